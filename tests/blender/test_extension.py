"""The extension as users get it: Blender's own tool validates and builds it, and it installs."""

import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import bpy
import extension

REPO = Path(__file__).resolve().parents[2]


def test_zip_holds_the_extension_and_nothing_else(tmp_path):
    archive = extension.build_zip(tmp_path)
    names = zipfile.ZipFile(archive).namelist()
    assert "blender_manifest.toml" in names
    assert "__init__.py" in names
    assert any(n.startswith("vblend_addon/") for n in names)
    assert any(n.startswith("operators/") for n in names)
    for excluded in ("tests/", "bench/", "tools/", ".ci/", ".venv/", "README.md", "pyproject.toml", ".git"):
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
