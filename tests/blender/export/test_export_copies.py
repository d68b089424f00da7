"""The exporters' temporary copies (operators/verbs/mesh_copy.py) leave the file as it was.

Blender keeps a shape-key datablock that ``Mesh.copy`` made after its mesh is gone (``users``
stays 1, ``user`` is None), and a .blend saved with it reports it invalid. Every route that
exports a copy (GLB, VAT, SKINNED) must leave no datablock behind, on a mesh with shape keys.
"""

from __future__ import annotations

import bpy
import pytest
from scene_tools import make_active


def _datablocks() -> dict[str, set[str]]:
    return {
        kind: {block.name for block in getattr(bpy.data, kind)}
        for kind in ("objects", "meshes", "shape_keys", "images", "materials")
    }


@pytest.fixture
def baked_and_limited(vb):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name="Tube", bone_count=4, max_influences=4)
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=1, frame_end=4) == {"FINISHED"}
    assert bpy.ops.vblend.limit_influences(max_influences=4, quantize="UNORM8") == {"FINISHED"}
    return obj


@pytest.mark.parametrize("format", ["GLB", "VAT", "SKINNED"])
def test_an_export_leaves_no_datablock_behind(vb, baked_and_limited, tmp_path, format):
    obj = baked_and_limited
    assert obj.data.shape_keys is not None
    before = _datablocks()
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "tube.glb"), format=format) == {"FINISHED"}
    assert _datablocks() == before
    assert all(key.user is not None for key in bpy.data.shape_keys), "a Key without its mesh"
