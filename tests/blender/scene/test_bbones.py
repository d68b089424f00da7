"""B-Bones (Straight mapping) against Blender's own Armature modifier, frame by frame."""


import bpy
import numpy as np
import pytest
from scene_tools import assert_passes, make_active, run_verify

# Per bone: segments, rest curvature (edit-mode values), then keyed pose values at the 3 key frames.
SETTINGS = {
    "Bone.000": dict(segments=4, rest={}, pose={}),
    "Bone.001": dict(
        segments=6,
        rest={"bbone_curveinx": 0.1, "bbone_easein": 1.4, "bbone_easeout": 0.6, "bbone_rollin": 0.2},
        pose={"bbone_curveinx": (0.0, 0.3, -0.2), "bbone_curveoutz": (0.0, -0.25, 0.15), "bbone_rollout": (0.0, 0.8, -0.4)},
    ),
    "Bone.002": dict(
        segments=8,
        rest={"bbone_scaleout": (1.0, 1.3, 1.0), "bbone_curveoutx": -0.05},
        pose={
            "bbone_easein": (0.0, 1.5, 0.4),
            "bbone_easeout": (0.0, -0.5, 0.8),
            "bbone_scalein": ((1, 1, 1), (1.4, 0.7, 0.8), (0.9, 1.2, 1.1)),
        },
    ),
}


def make_bbones(arm, settings=SETTINGS, frames=(1, 12, 24)):
    """Set segments and rest curvature, and key pose B-Bone values (and a stretch) on every bone."""
    for name, s in settings.items():
        bone = arm.data.bones[name]
        bone.bbone_segments = s["segments"]
        for key, value in s["rest"].items():
            setattr(bone, key, value)
        pose_bone = arm.pose.bones[name]
        for i, frame in enumerate(frames):
            for key, values in s["pose"].items():
                setattr(pose_bone, key, values[i])
                pose_bone.keyframe_insert(key, frame=frame)
            pose_bone.scale = (1.0, (1.0, 1.25, 0.85)[i], 1.0)
            pose_bone.keyframe_insert("scale", frame=frame)


@pytest.fixture
def bbone_tube(vb, empty_scene):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=2)
    make_bbones(arm)
    return obj, arm


@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
def test_bbones_match_blender_on_every_frame(bbone_tube, tmp_path, preserve_volume):
    obj, _ = bbone_tube
    obj.modifiers[0].use_deform_preserve_volume = preserve_volume
    report = run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24)
    assert_passes(report)
    assert len(report["frames"]) == 24


@pytest.mark.parametrize("segments", [4, 5, 7, 8])
def test_segment_counts(vb, empty_scene, tmp_path, segments):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=2)
    settings = {name: dict(s, segments=segments) for name, s in SETTINGS.items()}
    make_bbones(arm, settings)
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=3))


def test_treating_bbones_as_plain_bones_would_fail(vb, bbone_tube, tmp_path):
    """The comparison has teeth: Blender's B-Bone result is far from the plain-bone blend."""
    obj, arm = bbone_tube
    scene = bpy.context.scene
    scene.frame_set(12)
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ours = rig.evaluate(depsgraph)
        poses = [vb.vblend_addon.deform_stack.ModifierPose(p.deform_matrices, p.postmat, p.rest_matrices) for p in rig.poses(depsgraph)]
        plain = vb.vblend_addon.deform_stack.DeformStack(
            tuple(
                vb.vblend_addon.deform_stack.ArmatureDeform(m.name, m.armature_name, m.influences, m.bone_names, m.mask)
                for m in rig.stack.modifiers
            )
        ).evaluate(rig.input_positions(depsgraph), poses)
    assert np.abs(ours - plain).max() > 0.05


def test_segment_index_matches_blender(vb, bbone_tube):
    """The engine's Straight mapping picks Blender's joint and blend, before, inside and past each bone."""
    bbone = vb.vblend_addon.bbone
    _, arm = bbone_tube
    bpy.context.scene.frame_set(12)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    arm_eval = arm.evaluated_get(depsgraph)
    rng = np.random.default_rng(7)
    for name in SETTINGS:
        bone = arm.data.bones[name]
        head, tail = np.array(bone.head_local), np.array(bone.tail_local)
        t = np.concatenate([rng.uniform(-0.3, 1.3, 200), np.arange(bone.bbone_segments + 1) / bone.bbone_segments])
        points = (head + t[:, None] * (tail - head) + rng.normal(0, 0.3, (t.size, 3))).astype(np.float32)
        rest_inverse = np.linalg.inv(np.array(bone.matrix_local, np.float64)).astype(np.float32)
        index, blend = bbone.segment_index(
            points,
            np.broadcast_to(rest_inverse, (t.size, 4, 4)),
            np.full(t.size, bone.length, np.float32),
            np.full(t.size, bone.bbone_segments),
        )
        pose_bone = arm_eval.pose.bones[name]
        theirs = [pose_bone.bbone_segment_index(tuple(float(c) for c in p)) for p in points]
        their_index = np.array([i for i, _ in theirs])
        their_blend = np.array([b for _, b in theirs], np.float32)
        assert (index == their_index).mean() >= 0.99  # a point exactly on a joint may round either way
        same = index == their_index
        np.testing.assert_allclose(blend[same], their_blend[same], atol=2e-6)
        # Where the index differs the point sits on a joint: blend 1 of one is blend 0 of the next.
        for i in np.flatnonzero(~same):
            assert abs(int(index[i]) + float(blend[i]) - int(their_index[i]) - float(their_blend[i])) < 1e-5


def test_animated_shape_keys_reselect_segments(vb, bbone_tube, tmp_path):
    """Segment choice follows the input: a shape key that slides the mesh along the bones, keyed."""
    obj, _ = bbone_tube
    obj.shape_key_add(name="Basis")
    slide = obj.shape_key_add(name="Slide")
    bridge = vb.operators.bridge
    positions = bridge.read_shape_key_positions(slide)
    positions[:, 2] += 0.4 * np.sin(positions[:, 0] * 3.0) + 0.3
    bridge.write_shape_key_positions(slide, positions)
    for frame, value in ((1, 0.0), (12, 1.0), (24, 0.3)):
        slide.value = value
        slide.keyframe_insert("value", frame=frame)
    report = run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=2)
    assert_passes(report)


def test_moving_objects(vb, bbone_tube, tmp_path):
    """Unparented mesh with its own transform, armature moving: armature-space input changes per frame."""
    obj, arm = bbone_tube
    obj.parent = None
    obj.location = (0.3, -0.2, 0.4)
    obj.rotation_euler = (0.2, 0.1, 0.5)
    obj.scale = (1.1, 0.9, 1.0)
    for frame, z in ((1, 0.0), (24, 0.8)):
        arm.location = (0.0, 0.0, z)
        arm.keyframe_insert("location", frame=frame)
    arm.scale = (1.0, 1.0, 1.3)
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=3))


@pytest.mark.parametrize("invert", [False, True])
def test_modifier_mask_and_rest_position(vb, bbone_tube, tmp_path, invert):
    obj, arm = bbone_tube
    mask = obj.vertex_groups.new(name="Mask")
    mask.add(list(range(0, 150)), 0.4, "REPLACE")
    obj.modifiers[0].vertex_group = "Mask"
    obj.modifiers[0].invert_vertex_group = invert
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=4))
    arm.data.pose_position = "REST"
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=6))


def test_bake_with_bbones_matches_blender(vb, bbone_tube):
    obj, _ = bbone_tube
    make_active(obj)
    bpy.context.scene.frame_set(12)
    theirs = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=10, frame_end=12) == {"FINISHED"}
    baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks["vblend_0012"])
    assert np.abs(baked - theirs).max() < 1e-5 * 4.2


def test_capping_and_palettes_refuse_bbones_by_name(vb, bbone_tube):
    obj, _ = bbone_tube
    make_active(obj)
    with pytest.raises(RuntimeError, match="Bone 'Bone.000' of 'TubeRig' has B-Bone Segments = 4 .* only for plain bones"):
        bpy.ops.vblend.limit_influences(max_influences=1)
    with pytest.raises(RuntimeError, match="Bone 'Bone.000' of 'TubeRig' has B-Bone Segments = 4 .* only for plain bones"):
        bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_2")


# Curved mapping ----------------------------------------------------------------------------------


def curve_mapping(arm, names=SETTINGS) -> None:
    for name in names:
        arm.data.bones[name].bbone_mapping_mode = "CURVED"
    arm.data.update_tag()  # edits of data bones through the API do not tag the armature for evaluation


def test_curved_segment_index_matches_blender(vb, bbone_tube):
    """The engine's Curved mapping picks Blender's joint and blend (pose_bone.bbone_segment_index), near and far."""
    bbone = vb.vblend_addon.bbone
    obj, arm = bbone_tube
    curve_mapping(arm)
    # Strongly curved rest shapes: planes far from the straight split.
    arm.data.bones["Bone.000"].bbone_curveoutx = 0.5
    arm.data.bones["Bone.001"].bbone_curveinx = 0.6
    arm.data.bones["Bone.002"].bbone_curveoutz = -0.5
    arm.data.update_tag()
    scene = bpy.context.scene
    scene.frame_set(12)
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        rig_bbones = rig.stack.modifiers[0].bbones
        names = [rig.stack.modifiers[0].bone_names[b] for b in rig_bbones.bones]
    assert rig_bbones.curved is not None and rig_bbones.curved.is_curved.all()
    arm_eval = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
    rng = np.random.default_rng(11)
    offsets = rig_bbones.joint_offsets
    for i, name in enumerate(names):
        bone = arm.data.bones[name]
        head, tail = np.array(bone.head_local), np.array(bone.tail_local)
        t = rng.uniform(-0.4, 1.4, 400)
        points = (head + t[:, None] * (tail - head) + rng.normal(0, 0.4, (t.size, 3))).astype(np.float32)
        curved = rig_bbones.curved
        joints = slice(offsets[i], offsets[i + 1])
        index, blend = bbone.curved_segment_index(
            points, curved.normals[joints], curved.offsets[joints], curved.arc_reciprocal[i], curved.depth_scale[i]
        )
        theirs = [arm_eval.pose.bones[name].bbone_segment_index(tuple(float(c) for c in p)) for p in points]
        their_position = np.array([i + b for i, b in theirs])
        np.testing.assert_allclose(index + blend, their_position, atol=2e-5)
        # The straight choice differs for many of these points: the test has teeth.
        straight, straight_blend = bbone.segment_index(
            points, np.broadcast_to(rig_bbones.rest_inverse[i], (t.size, 4, 4)),
            np.full(t.size, bone.length, np.float32), np.full(t.size, bone.bbone_segments),
        )  # fmt: skip
        assert np.abs(straight + straight_blend - their_position).max() > 0.1


@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
@pytest.mark.parametrize("segments", [2, 4, 7, 16])
def test_curved_bbones_match_blender_on_every_frame(vb, empty_scene, tmp_path, segments, preserve_volume):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=2)
    make_bbones(arm, {name: dict(s, segments=segments) for name, s in SETTINGS.items()})
    curve_mapping(arm, ["Bone.000", "Bone.001"])  # Bone.002 stays Straight: both in one rig
    arm.data.bones["Bone.001"].bbone_curveinx = 0.4
    arm.data.update_tag()
    obj.modifiers[0].use_deform_preserve_volume = preserve_volume
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=3))


def test_bake_with_curved_bbones_matches_blender(vb, bbone_tube):
    obj, arm = bbone_tube
    curve_mapping(arm)
    make_active(obj)
    bpy.context.scene.frame_set(12)
    theirs = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=10, frame_end=12) == {"FINISHED"}
    baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks["vblend_0012"])
    assert np.abs(baked - theirs).max() < 1e-5 * 4.2
