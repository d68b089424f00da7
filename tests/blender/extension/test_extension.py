"""The extension as users get it: Blender's own tool validates and builds it, and it installs."""

import importlib.util
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import bpy
import extension

REPO = Path(__file__).resolve().parents[3]


def test_zip_holds_the_extension_and_nothing_else(tmp_path):
    archive = extension.build_zip(tmp_path)
    names = zipfile.ZipFile(archive).namelist()
    assert "blender_manifest.toml" in names
    assert "__init__.py" in names
    assert any(n.startswith("vblend_addon/") for n in names)
    assert any(n.startswith("operators/") for n in names)
    for excluded in ("tests/", "bench/", "tools/", "docs/", "dist/", ".ci/", ".venv", "README.md", "pyproject.toml", ".git"):
        assert not any(n.startswith(excluded) for n in names), excluded
    assert not any("__pycache__" in n for n in names)


def test_zip_declares_the_oldest_tested_blender(tmp_path):
    # The minimum is the oldest version tools/dev tests (tools/requirements-X.txt), and this Blender meets it.
    archive = extension.build_zip(tmp_path)
    manifest = tomllib.loads(zipfile.ZipFile(archive).read("blender_manifest.toml").decode())
    tested = [p.name for p in (REPO / "tools").glob("requirements-*.txt")]
    oldest = min(tuple(int(n) for n in re.fullmatch(r"requirements-(\d+)\.(\d+)\.txt", name).groups()) for name in tested)
    assert manifest["blender_version_min"] == f"{oldest[0]}.{oldest[1]}.0"
    assert bpy.app.version >= tuple(int(n) for n in manifest["blender_version_min"].split("."))


def test_operators_are_registered(vb):
    assert hasattr(bpy.ops.vblend, "verify")
    assert vb.__name__.startswith("bl_ext.")


def test_engine_imports_without_blender():
    # The engine must stand alone: block bpy, mathutils and bmesh, import every module.
    code = (
        "import sys, pkgutil, importlib\n"
        "for name in ('bpy', 'mathutils', 'bmesh'): sys.modules[name] = None\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "import vblend_addon\n"
        "for info in pkgutil.iter_modules(vblend_addon.__path__):\n"
        "    importlib.import_module('vblend_addon.' + info.name)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


_FRESH_INSTALL = """
import os, sys
os.environ["BLENDER_USER_RESOURCES"] = sys.argv[1]
import bpy
repo = bpy.context.preferences.extensions.repos.new(
    name="fresh", module="fresh", custom_directory=sys.argv[2], source="USER"
)
result = bpy.ops.extensions.package_install_files(filepath=sys.argv[3], repo="fresh", enable_on_install=True)
enabled = "bl_ext.fresh.vblend" in bpy.context.preferences.addons
print("RESULT", sorted(result), enabled, hasattr(bpy.types, "VBLEND_OT_verify"), hasattr(bpy.types, "VBLEND_PT_mesh_data"))
sys.stdout.flush()
os._exit(0)  # bpy 4.2.23 crashes in the interpreter's teardown (tools/extension.py)
"""


def test_dev_build_writes_a_zip_that_validates_and_installs_in_a_fresh_profile(tmp_path):
    version = f"{bpy.app.version[0]}.{bpy.app.version[1]}"  # the venv tools/dev keeps for this Blender
    out = tmp_path / "dist"
    build = subprocess.run(
        [str(REPO / "tools" / "dev"), "build", "--blender", version, "--output-dir", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert build.returncode == 0, build.stderr
    manifest = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    archive = out / f"vblend-{manifest['version']}.zip"
    assert build.stdout.strip() == str(archive)
    assert sorted(p.name for p in out.iterdir()) == [archive.name]  # no staging left behind
    names = zipfile.ZipFile(archive).namelist()
    assert "blender_manifest.toml" in names and not any(n.startswith(("dist/", "tests/", "tools/")) for n in names)
    extension.run_extension_tool("validate", str(archive))  # raises with the tool's output when it refuses
    profile, repo_dir = tmp_path / "profile", tmp_path / "repo"
    profile.mkdir()
    repo_dir.mkdir()
    install = subprocess.run(
        [sys.executable, "-c", _FRESH_INSTALL, str(profile), str(repo_dir), str(archive)],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert install.returncode == 0, install.stderr
    assert "RESULT ['FINISHED'] True True True" in install.stdout, install.stdout + install.stderr
    assert (repo_dir / "vblend" / "blender_manifest.toml").is_file()


def test_a_second_build_replaces_the_zip_whole(tmp_path):
    spec = importlib.util.spec_from_file_location("vblend_tools_build", REPO / "tools" / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    first = build.build(tmp_path)
    second = build.build(tmp_path)
    assert first == second and sorted(p.name for p in tmp_path.iterdir()) == [first.name]
    assert zipfile.ZipFile(second).testzip() is None
