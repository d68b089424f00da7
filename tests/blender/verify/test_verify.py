"""vblend.verify against Blender's own Armature modifier: real rigs and each semantic."""

import json

import bpy
import numpy as np
import pytest
from scene_tools import assert_passes, import_rig, make_active, run_verify, set_raw_weight

REAL_RIGS = [
    "khronos_simpleskin/SimpleSkin.gltf",
    "khronos_riggedfigure/RiggedFigure.glb",
    "threejs_robotexpressive/RobotExpressive.glb",
    "quaternius_male_casual_fbx/Male_Casual.fbx",
]


@pytest.mark.parametrize("rig", REAL_RIGS)
@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
def test_real_rig_matches_blender_on_every_frame(rigs_dir, tmp_path, rig, preserve_volume):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    for obj in meshes:
        for mod in obj.modifiers:
            mod.use_deform_preserve_volume = preserve_volume
        report = run_verify(obj, tmp_path)
        assert_passes(report)
        arm = obj.modifiers[0].object
        start, end = arm.animation_data.action.frame_range
        assert len(report["frames"]) == int(end) - int(start) + 1


def test_every_action_of_a_real_rig(rigs_dir, tmp_path):
    (obj,) = import_rig(rigs_dir / "quaternius_male_casual_fbx/Male_Casual.fbx")
    arm = obj.modifiers[0].object
    for action in [a for a in bpy.data.actions if a.name.startswith("HumanArmature|")][:4]:
        arm.animation_data.action = action
        assert_passes(run_verify(obj, tmp_path, frame_step=3))


TUBE_RIG = {"bone_count": 4, "max_influences": 3}


def test_demo_rigs(vb, empty_scene, tmp_path):
    for bones, influences in ((2, 2), (6, 6)):
        obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, name=f"T{bones}", bone_count=bones, max_influences=influences)
        assert_passes(run_verify(obj, tmp_path))


def test_frame_restored_and_range_options(tube, tmp_path):
    obj, _ = tube
    bpy.context.scene.frame_set(7)
    report = run_verify(obj, tmp_path, use_action_range=False, frame_start=3, frame_end=11, frame_step=4)
    assert [f["frame"] for f in report["frames"]] == [3, 7, 11]
    assert bpy.context.scene.frame_current == 7
    for key in ("max_error", "mean_error", "rms_error", "worst_vertex", "frame"):
        assert key in report["frames"][0]
    for key in ("max_error", "max_error_relative", "tolerance", "passed", "ignored_groups"):
        assert key in report


def test_object_transforms_unparented(tube, tmp_path):
    obj, arm = tube
    obj.parent = None
    obj.location = (1.5, -2.0, 0.5)
    obj.rotation_euler = (0.3, 0.2, 1.1)
    obj.scale = (1.2, 0.8, 1.0)
    arm.location = (-0.5, 0.25, 2.0)
    arm.rotation_euler = (0.0, 0.7, 0.0)
    arm.scale = (1.0, 1.0, 1.5)
    assert_passes(run_verify(obj, tmp_path))


def test_negative_object_scale(tube, tmp_path):
    obj, arm = tube
    arm.scale = (-1.0, 1.0, 1.0)
    assert_passes(run_verify(obj, tmp_path))


def test_unnormalized_and_tiny_weights(vb, tube, tmp_path):
    obj, arm = tube
    vertex_groups = vb.operators.vertex_groups
    names = [g.name for g in obj.vertex_groups]
    with vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        weights = reader.read_weights(names)
    rows = np.arange(len(weights))
    weights *= np.where(rows % 3 == 0, 0.3, 1.0)[:, None].astype(np.float32)  # sums 0.3
    weights[rows % 7 == 0] *= np.float32(5e-5)  # totals below Blender's 1e-4: undeformed
    vertex_groups.write_vertex_groups(obj, weights, names)
    report = run_verify(obj, tmp_path)
    assert_passes(report)


def test_weights_above_one(tube, tmp_path):
    obj, _ = tube
    set_raw_weight(obj, "Bone.001", 40, 1.7)
    set_raw_weight(obj, "Bone.002", 41, 3.0)
    assert_passes(run_verify(obj, tmp_path))


def test_ignored_groups_are_listed(tube, tmp_path):
    obj, arm = tube
    arm.data.bones["Bone.002"].use_deform = False
    obj.vertex_groups.new(name="NoSuchBone").add([0, 1, 2], 1.0, "REPLACE")
    obj.vertex_groups.new(name="Bone.001.001").add([3], 0.5, "REPLACE")
    report = run_verify(obj, tmp_path)
    assert_passes(report)
    reasons = {g["group"]: g["reason"] for g in report["ignored_groups"]}
    assert reasons["Bone.002"] == "bone 'Bone.002' has Deform off"
    assert reasons["NoSuchBone"] == "no bone of that name"
    assert reasons["Bone.001.001"] == "no bone of that name"


@pytest.mark.parametrize("invert", [False, True])
@pytest.mark.parametrize("preserve_volume", [False, True])
def test_modifier_vertex_group_mask(tube, tmp_path, invert, preserve_volume):
    obj, _ = tube
    mask = obj.vertex_groups.new(name="Mask")
    mask.add(list(range(0, 200)), 0.35, "REPLACE")
    mask.add(list(range(200, 250)), 1.0, "REPLACE")
    mod = obj.modifiers[0]
    mod.vertex_group = "Mask"
    mod.invert_vertex_group = invert
    mod.use_deform_preserve_volume = preserve_volume
    assert_passes(run_verify(obj, tmp_path))


@pytest.mark.parametrize("with_mask", [False, True])
def test_two_modifiers_and_multi_modifier(vb, empty_scene, tmp_path, with_mask):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=2)
    # A second armature with its own action, bending the other way.
    _, arm2 = vb.operators.verbs.demo.build_tube_rig(empty_scene, name="Other", bone_count=3, max_influences=2)
    for pose_bone in arm2.pose.bones:
        pose_bone.rotation_euler = (-0.5, 0.2, 0.0)
        pose_bone.keyframe_insert("rotation_euler", frame=12)
    arm2.location = (0.3, 0.0, 0.0)
    # Both builders name their bones Bone.000, Bone.001, ...: the groups drive both.
    second = obj.modifiers.new("Armature2", "ARMATURE")
    second.object = arm2
    assert_passes(run_verify(obj, tmp_path))
    second.use_multi_modifier = True
    if with_mask:
        group = obj.vertex_groups.new(name="Mix")
        group.add(list(range(0, 288, 2)), 0.6, "REPLACE")
        second.vertex_group = "Mix"
    assert_passes(run_verify(obj, tmp_path))


def test_shape_keys_apply_before_the_armature(tube, tmp_path):
    obj, _ = tube
    basis = obj.shape_key_add(name="Basis")
    assert basis
    bulge = obj.shape_key_add(name="Bulge", from_mix=False)
    co = np.empty(len(bulge.points) * 3, np.float32)
    bulge.points.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, :2] *= 1.5
    bulge.points.foreach_set("co", co.ravel())
    bulge.value = 0.0
    bulge.keyframe_insert("value", frame=1)
    bulge.value = 1.0
    bulge.keyframe_insert("value", frame=24)
    assert_passes(run_verify(obj, tmp_path))


def test_rest_position_deforms_nothing(tube, tmp_path):
    obj, arm = tube
    arm.data.pose_position = "REST"
    assert_passes(run_verify(obj, tmp_path))


def test_scaled_bones_linear_and_preserve_volume(tube, tmp_path):
    obj, arm = tube
    for i, pose_bone in enumerate(arm.pose.bones):
        pose_bone.scale = (1.0 + 0.2 * i, 0.7, 1.3)
    for preserve in (False, True):
        obj.modifiers[0].use_deform_preserve_volume = preserve
        assert_passes(run_verify(obj, tmp_path))


def test_zero_scale_pose_bone(tube, tmp_path):
    obj, arm = tube
    arm.pose.bones[1].scale = (0.0, 0.0, 0.0)
    assert_passes(run_verify(obj, tmp_path))


def test_armature_parent_without_modifier(tube, tmp_path):
    obj, arm = tube
    obj.modifiers.remove(obj.modifiers[0])
    obj.parent = arm
    obj.parent_type = "ARMATURE"
    report = run_verify(obj, tmp_path)
    assert_passes(report)
    assert report["modifiers"] == ["armature parent 'TubeRig'"]


def test_far_from_origin(tube, tmp_path):
    obj, arm = tube
    arm.location = (1.0e4, -2.0e4, 5.0e3)
    obj.location = (1.0e4, -2.0e4, 5.0e3)
    obj.parent = None
    report = run_verify(obj, tmp_path)
    assert_passes(report)


def test_over_tolerance_is_a_warning_not_a_pass(tube, tmp_path):
    obj, _ = tube
    make_active(obj)
    path = tmp_path / "strict.json"
    assert bpy.ops.vblend.verify(report_path=str(path), tolerance=0.0) == {"FINISHED"}
    report = json.loads(path.read_text())
    if report["max_error"] > report["allowed_error"]:
        assert report["passed"] is False


def test_preserve_volume_with_large_rotations_between_bones(vb, empty_scene, tmp_path):
    # Neighbouring bones more than 90 degrees apart: Blender's dual-quaternion
    # sign flips then depend on the order the weights are added.
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=5, max_influences=4, falloff=0.9)
    for i, pose_bone in enumerate(arm.pose.bones):
        pose_bone.rotation_euler = (1.9 * (-1) ** i, 0.4 * i, 1.2)
        pose_bone.keyframe_insert("rotation_euler", frame=12)
    obj.modifiers[0].use_deform_preserve_volume = True
    assert_passes(run_verify(obj, tmp_path))


def test_error_heatmap_is_written_only_when_asked(vb, tube, tmp_path):
    obj, _ = tube
    run_verify(obj, tmp_path)
    assert "vblend_verify_error" not in obj.data.color_attributes
    make_active(obj)
    assert bpy.ops.vblend.verify(write_heatmap=True) == {"FINISHED"}
    colors = obj.data.color_attributes["vblend_verify_error"]
    assert obj.data.color_attributes.active_color_name == "vblend_verify_error"
    rgba = np.empty(len(colors.data) * 4, np.float32)
    colors.data.foreach_get("color", rgba)
    rgba = rgba.reshape(-1, 4)
    assert len(rgba) == len(obj.data.vertices)
    # A passing rig stays in the blue half: every error is below the allowed one.
    assert np.all(rgba[:, 0] < 0.5) and np.all(rgba[:, 2] > 0.5)
    views = [
        space
        for area in (bpy.context.screen.areas if bpy.context.screen else [])
        if area.type == "VIEW_3D"
        for space in area.spaces
        if space.type == "VIEW_3D"
    ]
    assert all(view.shading.color_type == "VERTEX" for view in views)
