"""Preserve Volume and the order of a vertex's weights.

Blender adds dual quaternions in the order each vertex joined its groups.
vblend reads that order from a .blend of the mesh (the API reads it only
vertex by vertex); where it cannot (linked data), it adds them in group
order, and verify's report names the vertices where the order can matter.
Blender itself shows here that the order changes exactly those vertices.
"""

import json

import bpy
import numpy as np
import pytest
from scene_tools import link_tube_from_a_library, make_active


def opposed_chain(vb, scene, degrees: float):
    """6 bones, 3 weights on every vertex; bones 1 and 2 each turn +degrees about X (2 inherits 1's turn).

    A vertex blending bones 0, 1 and 2 (turned 0, 1 and 2 x degrees) has, from 90 degrees on, one pair of
    them more than 90 degrees apart as quaternions and two pairs not: the order can matter (Blender flips
    by the running sum, so at 150 degrees it does for a vertex weighted mostly to bones 0 and 1). Further up its
    bones turn at most two ways, and the order cannot matter.
    """
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, bone_count=6, max_influences=3, falloff=1.5)
    arm.animation_data_clear()
    bones = arm.pose.bones
    for frame, angle in ((1, 0.0), (10, np.radians(degrees))):
        for name, turn in (("Bone.001", angle), ("Bone.002", angle)):
            bones[name].rotation_mode = "XYZ"
            bones[name].rotation_euler = (turn, 0.0, 0.0)
            bones[name].keyframe_insert("rotation_euler", frame=frame)
    obj.modifiers[0].use_deform_preserve_volume = True
    return obj, arm


def join_groups_in_reverse(obj) -> None:
    """Take every vertex out of every group, then add it back last group first: the same weights, another order."""
    names = [g.name for g in obj.vertex_groups]
    count = len(obj.data.vertices)
    weights = np.zeros((count, len(names)), np.float32)
    for v in obj.data.vertices:  # a test fixture of 300 vertices
        for g in v.groups:
            weights[v.index, g.group] = g.weight
    for group in obj.vertex_groups:
        group.remove(list(range(count)))
    for g in reversed(range(len(names))):
        column = weights[:, g]
        for value in np.unique(column[column != 0]):
            obj.vertex_groups[g].add(np.flatnonzero(column == value).tolist(), float(value), "REPLACE")
    obj.data.update()


def blender_positions(vb, obj, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())


def order_sensitive(vb, obj, frames) -> np.ndarray:
    scene = bpy.context.scene
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        rig.stack.track_order = True
        for frame in frames:
            scene.frame_set(frame)
            rig.evaluate(bpy.context.evaluated_depsgraph_get())
        return rig.stack.order_sensitive[0]


def test_the_order_changes_blenders_result_only_on_the_vertices_named(vb, empty_scene):
    obj, _ = opposed_chain(vb, empty_scene, 150.0)
    flagged = order_sensitive(vb, obj, range(1, 11))
    before = blender_positions(vb, obj, 10)
    join_groups_in_reverse(obj)
    after = blender_positions(vb, obj, 10)
    changed = np.linalg.norm(after - before, axis=1) > 1e-5
    assert changed.any()  # the order does matter here: the test has teeth
    assert flagged.sum() < 0.8 * len(flagged)  # and not every vertex is named
    assert not (changed & ~flagged).any(), np.flatnonzero(changed & ~flagged)[:10]


def run_verify(obj, tmp_path) -> dict:
    make_active(obj)
    path = tmp_path / "verify.json"
    bpy.ops.vblend.verify(report_path=str(path), use_action_range=False, frame_start=1, frame_end=10)
    return json.loads(path.read_text())


@pytest.mark.parametrize("reverse", [False, True], ids=["group_order", "joined_in_reverse"])
def test_verify_reproduces_the_order_each_vertex_joined_its_groups(vb, empty_scene, tmp_path, reverse):
    obj, _ = opposed_chain(vb, empty_scene, 150.0)
    if reverse:  # group order would now be wrong by up to 1.4 units on the vertices named
        join_groups_in_reverse(obj)
    report = run_verify(obj, tmp_path)
    assert report["passed"] and report["max_error_relative"] <= 1e-5
    (entry,) = report["preserve_volume_order"]
    flagged = order_sensitive(vb, obj, range(1, 11))
    assert entry["modifier"] == "modifier 'Armature'" and entry["order_read"]
    assert entry["vertices"] == int(flagged.sum()) > 0
    assert entry["first_vertices"] == np.flatnonzero(flagged)[:100].tolist()


def test_bake_follows_the_order_each_vertex_joined_its_groups(vb, empty_scene):
    obj, _ = opposed_chain(vb, empty_scene, 150.0)
    join_groups_in_reverse(obj)
    theirs = blender_positions(vb, obj, 10)
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=10, frame_end=10) == {"FINISHED"}
    baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks["vblend_0010"])
    assert np.abs(baked - theirs).max() < 1e-5 * 4.2


def test_linked_data_names_the_vertices_the_order_could_matter_for(vb, empty_scene, tmp_path):
    """A linked mesh cannot be written to a .blend of its own: group order, and the report says where it may differ."""
    opposed_chain(vb, empty_scene, 150.0)
    linked = link_tube_from_a_library(tmp_path / "library.blend")
    report = run_verify(linked, tmp_path)
    (entry,) = report["preserve_volume_order"]
    assert not entry["order_read"] and entry["vertices"] > 0
    summary = vb.operators.verbs.verify.verify_object(linked, bpy.context.scene, list(range(1, 11))).summary()
    assert f"with Preserve Volume, {entry['vertices']} vertices of modifier 'Armature'" in summary
    assert "could not read from the mesh" in summary


@pytest.mark.parametrize("degrees", [0.0, 30.0])
def test_no_vertex_is_named_when_the_bones_stay_close(vb, empty_scene, tmp_path, degrees):
    obj, _ = opposed_chain(vb, empty_scene, degrees)
    make_active(obj)
    path = tmp_path / "verify.json"
    assert bpy.ops.vblend.verify(report_path=str(path), use_action_range=False, frame_start=1, frame_end=10) == {
        "FINISHED"
    }
    report = json.loads(path.read_text())
    assert report["passed"] and report["preserve_volume_order"][0]["vertices"] == 0
    before = blender_positions(vb, obj, 10)
    join_groups_in_reverse(obj)
    assert np.abs(blender_positions(vb, obj, 10) - before).max() < 1e-5  # and indeed the order does not matter
