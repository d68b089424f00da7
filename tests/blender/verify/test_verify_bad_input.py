"""Bad input to vblend.verify: a message naming what is wrong, CANCELLED, and nothing changed."""

import bpy
import pytest
from scene_tools import make_active, set_raw_weight, snapshot

TUBE_RIG = {"bone_count": 3, "max_influences": 2}


def refuse(vb, obj, match: str):
    """verify must raise with the message, and leave the object exactly as it was."""
    before = snapshot(vb, obj) if obj is not None and obj.type == "MESH" else None
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.vblend.verify()
    if before is not None:
        assert snapshot(vb, obj) == before


def test_non_mesh_active_object(vb, tube):
    _, arm = tube
    make_active(arm)
    with pytest.raises(RuntimeError, match="Object 'TubeRig' is of type ARMATURE, not a mesh"):
        bpy.ops.vblend.verify()


def test_no_active_object(vb, tube):
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="Select a mesh"):
        bpy.ops.vblend.verify()


def test_mesh_without_armature(vb, tube):
    obj, _ = tube
    obj.modifiers.remove(obj.modifiers[0])
    obj.parent = None
    make_active(obj)
    refuse(vb, obj, "Mesh 'Tube' has no Armature modifier and no armature parent")


def test_modifier_without_object(vb, tube):
    obj, _ = tube
    obj.modifiers[0].object = None
    make_active(obj)
    refuse(vb, obj, "Armature modifier 'Armature' on 'Tube' has no armature object")


def test_mesh_in_edit_mode(vb, tube):
    obj, _ = tube
    make_active(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        with pytest.raises(RuntimeError, match="Mesh 'Tube' is in Edit Mode"):
            bpy.ops.vblend.verify()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_armature_in_edit_mode(vb, tube):
    obj, arm = tube
    make_active(arm)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        make_active(obj)
        with pytest.raises(RuntimeError, match="Armature 'TubeRig' .* is in Edit Mode"):
            bpy.ops.vblend.verify()
    finally:
        make_active(arm)
        bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize(
    ("value", "problem"), [(float("nan"), "non-finite"), (-0.5, "negative"), (3.4e38, "too large")]
)
def test_bad_weights_name_vertex_and_group(vb, tube, value, problem):
    obj, _ = tube
    set_raw_weight(obj, "Bone.001", 57, value)
    make_active(obj)
    shown = {"non-finite": "nan", "negative": "-0.5", "too large": "3.4e\\+38"}[problem]
    refuse(vb, obj, rf"Mesh 'Tube': vertex 57 has a {problem} weight \({shown}\) in group 'Bone.001'")


def test_curved_bbones_are_verified(vb, tube):
    # Reproduced (tests/blender/scene/test_bbones.py), on a weighted bone and on an unweighted one.
    obj, arm = tube
    for name in ("Bone.001", "Bone.002"):
        arm.data.bones[name].bbone_segments = 4
        arm.data.bones[name].bbone_mapping_mode = "CURVED"
    obj.vertex_groups.remove(obj.vertex_groups["Bone.002"])
    make_active(obj)
    assert bpy.ops.vblend.verify() == {"FINISHED"}


def test_envelopes_where_they_act_are_verified(vb, tube):
    # Reproduced (tests/blender/scene/test_envelopes.py); Limit and Palette refuse them by name.
    obj, _ = tube
    obj.modifiers[0].use_bone_envelopes = True
    obj.vertex_groups["Bone.000"].remove([0, 1, 2])
    obj.vertex_groups["Bone.001"].remove([0, 1, 2])
    make_active(obj)
    assert bpy.ops.vblend.verify() == {"FINISHED"}


def test_envelopes_on_but_every_vertex_weighted_is_fine(vb, tube):
    obj, _ = tube
    obj.modifiers[0].use_bone_envelopes = True
    make_active(obj)
    assert bpy.ops.vblend.verify() == {"FINISHED"}


def test_topology_changing_modifiers_before_are_named(vb, tube):
    # Modifiers that keep the vertices are reproduced (tests/blender/scene/test_modifier_stack.py).
    obj, _ = tube
    obj.modifiers.new("Mirror", "MIRROR")
    make_active(obj)
    bpy.ops.object.modifier_move_to_index(modifier="Mirror", index=0)
    refuse(vb, obj, r"modifier 'Mirror' \(MIRROR\) comes before Armature modifier 'Armature' and changes the topology")


def test_disabled_modifiers_are_skipped(vb, tube):
    obj, _ = tube
    obj.modifiers.new("Smooth", "SMOOTH").show_viewport = False
    make_active(obj)
    assert bpy.ops.vblend.verify() == {"FINISHED"}


def test_empty_mesh(vb, empty_scene):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene)
    empty = bpy.data.objects.new("Empty", bpy.data.meshes.new("EmptyMesh"))
    empty_scene.collection.objects.link(empty)
    empty.modifiers.new("Armature", "ARMATURE").object = arm
    make_active(empty)
    refuse(vb, empty, "Mesh 'Empty' has no vertices")


def test_unwritable_report_path(vb, tube, tmp_path):
    obj, _ = tube
    make_active(obj)
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.vblend.verify(report_path=str(tmp_path / "missing" / "r.json"))


def test_modifiers_after_the_armature_are_named_and_left_on(vb, tube, tmp_path):
    # A Subdivision Surface after the Armature does not change what the
    # armature computes: verify compares without it and says so.
    import json

    obj, _ = tube
    subsurf = obj.modifiers.new("Subdivision", "SUBSURF")
    make_active(obj)
    before = snapshot(vb, obj)
    path = tmp_path / "after.json"
    assert bpy.ops.vblend.verify(report_path=str(path)) == {"FINISHED"}
    report = json.loads(path.read_text())
    assert report["passed"] and report["modifiers_not_compared"] == ["Subdivision"]
    assert subsurf.show_viewport
    assert snapshot(vb, obj) == before
