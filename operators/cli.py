"""vblend's command line, one handler for two entry points.

    blender -b rig.blend --command vblend VERB [options]          # the open file
    blender -b --command vblend VERB [options] FILE...            # each FILE in turn
    python tools/vblend.py VERB [options] FILE...                 # bpy module, no Blender binary

Grammar (options come before the files)::

    vblend VERB [--object NAME]... [--json PATH|-] [verb options] [FILE...]

    verify   [--frames START:END[:STEP]] [--tolerance T]
    limit    [--max-influences N] [--method OPTIMAL|DROP_LOWEST] [--quantize NONE|UNORM8|UNORM16]
             [--frames START:END[:STEP]] [--tolerance T] [--compare-methods] [--no-heatmap]
             [--envelopes-as-weights] [--save]
    palette  [--profile ID] [--palette-size N] [--fit-faces] [--save]
    bake     [--frames START:END[:STEP]] [--disable-modifier] [--save]
    export   --output PATH [--format GLB|NPZ] [--overwrite]
    demo     [--output DIR] [--render DIR]   (builds the demo rigs and runs every verb on them; takes no files)

FILE may be .blend (opened with Python auto-execution off and without its UI),
.glb/.gltf or .fbx (imported with Blender's bundled importers into an empty
file). Without FILE the verb runs on the file already open. ``--object``
(repeatable) picks meshes; by default every mesh an armature deforms.
``--save`` writes the .blend back, and nothing is ever written without it;
it needs a .blend input. ``--output`` may hold ``{stem}`` (the input file's
name without suffix) and ``{object}`` so that several files or objects get
their own exports. Negative frames need ``--frames=-10:20``.

Output: one JSON line per input file (``verb``, ``file``, ``exit_code``,
``passed``, ``objects``: one report per mesh, ``saved``, ``error``), strict
JSON (non-finite numbers are null), appended whole to ``--json PATH`` (never an
input, and only a new or empty file or earlier vblend JSON lines) or, with
``--json -``, written to stdout (everything else then goes to stderr, Blender's
own messages included). Human-readable summaries go to stdout otherwise. An
output that fails (full disk, closed pipe) is said once on stderr and the run
exits 2; the remaining files still run. ``--save`` replaces the .blend only
with a complete copy that reads back (operators/files.py).

Exit codes: 0 passed, 1 verification (or the operator's own check) over
tolerance, 2 bad input or usage, 3 an internal error (a vblend bug; the
traceback is in the JSON line). With several files the worst code wins.
Interrupted (SIGINT, SIGTERM, SIGHUP): 128 + the signal, after the write under
way has removed its temporary file; the remaining files are not run.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import logging
import math
import os
import re
import signal
import stat
import sys
import tempfile
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field

import bpy

from ..vblend_addon.errors import InvalidRigError, OutputPathError, VBlendError
from ..vblend_addon.metrics import error_within_tolerance
from ..vblend_addon.profiles import list_profiles
from ..vblend_addon.reports import stamped_report, unstamped
from ..vblend_addon.verification import DEFAULT_TOLERANCE
from . import demo, files
from .common import MAXFRAME, MINAFRAME
from .export import FORMATS
from .names import is_baked_key_name
from .panels import operator_available
from .properties import METHOD_ITEMS, QUANTIZE_ITEMS
from .rig import deformed_meshes, other_users, require_present, resolve_frames
from .verify import verify_object

__all__ = ["main", "load_input", "EXIT_PASSED", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERNAL", "INPUT_SUFFIXES"]

EXIT_PASSED = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3

INPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".fbx")

# The operator behind each verb (verify and demo call their functions directly).
VERB_OPERATORS = {
    "limit": "limit_influences",
    "palette": "build_palette",
    "bake": "bake_shape_keys",
    "export": "export_frames",
}


class _UsageError(Exception):
    pass


class _Exit(Exception):
    def __init__(self, status: int):
        super().__init__(status)
        self.status = status


class _InternalError(Exception):
    """An operator failed with a Python traceback: a bug, not bad input."""


class _Interrupted(BaseException):
    """SIGINT (Ctrl-C), SIGTERM or SIGHUP: stop the batch; every write on the way cleans up after itself."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_SIGNALS_RECEIVED: list[int] = []


def _on_signal(signum, _frame) -> None:
    first = not _SIGNALS_RECEIVED
    _SIGNALS_RECEIVED.append(signum)
    if first:  # later ones must not break the clean-up the first one started
        raise _Interrupted(signum)


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into _Interrupted for the run, so temporary files are removed.

    Without this a SIGTERM (a pipeline's timeout) killed the process in the
    middle of a write and left the ``.vblend-tmp-*`` file beside the target.
    """
    _SIGNALS_RECEIVED.clear()
    previous = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        number = getattr(signal, name, None)
        if number is not None:
            with contextlib.suppress(ValueError, OSError):  # not the main thread: leave signals alone
                previous[number] = signal.signal(number, _on_signal)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)


def _raise_if_interrupted() -> None:
    """An operator turns an exception in its execute into a RuntimeError: re-raise a signal that arrived there."""
    if _SIGNALS_RECEIVED:
        raise _Interrupted(_SIGNALS_RECEIVED[0])


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so Blender keeps control of the exit code."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: {message}")

    def exit(self, status=0, message=None):
        if message:
            print(message, file=sys.stderr, end="")
        raise _Exit(status)


def _common(cmd: argparse.ArgumentParser, files: bool = True) -> None:
    cmd.add_argument(
        "--object",
        action="append",
        metavar="NAME",
        help="mesh object to process; repeat for several (default: every mesh an armature deforms)",
    )
    cmd.add_argument("--json", metavar="PATH", help="write one JSON line per file here ('-' for stdout)")
    if files:
        cmd.add_argument(
            "files",
            nargs="*",
            metavar="FILE",
            help=".blend, .glb, .gltf or .fbx; none: the file already open (blender -b FILE --command vblend ...)",
        )


def _frames_option(cmd: argparse.ArgumentParser) -> None:
    cmd.add_argument(
        "--frames",
        type=_frames_arg,
        default=(True, 1, 250, 1),
        metavar="START:END[:STEP]",
        help="frame range (default: the armature's action; else the scene's)",
    )


def _save_option(cmd: argparse.ArgumentParser) -> None:
    cmd.add_argument("--save", action="store_true", help="write the .blend back (never done without this)")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vblend",
        description="Direct3D-style vertex blending checks, fixes and exports. Exit codes: 0 passed, "
        "1 over tolerance, 2 bad input or usage, 3 internal error.",
    )
    verbs = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser, metavar="VERB")

    demo_cmd = verbs.add_parser(
        "demo", help="build the demo rigs and run the whole pipeline on them: verify, limit, palette, bake, export"
    )
    demo_cmd.add_argument("--json", metavar="PATH", help="write the JSON report lines here ('-' for stdout)")
    demo_cmd.add_argument(
        "--output", metavar="DIR", help="folder for the exported GLB and NPZ files (default: a new temporary folder)"
    )
    demo_cmd.add_argument(
        "--render", metavar="DIR", help="also render each rig's capping-error heatmap and palette subsets as PNGs here"
    )

    cmd = verbs.add_parser("verify", help="compare vblend's deformation with Blender's, frame by frame")
    _frames_option(cmd)
    cmd.add_argument("--tolerance", type=_tolerance_arg, default=DEFAULT_TOLERANCE, help="fraction of the diagonal")
    _common(cmd)

    cmd = verbs.add_parser("limit", help="cap every vertex at N bone influences (vblend.limit_influences)")
    cmd.add_argument("--max-influences", type=int, default=4, metavar="N", help="influences kept per vertex (4)")
    cmd.add_argument("--method", choices=[item[0] for item in METHOD_ITEMS], default="OPTIMAL")
    cmd.add_argument("--quantize", choices=[item[0] for item in QUANTIZE_ITEMS], default="NONE")
    cmd.add_argument(
        "--frames",
        type=_frames_arg,
        default=(True, 1, 250, 1),
        metavar="START:END[:STEP]",
        help="poses the OPTIMAL fit and the error use (default: the armature's action)",
    )
    cmd.add_argument(
        "--tolerance",
        type=_tolerance_arg,
        default=None,
        help="exit 1 when the capping error exceeds this fraction of the diagonal (default: no check)",
    )
    cmd.add_argument("--compare-methods", action="store_true", help="also report the other method's error")
    cmd.add_argument("--no-heatmap", action="store_true", help="do not write the per-vertex error color attribute")
    cmd.add_argument(
        "--envelopes-as-weights",
        action="store_true",
        help="write the bone envelopes' influence as vertex-group weights first (hardware has no envelopes)",
    )
    _save_option(cmd)
    _common(cmd)

    cmd = verbs.add_parser("palette", help="split meshes into draw calls whose bones fit a palette (vblend.build_palette)")
    cmd.add_argument("--profile", choices=[p.id for p in list_profiles()], default="D3D_INDEXED_58")
    cmd.add_argument("--palette-size", type=int, default=0, metavar="N", help="for --profile CUSTOM")
    cmd.add_argument("--fit-faces", action="store_true", help="reduce faces needing more bones than the palette")
    _save_option(cmd)
    _common(cmd)

    cmd = verbs.add_parser("bake", help="bake the armature deformation into shape keys (vblend.bake_shape_keys)")
    _frames_option(cmd)
    cmd.add_argument(
        "--disable-modifier", action="store_true", help="turn the Armature modifiers off after baking (never deletes them)"
    )
    _save_option(cmd)
    _common(cmd)

    cmd = verbs.add_parser("export", help="export the frames of each mesh (vblend.export_frames)")
    cmd.add_argument("--output", required=True, metavar="PATH", help="file to write; may contain {stem} and {object}")
    cmd.add_argument("--format", choices=list(FORMATS), default="GLB")
    cmd.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    _common(cmd)
    return parser


def _frames_arg(text: str) -> tuple[bool, int, int, int]:
    """(use_action_range, start, end, step) from START:END[:STEP], inside Blender's frame limits."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or not all(p.lstrip("-").isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"must be START:END or START:END:STEP, got '{text}'")
    start, end = int(parts[0]), int(parts[1])
    step = int(parts[2]) if len(parts) == 3 else 1
    if step < 1 or end < start:
        raise argparse.ArgumentTypeError(f"'{text}' is empty: END must not be before START and STEP must be at least 1")
    if start < MINAFRAME or end > MAXFRAME:
        raise argparse.ArgumentTypeError(
            f"'{text}' is outside Blender's frames {MINAFRAME}..{MAXFRAME} (Blender clamps frames beyond them)"
        )
    return False, start, end, step


def _tolerance_arg(text: str) -> float:
    """A finite fraction >= 0: float() also takes 'nan', 'inf' and negatives."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got '{text}'") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (a fraction of the diagonal), got '{text}'")
    return value


# --- Input files -----------------------------------------------------------


def load_input(path: str) -> None:
    """Make ``path`` the current file: open a .blend (no scripts, no UI) or import a glTF/FBX into an empty file."""
    suffix = os.path.splitext(path)[1].lower()
    if os.path.isdir(path):
        raise InvalidRigError(f"Input '{path}' is a folder, not a file; give the files in it.")
    if suffix not in INPUT_SUFFIXES:
        raise InvalidRigError(f"Input '{path}': unsupported file type '{suffix}'; vblend reads {', '.join(INPUT_SUFFIXES)}.")
    if not os.path.isfile(path):
        raise InvalidRigError(f"Input '{path}' does not exist.")
    absolute = os.path.abspath(path)
    try:
        if suffix == ".blend":
            bpy.ops.wm.open_mainfile(filepath=absolute, load_ui=False, use_scripts=False)
        else:
            bpy.ops.wm.read_homefile(use_empty=True)
            with _stderr_kept_on_success():
                if suffix == ".fbx":
                    bpy.ops.import_scene.fbx(filepath=absolute)
                else:
                    bpy.ops.import_scene.gltf(filepath=absolute)
    except RuntimeError as error:
        raise InvalidRigError(f"Cannot read '{path}': {_operator_message(error)}") from None


@contextlib.contextmanager
def _stderr_kept_on_success() -> Iterator[None]:
    """Hold back what an importer prints on stderr; pass it on only if the import succeeds.

    Blender's FBX importer prints its own traceback for a corrupt file before
    failing; the reason is in the error vblend reports, so the traceback is dropped.
    """
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    try:
        held_file = tempfile.TemporaryFile()
    except OSError:  # a full temp folder: let the importer print as it would
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with held_file as held:
        os.dup2(held.fileno(), fd)
        succeeded = False
        try:
            yield
            succeeded = True
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            if succeeded:
                held.seek(0)
                with contextlib.suppress(OSError):
                    _write_all(fd, held.read())


def _targets(scene, names: list[str] | None) -> list:
    if names:
        targets = []
        for name in dict.fromkeys(names):  # --object A --object A: A once (twice would limit or bake it twice)
            obj = scene.objects.get(name)
            if obj is None:
                raise InvalidRigError(f"No object named '{name}' in scene '{scene.name}'.")
            require_present(obj)
            targets.append(obj)
        return targets
    targets = deformed_meshes(scene)
    if not targets:
        # A linked mesh whose library file is gone is only an Empty placeholder: say so.
        for obj in scene.objects:
            require_present(obj)
        raise InvalidRigError(f"Scene '{scene.name}' has no mesh deformed by an armature.")
    return targets


# --- Running one verb on one object ---------------------------------------


def _operator_message(error: RuntimeError) -> str:
    text = str(error).strip()
    # A refusal by the operator's poll ("Operator bpy.ops.vblend.verify.poll() <why>") carries the same message.
    text = re.sub(r"^Operator bpy\.ops\.[a-z_.]+\.poll\(\) ", "", text)
    for prefix in ("Error: ", "Warning: "):
        if text.startswith(prefix):
            text = text[len(prefix) :]
    return text


@contextlib.contextmanager
def _active(obj) -> Iterator[None]:
    """Make ``obj`` the active, only selected object for an operator; put activity and selection back after."""
    view_layer = bpy.context.view_layer
    if obj.name not in view_layer.objects:
        raise InvalidRigError(f"Object '{obj.name}' is not in view layer '{view_layer.name}' (excluded or hidden collection).")
    previous = view_layer.objects.active
    selected = [o for o in view_layer.objects if o.select_get()]
    for o in selected:
        o.select_set(False)
    view_layer.objects.active = obj
    obj.select_set(True)
    try:
        with bpy.context.temp_override(
            active_object=obj, object=obj, selected_objects=[obj], selected_editable_objects=[obj]
        ):
            yield
    finally:
        if obj.name_full in bpy.data.objects and obj.name in view_layer.objects:
            obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = previous


def _run_operator(verb: str, obj, options: dict) -> dict:
    """Run ``vblend.<verb>`` on ``obj`` with the options it knows; returns its JSON report, if it writes one."""
    operator = getattr(bpy.ops.vblend, verb)
    known = set(operator.get_rna_type().properties.keys())
    missing = sorted(set(options) - known)
    if missing:
        raise InvalidRigError(f"vblend.{verb} in this vblend build has no option {', '.join(missing)}.")
    _check_ranges(verb, operator.get_rna_type().properties, options)
    kwargs = dict(options)
    report: dict = {}
    with tempfile.TemporaryDirectory(prefix="vblend-cli-") as folder:
        report_path = os.path.join(folder, "report.json")
        if "report_path" in known:
            kwargs["report_path"] = report_path
        try:
            with _active(obj):
                result = operator("EXEC_DEFAULT", **kwargs)
        except RuntimeError as error:
            _raise_if_interrupted()
            message = _operator_message(error)
            if message.startswith("Python: Traceback"):
                raise _InternalError(f"vblend.{verb} failed on '{obj.name}': {message}") from None
            raise InvalidRigError(message) from None
        _raise_if_interrupted()
        if result != {"FINISHED"}:
            raise InvalidRigError(f"vblend.{verb} did not finish on '{obj.name}' ({', '.join(sorted(result))}).")
        if os.path.isfile(report_path):
            with open(report_path, encoding="utf-8") as handle:
                report = json.load(handle)
    return report


def _check_ranges(verb: str, properties, options: dict) -> None:
    """bpy.ops would clamp an out-of-range number silently: refuse it instead, naming the range."""
    for name, value in options.items():
        prop = properties[name]
        if prop.type in {"INT", "FLOAT"} and not isinstance(value, bool):
            if not prop.hard_min <= value <= prop.hard_max:
                raise InvalidRigError(
                    f"vblend.{verb}: {name} = {value} is outside {_number(prop.hard_min)}..{_number(prop.hard_max)}."
                )


def _number(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _shape_key_count(obj) -> int:
    keys = getattr(obj.data, "shape_keys", None)  # a non-mesh --object is refused by the operator
    return len(keys.key_blocks) if keys is not None else 0


def _check_json_is_no_backup(target: str, inputs: list[str]) -> None:
    """--save renames each .blend's backup into ``name.blend1``: a --json file there would be replaced, its lines lost."""
    resolved = os.path.realpath(target)
    for path in inputs:
        if path and re.fullmatch(re.escape(os.path.realpath(path)) + r"[0-9]+", resolved):
            raise _UsageError(
                f"--json: '{target}' is where --save keeps the backup of '{path}'; give another path"
            )


OUTPUT_PLACEHOLDERS = ("{stem}", "{object}")


def _check_output_template(template: str) -> None:
    """A usage error for a placeholder --output does not know (``{obj}``, ``{name}``): it would stay in the file name."""
    unknown = sorted(set(re.findall(r"\{[^{}]*\}", template)) - set(OUTPUT_PLACEHOLDERS))
    if unknown:
        raise _UsageError(
            f"vblend export: --output '{template}' has unknown placeholder(s) {', '.join(unknown)}; "
            f"it knows {' and '.join(OUTPUT_PLACEHOLDERS)}"
        )


def _output_path(template: str, obj, input_path: str) -> str:
    """--output with {stem} (the input file's name without suffix, whatever its type) and {object} filled in."""
    stem = os.path.splitext(os.path.basename(input_path))[0] if input_path else "untitled"
    filled = template.replace("{stem}", bpy.path.clean_name(stem)).replace("{object}", bpy.path.clean_name(obj.name))
    return files.absolute_path(filled)


def _same_file(a: str, b: str) -> bool:
    """True when the two paths name one file (hard links and symlinks included)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


@dataclass
class _Run:
    """One invocation: the parsed arguments and what it has written so far."""

    args: argparse.Namespace
    outputs: dict[str, str] = field(default_factory=dict)  # export path -> "'object' of 'input'" that wrote it
    input_path: str = ""  # the file being processed, for {stem}
    protected: list[str] = field(default_factory=list)  # inputs and the --json file: never an export target


def _process_object(run: _Run, obj, scene) -> dict:
    """One object's report (a dict with ``object`` and ``passed``)."""
    args = run.args
    if args.verb == "verify":
        use_action, start, end, step = args.frames
        frames = resolve_frames(obj, scene, use_action, start, end, step)
        report = verify_object(obj, scene, frames, args.tolerance)
        _say(report.summary())
        return stamped_report("verify", report.to_dict())

    verb = VERB_OPERATORS[args.verb]
    if args.verb == "limit":
        use_action, start, end, step = args.frames
        options = {
            "max_influences": args.max_influences,
            "method": args.method,
            "quantize": args.quantize,
            "use_action_range": use_action,
            "frame_start": start,
            "frame_end": end,
            "frame_step": step,
            "compare_methods": args.compare_methods,
            "write_heatmap": not args.no_heatmap,
            "use_envelopes_as_weights": args.envelopes_as_weights,
        }
    elif args.verb == "palette":
        options = {"profile": args.profile, "palette_size": args.palette_size, "fit_faces": args.fit_faces}
    elif args.verb == "bake":
        use_action, start, end, step = args.frames
        options = {
            "use_action_range": use_action,
            "frame_start": start,
            "frame_end": end,
            "frame_step": step,
            "disable_modifier": args.disable_modifier,
        }
    else:
        output = _output_path(args.output, obj, run.input_path)
        if output in run.outputs:
            raise OutputPathError(
                f"'{output}' would be written twice in one run (already by {run.outputs[output]}): "
                "put {stem} and/or {object} in --output (inputs of one name in different folders need "
                "separate runs)."
            )
        for path in run.protected:
            if _same_file(output, path):
                raise OutputPathError(f"--output '{output}' is '{path}', an input or the --json file of this run.")
        options = {"filepath": output, "format": args.format, "overwrite": args.overwrite}

    keys_before = _shape_key_count(obj)
    report = _run_operator(verb, obj, options)
    entry = {"object": obj.name, **report}
    if args.verb == "limit" and args.tolerance is not None:
        error = report.get("error") or {}
        entry["tolerance"] = args.tolerance
        entry["passed"] = error_within_tolerance(error, args.tolerance)
    entry.setdefault("passed", True)
    if args.verb == "bake":
        keys = obj.data.shape_keys
        entry.setdefault("shape_keys_before", keys_before)
        entry.setdefault("shape_keys_after", _shape_key_count(obj))
        entry.setdefault("baked_frames", sum(is_baked_key_name(k.name) for k in keys.key_blocks) if keys else 0)
        entry.setdefault("shared_with", other_users(obj))  # linked duplicates have the keys too
    if args.verb == "export":
        run.outputs[options["filepath"]] = f"'{obj.name}' of '{run.input_path}'"
        entry.setdefault("output", options["filepath"])
        if os.path.isfile(options["filepath"]):
            entry.setdefault("bytes", os.path.getsize(options["filepath"]))
    _say(f"{args.verb} {'done' if entry['passed'] else 'FAILED'} on '{obj.name}'")
    if args.verb in ("bake", "export"):
        entry = stamped_report(args.verb, entry)  # their reports exist only here; limit's and palette's come stamped
    return entry


def _require_savable(args, path: str) -> None:
    if getattr(args, "save", False) and not path.lower().endswith(".blend"):
        where = f"'{path}'" if path else "the current file (never saved)"
        raise InvalidRigError(f"--save writes the .blend back, but {where} is not a .blend file; nothing was changed.")


def blend_file_version(path: str) -> int | None:
    """The Blender version in a .blend's header (500 for 5.0), read through gzip or zstd; None if unreadable.

    bpy.data.version does not say it (measured: a header of 9.0 read as 5.0).
    """
    import gzip

    try:
        with open(path, "rb") as handle:
            head = handle.read(4)
            handle.seek(0)
            if head[:2] == b"\x1f\x8b":
                data = gzip.GzipFile(fileobj=handle).read(32)
            elif head == b"\x28\xb5\x2f\xfd":
                try:
                    import zstandard
                except ImportError:
                    return None
                data = zstandard.ZstdDecompressor().stream_reader(handle).read(32)
            else:
                data = handle.read(32)
    except (OSError, EOFError, ValueError):
        return None
    # "BLENDER-v279" (pointer size, endianness, 3 digits) or "BLENDER17-01v0500" (as _blendfile_header reads them).
    match = re.match(rb"BLENDER(?:[-_][vV]([0-9]{3})|[0-9]{2}-[0-9]{2}[vV]([0-9]{4}))", data)
    return int(match.group(1) or match.group(2)) if match else None


def _require_not_newer(args, path: str) -> None:
    """--save of a file from a newer Blender would write it in this version's format: what it cannot read is lost."""
    if not getattr(args, "save", False):
        return
    version = blend_file_version(path)
    this = bpy.app.version[0] * 100 + bpy.app.version[1]
    if version is not None and version > this:
        raise InvalidRigError(
            f"--save: '{path}' was written by Blender {version // 100}.{version % 100}, newer than this Blender "
            f"{bpy.app.version[0]}.{bpy.app.version[1]}; saving it here would drop what this version cannot read. "
            "Nothing was changed: run without --save, or with that Blender."
        )


def _leave_edit_mode() -> list[str]:
    """Switch every object of a file saved in Edit (or another) mode to Object Mode; their names.

    A shell user cannot leave Edit Mode; the file on disk changes only with --save.
    """
    view_layer = bpy.context.view_layer
    busy = [o for o in bpy.data.objects if o.mode != "OBJECT"]
    if not busy:
        return []
    for _attempt in range(len(busy)):  # one call per mode in use (Edit of several meshes, Pose, ...)
        visible = [o for o in busy if o.mode != "OBJECT" and o.name in view_layer.objects]
        if not visible:
            break
        with bpy.context.temp_override(
            active_object=visible[0], object=visible[0], selected_objects=visible, selected_editable_objects=visible
        ):
            bpy.ops.object.mode_set(mode="OBJECT")
    still = [o.name for o in busy if o.mode != "OBJECT"]
    if still:
        raise InvalidRigError(f"Cannot switch {', '.join(repr(n) for n in still)} to Object Mode.")
    return [o.name for o in busy]


def _check_saved_blend(path: str, expected_objects: set[str]) -> None:
    """OutputPathError unless ``path`` is a complete .blend that Blender reads back with the scene's objects.

    A truncated .blend lacks its DNA block (written last), so reading it fails.
    """
    try:
        with bpy.data.libraries.load(path) as (data_from, _data_to):
            found = set(data_from.objects)
    except (OSError, RuntimeError) as error:
        reason = str(error).strip().removeprefix("Error: ").strip()
        raise OutputPathError(f"the saved file does not read back ({reason})") from None
    missing = sorted(expected_objects - found)
    if missing:
        raise OutputPathError(f"the saved file lacks object(s) {', '.join(missing[:5])}")


def _save_blend(path: str) -> None:
    """Save the open file over ``path`` atomically: a copy into the same folder, read back, then renamed.

    ``copy=True`` leaves bpy.data.filepath as it was; compression and
    relative paths follow the file's own settings, as save_mainfile does.
    Blender's numbered backup (.blend1) is made as save_mainfile would.
    """
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise OutputPathError(f"Cannot save '{path}': the file is read-only; nothing was changed.")
    expected = {o.name for o in bpy.data.objects if o.library is None}

    def produce(temp: str) -> None:
        try:
            # relative_remap=False: the paths stay as written, as Ctrl-S keeps them (the temporary file is
            # beside the real one, which is not the opened path's folder when that path is a symlink).
            bpy.ops.wm.save_as_mainfile(filepath=temp, copy=True, check_existing=False, relative_remap=False)
        except RuntimeError as error:
            raise OutputPathError(_operator_message(error)) from None

    def check(temp: str) -> None:
        _check_saved_blend(temp, expected)

    try:
        files.write_via(path, produce, suffix=".blend", check=check, overwrite=True, backup=_backup_versions())
    except OutputPathError as error:
        reason = str(error).removeprefix(f"Cannot write '{files.resolve_path(path)}': ").rstrip(".")
        raise OutputPathError(f"Cannot save '{path}': {reason}; the file on disk is unchanged.") from None


def _backup_versions() -> int:
    return int(getattr(bpy.context.preferences.filepaths, "save_version", 0))


def _process_file(run: _Run, path: str | None) -> dict:
    """Load ``path`` (None: the open file), run the verb on its meshes, save if asked; one JSON line."""
    args = run.args
    line = {"verb": args.verb, "file": path if path is not None else bpy.data.filepath}
    objects: list[dict] = []
    run.input_path = path if path is not None else bpy.data.filepath
    try:
        _require_savable(args, run.input_path)
        if path is not None:
            load_input(path)
        _require_not_newer(args, bpy.data.filepath)
        switched = _leave_edit_mode()
        if switched:
            _say(f"vblend: switched {', '.join(repr(n) for n in switched)} to Object Mode (the file was saved in another mode)")
        scene = bpy.context.scene
        for obj in _targets(scene, args.object):
            objects.append(_process_object(run, obj, scene))
        passed = all(o.get("passed", True) for o in objects)
        saved = False
        if getattr(args, "save", False):
            _save_blend(bpy.data.filepath)
            saved = True
        line.update(exit_code=EXIT_PASSED if passed else EXIT_FAILED, passed=passed, saved=saved, error=None)
    except VBlendError as error:
        _say(f"vblend: {error}", error=True)
        line.update(exit_code=EXIT_BAD_INPUT, passed=False, saved=False, error=str(error))
    except _InternalError as error:
        _say(f"vblend: internal error: {error}", error=True)
        line.update(exit_code=EXIT_INTERNAL, passed=False, saved=False, error=str(error))
    except Exception:  # (the command line is the boundary: one asset's bug must not stop the batch)
        text = traceback.format_exc()
        _say(f"vblend: internal error (a bug, please report it):\n{text}", error=True)
        line.update(exit_code=EXIT_INTERNAL, passed=False, saved=False, error=text)
    line["objects"] = objects
    return line


# --- Output ----------------------------------------------------------------

_HUMAN = [sys.stdout]
# Output failures of this run (a closed pipe, a full disk): each said once on stderr, and the run exits 2.
_OUTPUT_ERRORS: list[str] = []


def _output_failed(message: str) -> None:
    if message not in _OUTPUT_ERRORS:
        _OUTPUT_ERRORS.append(message)
        with contextlib.suppress(OSError, ValueError):
            print(f"vblend: {message}", file=sys.stderr, flush=True)


def _silence_stdout() -> None:
    """After EPIPE: point stdout at /dev/null, so that later prints and the exit's flush do not fail again."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _say(text: str, error: bool = False) -> None:
    stream = sys.stderr if error else _HUMAN[0]
    try:
        print(text, file=stream, flush=True)
    except (OSError, ValueError) as failure:
        if stream is sys.stderr:
            return  # nowhere left to say anything
        _output_failed(f"cannot write to stdout: {getattr(failure, 'strerror', None) or failure}; the remaining files still run")
        if isinstance(failure, BrokenPipeError):
            _silence_stdout()


@contextlib.contextmanager
def _stdout_as_stderr() -> Iterator[None]:
    """Send everything printed to stdout (Python and C code alike) to stderr, so stdout stays JSON only."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        fd = None
    saved = os.dup(fd) if fd is not None else None
    if saved is not None:
        sys.stderr.flush()
        os.dup2(sys.stderr.fileno(), fd)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


JSON_VERBS = ("verify", "limit", "palette", "bake", "export", "demo")


def is_vblend_json_lines(handle_fd: int) -> bool:
    """True when the open regular file is empty or every non-blank line is a vblend JSON line.

    A vblend line is a JSON object whose ``verb`` is one of vblend's verbs and
    that has an ``exit_code``: what this command line writes, and nothing a
    user would keep in a .blend, an image or a hand-written JSON file.
    """
    size = os.fstat(handle_fd).st_size
    offset = 0
    pending = b""
    while offset < size:
        chunk = os.pread(handle_fd, 1 << 20, offset)
        if not chunk:
            break
        offset += len(chunk)
        pending += chunk
        *lines, pending = pending.split(b"\n")
        if not all(_is_vblend_line(text) for text in lines):
            return False
    return _is_vblend_line(pending)


def _is_vblend_line(text: bytes) -> bool:
    if not text.strip():
        return True
    try:
        value = json.loads(text)
    except ValueError:  # UnicodeDecodeError included
        return False
    return isinstance(value, dict) and value.get("verb") in JSON_VERBS and "exit_code" in value


class _JsonLines:
    """Where JSON lines go: a file the user named, stdout ('-'), or nowhere.

    A named file is opened for appending, and only if it is not one of the
    inputs and is empty, new, or already vblend JSON lines (else a usage
    error, before any input loads). Each line is appended whole under an
    exclusive lock, in one write; a failed write is cut back, so concurrent
    runs sharing one file never interleave and a full disk leaves the earlier
    lines as they were.
    """

    def __init__(self, target: str | None, inputs: list[str]):
        self.target = target
        self._fd: int | None = None
        self._regular = False
        self._failed = False
        if target == "":
            # Usually an unset shell variable (--json "$OUT"): no JSON at all would pass unnoticed.
            raise _UsageError("--json: the path is empty (give a file, or '-' for stdout)")
        if target and target != "-":
            self._fd = self._open(target, inputs)

    @staticmethod
    def _open(target: str, inputs: list[str]) -> int:
        if os.path.isdir(target):
            raise _UsageError(f"--json: '{target}' is a folder")
        folder = os.path.dirname(os.path.abspath(target))
        if not os.path.isdir(folder):
            raise _UsageError(f"--json: folder '{folder}' does not exist")
        for path in inputs:
            if path and os.path.exists(path) and _same_file(target, path):
                raise _UsageError(f"--json: '{target}' is the input file '{path}'; vblend never writes over an input")
        resolved = target
        if os.path.islink(target) and not os.path.exists(target):
            # A dangling symlink: create the file it names (O_EXCL on the link itself says "File exists").
            resolved = os.path.realpath(target)
            if not os.path.isdir(os.path.dirname(resolved)):
                raise _UsageError(f"--json: '{target}' links to '{resolved}', whose folder does not exist")
        try:
            try:
                fd = os.open(resolved, os.O_RDWR | os.O_APPEND)
            except FileNotFoundError:
                fd = os.open(resolved, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o666)
            except OSError as error:
                if error.errno not in (errno.EACCES, errno.EISDIR, errno.ENXIO, errno.EINVAL):
                    raise
                fd = os.open(resolved, os.O_WRONLY | os.O_APPEND)  # a device or FIFO such as /dev/stdout
        except OSError as error:
            raise _UsageError(f"--json: cannot write '{target}': {error.strerror}") from None
        try:
            if stat.S_ISREG(os.fstat(fd).st_mode) and not is_vblend_json_lines(fd):
                raise _UsageError(
                    f"--json: '{target}' exists and is not a vblend JSON-lines file; refusing to write over it "
                    "(give a new path, an empty file or an earlier --json output)"
                )
        except BaseException:
            os.close(fd)
            raise
        return fd

    @property
    def to_stdout(self) -> bool:
        return self.target == "-"

    def quiet(self):
        return _stdout_as_stderr() if self.to_stdout else contextlib.nullcontext()

    def write(self, line: dict) -> None:
        """Write one line; an output failure is said once on stderr (and makes the run exit 2), never raised."""
        if self._failed:
            return
        data = (json.dumps(line, allow_nan=False, default=files.json_default) + "\n").encode("utf-8")
        try:
            if self.to_stdout:
                sys.stdout.flush()
                _write_whole(sys.stdout.fileno(), data)
            elif self._fd is not None:
                self._append(data)
        except OSError as error:
            where = "stdout" if self.to_stdout else f"'{self.target}'"
            _output_failed(f"--json: cannot write to {where}: {error.strerror or error}; the remaining files still run")
            self._failed = True
            if isinstance(error, BrokenPipeError):
                _silence_stdout()

    def _append(self, data: bytes) -> None:
        fd = self._fd
        regular = stat.S_ISREG(os.fstat(fd).st_mode)
        if not regular:
            _write_all(fd, data)
            return
        locked = _lock(fd)
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                data = b"\n" + data  # an earlier line without its newline: keep lines apart
            try:
                _write_all(fd, data)
            except OSError:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, size)  # no partial line left behind
                raise
        finally:
            if locked:
                _unlock(fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _write_whole(fd: int, data: bytes) -> None:
    """``_write_all``; on a regular file (stdout redirected to one) a failed write is cut back: no partial line."""
    try:
        regular = stat.S_ISREG(os.fstat(fd).st_mode)
        start = os.lseek(fd, 0, os.SEEK_CUR) if regular else -1
    except OSError:
        regular, start = False, -1
    try:
        _write_all(fd, data)
    except OSError:
        if regular:
            with contextlib.suppress(OSError):
                if os.fstat(fd).st_size > start >= 0:
                    os.ftruncate(fd, start)
                    os.lseek(fd, start, os.SEEK_SET)
        raise


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.EIO, "short write")
        view = view[written:]


def _lock(fd: int) -> bool:
    try:
        import fcntl
    except ImportError:  # Windows: O_APPEND alone
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError:
        return False
    return True


def _unlock(fd: int) -> None:
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)


def _sanitize(value):
    """Strict JSON (RFC 8259) has no inf or NaN: they become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_sanitize(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _sanitize(value.tolist())
    return value


# --- Entry point -----------------------------------------------------------


# The demo rigs: the D3D tutorial's tube bent by two matrices (2 influences),
# and a 6-bone chain whose wide falloff gives vertices 5 influences, so that
# capping to 4 and fitting faces to 4 matrices have real work to do.
DEMO_RIGS = (("Tube2", 2, 2, 0.35), ("Tube6", 6, 5, 1.0))
DEMO_PROFILE = "D3D8_NONINDEXED_4"


def _demo_steps(obj, scene, folder: str) -> list[dict]:
    """The pipeline on one demo mesh, each step's report with its ``step`` name and ``passed``."""
    steps = []

    def verify(label: str) -> None:
        frames = resolve_frames(obj, scene, True, 1, 250, 1)
        report = verify_object(obj, scene, frames, DEFAULT_TOLERANCE)
        _say(f"  {label}: {report.summary()}")
        steps.append({"step": label, **report.to_dict()})

    def operator(label: str, verb: str, options: dict, summary) -> dict:
        report = _run_operator(verb, obj, options)
        _say(f"  {label}: {summary(report)}")
        # A step is the report plus its label, so not the report its schema describes: unstamped.
        steps.append({"step": label, "passed": True, **unstamped(report)})
        return report

    verify("verify")
    operator(
        "limit",
        "limit_influences",
        {"max_influences": 4, "method": "OPTIMAL", "use_action_range": True},
        lambda r: f"{r['vertices_over_cap']} vertices over 4, max error "
        f"{(r['error'] or {}).get('max_error_relative', 0.0):.2e} of the diagonal",
    )
    verify("verify after limit")
    operator(
        "palette",
        "build_palette",
        {"profile": DEMO_PROFILE, "fit_faces": True},
        lambda r: f"{r['subset_count']} draw calls of at most {r['palette_size']} matrices, "
        f"{r['duplicated_vertices']} vertices duplicated, {r['fitting']['fitted_faces']} faces fitted "
        f"(max error {r['fitting']['max_error_relative']:.2e} of the diagonal)",
    )
    operator(
        "bake",
        "bake_shape_keys",
        {"use_action_range": True},
        lambda r: f"{sum(is_baked_key_name(k.name) for k in obj.data.shape_keys.key_blocks)} frames baked into shape keys",
    )
    for fmt in FORMATS:
        path = os.path.join(folder, f"{bpy.path.clean_name(obj.name)}.{fmt.lower()}")
        operator(
            f"export {fmt}",
            "export_frames",
            {"filepath": path, "format": fmt, "overwrite": False},
            lambda _r, path=path: f"{path} ({os.path.getsize(path)} bytes)",
        )
        steps[-1]["output"] = path
    return steps


def _demo_lines(folder: str | None, pictures: str | None = None) -> list[dict]:
    """One JSON line per demo rig, after running every step on it (and rendering its pictures into ``pictures``)."""
    if pictures is not None:
        if not os.path.isdir(pictures):
            raise _UsageError(f"vblend demo: --render folder '{pictures}' does not exist")
        existing = [p for name, *_rig in DEMO_RIGS for p in demo.picture_paths(pictures, name) if os.path.lexists(p)]
        if existing:
            raise _UsageError(f"vblend demo: --render: {', '.join(existing)} already exist; the demo replaces nothing")
    if folder is None:
        folder = tempfile.mkdtemp(prefix="vblend-demo-")
    elif not os.path.isdir(folder):
        raise _UsageError(f"vblend demo: --output folder '{folder}' does not exist")
    else:
        # The user's folder: the demo replaces nothing in it (it has no --overwrite).
        names = [f"{bpy.path.clean_name(name)}.{fmt}" for name, *_rig in DEMO_RIGS for fmt in ("glb", "npz")]
        existing = [name for name in names if os.path.lexists(os.path.join(folder, name))]
        if existing:
            raise _UsageError(
                f"vblend demo: --output folder '{folder}' already has {', '.join(existing)}; the demo writes "
                f"{', '.join(names)} and replaces nothing: give a new or empty folder"
            )
    _say(f"vblend demo: exports go to {folder}")
    lines = []
    for name, bones, influences, falloff in DEMO_RIGS:
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        demo.build_tube_rig(scene, name=name, bone_count=bones, max_influences=influences, falloff=falloff)
        line = {"verb": "demo", "file": f"demo:{name}", "saved": False, "error": None}
        objects = []
        try:
            for obj in deformed_meshes(scene):
                _say(f"'{obj.name}': {bones} bones, up to {influences} influences per vertex")
                steps = _demo_steps(obj, scene, folder)
                objects.append({"object": obj.name, "passed": all(s["passed"] for s in steps), "steps": steps})
                if pictures is not None:
                    objects[-1]["pictures"] = demo.render_pictures(obj, scene, pictures)
                    _say(f"  pictures: {', '.join(objects[-1]['pictures'])}")
            passed = all(o["passed"] for o in objects)
            line.update(exit_code=EXIT_PASSED if passed else EXIT_FAILED, passed=passed)
        except VBlendError as error:
            _say(f"vblend: {error}", error=True)
            line.update(exit_code=EXIT_BAD_INPUT, passed=False, error=str(error))
        except _InternalError as error:
            _say(f"vblend: internal error: {error}", error=True)
            line.update(exit_code=EXIT_INTERNAL, passed=False, error=str(error))
        line["objects"] = objects
        lines.append(line)
    return lines


def main(argv: list[str], *, files_required: bool = False, stdout_closed: bool = False) -> int:
    """Run one vblend command over its input files; returns the process exit code.

    files_required : refuse to run on the current file (the bpy-module entry
                     point has no open file, only Blender's startup scene)
    stdout_closed  : the process started with stdout closed (now /dev/null):
                     ``--json -`` then has nowhere to go, an output failure
    """
    try:
        args = _parser().parse_args(argv)
        if files_required and args.verb != "demo" and not args.files:
            raise _UsageError(f"vblend {args.verb}: give at least one FILE (.blend, .glb, .gltf or .fbx)")
        if args.verb == "export":
            _check_output_template(args.output)
        if getattr(args, "save", False) and args.json not in (None, "", "-"):
            _check_json_is_no_backup(args.json, list(args.files or []) or [bpy.data.filepath])
        inputs = list(getattr(args, "files", None) or []) or ([bpy.data.filepath] if bpy.data.filepath else [])
        output = _JsonLines(args.json, inputs)
    except _Exit as done:
        return done.status
    except _UsageError as error:
        print(error, file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.verb in VERB_OPERATORS and not operator_available(VERB_OPERATORS[args.verb]):
        output.close()
        print(
            f"vblend {args.verb}: not available: the operator vblend.{VERB_OPERATORS[args.verb]} "
            "is not registered in this vblend build.",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    _HUMAN[0] = sys.stderr if output.to_stdout else sys.stdout
    worst = EXIT_PASSED
    run = _Run(args)
    run.protected = [*inputs] + ([args.json] if args.json and args.json != "-" else [])
    _OUTPUT_ERRORS.clear()
    if stdout_closed and output.to_stdout:
        _output_failed("--json -: stdout is closed, so no JSON line can be written; the files still run")
    # Blender's importers log to stdout; a closed pipe must not print logging's own tracebacks.
    raise_logging_errors, logging.raiseExceptions = logging.raiseExceptions, False
    try:
        if args.verb == "demo":
            try:
                with output.quiet():
                    lines = _demo_lines(args.output, args.render)
            except _UsageError as error:
                print(error, file=sys.stderr)
                return EXIT_BAD_INPUT
            for line in lines:
                output.write(_sanitize(line))
                worst = max(worst, line["exit_code"])
            return max(worst, EXIT_BAD_INPUT) if _OUTPUT_ERRORS else worst
        with _interruptible():  # the whole batch: a signal between two files stops it too
            for path in args.files or [None]:
                try:
                    with output.quiet():
                        line = _process_file(run, path)
                    output.write(_sanitize(line))
                except _Interrupted as stop:
                    return _stopped(stop, args.verb, run.input_path, output)
                worst = max(worst, line["exit_code"])
        return max(worst, EXIT_BAD_INPUT) if _OUTPUT_ERRORS else worst
    finally:
        output.close()
        _HUMAN[0] = sys.stdout
        logging.raiseExceptions = raise_logging_errors


def _stopped(stop: _Interrupted, verb: str, path: str, output: _JsonLines) -> int:
    """Say once that a signal stopped the batch, with a JSON line for the file it stopped; 128 + the signal."""
    name = signal.Signals(stop.signum).name
    _say(f"vblend: interrupted by {name}; nothing partial was left, the remaining files were not run", error=True)
    code = 128 + stop.signum
    line = {"verb": verb, "file": path, "exit_code": code, "passed": False, "saved": False}
    output.write({**line, "error": f"interrupted by {name}", "objects": []})
    return code


def register() -> None:
    if hasattr(bpy.utils, "register_cli_command"):
        global _cli_handle
        _cli_handle = bpy.utils.register_cli_command("vblend", main)


def unregister() -> None:
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None


_cli_handle = None
classes = ()
