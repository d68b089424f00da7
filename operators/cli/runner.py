"""Running a request on one file: load it, run each verb of the chain on its meshes, save; one JSON line.

Each verb runs through the plan/apply pair its operator module declared
(operators/verbs/registry.py), the same functions the operator's ``execute`` calls;
what a verb writes besides the scene (its ``outputs``) and whether it changes
the file are properties of the verb: no verb is named here.
A step that fails stops the file's chain; the steps after it are listed as
not run, with why. The exit code of a file is its worst step's.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import bpy

from ...vblend_addon.errors import InvalidRigError, OutputPathError, VBlendError
from ...vblend_addon.reports import stamped_report
from .. import files
from ..scene.discovery import drivers_not_run
from ..verbs import registry as verbs
from . import inputs
from .grammar import Request, vblend_version
from .output import Interrupted, raise_if_interrupted, same_file, say

__all__ = ["Run", "process_file", "run_variants", "LINE_SCHEMA", "EXIT_PASSED", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERNAL", "worker_failed_line"]

EXIT_PASSED = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3

# docs/schemas/cli-line.schema.json
LINE_SCHEMA = "vblend.cli-line/2"


@dataclass
class Run:
    """One invocation: the request and what it has written so far."""

    request: Request
    outputs: dict[str, str] = field(default_factory=dict)  # real path written -> "'object' of 'input'" (or the input) that wrote it
    input_path: str = ""  # the file being processed, for {stem} ("" for an unsaved open file)
    under_way: bool = False  # a file is being processed and its line is not written yet
    protected: list[str] = field(default_factory=list)  # inputs and the --json file: never an output
    drivers_not_run: list[dict] = field(default_factory=list)  # this file's Python drivers that failed (discovery.drivers_not_run)
    # --jobs worker: asks the parent for a path (who wrote it in an earlier file, or None: it is this file's now)
    reserve: Callable[[str, str], str | None] | None = None
    claiming: str = ""  # the path ``reserve`` is asked for (--scheduler removes what a killed worker left there)

    @property
    def args(self) -> argparse.Namespace:
        return self.request.args


def new_line(run: Run, path: str) -> dict:
    return {"schema": LINE_SCHEMA, "vblend_version": vblend_version(), "verb": run.request.name, "file": path}


@contextlib.contextmanager
def _active(obj) -> Iterator[None]:
    """Make ``obj`` the active, only selected object, as for its operator; put activity and selection back after."""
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


def input_stem(input_path: str) -> str:
    stem = os.path.splitext(os.path.basename(input_path))[0] if input_path else "untitled"
    return bpy.path.clean_name(stem)


def _claim(run: Run, path: str, flag: str, by: str) -> None:
    """OutputPathError when ``path`` is an input, the --json file, or already written in this run.

    Under --jobs the worker asks its parent last (``run.reserve``), which
    knows what every earlier file of the batch wrote: the same refusal as one process.
    """

    def written_twice(earlier: str) -> OutputPathError:
        return OutputPathError(
            f"'{path}' would be written twice in one run (already by {earlier}): "
            + (
                "put {stem} and/or {object} in --output (inputs of one name in different folders need separate runs)."
                if flag == "--output"
                else "put {stem} in --save-as (inputs of one name in different folders need separate runs)."
            )
        )

    key = _output_key(path)
    if key in run.outputs:
        raise written_twice(run.outputs[key])
    for protected in run.protected:
        if protected and same_file(path, protected):
            raise OutputPathError(f"{flag} '{path}' is '{protected}', an input or the --json file of this run.")
    run.claiming = path
    earlier = run.reserve(key, by) if run.reserve is not None else None
    if earlier is not None:
        raise written_twice(earlier)
    run.outputs[key] = by


def _output_key(path: str) -> str:
    """What names the file ``path`` will be, whatever the way to it: out/x.npz, link-to-out/x.npz and
    bind-mount-of-out/x.npz are one file (its folder's device and inode, and its name); the real path for a
    folder that does not exist yet."""
    real = os.path.realpath(path)
    try:
        folder = os.stat(os.path.dirname(real))
    except OSError:
        return real
    return f"{folder.st_dev}:{folder.st_ino}/{os.path.basename(real)}"


def _variants(run: Run, verb: verbs.Verb, values: argparse.Namespace, obj) -> list[argparse.Namespace]:
    """The runs of ``verb`` on ``obj``: one, or one per file the verb writes (its ``outputs``), each path claimed."""
    if verb.outputs is None:
        return [values]
    variants = []
    for variant in verb.outputs(values, obj, input_stem(run.input_path)):
        _claim(run, variant.filepath, "--output", f"'{obj.name}' of '{run.input_path}'")
        for beside in getattr(variant, "companion_paths", ()):  # written beside it as one set (VAT's textures)
            _claim(run, beside, "--output", f"'{obj.name}' of '{run.input_path}' (beside '{variant.filepath}')")
        variants.append(variant)
    return variants


def run_variants(verb: verbs.Verb, obj, scene, variants: list[argparse.Namespace], prefix: str = "") -> list[dict]:
    """``verb`` on ``obj`` once per set of values: each run's report entry (stamped, with ``passed``).

    Every run's plan (the target's refusals: exists, permission) before the first is applied, so a refused
    second file leaves no first file behind. Says each summary (after ``prefix``), and the report's warnings on stderr.
    """
    entries = []
    with _active(obj):
        plans = [verb.planned(obj, scene, variant) for variant in variants]
    # The files of this mesh's runs that exist before any is applied: only the others are removed on a failure.
    existed = {path: os.path.lexists(path) for variant in variants for path in _written_by(variant)}
    written: list[str] = []
    for variant, plan in zip(variants, plans, strict=True):
        try:
            with _active(obj):
                report = verb.apply(plan)
        except VBlendError as error:
            if not written:
                raise
            # The error's own class from vblend_addon/errors.py (a subclass may take other arguments).
            kind = next(k for k in type(error).__mro__ if k.__module__ == VBlendError.__module__)
            raise kind(f"{error} {_undo_written(obj, written, existed)}") from error
        written += _written_by(variant)
        entry = stamped_report(verb.cli, {"object": obj.name, **report})
        entry.update(verb.verdict(report, variant))
        entries.append(entry)
        say(prefix + verb.summary_line(obj, plan, report))
        for warning in report.get("warnings", ()):  # engine limits the export breaks (vblend_addon/budgets.py)
            say(f"vblend: warning: '{obj.name}': {warning}", error=True)
    return entries


def _written_by(variant: argparse.Namespace) -> list[str]:
    """The files one run writes: its ``filepath`` (an export's) and the set written beside it (VAT's textures)."""
    path = getattr(variant, "filepath", None)
    return [path, *getattr(variant, "companion_paths", ())] if path else []


def _undo_written(obj, written: list[str], existed: dict[str, bool]) -> str:
    """Remove the files a failed run's earlier runs on ``obj`` created (its other --clip-frames parts, {action}
    files, --output formats): a mesh's files are all written or none. One it replaced (--overwrite) cannot be
    put back and stays, named. Returns the sentence saying so."""
    removed, kept = [], []
    for path in written:
        if existed.get(path):
            kept.append(path)
            continue
        with contextlib.suppress(OSError):
            os.unlink(path)
        (kept if os.path.lexists(path) else removed).append(path)
    said = f"The {len(removed)} file(s) already written for mesh '{obj.name}' were removed: {removed}." if removed else ""
    if kept:
        said += f" Written for mesh '{obj.name}' and kept (replaced with --overwrite, or not removable): {kept}."
    return said.strip()


def _run_step(run: Run, verb: verbs.Verb, objects: list, scene) -> dict:
    """One verb on every target mesh: the step's entry (``verb``, ``status``, ``exit_code``, ``objects``, ``error``)."""
    started = time.perf_counter()
    entries: list[dict] = []
    step = {"verb": verb.cli, "status": "passed", "exit_code": EXIT_PASSED, "objects": entries, "error": None}
    try:
        values = run.request.values(verb)
        for obj in objects:
            entries += run_variants(verb, obj, scene, _variants(run, verb, values, obj))
        if not all(entry["passed"] for entry in entries):
            step.update(status="failed", exit_code=EXIT_FAILED)
    except VBlendError as error:
        raise_if_interrupted()
        say(f"vblend: {error}", error=True)
        step.update(status="error", exit_code=EXIT_BAD_INPUT, error=str(error))
    except UnicodeDecodeError as error:  # a bone, group or other name Blender cannot hand to Python
        raise_if_interrupted()
        message = NOT_UTF8.format(error=error)
        say(f"vblend: {message}", error=True)
        step.update(status="error", exit_code=EXIT_BAD_INPUT, error=message)
    except Exception:  # (the command line is the boundary: one asset's bug must not stop the batch)
        raise_if_interrupted()
        text = traceback.format_exc()
        say(f"vblend: internal error (a bug, please report it):\n{text}", error=True)
        step.update(status="error", exit_code=EXIT_INTERNAL, error=text)
    step["seconds"] = round(time.perf_counter() - started, 3)
    return step


def _not_run(verb: verbs.Verb, reason: str) -> dict:
    return {"verb": verb.cli, "status": "not run", "exit_code": None, "objects": [], "error": None, "reason": reason}


def _require_savable(run: Run, path: str) -> None:
    if getattr(run.args, "save", False) and not path.lower().endswith(".blend"):
        where = f"'{path}'" if path else "the current file (never saved)"
        raise InvalidRigError(
            f"--save writes the .blend back, but {where} is not a .blend file; nothing was changed "
            "(--save-as writes a new .blend for any input)."
        )


def _shown_name(block) -> tuple[str, str]:
    """A data-block's type and name as Blender's text of it shows them (each byte that is not UTF-8 as U+FFFD).

    ``block.name`` raises UnicodeDecodeError for such a name (and ``repr(block)`` crashed Blender 5.0);
    ``str(block)`` is '<bpy_struct, Object("\ufffd\ufffdod") at 0x...>'.
    """
    match = re.search(r'<bpy_struct, (\w+)\("(.*)"\) at 0x', str(block), re.S)
    if match is None:
        return type(block).__name__, "(its name cannot be shown)"
    return match.group(1), match.group(2)


def _require_utf8_names() -> None:
    """InvalidRigError naming (with U+FFFD) the first data-block of the file whose name is not UTF-8.

    Nothing could name it in a report, and Blender's own Python (the glTF
    exporter, reading a saved file back) fails on it part way.
    """
    for attribute in dir(bpy.data):
        collection = getattr(bpy.data, attribute, None)
        if not isinstance(collection, bpy.types.bpy_prop_collection):
            continue
        for block in collection:
            if not isinstance(block, bpy.types.ID):
                break
            try:
                owner = block.name
            except UnicodeDecodeError:
                _refuse_not_utf8(block, "")
            # The names inside it that vblend or the glTF exporter reads: bones, vertex groups, modifiers, shape
            # keys, a mesh's attributes and UV maps (a UV map's failed Limit after the bake had run, unnamed).
            parts = [
                *(getattr(block, "bones", None) or ()),
                *(getattr(block, "vertex_groups", None) or ()),
                *(getattr(block, "modifiers", None) or ()),
                *(getattr(block, "key_blocks", None) or ()),
                *(getattr(block, "attributes", None) or ()),
                *(getattr(block, "uv_layers", None) or ()),
            ]
            for part in parts:
                try:
                    part.name  # noqa: B018 (reading it is the check)
                except UnicodeDecodeError:
                    _refuse_not_utf8(part, f" of {_shown_name(block)[0]} '{owner}'")


def _refuse_not_utf8(thing, where: str) -> None:
    kind, shown = _shown_name(thing)
    raise InvalidRigError(
        f"{kind} '{shown}'{where} has a name that is not valid UTF-8 (each bad byte shown as \ufffd); "
        "vblend cannot name it in its reports or outputs: rename it in Blender. Nothing was changed."
    )


NOT_UTF8 = (
    "A name in this file is not valid UTF-8 ({error}); vblend cannot name it in its reports or outputs: "
    "rename it in Blender."
)


def _load(run: Run, path: str | None) -> list:
    """Load the file and find the meshes to work on."""
    _require_savable(run, run.input_path)
    run.drivers_not_run = []
    enable_autoexec = bool(getattr(run.args, "enable_autoexec", False))
    if path is not None:
        inputs.load_input(path, allow_outside_uris=bool(getattr(run.args, "allow_outside_uris", False)), enable_autoexec=enable_autoexec)
    _require_utf8_names()
    run.drivers_not_run = drivers_not_run()
    warning = inputs.require_drivers_ran(run.drivers_not_run, path, enable_autoexec)
    if warning:
        say(f"vblend: warning: {warning}", error=True)
    if getattr(run.args, "save", False):
        inputs.require_save_version(bpy.data.filepath, upgrade=getattr(run.args, "upgrade_file", False))
        inputs.require_save_folder(bpy.data.filepath)
    switched = inputs.leave_edit_mode()
    if switched:
        say(f"vblend: switched {', '.join(repr(n) for n in switched)} to Object Mode (the file was saved in another mode)")
    return inputs.targets(bpy.context.scene, run.args.object)


def _save(run: Run, line: dict) -> None:
    """--save (the .blend input back) or --save-as (a new .blend, never over an input)."""
    if getattr(run.args, "save", False):
        inputs.save_blend(bpy.data.filepath)
        line["saved"] = True
    if run.args.save_as is not None:
        path = files.absolute_path(run.args.save_as.replace("{stem}", input_stem(run.input_path)))
        _claim(run, path, "--save-as", f"'{run.input_path}'")
        inputs.save_blend(path, overwrite=bool(run.args.overwrite), backup=False, remap_relative=True)
        line["saved_as"] = path
        say(f"saved '{path}'")


def _save_asked(run: Run) -> bool:
    return bool(getattr(run.args, "save", False) or run.args.save_as is not None)


def _why_not_saved(run: Run, steps: list[dict], exit_code: int) -> str | None:
    """Why --save or --save-as must not write this file (None: save, or nothing asked).

    A step that failed its check (exit 1) writes nothing back, unless --save-failed
    asks for it; nothing is saved after an error (exit 2, 3).
    """
    if not _save_asked(run) or exit_code == EXIT_PASSED:
        return None
    if exit_code == EXIT_FAILED:
        if getattr(run.args, "save_failed", False):
            return None
        failed = next((step["verb"] for step in steps if step["status"] == "failed"), "a step")
        return f"'{failed}' failed its check on this file, and nothing is written back then (--save-failed saves anyway)"
    return "nothing is saved after an error"


def _objects_summary(steps: list[dict]) -> list[dict]:
    """A chain's ``objects``: each mesh with whether every step that ran passed on it."""
    passed: dict[str, bool] = {}
    for step in steps:
        for entry in step["objects"]:
            passed[entry["object"]] = passed.get(entry["object"], True) and bool(entry["passed"])
        if step["status"] == "error":
            for name in passed:
                passed[name] = False
    return [{"object": name, "passed": ok} for name, ok in passed.items()]


def process_file(run: Run, path: str | None) -> dict:
    """Load ``path`` (None: the open file), run the chain on its meshes, save if asked; one JSON line."""
    started = time.perf_counter()
    run.input_path = path if path is not None else bpy.data.filepath
    run.under_way = True  # until the caller has written its line
    line = new_line(run, run.input_path)
    line.update(exit_code=EXIT_PASSED, passed=True, saved=False, saved_as=None, error=None)
    chain = run.request.chain
    steps: list[dict] = []
    try:
        objects = _load(run, path)
    except VBlendError as error:
        raise_if_interrupted()
        say(f"vblend: {error}", error=True)
        line.update(exit_code=EXIT_BAD_INPUT, error=str(error))
        steps = [_not_run(verb, f"the file was not processed: {error}") for verb in chain]
    except UnicodeDecodeError as error:
        raise_if_interrupted()
        message = NOT_UTF8.format(error=error)
        say(f"vblend: {message}", error=True)
        line.update(exit_code=EXIT_BAD_INPUT, error=message)
        steps = [_not_run(verb, f"the file was not processed: {message}") for verb in chain]
    except Exception:  # (the command line is the boundary)
        raise_if_interrupted()
        text = traceback.format_exc()
        say(f"vblend: internal error (a bug, please report it):\n{text}", error=True)
        line.update(exit_code=EXIT_INTERNAL, error=text)
        steps = [_not_run(verb, "the file was not processed: internal error") for verb in chain]
    else:
        scene = bpy.context.scene
        for index, verb in enumerate(chain):
            step = _run_step(run, verb, objects, scene)
            steps.append(step)
            if step["exit_code"] != EXIT_PASSED:
                why = f"'{verb.cli}' {'failed' if step['status'] == 'failed' else 'stopped with an error'} on this file"
                steps += [_not_run(later, why) for later in chain[index + 1 :]]
                break
        codes = [step["exit_code"] for step in steps if step["exit_code"] is not None]
        line["exit_code"] = max(codes, default=EXIT_PASSED)
        line["error"] = next((step["error"] for step in steps if step["error"]), None)
        held_back = _why_not_saved(run, steps, line["exit_code"])
        if held_back is not None:
            line["not_saved"] = held_back
            if line["exit_code"] == EXIT_FAILED:  # (an error has been said on stderr already)
                say(f"vblend: '{run.input_path}' not saved: {held_back}", error=True)
        else:
            try:
                _save(run, line)
            except VBlendError as error:
                raise_if_interrupted()
                say(f"vblend: {error}", error=True)
                line.update(exit_code=EXIT_BAD_INPUT, error=str(error))
    if _save_asked(run) and not line["saved"] and line["saved_as"] is None:
        line.setdefault("not_saved", "nothing is saved after an error")
    line["passed"] = line["exit_code"] == EXIT_PASSED
    if run.drivers_not_run:
        line["drivers_not_run"] = run.drivers_not_run
    line["objects"] = steps[0]["objects"] if len(chain) == 1 else _objects_summary(steps)
    line["steps"] = steps
    line["seconds"] = round(time.perf_counter() - started, 3)
    return line


def worker_failed_line(run: Run, path: str, reason: str) -> dict:
    """The line of a file whose worker (a --jobs process, a --scheduler task) ended without one: every step not run."""
    line = new_line(run, path)
    line.update(exit_code=EXIT_INTERNAL, passed=False, saved=False, saved_as=None, error=reason, objects=[])
    line["steps"] = [
        {"verb": v.cli, "status": "not run", "exit_code": None, "objects": [], "error": None, "reason": reason}
        for v in run.request.chain
    ]
    return line


def stopped_line(run: Run, signum_name: str, code: int, path: str | None = None) -> dict:
    """The JSON line for the file a signal stopped: ``path``, or the one this process runs (``run.input_path``)."""
    line = new_line(run, run.input_path if path is None else path)
    line.update(exit_code=code, passed=False, saved=False, saved_as=None, error=f"interrupted by {signum_name}")
    line.update(objects=[], steps=[_not_run(verb, f"interrupted by {signum_name}") for verb in run.request.chain])
    return line


__all__ += ["stopped_line", "new_line", "Interrupted"]
