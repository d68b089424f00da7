"""Fixtures for tests that run the installed extension inside real Blender (the bpy module).

The extension is built with Blender's own tool and installed from the zip,
as users get it. Set VBLEND_TEST_LINKED=1 to link the checkout instead while
iterating locally; CI always uses the zip.
"""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # scene_tools and other test helpers
# Tests grouped by what they test (verify/, cli/, ...) import each other's helpers by module name.
for _folder in sorted(p for p in Path(__file__).resolve().parent.iterdir() if p.is_dir() and not p.name.startswith((".", "_"))):
    sys.path.append(str(_folder))
import extension  # noqa: E402, I001  (sets BLENDER_USER_RESOURCES before bpy is imported)

import bpy  # noqa: E402

_VBLEND = extension.install(linked=os.environ.get("VBLEND_TEST_LINKED") == "1")
# The CLI runs of this session share one extension cache (the first builds it), never the user's.
os.environ["VBLEND_CACHE_DIR"] = str(extension.session_folder("vblend-cache-"))


def pytest_sessionfinish(session, exitstatus):
    session.config.vblend_exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # After pytest's own summary: bpy 4.2.23 would crash in the interpreter's teardown (extension.py says why).
    extension.exit_without_teardown(getattr(config, "vblend_exit_status", 0))


@pytest.fixture(scope="session")
def vb():
    """The installed add-on module (``bl_ext.<repo>.vblend``)."""
    return _VBLEND


@pytest.fixture
def cli(vb):
    """The command line's package (``operators.cli``): ``cli.main(argv)`` runs a command in this process."""
    return vb.operators.cli


@pytest.fixture(autouse=True)
def empty_scene():
    """Each test starts from an empty file; extensions stay enabled."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy.context.scene


@pytest.fixture
def tube(vb, empty_scene, request):
    """(mesh, armature): a tube deformed by a chain of bones (demo.build_tube_rig), the mesh active.

    A test module changes the rig with ``TUBE_RIG = {"bone_count": ..., "max_influences": ..., ...}``.
    """
    options = getattr(request.module, "TUBE_RIG", {"bone_count": 3, "max_influences": 2})
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, **options)
    bpy.context.view_layer.objects.active = obj
    return obj, arm


@pytest.fixture
def rigs_dir():
    path = Path(__file__).resolve().parents[3] / "shared" / "rigs"
    if not path.is_dir():
        pytest.skip(f"real rigs not found at {path}")
    return path
