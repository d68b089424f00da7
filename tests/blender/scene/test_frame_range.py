"""An explicitly set frame range is the range used; the action's range applies when no range is given.

The tube's action runs from frame 1 to 24 (demo.build_tube_rig), the scene
from 1 to 24 as well, so a range of 5-6 can only come from the call.
"""

import json

import bpy
import pytest
from scene_tools import refusal_of, snapshot

TUBE_RIG = {"bone_count": 3, "max_influences": 3}
ACTION = list(range(1, 25))


def verified_frames(tmp_path, **options) -> list[int]:
    path = tmp_path / "verify.json"
    assert bpy.ops.vblend.verify(report_path=str(path), **options) == {"FINISHED"}
    return [f["frame"] for f in json.loads(path.read_text())["frames"]]


def limit_poses(tmp_path, **options) -> str:
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=2, report_path=str(path), **options) == {"FINISHED"}
    return json.loads(path.read_text())["poses"]


def baked_frames(vb, obj, **options) -> list[int]:
    assert bpy.ops.vblend.bake_shape_keys(**options) == {"FINISHED"}
    return [frame for frame, _key in vb.operators.scene.baked.baked_keys(obj)]


@pytest.mark.parametrize(
    ("options", "frames"),
    [
        ({}, ACTION),
        ({"frame_start": 5, "frame_end": 6}, [5, 6]),
        ({"frame_start": 20}, [20, 21, 22, 23, 24, *range(25, 251)]),  # End keeps its default, 250
        ({"frame_end": 3}, [1, 2, 3]),
        ({"frame_step": 8}, [1, 9, 17]),  # a step alone keeps the action's range
        ({"frame_start": 5, "frame_end": 6, "use_action_range": True}, ACTION),  # set, the switch wins
        ({"use_action_range": False}, list(range(1, 251))),
    ],
    ids=["nothing", "start_and_end", "start", "end", "step", "action_range_set", "action_range_off"],
)
def test_verify_uses_the_range_it_is_given(vb, tube, tmp_path, options, frames):
    assert verified_frames(tmp_path, **options) == frames


@pytest.mark.parametrize(
    ("options", "poses"),
    [
        ({}, "frames 1-24 (24)"),
        ({"frame_start": 5, "frame_end": 6}, "frames 5-6 (2)"),
        ({"frame_start": 5, "frame_end": 6, "use_action_range": True}, "frames 1-24 (24)"),
    ],
    ids=["nothing", "start_and_end", "action_range_set"],
)
def test_limit_influences_uses_the_range_it_is_given(vb, tube, tmp_path, options, poses):
    assert limit_poses(tmp_path, **options) == poses


@pytest.mark.parametrize(
    ("options", "frames"),
    [
        ({}, ACTION),
        ({"frame_start": 5, "frame_end": 6}, [5, 6]),
        ({"frame_start": 5, "frame_end": 6, "use_action_range": True}, ACTION),
    ],
    ids=["nothing", "start_and_end", "action_range_set"],
)
def test_bake_uses_the_range_it_is_given(vb, tube, options, frames):
    assert baked_frames(vb, tube[0], **options) == frames



def test_time_stretching_is_refused_by_the_bake_and_the_export(vb, tube, tmp_path):
    obj, _arm = tube
    scene = bpy.context.scene
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=12) == {"FINISHED"}
    # Blender's own behaviour, the refusal's reason: frame f evaluates the keys' value curves at f x Old / New.
    key = obj.data.shape_keys.key_blocks["vblend_0006"]
    scene.render.frame_map_old, scene.render.frame_map_new = 100, 50
    scene.frame_set(6)
    assert key.value == 0.0 and obj.data.shape_keys.key_blocks["vblend_0012"].value == 1.0
    before = snapshot(vb, obj)
    expected = (
        f"Scene '{scene.name}' uses Time Stretching (Output Properties > Frame Range: Old 100, New 50): Blender "
        "evaluates frame f's animation at f x 100 / 50, the baked keys' own values included, so the keys would "
        "play back at other frames than their poses'; {} needs Old and New equal."
    )
    for operator, options, label in (
        (bpy.ops.vblend.bake_shape_keys, {}, "Bake Shape Keys"),
        (bpy.ops.vblend.export_frames, {"filepath": str(tmp_path / "f.npz"), "format": "NPZ"}, "Export Frames"),
        (bpy.ops.vblend.export_frames, {"filepath": str(tmp_path / "f.glb"), "format": "GLB"}, "Export Frames"),
    ):
        with pytest.raises(RuntimeError) as refused:
            operator(**options)
        assert refusal_of(refused.value) == expected.format(label)
        assert snapshot(vb, obj) == before
    assert not list(tmp_path.iterdir())
