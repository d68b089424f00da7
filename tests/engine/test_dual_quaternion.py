"""Preserve Volume (dual quaternion) skinning: seeded properties of Blender's rule.

numpy only. The comparison with real Blender lives in the Blender suite.
"""

import numpy as np
import pytest

from vblend_addon.dual_quaternion import (
    DualQuaternionPlan,
    bone_dual_quaternions,
    matrix_to_quaternion,
    skin_dual_quaternion,
)
from vblend_addon.influences import Influences, influences_from_dense


def rotation(axis, degrees):
    """(4, 4) float64 rotation about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)
    return m


def random_rigid(rng, count):
    """(count, 4, 4) float64 random rotations with translations."""
    out = np.empty((count, 4, 4))
    for i in range(count):
        out[i] = rotation(rng.normal(size=3), rng.uniform(-180, 180))
        out[i, :3, 3] = rng.uniform(-2, 2, 3)
    return out


def random_rig(rng, bone_count, scaled):
    """(rest, deform) (B, 4, 4) float64: rigid rest matrices, deform = pose @ inv(rest)."""
    rest = random_rigid(rng, bone_count)
    pose = random_rigid(rng, bone_count)
    if scaled:
        stretch = np.tile(np.eye(4), (bone_count, 1, 1))
        stretch[:, :3, :3] = np.eye(3) * rng.uniform(0.5, 2.0, (bone_count, 1, 3))
        stretch[:, 0, 1] = rng.uniform(-0.3, 0.3, bone_count)  # shear
        pose = pose @ stretch
    return rest, pose @ np.linalg.inv(rest)


def random_influences(rng, vertex_count, bone_count, max_k):
    """Influences with 1..max_k distinct bones per vertex and unnormalized weights."""
    dense = np.zeros((vertex_count, bone_count), np.float32)
    for k in range(max_k):
        bones = rng.integers(0, bone_count, vertex_count)
        keep = (rng.random(vertex_count) < 0.7) | (k == 0)
        dense[np.flatnonzero(keep), bones[keep]] = rng.uniform(0.05, 1.5, keep.sum())
    return influences_from_dense(dense)


def transform(m, points):
    """(4, 4) or (V, 4, 4) matrices applied to (V, 3) points, float64."""
    m = np.asarray(m)
    if m.ndim == 2:
        return points @ m[:3, :3].T + m[:3, 3]
    return np.einsum("nij,nj->ni", m[:, :3, :3], points) + m[:, :3, 3]


def single(bone_indices, weights):
    return Influences(np.asarray(bone_indices, np.int32), np.asarray(weights, np.float32))


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def reference_vertex(p, bones, weights, dq, mask=1.0):
    """Straightforward per-vertex statement of Blender's rule, for a few vertices."""
    sum_q, sum_t, contrib = np.zeros(4), np.zeros(4), np.float32(0)
    for b, w in zip(bones, weights, strict=True):
        if b < 0 or w == 0:
            continue
        q = dq.quat[b]
        d = dq.scale[b][:, :3] @ p + dq.scale[b][:, 3] - p
        t = dq.trans[b] + 0.5 * quat_mul(q, np.r_[0.0, d])
        sign = -1.0 if q @ sum_q < 0 else 1.0
        sum_q = sum_q + sign * float(w) * q
        sum_t = sum_t + sign * float(w) * t
        contrib = np.float32(contrib + np.float32(w))
    if not contrib > np.float32(1e-4) or mask == 0:
        return p
    conj = sum_q * np.array([1, -1, -1, -1])
    moved = quat_mul(quat_mul(sum_q, np.r_[0.0, p]), conj)[1:] + 2 * quat_mul(sum_t, conj)[1:]
    moved = moved / (sum_q @ sum_q)
    return p + (moved - p) * mask


# --- per-bone dual quaternions -------------------------------------------------


def test_matrix_to_quaternion_round_trips_with_non_negative_w():
    rng = np.random.default_rng(1)
    rigid = random_rigid(rng, 200)
    q = matrix_to_quaternion(rigid * rng.uniform(0.5, 3.0, (200, 1, 4)))  # column scale is ignored
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    w, v = q[:, :1], q[:, 1:]
    for i in range(0, 200, 17):
        expected = rotation(v[i], 2 * np.degrees(np.arctan2(np.linalg.norm(v[i]), w[i, 0])))[:3, :3]
        np.testing.assert_allclose(expected, rigid[i, :3, :3], atol=1e-10)


def test_matrix_to_quaternion_negative_determinant_uses_negated_matrix():
    m = -rotation((1, 2, 3), 70)[:3, :3]
    np.testing.assert_allclose(matrix_to_quaternion(m[None]), matrix_to_quaternion(-m[None]), atol=1e-14)


def test_scale_split_only_for_non_rigid_bones():
    rng = np.random.default_rng(2)
    rest, rigid = random_rig(rng, 5, scaled=False)
    _, scaled = random_rig(rng, 5, scaled=True)
    assert not bone_dual_quaternions(rigid, rest).has_scale.any()
    assert bone_dual_quaternions(scaled, rest).has_scale.all()
    uniform = rigid.copy()
    uniform[:, :3, :3] *= 1.5
    assert bone_dual_quaternions(uniform, rest).has_scale.all()


def test_rest_matrices_required_only_when_a_bone_is_scaled():
    rng = np.random.default_rng(3)
    rest, rigid = random_rig(rng, 3, scaled=False)
    np.testing.assert_allclose(bone_dual_quaternions(rigid).quat, bone_dual_quaternions(rigid, rest).quat)
    _, scaled = random_rig(rng, 3, scaled=True)
    with pytest.raises(ValueError, match="rest_matrices"):
        bone_dual_quaternions(scaled)


# --- skinning properties ----------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bones_sharing_one_rigid_transform_move_vertices_rigidly(seed):
    rng = np.random.default_rng(seed)
    m = random_rigid(rng, 1)[0]
    deform = np.repeat(m[None], 6, axis=0)
    inf = random_influences(rng, 500, 6, 4)
    p = rng.uniform(-3, 3, (500, 3)).astype(np.float32)
    out = skin_dual_quaternion(p, inf, deform)
    np.testing.assert_allclose(out, transform(m, p.astype(np.float64)), atol=4e-6)


@pytest.mark.parametrize("scaled", [False, True])
def test_single_influence_equals_the_matrix_transform(scaled):
    # For scaled and sheared bones too: Blender folds the scale in at the vertex.
    rng = np.random.default_rng(4)
    rest, deform = random_rig(rng, 7, scaled)
    bones = rng.integers(0, 7, 400)
    inf = single(np.c_[bones, np.full(400, -1)], np.c_[rng.uniform(0.01, 2, 400), np.zeros(400)])
    p = rng.uniform(-3, 3, (400, 3)).astype(np.float32)
    out = skin_dual_quaternion(p, inf, deform, rest_matrices=rest)
    np.testing.assert_allclose(out, transform(deform[bones], p.astype(np.float64)), atol=1e-5)


@pytest.mark.parametrize("factor", [0.01, 0.37, 8.0])
def test_uniformly_scaling_all_weights_changes_nothing(factor):
    rng = np.random.default_rng(5)
    rest, deform = random_rig(rng, 6, scaled=True)
    inf = random_influences(rng, 600, 6, 4)
    p = rng.uniform(-3, 3, (600, 3)).astype(np.float32)
    scaled = Influences(inf.bone_indices, (inf.weights * np.float32(factor)).astype(np.float32))
    a = skin_dual_quaternion(p, inf, deform, rest_matrices=rest)
    b = skin_dual_quaternion(p, scaled, deform, rest_matrices=rest)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_total_weight_at_most_1e_4_leaves_the_vertex_alone():
    deform = np.stack([rotation((0, 0, 1), 90), rotation((1, 0, 0), 45)])
    deform[:, :3, 3] = [1.0, 2.0, 3.0]
    weights = [[1e-4, 0], [5e-5, 5e-5], [0.5, -0.5], [-1.0, 0], [2e-4, 0]]
    inf = single([[0, 1]] * 5, weights)
    p = np.ones((5, 3), np.float32)
    out = skin_dual_quaternion(p, inf, deform)
    np.testing.assert_array_equal(out[:4], p[:4])
    np.testing.assert_allclose(out[4], transform(deform[0], p[4:].astype(np.float64))[0], atol=1e-6)


def test_zero_weight_slots_are_skipped():
    rng = np.random.default_rng(6)
    rest, deform = random_rig(rng, 3, scaled=True)
    p = rng.uniform(-2, 2, (50, 3)).astype(np.float32)
    with_zero = single(np.tile([2, 0, 1], (50, 1)), np.tile([0.0, 0.6, 0.3], (50, 1)))
    without = single(np.tile([0, 1, -1], (50, 1)), np.tile([0.6, 0.3, 0.0], (50, 1)))
    np.testing.assert_array_equal(
        skin_dual_quaternion(p, with_zero, deform, rest_matrices=rest),
        skin_dual_quaternion(p, without, deform, rest_matrices=rest),
    )


def test_mask_scales_the_displacement_and_zero_leaves_the_vertex_alone():
    rng = np.random.default_rng(7)
    rest, deform = random_rig(rng, 5, scaled=True)
    inf = random_influences(rng, 300, 5, 3)
    p = rng.uniform(-2, 2, (300, 3)).astype(np.float32)
    full = skin_dual_quaternion(p, inf, deform, rest_matrices=rest)
    np.testing.assert_array_equal(skin_dual_quaternion(p, inf, deform, np.ones(300, np.float32), rest), full)
    np.testing.assert_array_equal(skin_dual_quaternion(p, inf, deform, np.zeros(300, np.float32), rest), p)
    mask = rng.random(300).astype(np.float32)
    partial = skin_dual_quaternion(p, inf, deform, mask, rest)
    expected = p + (full.astype(np.float64) - p) * mask[:, None]
    np.testing.assert_allclose(partial, expected, atol=2e-6)


def test_rotations_past_180_degrees_blend_the_short_way():
    # Bone 1 turns 200 degrees about Z, i.e. -160: half and half is -80, not +100.
    deform = np.stack([np.eye(4), rotation((0, 0, 1), 200)])
    p = np.array([[1.0, 0.0, 0.0]], np.float32)
    for order in ([0, 1], [1, 0]):
        inf = single([order], [[0.5, 0.5]])
        out = skin_dual_quaternion(p, inf, deform)
        np.testing.assert_allclose(out, transform(rotation((0, 0, 1), -80), p.astype(np.float64)), atol=1e-6)


def test_exactly_180_degrees_is_not_flipped():
    # The quaternions are orthogonal (dot 0): Blender flips only on dot < 0.
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])
    deform = np.stack([np.eye(4), half_turn])
    p = np.array([[1.0, 0.0, 0.0]], np.float32)
    for order in ([0, 1], [1, 0]):
        out = skin_dual_quaternion(p, single([order], [[0.5, 0.5]]), deform)
        np.testing.assert_allclose(out, [[0.0, 1.0, 0.0]], atol=1e-7)


def test_slot_order_decides_the_sign_flips_for_three_bones_120_degrees_apart():
    deform = np.stack([rotation((0, 1, 0), a) for a in (0, 120, 240)])
    dq = bone_dual_quaternions(deform)
    p = np.array([[1.0, 0.3, 0.0]], np.float32)
    # q0 . q1 = q0 . q2 = 0.5 but q1 . q2 = -0.5 (w >= 0 signs): which of
    # bones 1 and 2 joins the sum first decides which one is negated.
    weights = [0.2, 0.5, 0.3]
    results = []
    for order in ([0, 1, 2], [0, 2, 1], [1, 2, 0]):
        w = [weights[b] for b in order]
        out = skin_dual_quaternion(p, single([order], [w]), deform)
        np.testing.assert_allclose(out[0], reference_vertex(p[0].astype(np.float64), order, w, dq), atol=1e-6)
        results.append(out[0])
    assert np.abs(results[0] - results[1]).max() > 0.1


@pytest.mark.parametrize("seed", [10, 11])
def test_matches_a_per_vertex_statement_of_the_rule(seed):
    rng = np.random.default_rng(seed)
    rest, deform = random_rig(rng, 6, scaled=True)
    deform[:2] = random_rig(rng, 2, scaled=False)[1]  # mix rigid and scaled bones
    inf = random_influences(rng, 120, 6, 4)
    weights = inf.weights.copy()
    weights[::7, 0] = -0.2  # negative weights are not skipped
    inf = Influences(inf.bone_indices, weights)
    mask = rng.random(120).astype(np.float32)
    p = rng.uniform(-2, 2, (120, 3)).astype(np.float32)
    out = skin_dual_quaternion(p, inf, deform, mask, rest)
    dq = bone_dual_quaternions(deform, rest)
    expected = np.array(
        [
            reference_vertex(p[i].astype(np.float64), inf.bone_indices[i], inf.weights[i], dq, float(mask[i]))
            for i in range(120)
        ]
    )
    np.testing.assert_allclose(out, expected, atol=2e-6)


@pytest.mark.parametrize("scaled", [False, True])
def test_bone_and_plan_leave_the_callers_matrices_untouched(scaled):
    # (B, 4, 4) float64 matrices are used in place, not copied: nothing may write into them.
    rng = np.random.default_rng(23)
    rest, deform = random_rig(rng, 6, scaled)
    deform[2, :3, :3] *= -1.0  # a mirrored bone takes the split too
    kept_rest, kept_deform = rest.copy(), deform.copy()
    dq = bone_dual_quaternions(deform, rest)
    assert dq.has_scale.any()
    positions = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    influences = random_influences(rng, 50, 6, 4)
    DualQuaternionPlan(influences, 6).deform(positions, deform, rest)
    skin_dual_quaternion(positions, influences, deform, rest_matrices=rest)
    np.testing.assert_array_equal(deform, kept_deform)
    np.testing.assert_array_equal(rest, kept_rest)
    # Writing into the results does not reach the inputs either.
    dq.quat[:] = 0
    dq.trans[:] = 0
    dq.scale[:] = 0
    np.testing.assert_array_equal(deform, kept_deform)


@pytest.mark.parametrize("layout", ["fortran", "strided"])
def test_bone_dual_quaternions_same_bits_in_any_memory_layout(layout):
    # Matrix products' bits follow their operands' layout: other layouts are copied to C order first.
    rng = np.random.default_rng(31)
    rest, deform = random_rig(rng, 8, scaled=True)

    def relaid(m):
        if layout == "fortran":
            return np.asfortranarray(m)
        wide = np.zeros((m.shape[0], 4, 8))
        wide[:, :, ::2] = m
        return wide[:, :, ::2]

    expected = bone_dual_quaternions(deform, rest)
    got = bone_dual_quaternions(relaid(deform), relaid(rest))
    for name in ("quat", "trans", "scale", "has_scale"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))


def test_rejects_mismatched_shapes():
    inf = single([[0]], [[1.0]])
    with pytest.raises(ValueError):
        skin_dual_quaternion(np.zeros((2, 3), np.float32), inf, np.eye(4)[None])
    with pytest.raises(ValueError):
        skin_dual_quaternion(np.zeros((1, 3), np.float32), single([[1]], [[1.0]]), np.eye(4)[None])
    with pytest.raises(ValueError):
        skin_dual_quaternion(np.zeros((1, 3), np.float32), inf, np.eye(4)[None], np.ones(2, np.float32))


# --- DualQuaternionPlan -----------------------------------------------------------


def per_slot_reference(p, inf, deform, mask=None, rest=None):
    """The rule vectorized slot by slot (running 4-d sums, no Gram matrix), float64."""
    dq = bone_dual_quaternions(deform, rest)
    p64 = p.astype(np.float64)
    sum_q = np.zeros((len(p), 4))
    sum_t = np.zeros((len(p), 4))
    contrib = np.zeros(len(p), np.float32)
    for k in range(inf.slot_count):
        b, w32 = inf.bone_indices[:, k], inf.weights[:, k]
        used = (b >= 0) & (w32 != 0)
        bb = np.where(used, b, 0)
        q = dq.quat[bb]
        d = np.einsum("nij,nj->ni", dq.scale[bb][:, :, :3], p64) + dq.scale[bb][:, :, 3] - p64
        t = dq.trans[bb] + 0.5 * np.stack([quat_mul(q[i], np.r_[0.0, d[i]]) for i in range(len(p))])
        w = np.where(used, w32.astype(np.float64), 0.0)
        w[(q * sum_q).sum(axis=1) < 0] *= -1
        sum_q += w[:, None] * q
        sum_t += w[:, None] * t
        contrib[used] += w32[used]
    out = p64.copy()
    moved = contrib > np.float32(1e-4)
    if mask is not None:
        moved &= mask != 0
    conj = sum_q * [1, -1, -1, -1]
    for i in np.flatnonzero(moved):
        r = quat_mul(quat_mul(sum_q[i], np.r_[0.0, p64[i]]), conj[i])[1:] + 2 * quat_mul(sum_t[i], conj[i])[1:]
        r = r / (sum_q[i] @ sum_q[i])
        out[i] = r if mask is None or mask[i] == 1 else p64[i] + (r - p64[i]) * mask[i]
    return out


def rig_case(seed, vertex_count=400, bone_count=7, flips=False, ordered=False):
    """Rigid and scaled bones, negative and zero weights, unused slots in the middle, a mask."""
    rng = np.random.default_rng(seed)
    rest, deform = random_rig(rng, bone_count, scaled=True)
    deform[::2] = random_rig(rng, bone_count, scaled=False)[1][::2]
    if flips:  # bones about one axis 120 degrees apart: order-dependent flips
        for b in range(3):
            deform[b] = rotation((0, 1, 0), 120 * b)
    inf = random_influences(rng, vertex_count, bone_count, 4)
    idx, w = inf.bone_indices.copy(), inf.weights.copy()
    if ordered:  # long runs of one combination, as stored meshes have
        order = np.lexsort(idx.T[::-1])
        idx, w = idx[order], w[order]
    w[::9, 0] = -0.3
    w[::13, 1] = 0.0
    idx[::17, 1] = -1
    w[::17, 1] = 0.0
    shuffle = rng.permuted(np.tile(np.arange(idx.shape[1]), (vertex_count, 1)), axis=1)
    idx, w = np.take_along_axis(idx, shuffle, 1), np.take_along_axis(w, shuffle, 1)
    mask = rng.random(vertex_count).astype(np.float32)
    mask[::5] = 1.0
    mask[::11] = 0.0
    p = rng.uniform(-2, 2, (vertex_count, 3)).astype(np.float32)
    return p, Influences(idx, w), deform, rest, mask


@pytest.mark.parametrize("grouped", [None, False, True])
@pytest.mark.parametrize("flips", [False, True])
@pytest.mark.parametrize("with_mask", [False, True])
def test_plan_equals_the_one_shot_function_and_the_per_slot_rule(grouped, flips, with_mask):
    p, inf, deform, rest, mask = rig_case(20 + flips, flips=flips, ordered=grouped is not False)
    mask = mask if with_mask else None
    plan = DualQuaternionPlan(inf, deform.shape[0], mask, grouped=grouped)
    if grouped is not None:
        assert plan._grouped == grouped
    for frame in range(3):  # one plan, several poses
        if frame:
            deform = deform @ rotation((1, frame, 0), 40 * frame)
        out = plan.deform(p, deform, rest)
        assert out.dtype == np.float32 and out.shape == p.shape
        np.testing.assert_array_equal(out, skin_dual_quaternion(p, inf, deform, mask, rest))
        np.testing.assert_allclose(out, per_slot_reference(p, inf, deform, mask, rest), atol=2e-6)


def test_plan_sign_flips_follow_the_slot_order():
    deform = np.stack([rotation((0, 1, 0), a) for a in (0, 120, 240)] + [np.eye(4)])
    p = np.tile(np.array([[1.0, 0.3, 0.0]], np.float32), (6, 1))
    orders = [[0, 1, 2], [0, 2, 1], [1, 2, 0], [2, 0, 1], [1, 0, 2], [2, 1, 0]]
    weights = np.array([0.2, 0.5, 0.3])
    inf = single(orders, [weights[o] for o in orders])
    dq = bone_dual_quaternions(deform)
    for grouped in (False, True):
        out = DualQuaternionPlan(inf, 4, grouped=grouped).deform(p, deform)
        for i, order in enumerate(orders):
            expected = reference_vertex(p[i].astype(np.float64), order, weights[order], dq)
            np.testing.assert_allclose(out[i], expected, atol=1e-6)
        assert np.abs(out[0] - out[1]).max() > 0.1


def test_plan_chunks_and_runs_across_chunk_boundaries():
    # More vertices than one chunk, runs of one combination crossing chunk edges.
    from vblend_addon import dual_quaternion

    count = dual_quaternion._CHUNK * 2 + 77
    rng = np.random.default_rng(30)
    rest, deform = random_rig(rng, 5, scaled=False)
    deform[3] = rotation((0, 0, 1), 170) @ deform[3]  # some pairs need flips
    run = np.repeat(np.arange(count // 500 + 1), 500)[:count]
    idx = np.stack([run % 5, (run + 1) % 5, (run + 3) % 5], axis=1).astype(np.int32)
    w = rng.uniform(0.1, 1.0, idx.shape).astype(np.float32)
    inf = Influences(idx, w)
    p = rng.uniform(-2, 2, (count, 3)).astype(np.float32)
    grouped = DualQuaternionPlan(inf, 5)
    assert grouped._grouped
    gathered = DualQuaternionPlan(inf, 5, grouped=False).deform(p, deform, rest)
    np.testing.assert_allclose(grouped.deform(p, deform, rest), gathered, atol=1e-6)
    sample = slice(0, count, 97)
    expected = per_slot_reference(p[sample], Influences(idx[sample], w[sample]), deform, rest=rest)
    np.testing.assert_allclose(gathered[sample], expected, atol=2e-6)


def test_plan_with_nothing_to_move_and_input_left_untouched():
    deform = np.stack([rotation((0, 0, 1), 30), np.eye(4)])
    p = np.arange(6, dtype=np.float32).reshape(2, 3)
    before = p.copy()
    still = single([[0, -1], [1, 0]], [[0.0, 0.0], [5e-5, 0.0]])
    np.testing.assert_array_equal(DualQuaternionPlan(still, 2).deform(p, deform), p)
    moving = single([[0, -1]], [[1.0, 0.0]])
    one = p[:1]
    DualQuaternionPlan(moving, 2).deform(one, deform)
    DualQuaternionPlan(moving, 2).deform(one, deform)
    np.testing.assert_array_equal(p, before)


def test_plan_rejects_mismatched_shapes():
    inf = single([[0]], [[1.0]])
    with pytest.raises(ValueError):
        DualQuaternionPlan(single([[1]], [[1.0]]), 1)
    with pytest.raises(ValueError):
        DualQuaternionPlan(inf, 1, np.ones(2, np.float32))
    plan = DualQuaternionPlan(inf, 1)
    with pytest.raises(ValueError):
        plan.deform(np.zeros((2, 3), np.float32), np.eye(4)[None])
    with pytest.raises(ValueError):
        plan.deform(np.zeros((1, 3), np.float32), np.tile(np.eye(4), (2, 1, 1)))


def test_plan_writes_into_a_given_out_and_refuses_a_bad_one():
    p, inf, deform, rest, mask = rig_case(30, flips=True, ordered=False)
    plan = DualQuaternionPlan(inf, deform.shape[0], mask)
    expected = plan.deform(p, deform, rest)
    out = np.full(p.shape, np.nan, np.float32)  # vertices left alone must get their input too
    assert plan.deform(p, deform, rest, out=out) is out
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(plan.deform(p, deform, rest, out=out), expected)  # kept buffers: same bits
    for bad in (p, p[1:], np.empty((p.shape[0], 3), np.float64), np.empty((p.shape[0] + 1, 3), np.float32), [[0.0] * 3]):
        with pytest.raises(ValueError, match="out must be"):
            plan.deform(p, deform, rest, out=bad)
