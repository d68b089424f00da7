"""Bone envelopes against Blender's own Armature modifier, frame by frame.

Envelopes act on the vertices in no deforming group (Bone Envelopes on) and,
with Envelope Multiply, on a bone's group weights. Each case checks that the
envelopes really change Blender's result (else it tests nothing), then that
verify passes at 1e-5 of the diagonal on every frame and the bake's keys
equal Blender's deformation.
"""

import json

import bpy
import numpy as np
import pytest
from scene_tools import assert_passes, make_active, run_verify, snapshot

TUBE_RIG = {"bone_count": 3, "max_influences": 2}

# Per bone: head radius, tail radius, envelope distance, envelope weight (a spread of each).
ENVELOPES = {
    "Bone.000": (0.25, 0.1, 0.3, 1.0),
    "Bone.001": (0.05, 0.3, 0.15, 0.6),
    "Bone.002": (0.2, 0.2, 0.0, 2.5),  # distance 0: only inside the radius
}


def shape_envelopes(arm, envelopes=ENVELOPES) -> None:
    for name, (head, tail, distance, weight) in envelopes.items():
        bone = arm.data.bones[name]
        bone.head_radius, bone.tail_radius = head, tail
        bone.envelope_distance, bone.envelope_weight = distance, weight


def ungroup(obj, vertices) -> None:
    """Take ``vertices`` out of every group: envelopes move them."""
    for group in obj.vertex_groups:
        group.remove(list(vertices))
    obj.data.update()  # a group edit through the API does not tag the mesh for evaluation


def blender_positions(vb, obj, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())


def envelopes_matter(vb, obj, change, frame: int = 12) -> float:
    """How far Blender's result moves when ``change(on: bool)`` switches the envelope setting on."""
    change(False)
    off = blender_positions(vb, obj, frame)
    change(True)
    on = blender_positions(vb, obj, frame)
    return float(np.linalg.norm(on - off, axis=1).max())


FRAMES = dict(use_action_range=False, frame_start=1, frame_end=24, frame_step=3)


@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
@pytest.mark.parametrize("where", ["ends", "all", "no_vertex_groups"])
def test_envelopes_move_vertices_in_no_group(vb, tube, tmp_path, where, preserve_volume):
    obj, arm = tube
    mod = obj.modifiers[0]
    mod.use_deform_preserve_volume = preserve_volume
    shape_envelopes(arm)
    count = len(obj.data.vertices)
    if where == "ends":  # mixed: the first and last rings by envelope, the rest by groups
        ungroup(obj, list(range(36)) + list(range(count - 36, count)))
    elif where == "all":
        ungroup(obj, range(count))
    else:  # the modifier ignores the groups
        mod.use_vertex_groups = False
    assert envelopes_matter(vb, obj, lambda on: setattr(mod, "use_bone_envelopes", on)) > 0.05
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


@pytest.mark.parametrize("use_bone_envelopes", [True, False])
@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
def test_envelope_multiply(vb, tube, tmp_path, use_bone_envelopes, preserve_volume):
    obj, arm = tube
    mod = obj.modifiers[0]
    mod.use_bone_envelopes = use_bone_envelopes
    mod.use_deform_preserve_volume = preserve_volume
    shape_envelopes(arm)
    count = len(obj.data.vertices)
    ungroup(obj, range(count - 24, count))  # some by envelope too, when they are on
    bones = arm.data.bones

    def multiply(on):
        bones["Bone.000"].use_envelope_multiply = on
        bones["Bone.002"].use_envelope_multiply = on

    assert envelopes_matter(vb, obj, multiply) > 0.01
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_a_zero_weight_member_is_not_moved_by_envelopes(vb, tube, tmp_path):
    """Blender counts group membership, not weight: a vertex in a group with weight 0 gets no envelope."""
    obj, arm = tube
    mod = obj.modifiers[0]
    mod.use_bone_envelopes = True
    shape_envelopes(arm)
    top = list(range(14 * 12, 17 * 12))  # rings inside Bone.001's envelope
    ungroup(obj, top)
    obj.vertex_groups["Bone.001"].add(top[:12], 0.0, "REPLACE")
    before = blender_positions(vb, obj, 12)
    obj.vertex_groups["Bone.001"].remove(top[:12])
    obj.data.update()
    moved = blender_positions(vb, obj, 12)
    assert np.linalg.norm(moved - before, axis=1).max() > 0.05  # membership decides
    obj.vertex_groups["Bone.001"].add(top[:12], 0.0, "REPLACE")
    obj.data.update()
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_envelopes_on_bones_without_a_group_and_deform_off(vb, tube, tmp_path):
    """Every deforming bone's envelope acts, with or without a group; a bone with Deform off does not."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm)
    obj.vertex_groups.remove(obj.vertex_groups["Bone.002"])
    ungroup(obj, range(len(obj.data.vertices) - 48, len(obj.data.vertices)))
    assert_passes(run_verify(obj, tmp_path, **FRAMES))
    arm.data.bones["Bone.001"].use_deform = False
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_envelopes_follow_the_input_on_every_frame(vb, tube, tmp_path):
    """A keyed shape key slides the unweighted vertices through the envelopes: the weights change per frame."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm)
    ungroup(obj, range(len(obj.data.vertices)))
    obj.shape_key_add(name="Basis")
    slide = obj.shape_key_add(name="Slide")
    bridge = vb.operators.bridge
    positions = bridge.read_shape_key_positions(slide)
    positions[:, :2] *= 1.6
    positions[:, 2] += 0.3
    bridge.write_shape_key_positions(slide, positions)
    for frame, value in ((1, 0.0), (12, 1.0), (24, 0.4)):
        slide.value = value
        slide.keyframe_insert("value", frame=frame)
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=2))


def test_envelopes_with_bbones_moving_objects_and_a_mask(vb, tube, tmp_path):
    obj, arm = tube
    mod = obj.modifiers[0]
    mod.use_bone_envelopes = True
    shape_envelopes(arm)
    arm.data.bones["Bone.001"].bbone_segments = 4
    ungroup(obj, range(len(obj.data.vertices)))
    obj.parent = None
    obj.location, obj.rotation_euler = (0.2, -0.1, 0.3), (0.1, 0.2, 0.3)
    mask = obj.vertex_groups.new(name="Mask")
    mask.add(list(range(0, 150)), 0.4, "REPLACE")
    mod.vertex_group = "Mask"
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_bake_with_envelopes_equals_blender(vb, tube):
    obj, arm = tube
    mod = obj.modifiers[0]
    mod.use_bone_envelopes = True
    shape_envelopes(arm)
    arm.data.bones["Bone.002"].use_envelope_multiply = True
    count = len(obj.data.vertices)
    ungroup(obj, list(range(48)))
    theirs = {frame: blender_positions(vb, obj, frame) for frame in (6, 18)}
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=6, frame_end=18, frame_step=12) == {
        "FINISHED"
    }
    diagonal = vb.vblend_addon.metrics.bounding_diagonal(vb.operators.bridge.read_positions(obj.data))
    for frame, positions in theirs.items():
        baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks[f"vblend_{frame:04d}"])
        assert np.abs(baked - positions).max() <= 1e-5 * diagonal, frame
    assert count == len(obj.data.vertices)


def test_limit_and_palette_refuse_envelopes_by_name(vb, tube):
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    ungroup(obj, [5, 6, 7])
    make_active(obj)
    before = snapshot(vb, obj)
    message = r"modifier 'Armature' of 'Tube' uses Bone Envelopes and vertex 5 \(3 in all\) is in no deforming group"
    for operator in (bpy.ops.vblend.limit_influences, bpy.ops.vblend.build_palette):
        with pytest.raises(RuntimeError, match=message):
            operator()
        assert snapshot(vb, obj) == before
    obj.vertex_groups["Bone.000"].add([5, 6, 7], 1.0, "REPLACE")
    arm.data.bones["Bone.001"].use_envelope_multiply = True
    with pytest.raises(RuntimeError, match="Bone 'Bone.001' of 'TubeRig' has Envelope Multiply on and deforms 'Tube'"):
        bpy.ops.vblend.limit_influences()


def test_select_over_limit_counts_envelope_influences(vb, tube):
    """Vertices in no group are counted by the envelopes that reach them (at the current frame's input)."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm, {name: (0.3, 0.3, 0.6, 1.0) for name in ENVELOPES})  # wide: they overlap
    ungroup(obj, range(len(obj.data.vertices)))
    make_active(obj)
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    selected = np.zeros(len(obj.data.vertices), bool)
    obj.data.vertices.foreach_get("select", selected)
    # Where two bones' envelopes overlap (near each joint) Blender blends both: those are over 1.
    z = vb.operators.bridge.read_positions(obj.data)[:, 2]
    near_joint = (np.abs(z - 4 / 3) < 0.3) | (np.abs(z - 8 / 3) < 0.3)
    assert selected[near_joint].all() and not selected[np.abs(z - 2.0) > 1.5].any()


def test_limit_turns_envelopes_into_weights_when_asked(vb, tube, tmp_path):
    """Envelopes as Weights: the unweighted vertices get the envelopes' weights; Blender then deforms them the same."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm)
    moved = list(range(14 * 12, 17 * 12))
    ungroup(obj, moved)
    before = {frame: blender_positions(vb, obj, frame) for frame in (6, 18)}
    make_active(obj)
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(
        max_influences=4, use_envelopes_as_weights=True, report_path=str(path)
    ) == {"FINISHED"}
    conversion = json.loads(path.read_text())["envelope_weights"]
    assert conversion["vertices"] == len(moved) and conversion["bones"] and conversion["max_error"] < 1e-5
    members = {v.index for v in obj.data.vertices if len(v.groups)}
    assert set(moved) <= members  # the envelopes no longer act: the weights do
    diagonal = vb.vblend_addon.metrics.bounding_diagonal(vb.operators.bridge.read_positions(obj.data))
    for frame, positions in before.items():
        assert np.abs(blender_positions(vb, obj, frame) - positions).max() <= 1e-5 * diagonal, frame
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_envelopes_as_weights_reports_the_error_of_an_input_that_moves(vb, tube, tmp_path):
    """A keyed shape key slides the vertices through the envelopes: fixed weights cannot follow, and the report says how far."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm)
    ungroup(obj, range(len(obj.data.vertices)))
    obj.shape_key_add(name="Basis")
    slide = obj.shape_key_add(name="Slide")
    positions = vb.operators.bridge.read_shape_key_positions(slide)
    positions[:, 2] += 0.5
    vb.operators.bridge.write_shape_key_positions(slide, positions)
    for frame, value in ((1, 0.0), (24, 1.0)):
        slide.value = value
        slide.keyframe_insert("value", frame=frame)
    bpy.context.scene.frame_set(1)
    make_active(obj)
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=2, use_envelopes_as_weights=True, report_path=str(path)) == {
        "FINISHED"
    }
    conversion = json.loads(path.read_text())["envelope_weights"]
    assert conversion["max_error"] > 0.01 and conversion["measured_on"].startswith("frames 1-24")


def test_envelopes_as_weights_refuses_a_bone_without_a_group_and_envelope_multiply(vb, tube):
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm, {name: (0.3, 0.3, 0.6, 1.0) for name in ENVELOPES})  # each reaches the tube
    ungroup(obj, range(len(obj.data.vertices) - 48, len(obj.data.vertices)))
    make_active(obj)
    arm.data.bones["Bone.000"].use_envelope_multiply = True
    before = snapshot(vb, obj)
    with pytest.raises(RuntimeError, match="Bone 'Bone.000' of 'TubeRig' has Envelope Multiply on"):
        bpy.ops.vblend.limit_influences(use_envelopes_as_weights=True)
    arm.data.bones["Bone.000"].use_envelope_multiply = False
    obj.vertex_groups.remove(obj.vertex_groups["Bone.002"])
    with pytest.raises(RuntimeError, match="The envelope of bone 'Bone.002' of 'TubeRig' moves vertices of 'Tube', which has no vertex group 'Bone.002'"):
        bpy.ops.vblend.limit_influences(use_envelopes_as_weights=True)
    assert snapshot(vb, obj)["modifiers"] == before["modifiers"]
    obj.vertex_groups.new(name="Bone.002")  # an empty group is enough
    assert bpy.ops.vblend.limit_influences(use_envelopes_as_weights=True) == {"FINISHED"}


def test_envelopes_of_an_armature_parent(vb, tube, tmp_path):
    """The implicit modifier of an ARMATURE parent uses vertex groups and envelopes."""
    obj, arm = tube
    obj.modifiers.remove(obj.modifiers[0])
    obj.parent, obj.parent_type = arm, "ARMATURE"
    shape_envelopes(arm)
    ungroup(obj, range(len(obj.data.vertices) - 48, len(obj.data.vertices)))
    ungroup(obj, range(14 * 12, 17 * 12))
    assert_passes(run_verify(obj, tmp_path, **FRAMES))


def test_envelopes_after_a_modifier_that_moves_the_input(vb, tube, tmp_path):
    """A Wave before the armature moves the vertices through the envelopes, frame by frame."""
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm, {name: (0.3, 0.3, 0.4, 1.0) for name in ENVELOPES})
    ungroup(obj, range(len(obj.data.vertices)))
    wave = obj.modifiers.new("Wave", "WAVE")
    wave.height, wave.width, wave.speed = 0.3, 0.8, 0.3
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.modifier_move_to_index(modifier="Wave", index=0)
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=2))


def test_cli_limit_envelopes_as_weights(vb, tube, tmp_path):
    obj, arm = tube
    obj.modifiers[0].use_bone_envelopes = True
    shape_envelopes(arm)
    ungroup(obj, range(14 * 12, 17 * 12))
    target = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["limit", "--json", str(target)]) == 2  # refused by name without the flag
    assert "turn on Envelopes as Weights" in json.loads(target.read_text().splitlines()[-1])["error"]
    target.unlink()
    assert vb.operators.cli.main(["limit", "--json", str(target), "--envelopes-as-weights"]) == 0
    line = json.loads(target.read_text().splitlines()[-1])
    (tube_line,) = line["objects"]
    assert tube_line["envelope_weights"]["vertices"] == 36
