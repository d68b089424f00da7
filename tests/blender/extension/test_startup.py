"""tools/vblend.py's start-up: the extension cache (tools/extension.py) and the answers given without bpy.

Each test runs a copy of the extension's sources with its own cache folder,
so a change to the copy is a change of sources, and no test shares a cache.
"""

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import bpy
import extension
import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "tests"))
from report_schemas import validate_report  # noqa: E402

MARKER = "vblend-startup-test-marker"


@pytest.fixture
def checkout(tmp_path, vb):
    """(copy of the extension's sources and tools/, its cache folder, a small .blend to run on)."""
    copy = tmp_path / "checkout"
    for relative in [*extension.source_files(), Path("tools/extension.py"), Path("tools/vblend.py")]:
        (copy / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / relative, copy / relative)
    blend = tmp_path / "tube.blend"
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, frames=(1, 3))
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    return copy, tmp_path / "cache", blend


def command(copy: Path, *argv) -> list[str]:
    return [sys.executable, str(copy / "tools" / "vblend.py"), *argv]


def environment(cache: Path, **extra) -> dict:
    """A child's environment: its own Blender profile, this cache, the built extension (never the linked checkout)."""
    env = {k: v for k, v in os.environ.items() if k not in ("BLENDER_USER_RESOURCES", "VBLEND_LINKED")}
    return {**env, "VBLEND_CACHE_DIR": str(cache), **extra}


def run(copy: Path, cache: Path, *argv, **extra) -> subprocess.CompletedProcess:
    return subprocess.run(command(copy, *argv), env=environment(cache, **extra), capture_output=True, text=True, check=False)


def entries(cache: Path) -> list[Path]:
    return sorted(p for p in cache.iterdir() if p.is_dir()) if cache.is_dir() else []


def mark(copy: Path, text: str) -> None:
    """Make the copy's extension print ``text`` when it loads (a change of its sources)."""
    init = copy / "__init__.py"
    source = init.read_text().split(f"# {MARKER}")[0]
    init.write_text(source + f"# {MARKER}\nimport sys as _sys\nprint({text!r}, file=_sys.stderr)\n")


def test_the_hashed_files_are_the_files_the_zip_holds(tmp_path):
    archive = extension.build_zip(tmp_path)
    in_zip = {n for n in zipfile.ZipFile(archive).namelist() if not n.endswith("/")}
    assert {p.as_posix() for p in extension.source_files()} == in_zip


def test_a_changed_source_is_built_again_and_its_code_runs(checkout):
    copy, cache, blend = checkout
    mark(copy, "first version")
    first = run(copy, cache, "verify", str(blend))
    assert first.returncode == 0, first.stderr
    assert "first version" in first.stderr
    (entry,) = entries(cache)
    archive = next((entry / "zip").glob("*.zip"))
    built = archive.stat().st_mtime_ns, archive.stat().st_ino

    again = run(copy, cache, "verify", str(blend))
    assert again.returncode == 0 and "first version" in again.stderr
    assert entries(cache) == [entry]
    assert (archive.stat().st_mtime_ns, archive.stat().st_ino) == built  # a hit: nothing built again

    mark(copy, "second version")
    changed = run(copy, cache, "verify", str(blend))
    assert changed.returncode == 0, changed.stderr
    assert "second version" in changed.stderr and "first version" not in changed.stderr
    assert len(entries(cache)) == 2


def test_concurrent_first_runs_leave_one_complete_entry(checkout):
    copy, cache, blend = checkout
    runs = [
        subprocess.Popen(command(copy, "verify", str(blend)), env=environment(cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    # communicate before the status: a child filling a pipe would block a bare wait().
    results = [(p, *p.communicate(timeout=300)) for p in runs]
    for process, _out, err in results:
        assert process.returncode == 0, err
    (entry,) = entries(cache)
    assert not [p.name for p in cache.iterdir() if p.name.startswith(".tmp-")]
    archive = zipfile.ZipFile(next((entry / "zip").glob("*.zip")))
    installed = entry / "repo" / "vblend"
    for name in archive.namelist():
        if not name.endswith("/"):
            assert (installed / name).read_bytes() == archive.read(name), name
    assert run(copy, cache, "verify", str(blend)).returncode == 0


@pytest.fixture
def no_bpy(tmp_path) -> Path:
    """A folder whose bpy module fails to import: on PYTHONPATH, it proves a run never imported bpy."""
    folder = tmp_path / "no_bpy"
    folder.mkdir()
    (folder / "bpy.py").write_text("raise ImportError('this run imported bpy')\n")
    return folder


def test_version_is_answered_without_bpy(checkout, no_bpy):
    copy, cache, _blend = checkout
    result = run(copy, cache, "--version", PYTHONPATH=str(no_bpy))
    assert result.returncode == 0, result.stderr
    version = tomllib.loads((copy / "blender_manifest.toml").read_text())["version"]
    assert result.stdout == f"vblend {version} (Blender {importlib.metadata.version('bpy')})\n"
    assert bpy.app.version_string.startswith(importlib.metadata.version("bpy"))
    assert entries(cache) == []


@pytest.mark.parametrize("argv", [["--help"], ["verify", "--help"]])
def test_help_builds_nothing_and_is_answered_without_bpy_the_next_time(checkout, no_bpy, argv):
    copy, cache, _blend = checkout
    first = run(copy, cache, *argv, COLUMNS="100")
    assert first.returncode == 0, first.stderr
    assert "usage: vblend" in first.stdout
    assert entries(cache) == []  # nothing built or installed for help
    cached = run(copy, cache, *argv, COLUMNS="100", PYTHONPATH=str(no_bpy))
    assert cached.returncode == 0, cached.stderr
    assert cached.stdout == first.stdout
    mark(copy, "changed")  # another help for other sources: the cached text is not used
    assert run(copy, cache, *argv, COLUMNS="100", PYTHONPATH=str(no_bpy)).returncode != 0


def test_an_unusable_cache_folder_costs_speed_not_the_run(checkout):
    copy, _cache, blend = checkout
    not_a_folder = copy / "a-file"
    not_a_folder.write_text("")
    result = run(copy, not_a_folder / "cache", "verify", "--json", "-", str(blend))
    assert result.returncode == 0, result.stderr
    assert "cannot use the extension cache" in result.stderr and "building the extension for this run only" in result.stderr
    (line,) = [json.loads(text) for text in result.stdout.splitlines()]
    assert line["passed"] is True
    for entry in line["objects"]:
        validate_report(entry)
