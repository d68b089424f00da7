"""B-Bone segment choice and expansion into virtual bones: Blender's rule stated directly.

numpy only. The comparison with real Blender lives in tests/blender/scene/test_bbones.py.
"""

import numpy as np
import pytest

from vblend_addon.bbone import BBoneDeformer, BBoneRig, bbone_pose, expand_influences, segment_index
from vblend_addon.dual_quaternion import skin_dual_quaternion
from vblend_addon.influences import Influences, influences_from_dense
from vblend_addon.skinning import skin_linear


def rotation_x(degrees):
    t = np.radians(degrees)
    m = np.eye(4)
    m[1:3, 1:3] = [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]
    return m


def chain(bone_count, length=1.0):
    """(B, 4, 4) rest matrices of a chain along +Z (bone Y axis = world Z), like the demo rig."""
    rest = np.tile(rotation_x(90), (bone_count, 1, 1))
    rest[:, 2, 3] = np.arange(bone_count) * length
    return rest


def rig_for(rest, bones, segments, length=1.0):
    bones = np.asarray(bones, np.int32)
    return BBoneRig(
        bones=bones,
        segments=np.asarray(segments, np.int32),
        lengths=np.full(bones.size, length, np.float32),
        rest_inverse=np.linalg.inv(rest[bones]).astype(np.float32),
    )


def reference_segment(y, length, n):
    """Blender's BKE_pchan_bbone_deform_clamp_segment_index, one scalar at a time."""
    t = min(max(np.float32(y) / np.float32(length), np.float32(0)), np.float32(1))
    pre = np.float32(t * np.float32(n))
    index = min(max(int(np.floor(pre)), 0), n - 1)
    return index, float(min(max(np.float32(pre - np.float32(index)), 0.0), 1.0))


def test_segment_index_known_values():
    rest = chain(1, 2.0)
    n = 4
    rig = rig_for(rest, [0], [n], 2.0)
    # Along the bone (world Z), with sideways offsets that must not matter.
    z = np.array([-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 1.3, 1.99, 2.0, 3.0], np.float32)
    points = np.stack([np.full_like(z, 0.3), np.full_like(z, -0.2), z], axis=1)
    index, blend = segment_index(points, np.broadcast_to(rig.rest_inverse[0], (z.size, 4, 4)), np.float32(2.0), n)
    expected = [reference_segment(v, 2.0, n) for v in z]
    assert index.dtype == np.int32 and blend.dtype == np.float32
    assert index.tolist() == [e[0] for e in expected]
    np.testing.assert_allclose(blend, [e[1] for e in expected], atol=1e-6)
    # Before the head: joint 0 fully; past the tail: the last joint fully.
    assert (index[0], blend[0]) == (0, 0.0)
    assert (index[-1], blend[-1]) == (n - 1, 1.0)
    assert (index[3], float(blend[3])) == (1, 0.0)


def test_segment_index_random_against_scalar_rule():
    rng = np.random.default_rng(3)
    rest = chain(3, 1.5)
    for b, n in ((0, 2), (1, 5), (2, 32)):
        points = rng.uniform(-1, 6, (500, 3)).astype(np.float32)
        inv = np.linalg.inv(rest[b]).astype(np.float32)
        index, blend = segment_index(points, np.broadcast_to(inv, (500, 4, 4)), np.float32(1.5), n)
        y = (points.astype(np.float32) @ inv[1, :3]) + inv[1, 3]
        expected = [reference_segment(v, 1.5, n) for v in y]
        agree = index == np.array([e[0] for e in expected])
        assert agree.mean() > 0.99  # the dot product's rounding may differ right on a joint
        np.testing.assert_allclose(blend[agree], np.array([e[1] for e in expected])[agree], atol=2e-6)


def test_expand_splits_weights_and_keeps_order():
    rest = chain(3)
    rig = rig_for(rest, [1], [4])
    # Vertex 0: bone 0 plain then bone 1 at 3/8 of its length; vertex 1: bone 1 exactly on joint 2;
    # vertex 2: total below Blender's threshold; vertex 3: bone 2 only (plain).
    idx = np.array([[0, 1], [1, -1], [1, 0], [2, -1]], np.int32)
    w = np.array([[0.6, 0.4], [1.0, 0.0], [4e-5, 4e-5], [0.7, 0.0]], np.float32)
    z = np.array([1.375, 1.5, 1.2, 2.5], np.float32)
    points = np.stack([np.zeros(4), np.zeros(4), z], axis=1).astype(np.float32)
    out = expand_influences(Influences(idx, w), rig, 3, points)
    # Virtual bones: 0..2 the bones, 3..7 bone 1's joints 0..4.
    assert out.bone_indices.tolist() == [[0, 4, 5], [5, -1, -1], [-1, -1, -1], [2, -1, -1]]
    np.testing.assert_allclose(out.weights[0], [0.6, 0.4 * 0.5, 0.4 * 0.5], rtol=1e-6)
    assert out.weights[1].tolist() == [1.0, 0.0, 0.0]  # blend 0 on the joint: the second is dropped
    assert out.weights[2].tolist() == [0.0, 0.0, 0.0]
    assert out.weights[3, 0] == np.float32(0.7)
    np.testing.assert_allclose(out.totals()[[0, 1, 3]], Influences(idx, w).totals()[[0, 1, 3]], rtol=1e-6)


def random_case(seed, bone_count=4, k=3, vertices=400):
    rng = np.random.default_rng(seed)
    rest = chain(bone_count)
    z = rng.uniform(-0.5, bone_count + 0.5, vertices)
    points = np.stack([rng.normal(0, 0.3, vertices), rng.normal(0, 0.3, vertices), z], axis=1).astype(np.float32)
    dense = rng.uniform(0, 1, (vertices, bone_count)) * (rng.uniform(0, 1, (vertices, bone_count)) < 0.6)
    influences = influences_from_dense(dense.astype(np.float32), order="COLUMN")
    chan = np.stack([rotation_x(a) for a in rng.uniform(-40, 40, bone_count)])
    chan[:, :3, 3] = rng.normal(0, 0.2, (bone_count, 3))
    return rng, rest, points, influences, chan


def joints(rng, rig, rest, chan, scaled):
    """Random joint matrices P_a, R_a (rest in the bone's own space) and the resulting BBonePose."""
    j = rig.joint_count
    joint_rest = np.tile(np.eye(4), (j, 1, 1))
    joint_rest[:, 1, 3] = rng.uniform(0, 1, j)
    joint_pose = np.stack([rotation_x(a) for a in rng.uniform(-30, 30, j)])
    joint_pose[:, :3, 3] = joint_rest[:, :3, 3] + rng.normal(0, 0.1, (j, 3))
    if scaled:
        joint_pose[:, 0, 0] *= rng.uniform(0.7, 1.3, j)
        joint_pose[:, 2, 2] *= rng.uniform(0.7, 1.3, j)
    return bbone_pose(rig, chan[rig.bones], rest[rig.bones], joint_pose, joint_rest)


def direct_rule(points, influences, rig, chan, pose, bone_count):
    """Blender's b_bone_deform, linear: per slot, the two joints' displacements, over the original total."""
    p = points.astype(np.float64)
    acc = np.zeros_like(p)
    which = {int(b): i for i, b in enumerate(rig.bones)}
    offsets = rig.joint_offsets
    for v in range(p.shape[0]):
        for bone, weight in zip(influences.bone_indices[v], influences.weights[v], strict=True):
            if bone < 0 or weight == 0:
                continue
            h = np.append(p[v], 1.0)
            if int(bone) in which:
                i = which[int(bone)]
                y = (points[v].astype(np.float32) @ rig.rest_inverse[i, 1, :3]) + rig.rest_inverse[i, 1, 3]
                index, blend = reference_segment(y, rig.lengths[i], int(rig.segments[i]))
                d0, d1 = pose.joint_deform[offsets[i] + index], pose.joint_deform[offsets[i] + index + 1]
                acc[v] += weight * (1 - blend) * ((d0 @ h)[:3] - p[v]) + weight * blend * ((d1 @ h)[:3] - p[v])
            else:
                acc[v] += weight * ((chan[bone] @ h)[:3] - p[v])
    total = influences.totals()
    moved = total > 1e-4
    return np.where(moved[:, None], p + acc / np.where(moved, total, 1)[:, None], p)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_matches_the_direct_rule(seed):
    rng, rest, points, influences, chan = random_case(seed)
    rig = rig_for(rest, [1, 3], [4, 7])
    pose = joints(rng, rig, rest, chan, scaled=True)
    deformer = BBoneDeformer(influences, 4, rig)
    ours = deformer.deform(points, chan, pose, rest)
    assert ours.dtype == np.float32 and ours.shape == points.shape
    np.testing.assert_allclose(ours, direct_rule(points, influences, rig, chan, pose, 4), atol=2e-6)


@pytest.mark.parametrize("preserve_volume", [False, True])
def test_unbent_bbones_are_plain_bones(preserve_volume):
    """Joints that only follow the bone (P_a = R_a) give exactly the plain-bone deformation."""
    rng, rest, points, influences, chan = random_case(5)
    rig = rig_for(rest, [0, 2], [3, 6])
    j = rig.joint_count
    joint_rest = np.tile(np.eye(4), (j, 1, 1))
    joint_rest[:, 1, 3] = rng.uniform(0, 1, j)
    joint_rest[:, 0, 0] = 1.2  # a rest joint need not be rigid: normalize() takes care of the basemat
    pose = bbone_pose(rig, chan[rig.bones], rest[rig.bones], joint_rest, joint_rest)
    np.testing.assert_allclose(pose.joint_deform, chan[np.repeat(rig.bones, rig.segments + 1)], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(pose.joint_rest[:, :3, :3], axis=1), 1.0, atol=1e-12)
    ours = BBoneDeformer(influences, 4, rig, preserve_volume=preserve_volume).deform(points, chan, pose, rest)
    if preserve_volume:
        plain = skin_dual_quaternion(points, influences, chan, rest_matrices=rest)
    else:
        plain = skin_linear(points, influences, chan)
    np.testing.assert_allclose(ours, plain, atol=2e-6)


def test_preserve_volume_single_segment_vertex_is_exact():
    """A vertex fully on one joint (blend 0) moves exactly by that joint's matrix, with scale split off."""
    rng, rest, _, _, chan = random_case(8, bone_count=2)
    rig = rig_for(rest, [1], [4])
    pose = joints(rng, rig, rest, chan, scaled=True)
    # On joint 2 of bone 1: z = 1 + 2/4.
    points = np.array([[0.1, -0.05, 1.5], [0.0, 0.2, 1.5]], np.float32)
    influences = Influences(np.array([[1], [1]], np.int32), np.array([[1.0], [0.5]], np.float32))
    ours = BBoneDeformer(influences, 2, rig, preserve_volume=True).deform(points, chan, pose, rest)
    d = pose.joint_deform[rig.joint_offsets[0] + 2]
    expected = points.astype(np.float64) @ d[:3, :3].T + d[:3, 3]
    np.testing.assert_allclose(ours, expected, atol=2e-6)


def test_mask_and_plan_reuse():
    rng, rest, points, influences, chan = random_case(4)
    rig = rig_for(rest, [2], [5])
    pose = joints(rng, rig, rest, chan, scaled=False)
    mask = rng.uniform(0, 1, points.shape[0]).astype(np.float32)
    deformer = BBoneDeformer(influences, 4, rig, mask)
    full = BBoneDeformer(influences, 4, rig).deform(points, chan, pose, rest)
    ours = deformer.deform(points, chan, pose, rest)
    np.testing.assert_allclose(ours, points + (full - points) * mask[:, None], atol=2e-6)
    deformer.deform(points, chan, pose, rest)
    assert deformer.rebuilds == 1  # same input, same joints: the plan is kept
    moved = points + np.float32(0.05) * np.array([0, 0, 1], np.float32)
    again = deformer.deform(moved, chan, pose, rest)
    assert deformer.rebuilds == 2
    np.testing.assert_allclose(
        again, moved + (BBoneDeformer(influences, 4, rig).deform(moved, chan, pose, rest) - moved) * mask[:, None], atol=2e-6
    )


def test_bad_shapes_are_refused():
    rest = chain(2)
    with pytest.raises(ValueError, match="more than one segment"):
        rig_for(rest, [0], [1])
    rig = rig_for(rest, [1], [3])
    with pytest.raises(ValueError, match="joint matrices"):
        bbone_pose(rig, np.eye(4)[None], rest[1:], np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (4, 1, 1)))
