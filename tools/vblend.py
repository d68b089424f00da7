"""vblend's command line where only the bpy module is installed (no Blender binary).

    python tools/vblend.py VERB [options] FILE...

runs the handler that ``blender -b FILE --command vblend VERB [options]`` runs
(operators/cli/; its docstring has the whole grammar). This script builds
the extension with Blender's own tool, installs it into a private temporary
Blender profile, then hands over the arguments unchanged: the handler loads
each FILE in turn (.blend with Python auto-execution off, .glb/.gltf/.fbx
through Blender's importers) and prints or writes one JSON line per file.

Examples::

    python tools/vblend.py verify --json - rigs/hero.blend rigs/robot.glb
    python tools/vblend.py limit --max-influences 4 --method OPTIMAL --save hero.blend
    python tools/vblend.py export --output 'out/{stem}_{object}.glb' hero.blend
    python tools/vblend.py limit,palette,bake,export --output 'out/{stem}_{object}.glb' --save-as 'out/{stem}.blend' assets/
    python tools/vblend.py limit --help

Exit codes: 0 passed, 1 over tolerance, 2 bad input or usage, 3 internal error.
Set VBLEND_LINKED=1 to run the checkout itself instead of the built zip.

Start-up: the built zip and the installed extension are cached per hash of
the extension's sources (tools/extension.py, ``VBLEND_CACHE_DIR``), so only
the first run after a change builds and installs. ``--version`` and a
``--help`` seen before (its text is cached with the sources' hash) are
answered without importing bpy; a first ``--help`` runs the checkout linked,
building nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import sys
from pathlib import Path


def _reopen_closed_standard_streams() -> set[int]:
    """Put /dev/null on a closed stdin, stdout or stderr (``>&-``); returns the fds that were closed.

    Done before anything opens a file: the next file opened would take fd 1,
    and everything Blender prints would land in it (a JSON-lines file, a .blend
    being saved).
    """
    closed = set()
    for fd in (0, 1, 2):  # ascending, so os.open returns exactly the closed fd
        try:
            os.fstat(fd)
        except OSError:
            closed.add(fd)
            null = os.open(os.devnull, os.O_RDWR)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
    if 1 in closed or sys.stdout is None:
        sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115 (lives as long as the process)
    if 2 in closed or sys.stderr is None:
        sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
    return closed


CLOSED_STREAMS = _reopen_closed_standard_streams()

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extension  # noqa: E402  (must come before bpy)


def installed_vblend(linked: bool = False):
    """The vblend add-on module, installed into this bpy session on first use (from the cache, or linked)."""
    import importlib

    import bpy

    name = f"bl_ext.{extension.REPO_MODULE}.vblend"
    if name in bpy.context.preferences.addons:
        return importlib.import_module(name)
    with _stdout_to_stderr():
        return extension.install(linked=linked or os.environ.get("VBLEND_LINKED") == "1", cached=True)


def version_line() -> str:
    """What --version prints: vblend's version (the manifest) and Blender's (the bpy wheel's metadata)."""
    return f"vblend {extension.manifest()['version']} (Blender {extension.bpy_version()})"


def _is_help_request(argv: list[str]) -> bool:
    """-h or --help as an option of its own (before ``--``): argparse prints help and stops there."""
    words = argv[: argv.index("--")] if "--" in argv else argv
    return any(word in ("-h", "--help") for word in words)


def _help_text_name(argv: list[str]) -> str:
    """The cache name of this help request's text (argparse wraps to the terminal's width)."""
    key = json.dumps([argv, shutil.get_terminal_size().columns])
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()[:24] + ".help"


def _answer_without_blender(argv: list[str]) -> int | None:
    """Exit code of --version, or of a --help whose text is cached; None when the handler must run."""
    if argv[:1] == ["--version"]:
        try:
            print(version_line())
        except (OSError, RuntimeError, KeyError, ValueError) as error:  # no bpy wheel, an unreadable manifest
            print(f"vblend: cannot tell the versions: {error}", file=sys.stderr)
            return 2
        return 0
    if _is_help_request(argv):
        text = extension.cached_text(_help_text_name(argv))
        if text is not None:
            sys.stdout.write(text)
            sys.stdout.flush()
            return 0
    return None


def _help_from_handler(vblend, argv: list[str]) -> int:
    """Run a help request through the handler, keeping its text for the next time when it succeeds."""
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        status = vblend.operators.cli.main(argv, files_required=True, stdout_closed=1 in CLOSED_STREAMS)
    text = captured.getvalue()
    sys.stdout.write(text)
    sys.stdout.flush()
    if status == 0 and text:
        with contextlib.suppress(OSError):  # a read-only cache only costs the next run its speed
            extension.store_text(_help_text_name(argv), text)
    return status


@contextlib.contextmanager
def _stdout_to_stderr():
    """The installer's messages are diagnostics: keep stdout for the JSON lines."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        fd = None
    saved = os.dup(fd) if fd is not None else None
    if saved is not None:
        os.dup2(sys.stderr.fileno(), fd)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


def main(argv: list[str]) -> int:
    """Run one vblend command (installing vblend first if needed); returns the exit code."""
    answered = _answer_without_blender(argv)
    if answered is not None:
        return answered
    help_request = _is_help_request(argv)
    try:
        with _signals_noted() as stopped:
            vblend = installed_vblend(linked=help_request)  # help needs no build: the checkout is the same sources
    except Exception as error:  # (a full temp folder, a failed build: one line, not a traceback and exit 1)
        print(f"vblend: cannot install vblend into its temporary Blender profile: {_install_failure(error)}", file=sys.stderr)
        return 2
    if stopped:
        print(f"vblend: interrupted by {signal.Signals(stopped[0]).name} while installing; nothing was run", file=sys.stderr)
        return 128 + stopped[0]
    if help_request:
        return _help_from_handler(vblend, argv)
    return vblend.operators.cli.main(
        argv,
        files_required=True,
        stdout_closed=1 in CLOSED_STREAMS,
        # --jobs: each worker is this script again, with its own private Blender profile.
        worker_command=[sys.executable, str(Path(__file__).resolve())],
        worker_env={"BLENDER_USER_RESOURCES": None},
    )


@contextlib.contextmanager
def _signals_noted():
    """SIGINT, SIGTERM and SIGHUP during the install are noted (the list yielded), and the run stops after it.

    Raising from the handler instead would land inside ``import bpy`` or an add-on's register(),
    which catch it and go on half-registered: the run then finished (a --save written, exit 0) or
    crashed. Noted, the install completes and the caller exits 128 + signal, the session folder
    removed as on any exit.
    """
    stopped: list[int] = []

    def note(signum, _frame):
        stopped.append(signum)

    previous = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        number = getattr(signal, name, None)
        if number is not None:
            previous[number] = signal.signal(number, note)
    try:
        yield stopped
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)


def _install_failure(error: Exception) -> str:
    """The telling part of an install failure: the build tool's FATAL_ERROR line, else the error itself."""
    if isinstance(error, OSError):
        where = f" ({error.filename})" if error.filename else ""
        return f"{error.strerror or error}{where}"
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    fatal = [line for line in lines if line.startswith("FATAL_ERROR")]
    return (fatal or lines or [type(error).__name__])[-1]


if __name__ == "__main__":
    extension.exit_without_teardown(main(sys.argv[1:]))
