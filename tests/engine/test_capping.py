"""Capping influences to K <= 4 (numpy only)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vblend_addon.capping import (
    CappedInfluences,
    cap_influences,
    capping_error,
    pack_d3dcolor_indices,
    quantize_weights,
    sample_bone_rotations,
    unpack_d3dcolor_indices,
)
from vblend_addon.errors import InvalidRigError
from vblend_addon.influences import Influences, influences_from_dense
from vblend_addon.metrics import ErrorAccumulator, bounding_diagonal
from vblend_addon.skinning import LinearBlendPlan

BONES = 12


def random_rig(seed: int, vertex_count: int = 300, max_count: int = 7, pose_count: int = 16):
    """Positions, unnormalized influences (1..max_count per vertex) and a pose set."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (vertex_count, 3)).astype(np.float32)
    heads = rng.uniform(-1, 1, (BONES, 3))
    dense = np.zeros((vertex_count, BONES), np.float32)
    counts = rng.integers(1, max_count + 1, vertex_count)
    for k in range(max_count):
        rows = np.flatnonzero(counts > k)
        dense[rows, rng.integers(0, BONES, rows.size)] += rng.uniform(0.01, 1.0, rows.size).astype(np.float32)
    poses = sample_bone_rotations(heads, pose_count, 0.6, seed)
    return pos, influences_from_dense(dense), poses


def per_vertex_max_error(pos, full, capped, poses):
    acc = ErrorAccumulator(pos.shape[0])
    a, b = LinearBlendPlan(full, poses.shape[1]), LinearBlendPlan(capped, poses.shape[1])
    for pose in poses:
        acc.add(a.deform(pos, pose), b.deform(pos, pose))
    return acc.vertex_max


def assert_valid(capped: CappedInfluences, k: int):
    idx, w = capped.bone_indices, capped.weights
    assert idx.shape[1] == k and idx.dtype == np.int32 and w.dtype == np.float32
    used = idx >= 0
    assert (w[used] > 0).all() and (w[~used] == 0).all()
    # Used slots first, weight descending, ties by bone index.
    assert not (~used[:, :-1] & used[:, 1:]).any()
    both = used[:, :-1] & used[:, 1:]
    desc = (w[:, :-1] > w[:, 1:]) | ((w[:, :-1] == w[:, 1:]) & (idx[:, :-1] < idx[:, 1:]))
    assert desc[both].all()
    has = capped.has_influence
    sums = w.sum(axis=1, dtype=np.float32)
    assert np.all(np.abs(sums[has] - 1) <= 1e-6)
    assert (sums[~has] == 0).all()
    assert np.all(np.abs(capped.implicit_weight[has] - w[has, k - 1]) <= 1e-6)


@pytest.mark.parametrize("method", ["DROP_LOWEST", "OPTIMAL"])
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_caps_and_sums_hold(method, k):
    pos, inf, poses = random_rig(k)
    capped = cap_influences(inf, k, method, pos, poses)
    assert_valid(capped, k)
    assert capped.explicit_weights.shape == (pos.shape[0], k - 1)
    rep = capped.report
    assert rep.vertices_over_cap == int((inf.counts() > k).sum())
    assert rep.vertices_not_normalized > 0  # the random weights are unnormalized
    assert rep.error is not None and rep.error.pose_count == poses.shape[0]


def test_drop_lowest_keeps_the_largest_and_renormalizes():
    dense = np.array([[0.1, 0.4, 0.2, 0.3, 0.05, 0.4]], np.float32)
    capped = cap_influences(influences_from_dense(dense), 3, "DROP_LOWEST")
    # 0.4 and 0.4 tie: the lower bone index first.
    assert capped.bone_indices.tolist() == [[1, 5, 3]]
    np.testing.assert_allclose(capped.weights[0], np.array([0.4, 0.4, 0.3]) / 1.1, rtol=1e-6)
    assert capped.report.weights_dropped_total == 3
    assert capped.report.weights_dropped_max == pytest.approx(0.2 / 1.45, rel=1e-6)


def test_k1_single_weight_is_implicitly_one():
    pos, inf, poses = random_rig(5)
    capped = cap_influences(inf, 1, "OPTIMAL", pos, poses)
    assert capped.explicit_weights.shape == (pos.shape[0], 0)
    assert (capped.weights[:, 0] == 1).all() and (capped.implicit_weight == 1).all()


def test_deterministic():
    pos, inf, poses = random_rig(7)
    a = cap_influences(inf, 4, "OPTIMAL", pos, poses, quantize="UNORM8")
    b = cap_influences(inf, 4, "OPTIMAL", pos, poses, quantize="UNORM8")
    np.testing.assert_array_equal(a.bone_indices, b.bone_indices)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.report == b.report


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_optimal_never_worse_than_drop_lowest_per_vertex(k):
    pos, inf, poses = random_rig(11 + k)
    drop = cap_influences(inf, k, "DROP_LOWEST", pos, poses)
    opt = cap_influences(inf, k, "OPTIMAL", pos, poses)
    e_drop = per_vertex_max_error(pos, inf, drop.influences, poses)
    e_opt = per_vertex_max_error(pos, inf, opt.influences, poses)
    # float32 storage of the weights is the only slack.
    assert np.all(e_opt <= e_drop + 1e-5 * bounding_diagonal(pos))
    assert opt.report.error.max_error <= drop.report.error.max_error + 1e-6
    assert opt.report.error.rms_error <= drop.report.error.rms_error
    if k > 1:
        assert opt.report.error.max_error < 0.9 * drop.report.error.max_error


def test_optimal_clearly_better_on_a_constructed_vertex():
    # Bones 0 and 4 move together; 1-3 stay. Giving bone 4's weight to bone 0
    # reproduces the full blend exactly, which DROP_LOWEST cannot.
    pos = np.array([[0.2, 0.1, -0.3]], np.float32)
    inf = Influences(np.array([[0, 1, 2, 3, 4]], np.int32), np.array([[0.3, 0.25, 0.2, 0.15, 0.1]], np.float32))
    poses = np.tile(np.eye(4)[:3], (6, 5, 1, 1))
    shifts = np.random.default_rng(0).normal(size=(6, 3))
    poses[:, 0, :, 3] = shifts
    poses[:, 4, :, 3] = shifts
    drop = cap_influences(inf, 4, "DROP_LOWEST", pos, poses)
    opt = cap_influences(inf, 4, "OPTIMAL", pos, poses)
    assert drop.report.error.max_error > 0.05
    assert opt.report.error.max_error < 1e-6
    assert opt.bone_indices.tolist() == [[0, 1, 2, 3]]
    np.testing.assert_allclose(opt.weights[0], [0.4, 0.25, 0.2, 0.15], atol=1e-6)


def test_degenerate_pose_set_keeps_drop_lowest_weights():
    # The rest pose alone tells no bones apart: OPTIMAL must not invent weights.
    pos, inf, _ = random_rig(3)
    rest = np.tile(np.eye(4)[:3], (1, BONES, 1, 1))
    drop = cap_influences(inf, 3, "DROP_LOWEST", pos, rest)
    opt = cap_influences(inf, 3, "OPTIMAL", pos, rest)
    np.testing.assert_array_equal(opt.bone_indices, drop.bone_indices)
    np.testing.assert_allclose(opt.weights, drop.weights, atol=1e-6)


@pytest.mark.parametrize("quantize,levels", [("UNORM8", 255), ("UNORM16", 65535)])
def test_quantized_weights_sum_exactly(quantize, levels):
    pos, inf, poses = random_rig(21)
    capped = cap_influences(inf, 4, "OPTIMAL", pos, poses, quantize=quantize)
    assert_valid(capped, 4)
    q = capped.weights.astype(np.float64) * levels
    np.testing.assert_allclose(q, np.round(q), atol=1e-3)
    ints = np.round(q).astype(np.int64)
    assert (ints.sum(axis=1) == levels).all()
    # The stored floats are exactly the quantized ones.
    np.testing.assert_array_equal(capped.weights, (ints / levels).astype(np.float32))
    rep = capped.report
    assert rep.quantization_error is not None and rep.quantization_weight_error_max <= 1.0 / levels


def test_quantize_weights_largest_remainder():
    q = quantize_weights(np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0, 0, 0]]), 255)
    assert q.tolist() == [[85, 85, 85], [128, 127, 0], [0, 0, 0]]
    q = quantize_weights(np.array([[0.6, 0.3, 0.1, 0.0]]), 255)
    assert q.sum() == 255 and q[0, 3] == 0


@pytest.mark.parametrize("method", ["DROP_LOWEST", "OPTIMAL"])
@pytest.mark.parametrize("quantize", ["NONE", "UNORM8", "UNORM16"])
def test_idempotent(method, quantize):
    pos, inf, poses = random_rig(31)
    once = cap_influences(inf, 3, method, pos, poses, quantize=quantize)
    twice = cap_influences(once.influences, 3, method, pos, poses, quantize=quantize)
    np.testing.assert_array_equal(twice.bone_indices, once.bone_indices)
    np.testing.assert_array_equal(twice.weights, once.weights)
    assert twice.report.vertices_changed == 0
    assert twice.report.vertices_over_cap == 0 and twice.report.vertices_not_normalized == 0


def test_vertices_without_weight_get_no_influence():
    idx = np.array([[0, 1], [0, 1], [0, -1], [2, 1]], np.int32)
    w = np.array([[0.5, 0.5], [4e-5, 5e-5], [0, 0], [0.7, 0.0]], np.float32)
    capped = cap_influences(Influences(idx, w), 2, "DROP_LOWEST")
    assert capped.has_influence.tolist() == [True, False, False, True]
    assert capped.bone_indices[1].tolist() == [-1, -1] and capped.weights[1].tolist() == [0, 0]
    assert capped.implicit_weight.tolist() == [0.5, 0.0, 0.0, 0.0]
    assert capped.bone_indices[3].tolist() == [2, -1] and capped.weights[3].tolist() == [1, 0]
    rep = capped.report
    assert rep.vertices_without_weight == 2
    assert rep.vertices_not_normalized == 1  # the 0.7; unusable vertices are counted apart
    assert rep.vertices_changed == 2  # the tiny weights cleared, the 0.7 normalized
    assert capped.blend_indices()[3].tolist() == [2, 2] and capped.blend_indices()[2].tolist() == [0, 0]


weights_rows = hnp.arrays(
    np.float32,
    st.tuples(st.integers(1, 12), st.integers(1, 7)),
    elements=st.one_of(st.just(0.0), st.floats(0, 1, width=32), st.floats(0, float(np.float32(1e-4)), width=32)),
)


@settings(max_examples=60, deadline=None)
@given(weights=weights_rows, k=st.integers(1, 4), quantize=st.sampled_from(["NONE", "UNORM8", "UNORM16"]))
def test_random_weights_property(weights, k, quantize):
    vertex_count, slots = weights.shape
    weights[0] = 0  # always an all-zero row
    idx = np.tile(np.arange(slots, dtype=np.int32), (vertex_count, 1))
    inf = Influences(np.where(weights > 0, idx, -1).astype(np.int32), weights)
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(vertex_count, 3)).astype(np.float32)
    poses = sample_bone_rotations(rng.normal(size=(slots, 3)), 4, 0.5, 1)
    for method in ("DROP_LOWEST", "OPTIMAL"):
        capped = cap_influences(inf, k, method, pos, poses, quantize=quantize)
        assert_valid(capped, k)
        usable = inf.totals() > 1e-4
        np.testing.assert_array_equal(capped.has_influence, usable)
        again = cap_influences(capped.influences, k, method, pos, poses, quantize=quantize)
        np.testing.assert_array_equal(again.weights, capped.weights)
        np.testing.assert_array_equal(again.bone_indices, capped.bone_indices)


def test_vertex_error_is_each_vertexs_worst_distance():
    pos, inf, poses = random_rig(43, vertex_count=50)
    capped = cap_influences(inf, 2, "OPTIMAL", pos, poses)
    share = inf.weights / inf.totals()[:, None]
    xh = np.concatenate([pos, np.ones((50, 1), np.float32)], axis=1).astype(np.float64)
    cw = capped.weights.astype(np.float64)
    worst = np.zeros(50)
    for pose in poses:
        full = np.einsum("vk,vkij,vj->vi", share, pose[np.maximum(inf.bone_indices, 0)], xh)
        cap = np.einsum("vk,vkij,vj->vi", cw, pose[np.maximum(capped.bone_indices, 0)], xh)
        worst = np.maximum(worst, np.linalg.norm(full - cap, axis=1))
    assert capped.vertex_error.shape == (50,) and capped.vertex_error.dtype == np.float64
    np.testing.assert_allclose(capped.vertex_error, worst, rtol=1e-4, atol=1e-6)
    assert capped.vertex_error.max() == capped.report.error.max_error
    assert cap_influences(inf, 2, "DROP_LOWEST").vertex_error is None


def test_capping_error_matches_direct_blend():
    pos, inf, poses = random_rig(41, vertex_count=50)
    capped = cap_influences(inf, 2, "DROP_LOWEST")
    diag = bounding_diagonal(pos)
    stats = capping_error(pos, inf, capped, poses, diag)
    share = inf.weights / inf.totals()[:, None]
    xh = np.concatenate([pos, np.ones((50, 1), np.float32)], axis=1).astype(np.float64)
    cw = capped.weights.astype(np.float64)
    worst = 0.0
    for pose in poses:
        full = np.einsum("vk,vkij,vj->vi", share, pose[np.maximum(inf.bone_indices, 0)], xh)
        cap = np.einsum("vk,vkij,vj->vi", cw, pose[np.maximum(capped.bone_indices, 0)], xh)
        worst = max(worst, np.linalg.norm(full - cap, axis=1).max())
    assert stats.max_error == pytest.approx(worst, rel=1e-4)
    assert stats.max_error_relative == pytest.approx(worst / diag, rel=1e-4)


def test_report_to_dict_is_json():
    pos, inf, poses = random_rig(51, vertex_count=40)
    rep = cap_influences(inf, 4, "OPTIMAL", pos, poses, quantize="UNORM8").report
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["method"] == "OPTIMAL" and d["max_influences"] == 4 and d["quantize"] == "UNORM8"
    assert set(d["error"]) >= {"max_error", "mean_error", "rms_error", "max_error_relative", "worst_vertex"}
    assert d["quantization_error"]["max_error"] >= 0
    assert cap_influences(inf, 4, "DROP_LOWEST").report.to_dict()["error"] is None


def test_invalid_input_is_refused():
    good_idx = np.array([[0, 1]], np.int32)
    with pytest.raises(InvalidRigError):
        cap_influences(Influences(good_idx, np.array([[0.5, -0.1]], np.float32)), 2, "DROP_LOWEST")
    with pytest.raises(InvalidRigError):
        cap_influences(Influences(np.array([[0, 0]], np.int32), np.array([[0.5, 0.5]], np.float32)), 2, "DROP_LOWEST")
    with pytest.raises(InvalidRigError):
        cap_influences(Influences(good_idx, np.array([[np.nan, 0.5]], np.float32)), 2, "DROP_LOWEST")
    inf = Influences(good_idx, np.array([[0.5, 0.5]], np.float32))
    with pytest.raises(InvalidRigError):
        cap_influences(inf, 1, "OPTIMAL", np.zeros((1, 3), np.float32), np.zeros((2, 1, 3, 4)))
    for bad_k in (0, 5):
        with pytest.raises(ValueError):
            cap_influences(inf, bad_k, "DROP_LOWEST")
    with pytest.raises(ValueError):
        cap_influences(inf, 1, "OPTIMAL")  # no pose set
    with pytest.raises(ValueError):
        cap_influences(inf, 1, "AVERAGE")


def test_pack_unpack_round_trip():
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 256, (1000, 4))
    packed = pack_d3dcolor_indices(idx)
    assert packed.dtype == np.uint32 and packed.shape == (1000,)
    np.testing.assert_array_equal(unpack_d3dcolor_indices(packed), idx)
    # D3DCOLOR byte order: B = index0 in the low byte, A = index3 in the high byte.
    assert pack_d3dcolor_indices(np.array([[1, 2, 3, 4]]))[0] == 0x04030201
    assert pack_d3dcolor_indices(np.array([[7, 9]]))[0] == 0x0907


def test_pack_refuses_indices_outside_a_byte():
    with pytest.raises(InvalidRigError, match="256|0..255"):
        pack_d3dcolor_indices(np.array([[0, 256, 1, 2]]))
    with pytest.raises(InvalidRigError):
        pack_d3dcolor_indices(np.array([[0, -1, 1, 2]]))


def test_sample_bone_rotations_rotate_about_heads():
    heads = np.random.default_rng(0).normal(size=(5, 3))
    poses = sample_bone_rotations(heads, 8, 0.5, seed=3)
    assert poses.shape == (8, 5, 3, 4)
    rot = poses[..., :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    moved_heads = (rot @ heads[..., None])[..., 0] + poses[..., 3]
    np.testing.assert_allclose(moved_heads, np.broadcast_to(heads, moved_heads.shape), atol=1e-12)
    angle = np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    assert angle.max() <= 0.5 + 1e-9
    np.testing.assert_array_equal(poses, sample_bone_rotations(heads, 8, 0.5, seed=3))


def test_sample_bone_rotations_follow_parents():
    heads = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0]], np.float64)
    parents = np.array([-1, 0, 1])
    flat = sample_bone_rotations(heads, 4, 0.4, seed=9)
    chain = sample_bone_rotations(heads, 4, 0.4, seed=9, bone_parents=parents)
    np.testing.assert_array_equal(chain[:, 0], flat[:, 0])
    # A child's head moves with its parent's deform, so it lands where the parent sends it.
    head1 = (chain[:, 1, :, :3] @ heads[1]) + chain[:, 1, :, 3]
    np.testing.assert_allclose(head1, (chain[:, 0, :, :3] @ heads[1]) + chain[:, 0, :, 3], atol=1e-12)
    with pytest.raises(InvalidRigError):
        sample_bone_rotations(heads, 2, 0.4, 0, bone_parents=np.array([2, 0, 1]))


def test_optimal_same_bits_on_any_thread_count(monkeypatch):
    """The least-squares pass runs its chunks on the pool: the result must not depend on the thread count."""
    from vblend_addon import parallel

    pos, inf, poses = random_rig(11, vertex_count=6000)  # many chunks of every candidate count
    results = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
        results.append(cap_influences(inf, 4, "OPTIMAL", pos, poses))
    for other in results[1:]:
        np.testing.assert_array_equal(other.bone_indices, results[0].bone_indices)
        np.testing.assert_array_equal(other.weights, results[0].weights)
        np.testing.assert_array_equal(other.vertex_error, results[0].vertex_error)
        assert other.report == results[0].report


def test_capping_runs_blas_on_one_thread_and_puts_its_count_back(monkeypatch):
    """OpenBLAS on one thread for the whole call (its spinning workers took the chunks' cores), restored after."""
    from vblend_addon import capping, parallel

    functions = parallel._openblas_thread_functions()
    if not functions:
        pytest.skip("numpy's BLAS here is not an OpenBLAS this process maps")
    get = functions[0][0]
    before = get()
    seen = []
    real = capping._best_simplex_fit

    def spy(*args):
        seen.append(get())
        return real(*args)

    monkeypatch.setattr(capping, "_best_simplex_fit", spy)
    pos, inf, poses = random_rig(3, vertex_count=400)
    cap_influences(inf, 4, "OPTIMAL", pos, poses)
    assert seen and set(seen) == {1}
    assert get() == before
    with pytest.raises(ValueError):
        cap_influences(inf, 9, "OPTIMAL", pos, poses)  # refused inside the block
    assert get() == before
