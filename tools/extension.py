"""Build vblend's zip with Blender's own extension tool and install it into a bpy session.

Used by the test suite and the command-line entry point. Import this module
before anything imports bpy: it points BLENDER_USER_RESOURCES at a private
temporary folder so nothing touches the user's own Blender settings.

Everything this module creates (the Blender profile, the user repository, the
built zip) lives in one ``vblend-session-*`` folder in the temp folder, removed
when the process exits, so a batch of runs leaves nothing behind.
"""

from __future__ import annotations

import atexit
import importlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
REPO_MODULE = "vblend_local"

# Registered before bpy is imported, so it runs after bpy's own exit handlers.
_SESSION = Path(tempfile.mkdtemp(prefix="vblend-session-"))
atexit.register(shutil.rmtree, _SESSION, ignore_errors=True)


def session_folder(prefix: str) -> Path:
    """A new folder inside this process's session folder (removed at exit)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=_SESSION))


if "BLENDER_USER_RESOURCES" not in os.environ:
    os.environ["BLENDER_USER_RESOURCES"] = str(session_folder("vblend-user-"))


def extension_tool() -> Path:
    """Path of blender_ext.py inside the installed bpy wheel (found without importing bpy)."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        raise RuntimeError("The bpy module is not installed in this Python.")
    base = Path(spec.origin).parent
    matches = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not matches:
        raise RuntimeError(f"blender_ext.py not found under {base}.")
    return matches[-1]


def run_extension_tool(*args: str) -> str:
    """Run Blender's extension tool; raise with its output when it fails."""
    result = subprocess.run(
        [sys.executable, str(extension_tool()), *args], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise RuntimeError(f"blender_ext.py {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout


def build_zip(output_dir: Path) -> Path:
    """Validate the manifest and build the extension zip into output_dir."""
    output_dir.mkdir(parents=True, exist_ok=True)
    run_extension_tool("validate", str(REPO_ROOT))
    run_extension_tool("build", "--source-dir", str(REPO_ROOT), "--output-dir", str(output_dir))
    zips = sorted(output_dir.glob("vblend-*.zip"))
    if not zips:
        raise RuntimeError(f"The build wrote no zip into {output_dir}.")
    return zips[-1]


def install(linked: bool = False):
    """Install vblend into a temporary user repository and enable it; returns the add-on module.

    linked=False installs the built zip, as a user gets it. linked=True
    points the repository at a symlink to this checkout (faster to iterate).
    """
    import bpy

    repo_dir = session_folder("vblend-repo-")
    repos = bpy.context.preferences.extensions.repos
    repo = repos.get(REPO_MODULE) if hasattr(repos, "get") else None
    if repo is None:
        repo = repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(repo_dir), source="USER")
    module_name = f"bl_ext.{REPO_MODULE}.vblend"
    if linked:
        (Path(repo.custom_directory) / "vblend").symlink_to(REPO_ROOT, target_is_directory=True)
        bpy.ops.preferences.addon_enable(module=module_name)
    else:
        archive = build_zip(session_folder("vblend-build-"))
        result = bpy.ops.extensions.package_install_files(
            filepath=str(archive), repo=REPO_MODULE, enable_on_install=True
        )
        if result != {"FINISHED"}:
            raise RuntimeError(f"Installing {archive} returned {result}.")
    if module_name not in bpy.context.preferences.addons:
        raise RuntimeError(f"{module_name} is not enabled after install.")
    return importlib.import_module(module_name)


def exit_without_teardown(status: int) -> None:
    """End the process with ``status`` once everything is written, skipping the interpreter's teardown.

    The bpy 4.2.23 wheel crashes (SIGSEGV, exit 139) in the interpreter's
    final teardown once the glTF exporter's animation modules have been
    imported, after every test passed or the command finished. What that
    teardown would clean up is done here instead, on every version alike:
    Python's exit handlers (this module's session folder among them) and
    Blender's session temp folder (``bpy.app.tempdir``, a ``blender_*`` folder).
    """
    bpy = sys.modules.get("bpy")
    blender_temp = Path(bpy.app.tempdir) if bpy is not None and bpy.app.tempdir else None
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    if blender_temp is not None and blender_temp.name.startswith("blender_"):
        shutil.rmtree(blender_temp, ignore_errors=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(status))
