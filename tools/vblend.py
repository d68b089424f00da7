"""vblend's command line where only the bpy module is installed (no Blender binary).

    python tools/vblend.py VERB [options] FILE...

runs the handler that ``blender -b FILE --command vblend VERB [options]`` runs
(operators/cli.py; its docstring has the whole grammar). This script builds
the extension with Blender's own tool, installs it into a private temporary
Blender profile, then hands over the arguments unchanged: the handler loads
each FILE in turn (.blend with Python auto-execution off, .glb/.gltf/.fbx
through Blender's importers) and prints or writes one JSON line per file.

Examples::

    python tools/vblend.py verify --json - rigs/hero.blend rigs/robot.glb
    python tools/vblend.py limit --max-influences 4 --method OPTIMAL --save hero.blend
    python tools/vblend.py export --output 'out/{stem}_{object}.glb' hero.blend
    python tools/vblend.py limit --help

Exit codes: 0 passed, 1 over tolerance, 2 bad input or usage, 3 internal error.
Set VBLEND_LINKED=1 to run the checkout itself instead of the built zip.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extension  # noqa: E402  (must come before bpy)


def installed_vblend():
    """The vblend add-on module, installed into this bpy session on first use."""
    import importlib

    import bpy

    name = f"bl_ext.{extension.REPO_MODULE}.vblend"
    if name in bpy.context.preferences.addons:
        return importlib.import_module(name)
    with _stdout_to_stderr():
        return extension.install(linked=os.environ.get("VBLEND_LINKED") == "1")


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
    return installed_vblend().operators.cli.main(argv, files_required=True)


if __name__ == "__main__":
    extension.exit_without_teardown(main(sys.argv[1:]))
