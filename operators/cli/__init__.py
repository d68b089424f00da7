"""vblend's command line, one handler for two entry points.

    blender -b rig.blend --command vblend VERB[,VERB...] [options]      # the open file
    blender -b --command vblend VERB[,VERB...] [options] FILE...        # each FILE in turn
    python tools/vblend.py VERB[,VERB...] [options] FILE...             # bpy module, no Blender binary

The verbs and their options come from the verb registry (operators/verbs/registry.py;
``vblend VERB --help`` lists them with their defaults). Verbs joined by commas
run in order on each file, each on the state the previous one left:

    vblend limit,palette,bake,export --max-influences 4 --profile D3D_INDEXED_58 --frames 1:48 \\
        --output 'out/{stem}_{object}.glb' --output 'out/{stem}_{object}.npz' assets/

FILE may be .blend (opened with Python auto-execution off and without its UI),
.glb/.gltf or .fbx (imported with Blender's bundled importers into an empty
file), a folder (its supported files, sorted) or a glob. Without FILE the
verbs run on the file already open. ``--object`` (repeatable) picks meshes; by
default every mesh an armature deforms. Options may come after the files.
``--save`` writes a .blend input back; ``--save-as PATH`` (``{stem}``) writes
the result as a new .blend for any input, never over an input. Nothing is
written without them. ``--output`` may hold ``{stem}`` and ``{object}``.
Negative frames need ``--frames=-10:20``. ``--jobs N`` runs the files in N
worker processes; the lines and refusals are the same as with one. A file
named twice (a symlink, a hard link, ``x/../a.blend``) is a usage error.

Output: one JSON line per input file (schema ``vblend.cli-line/2``,
docs/schemas/cli-line.schema.json: ``verb``, ``file``, ``exit_code``,
``passed``, ``steps``: one entry per verb with its reports per mesh,
``objects``, ``saved``, ``saved_as``, ``error``), strict JSON (non-finite
numbers are null), appended whole to ``--json PATH`` (never an input, and only
a new or empty file or earlier vblend JSON lines) or, with ``--json -``,
written to stdout (everything else then goes to stderr, Blender's own messages
included). vblend's own summaries go to stdout otherwise, and Blender's
messages to stderr. A last line sums the batch up (files passed, failed, time).
An output that fails (full disk, closed pipe) is said once on stderr and the
run exits 2; the remaining files still run.

Exit codes: 0 passed, 1 verification (or the operator's own check) over
tolerance, 2 bad input or usage, 3 an internal error (a vblend bug; the
traceback is in the JSON line). With several files the worst code wins.
Interrupted (SIGINT, SIGTERM, SIGHUP): 128 + the signal, after the write under
way has removed its temporary file; the remaining files are not run.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import sys
import time

import bpy

from ..common import command_line_run
from ..verbs import registry as verbs
from . import cluster, jobs
from .grammar import Request, parse
from .inputs import INPUT_SUFFIXES, blend_file_version, expand_inputs, load_input
from .output import (
    OUTPUT_ERRORS,
    Exit,
    Interrupted,
    JsonLines,
    UsageError,
    human_output,
    interruptible,
    is_vblend_json_lines,
    output_failed,
    quiet,
    say,
)
from .output import sanitize as _sanitize
from .runner import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERNAL,
    EXIT_PASSED,
    LINE_SCHEMA,
    Run,
    new_line,
    process_file,
    run_variants,
    stopped_line,
    worker_failed_line,
)

__all__ = [
    "main",
    "load_input",
    "blend_file_version",
    "is_vblend_json_lines",
    "EXIT_PASSED",
    "EXIT_FAILED",
    "EXIT_BAD_INPUT",
    "EXIT_INTERNAL",
    "INPUT_SUFFIXES",
    "LINE_SCHEMA",
]


def _check_json_is_no_backup(target: str, inputs: list[str]) -> None:
    """--save renames each .blend's backup into ``name.blend1``: a --json file there would be replaced, its lines lost."""
    resolved = os.path.realpath(target)
    for path in inputs:
        if path and re.fullmatch(re.escape(os.path.realpath(path)) + r"[0-9]+", resolved):
            raise UsageError(f"--json: '{target}' is where --save keeps the backup of '{path}'; give another path")


def _default_worker_command() -> list[str] | None:
    """How to start a worker under the Blender binary (``blender -b --command vblend``); None under the bpy module."""
    binary = bpy.app.binary_path
    if binary and os.path.basename(binary).lower().startswith("blender"):
        return [binary, "-b", "--command", "vblend"]
    return None


def _summary(counts: dict, started: float) -> str:
    return (
        f"vblend: {counts['files']} file{'s' if counts['files'] != 1 else ''}: {counts['passed']} passed, "
        f"{counts['files'] - counts['passed']} failed, in {time.perf_counter() - started:.1f} s"
    )


def main(
    argv: list[str],
    *,
    files_required: bool = False,
    stdout_closed: bool = False,
    worker_command: list[str] | None = None,
    worker_env: dict | None = None,
) -> int:
    """Run one vblend command over its input files; returns the process exit code.

    files_required : refuse to run on the current file (the bpy-module entry
                     point has no open file, only Blender's startup scene)
    stdout_closed  : the process started with stdout closed (now /dev/null):
                     ``--json -`` then has nowhere to go, an output failure
    worker_command : the command that starts this command line again, for
                     --jobs (tools/vblend.py passes itself)
    worker_env     : environment changes for the workers (None values remove a variable)
    """
    try:
        request = parse(argv)
        args = request.args
        if request.chain and files_required and not args.files and not args.worker:
            raise UsageError(f"vblend {request.name}: give at least one FILE (.blend, .glb, .gltf or .fbx, a folder or a glob)")
        file_args = list(getattr(args, "files", None) or [])
        if getattr(args, "save", False) and args.json not in (None, "", "-") and not args.worker:
            _check_json_is_no_backup(args.json, file_args or [bpy.data.filepath])
        inputs = file_args or ([bpy.data.filepath] if bpy.data.filepath else [])
        if request.chain and args.jobs > 1 and not args.worker:
            worker_command = worker_command or _default_worker_command()
            if worker_command is None:
                raise UsageError(f"vblend {request.name}: --jobs needs tools/vblend.py or the Blender binary to start workers")
        if request.chain and getattr(args, "scheduler", None) is not None and not args.worker:
            cluster.require_usable(request)
        paths: list[str | None] = [None]
        if request.chain and not args.worker:
            # Refused before the --json file is opened (created): a usage error leaves no file behind.
            paths = expand_inputs(list(args.files)) if args.files else [None]
            refusal = _named_twice(paths) or _missing_output_folder(args) or _shared_output(args, paths)
            if refusal:
                raise UsageError(refusal)
        # A worker's lines go to its parent (jobs.WorkerChannel), never to the --json the parent writes.
        worker = bool(getattr(args, "worker", False))  # (a command has no --worker)
        output = JsonLines(None if worker else getattr(args, "json", None), inputs)
    except Exit as done:
        return done.status
    except UsageError as error:
        print(error, file=sys.stderr)
        return EXIT_BAD_INPUT
    missing = [verb for verb in request.chain if not verbs.operator_available(verb.idname)]
    if missing:
        output.close()
        print(
            f"vblend {request.name}: not available: the operator vblend.{missing[0].idname} "
            "is not registered in this vblend build.",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    OUTPUT_ERRORS.clear()
    if stdout_closed and output.to_stdout:
        output_failed("--json -: stdout is closed, so no JSON line can be written; the files still run")
    # Blender's importers log to stdout; a closed pipe must not print logging's own tracebacks.
    raise_logging_errors, logging.raiseExceptions = logging.raiseExceptions, False
    try:
        with human_output(to_stderr=output.to_stdout or worker), command_line_run():
            if not request.chain:
                worst = request.command.run(args, _CommandIO(request, output))
            elif args.worker:
                worst = _run_worker(request)
            else:
                worst = _run_batch(request, argv, output, inputs, paths, worker_command, worker_env or {})
        return max(worst, EXIT_BAD_INPUT) if OUTPUT_ERRORS else worst
    finally:
        output.close()
        logging.raiseExceptions = raise_logging_errors


def _new_run(request: Request, inputs: list[str]) -> Run:
    run = Run(request)
    json_target = request.args.json
    run.protected = [*inputs] + ([json_target] if json_target and json_target != "-" else [])
    return run


def _run_batch(
    request: Request, argv: list[str], output: JsonLines, inputs: list[str], paths: list[str | None], worker_command, worker_env
) -> int:
    """paths : the expanded FILEs (None: the open file), their outputs checked already (`main`)."""
    args = request.args
    run = _new_run(request, [*inputs, *(p for p in paths if p)])
    counts = {"files": 0, "passed": 0}
    started = time.perf_counter()
    worst = EXIT_PASSED

    def record(line: dict) -> None:
        nonlocal worst
        output.write(_sanitize(line))
        worst = max(worst, line["exit_code"])
        counts["files"] += 1
        counts["passed"] += bool(line["passed"])

    with interruptible():  # the whole batch: a signal between two files stops it too
        try:
            if getattr(args, "scheduler", None) is not None:
                code = cluster.run_batch(run, argv, paths, record, _progress)  # (operators/cli/cluster.py)
                if code:  # the cluster refused the batch and said which files ran: no summary, as for --jobs's refusals
                    return max(worst, code)
            elif args.jobs > 1 and len(paths) > 1:
                _run_jobs(run, argv, paths, worker_command, worker_env, record)
            else:
                for path in paths:
                    with quiet():
                        line = process_file(run, path)
                    record(line)
                    run.under_way = False  # its line is written: a signal now stops no file
                    _progress(line["file"], line, line["seconds"])
        except Interrupted as stop:
            return _stopped(stop, run, output.write)
    say(_summary(counts, started))
    return worst


def _output_templates(args) -> list[tuple[str, str]]:
    """(flag, template) of every --output and the --save-as."""
    found = [("--output", t) for t in (getattr(args, "output", None) or [])]
    if getattr(args, "save_as", None):
        found.append(("--save-as", args.save_as))
    return found


def _missing_output_folder(args) -> str | None:
    """Why an --output or --save-as folder cannot be written, before any file runs (None when all exist).

    Only folders known now: one with a placeholder or relative to the .blend
    ('//') is checked per file, when it is written.
    """
    for flag, template in _output_templates(args):
        if template.startswith("//"):
            continue
        folder = os.path.dirname(os.path.abspath(template))
        if "{" not in folder and not os.path.isdir(folder):
            return f"{flag} '{template}': the folder '{folder}' does not exist; no file was run."
    return None


def _named_twice(paths: list) -> str | None:
    """Why the batch would run one file twice (``a.blend a.blend``, a symlink or hard link to it, ``x/../a.blend``,
    a folder and a file in it): its second --save would replace the backup of the first. None when every file is one.

    An existing file is known by its device and inode (through symlinks), a missing one by its real path.
    """
    seen: dict[tuple, str] = {}
    for path in paths:
        if not path:
            continue
        try:
            status = os.stat(path)
            key: tuple = ("inode", status.st_dev, status.st_ino)
        except (OSError, ValueError):
            key = ("path", os.path.realpath(path))
        if key in seen:
            return (
                f"'{seen[key]}' and '{path}' are the same file, named twice; give each file once "
                "(it would be run, and with --save saved, twice). No file was run."
            )
        seen[key] = path
    return None


def _shared_output(args, paths: list) -> str | None:
    """Why several files would write one path (a template with no placeholder), before any file runs."""
    files = [p for p in paths if p]
    if len(files) < 2:
        return None
    for flag, template in _output_templates(args):
        if "{stem}" not in template and "{object}" not in template:
            return (
                f"{flag} '{template}' has no {{stem}}, so the {len(files)} files would all write it; "
                "no file was run."
            )
    return None


def _run_jobs(run: Run, argv: list[str], paths: list[str], worker_command, worker_env, record) -> None:
    """The files in worker processes (operators/cli/jobs.py): the inputs and the --json file go to
    each worker in the protocol, and every output path through the parent, in input order."""
    command = [*worker_command, *jobs.worker_argv(argv)]

    def failed_line(path: str, reason: str) -> dict:
        return worker_failed_line(run, path, reason)

    def interrupted_line(path: str, error: BaseException) -> dict | None:
        if not isinstance(error, Interrupted):
            return None
        name = signal.Signals(error.signum).name
        return stopped_line(run, name, 128 + error.signum, path)

    jobs.run_in_workers(
        command, worker_env, paths, run.args.jobs, failed_line, lambda _i, line: record(line), _progress, interrupted_line,
        protected=[p for p in run.protected if p],
    )


def _progress(path: str, line: dict, seconds: float) -> None:
    """One human line per file as it finishes, with its time (on stderr with --json -)."""
    verdict = "passed" if line.get("passed") else f"FAILED (exit {line.get('exit_code')})"
    shown = path if path.isprintable() else repr(path)[1:-1]  # 'x\nvictim.blend' must not read as two files
    say(f"vblend: {shown}: {verdict} in {seconds:.1f} s")


def _run_worker(request: Request) -> int:
    """--worker: the files its parent hands over (jobs.py's protocol), one JSON line each, until stdin ends.

    The FILEs, --jobs and --json of its command line are the parent's: the
    parent sends the files, and each output path is claimed through it.
    """
    channel = jobs.WorkerChannel()
    run = _new_run(request, [])
    run.reserve = channel.reserve
    worst = EXIT_PASSED
    with interruptible():
        try:
            for message in channel.requests():
                if "protected" in message:
                    run.protected += [path for path in message["protected"] if path]
                    continue
                path = message["file"]
                run.protected.append(path)
                with quiet():
                    line = process_file(run, path)
                channel.send({"line": _sanitize(line)})
                run.under_way = False
                worst = max(worst, line["exit_code"])
        except Interrupted as stop:
            return _stopped(stop, run, lambda line: channel.send({"line": _sanitize(line)}))
    return worst


class _CommandIO:
    """What a command of the registry (`verbs.Command`, the demo) gets from the command line: its lines,
    its JSON lines and the runner's route for one verb on one mesh."""

    def __init__(self, request: Request, output: JsonLines):
        self._request, self._output = request, output
        self.say = say
        self.quiet = quiet

    def write(self, line: dict) -> None:
        self._output.write(_sanitize(line))

    def new_line(self, file: str) -> dict:
        return new_line(Run(self._request), file)

    def run_verb(self, verb: verbs.Verb, obj, scene, values, prefix: str = "") -> dict:
        (entry,) = run_variants(verb, obj, scene, [values], prefix)
        return entry


def _stopped(stop: Interrupted, run: Run, write) -> int:
    """Say once that a signal stopped the batch, with a JSON line for the file it stopped; 128 + the signal."""
    name = signal.Signals(stop.signum).name
    say(f"vblend: interrupted by {name}; nothing partial was left, the remaining files were not run", error=True)
    code = 128 + stop.signum
    if run.under_way:  # else no file was (between two files, or --jobs: its workers' files have lines)
        with contextlib.suppress(OSError):  # a worker whose parent is gone
            write(stopped_line(run, name, code))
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
