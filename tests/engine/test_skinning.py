"""LinearBlendPlan against a direct statement of Blender's per-vertex rule, on both of its paths."""

import numpy as np
import pytest

from vblend_addon.influences import Influences, influences_from_dense
from vblend_addon.skinning import LinearBlendPlan, skin_linear


def blender_rule(positions, influences, matrices, mask=None):
    """p + sum_i w_i (D_i p - p) * mask / sum_i w_i, only where sum > 1e-4 (float64, per vertex, vectorized)."""
    idx, w = influences.bone_indices, influences.weights.astype(np.float64)
    m = np.concatenate([matrices, np.zeros((1, 3, 4))])  # row -1 -> zeros, weight is 0 there anyway
    gathered = m[np.where(idx >= 0, idx, len(matrices))]  # (V, K, 3, 4)
    p = positions.astype(np.float64)
    moved = np.einsum("vkij,vj->vki", gathered[..., :3], p) + gathered[..., 3]
    acc = np.einsum("vk,vki->vi", w, moved - p[:, None, :])
    contrib = influences.weights.sum(axis=1, dtype=np.float32)
    scale = np.where(contrib > 1e-4, 1.0 / np.where(contrib > 1e-4, contrib, 1), 0.0)
    if mask is not None:
        scale = scale * mask
    return p + acc * scale[:, None]


def random_rig(seed, vertices, bones, k, coherent):
    rng = np.random.default_rng(seed)
    positions = rng.normal(0, 2, (vertices, 3)).astype(np.float32)
    if coherent:
        base = (np.arange(vertices) * bones // vertices)[:, None] + np.arange(k)[None, :]
        idx = np.minimum(base, bones - 1)
    else:
        idx = np.argsort(rng.random((vertices, bones)), axis=1)[:, :k]
    dense = np.zeros((vertices, bones), np.float32)
    np.put_along_axis(dense, idx, rng.random((vertices, k)).astype(np.float32) * 1.5, axis=1)
    dense[:: 11] *= 1e-5  # totals below Blender's 1e-4: not moved
    matrices = np.tile(np.eye(4)[:3], (bones, 1, 1)) + rng.normal(0, 0.3, (bones, 3, 4))
    return positions, influences_from_dense(dense), matrices


def shuffled_rig(positions, influences, seed):
    """The same rig with its vertices in a random order (vertex i moved to a seeded permutation's place)."""
    perm = np.random.default_rng(seed).permutation(len(positions))
    return positions[perm], Influences(influences.bone_indices[perm], influences.weights[perm])


@pytest.mark.parametrize("coherent", [True, False], ids=["grouped", "per_slot"])
@pytest.mark.parametrize("with_mask", [False, True])
@pytest.mark.parametrize("shuffled", [False, True], ids=["mesh_order", "shuffled"])
def test_plan_equals_blenders_rule(coherent, with_mask, shuffled):
    positions, influences, matrices = random_rig(3, 6000, 64, 4, coherent)
    if shuffled:
        # Grouped vertices then need the permutation in and out.
        positions, influences = shuffled_rig(positions, influences, seed=9)
    mask = np.random.default_rng(4).random(6000).astype(np.float32) if with_mask else None
    plan = LinearBlendPlan(influences, 64, mask)
    assert plan._grouped is coherent  # both code paths are exercised
    got = plan.deform(positions, matrices)
    want = blender_rule(positions, influences, matrices, mask)
    scale = np.abs(want).max()
    assert np.abs(got - want).max() <= 8 * np.finfo(np.float32).eps * scale


def test_undeformed_vertices_are_exactly_unchanged():
    positions, influences, matrices = random_rig(5, 2000, 16, 3, True)
    out = skin_linear(positions, influences, matrices)
    still = influences.totals() <= 1e-4
    assert still.any()
    assert np.array_equal(out[still], positions[still])


def test_identity_matrices_change_nothing():
    positions, influences, _ = random_rig(6, 1000, 8, 2, False)
    identity = np.tile(np.eye(4), (8, 1, 1))
    assert np.array_equal(skin_linear(positions, influences, identity), positions)


def test_shape_errors_name_the_shapes():
    positions, influences, matrices = random_rig(7, 100, 4, 2, True)
    plan = LinearBlendPlan(influences, 4)
    with pytest.raises(ValueError, match=r"positions must be \(100, 3\)"):
        plan.deform(positions[:50], matrices)
    with pytest.raises(ValueError, match="expected 4 deform matrices"):
        plan.deform(positions, matrices[:3])
    with pytest.raises(ValueError, match="out of range"):
        LinearBlendPlan(Influences(np.full((3, 1), 9, np.int32), np.ones((3, 1), np.float32)), 4)


def test_deform_into_a_buffer_gives_the_same_bits_and_refuses_the_input():
    """A frame loop's buffer (bake): out= writes the same result, and never over the positions."""
    rng = np.random.default_rng(4)
    v, b = 20_000, 9
    idx = np.sort(rng.integers(0, b, (v, 3)), axis=1).astype(np.int32)
    w = rng.random((v, 3)).astype(np.float32)
    plan = LinearBlendPlan(Influences(idx, w), b)
    p = rng.normal(size=(v, 3)).astype(np.float32)
    m = np.tile(np.eye(4), (b, 1, 1))
    m[:, :3, :] += rng.normal(scale=0.1, size=(b, 3, 4))
    buffer = np.full((2, v, 3), np.nan, np.float32)
    row = buffer[1]
    assert plan.deform(p, m, out=row) is row
    np.testing.assert_array_equal(buffer[1], plan.deform(p, m))
    assert np.isnan(buffer[0]).all()
    with pytest.raises(ValueError, match="separate"):
        plan.deform(p, m, out=p)
    with pytest.raises(ValueError, match="separate"):
        plan.deform(p, m, out=np.empty((v, 3), np.float64))


@pytest.mark.parametrize("coherent", [True, False], ids=["grouped", "per_slot"])
@pytest.mark.parametrize("shuffled", [False, True], ids=["mesh_order", "shuffled"])
@pytest.mark.parametrize("frames", [2, 8, 11])
def test_frames_equal_blenders_rule_frame_by_frame(coherent, shuffled, frames):
    """deform_frames (FRAME_BLOCK frames per product; 11 leaves a block of 3) against the rule, each frame."""
    positions, influences, _ = random_rig(8, 6000, 64, 4, coherent)
    if shuffled:
        positions, influences = shuffled_rig(positions, influences, seed=2)
    rng = np.random.default_rng(frames)
    poses = np.tile(np.eye(4)[:3], (frames, 64, 1, 1)) + rng.normal(0, 0.3, (frames, 64, 3, 4))
    mask = np.random.default_rng(5).random(6000).astype(np.float32)
    plan = LinearBlendPlan(influences, 64, mask)
    got = plan.deform_frames(positions, poses)
    assert got.shape == (frames, 6000, 3) and got.dtype == np.float32
    for f in range(frames):
        want = blender_rule(positions, influences, poses[f], mask)
        assert np.abs(got[f] - want).max() <= 8 * np.finfo(np.float32).eps * np.abs(want).max()
        # Frame by frame, the same result within float32 rounding (identical on the per-slot path).
        single = plan.deform(positions, poses[f])
        if coherent:
            assert np.abs(got[f] - single).max() <= 8 * np.finfo(np.float32).eps * np.abs(want).max()
        else:
            np.testing.assert_array_equal(got[f], single)


def test_frames_leave_unmoved_vertices_exactly_and_refuse_bad_shapes():
    positions, influences, matrices = random_rig(5, 2000, 16, 3, True)
    plan = LinearBlendPlan(influences, 16)
    still = influences.weights.sum(axis=1, dtype=np.float32) <= 1e-4
    assert still.any()
    got = plan.deform_frames(positions, np.stack([matrices, matrices * 1.1]))
    for frame in got:
        np.testing.assert_array_equal(frame[still], positions[still])
    with pytest.raises(ValueError, match=r"expected \(F, 16\) deform matrices"):
        plan.deform_frames(positions, matrices)
    with pytest.raises(ValueError, match="separate"):
        plan.deform_frames(positions, matrices[None], out=np.empty((2, 2000, 3), np.float32))


def test_a_stack_blends_frames_of_one_input_together_and_others_frame_by_frame():
    """DeformStack.evaluate_frames: one shared input array takes the frame block; per-frame arrays go one by one."""
    from vblend_addon.deform_stack import ArmatureDeform, DeformStack, ModifierPose

    positions, influences, _ = random_rig(6, 3000, 16, 3, True)
    rng = np.random.default_rng(1)
    poses = [
        [ModifierPose(np.concatenate([np.eye(4)[:3] + rng.normal(0, 0.2, (3, 4)), [[0, 0, 0, 1]]])[None].repeat(16, 0), np.eye(4))]
        for _ in range(3)
    ]
    stack = DeformStack((ArmatureDeform("Armature", "Rig", influences, tuple(f"b{i}" for i in range(16))),))
    one_by_one = np.stack([stack.evaluate(positions, frame) for frame in poses])
    moved = [positions + np.float32(f) for f in range(3)]  # three different inputs
    np.testing.assert_array_equal(
        stack.evaluate_frames(moved, poses), np.stack([stack.evaluate(p, frame) for p, frame in zip(moved, poses, strict=True)])
    )
    shared = stack.evaluate_frames([positions] * 3, poses)
    np.testing.assert_array_equal(shared, stack.evaluate_frames(positions, poses))
    np.testing.assert_allclose(shared, one_by_one, rtol=0, atol=8 * np.finfo(np.float32).eps * np.abs(one_by_one).max())
    assert stack.evaluate_frames([], []).shape == (0, 0, 3)


def test_weight_totals_do_not_depend_on_the_arrays_memory_layout():
    # numpy sums a contiguous row of 8 or more pairwise and a strided one in order: the shares (and so
    # the deformed bits) of 10-influence vertices depended on C or Fortran order (found by a review helper).
    rng = np.random.default_rng(3)
    vertices, slots, bones = 3000, 10, 12
    idx = np.stack([rng.permutation(bones)[:slots] for _ in range(vertices)]).astype(np.int32)
    w = rng.random((vertices, slots), dtype=np.float32)
    positions = rng.normal(size=(vertices, 3)).astype(np.float32)
    matrices = np.tile(np.eye(4), (bones, 1, 1))
    matrices[:, :3, :] += rng.normal(0, 0.1, (bones, 3, 4))
    in_c = Influences(idx, w)
    in_fortran = Influences(np.asfortranarray(idx), np.asfortranarray(w))
    sequential = np.zeros(vertices, np.float32)
    for k in range(slots):
        sequential += w[:, k]  # Blender: contrib += weight, one influence after the other
    assert np.array_equal(in_c.totals().view(np.uint32), sequential.view(np.uint32))
    assert np.array_equal(in_fortran.totals().view(np.uint32), sequential.view(np.uint32))
    a = LinearBlendPlan(in_c, bones).deform(positions, matrices)
    b = LinearBlendPlan(in_fortran, bones).deform(positions, matrices)
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
