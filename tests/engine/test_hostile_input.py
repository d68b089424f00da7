"""Property tests (hypothesis) on the engine with hostile input.

Weights with NaN, infinities, negatives, huge values and all-zero rows; degenerate
matrices (zero scale, huge translation); random palettes. Invariants: a clear
InvalidRigError or ValueError for bad input, never a crash; finite output from
finite input; caps and sums hold; every face in exactly one subset; the per-subset
blend equals the whole-mesh one.
"""

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vblend_addon.capping import cap_influences, sample_bone_rotations
from vblend_addon.dual_quaternion import DualQuaternionPlan
from vblend_addon.errors import InvalidRigError
from vblend_addon.influences import Influences, influences_from_dense
from vblend_addon.palette import partition_palette, skin_by_subset
from vblend_addon.skinning import BLENDER_MIN_CONTRIB, LinearBlendPlan, skin_linear

F32_EPS = float(np.finfo(np.float32).eps)
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Each weight: mostly ordinary, sometimes zero, tiny, huge, negative or non-finite.
ORDINARY = st.floats(0.0, 1.0, width=32)
SPECIAL = st.sampled_from([0.0, -0.0, 1e-7, 3e-5, 1.5, 1e6, 1e30, -0.25, -1e30, np.nan, np.inf, -np.inf])


@st.composite
def dense_weights(draw, allow_negative=True, allow_nonfinite=True, max_bones=10):
    """(V, B) float32 weights with hostile values and whole rows of zeros."""
    vertex_count = draw(st.integers(1, 24))
    bone_count = draw(st.integers(0, max_bones))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    dense = rng.random((vertex_count, bone_count)).astype(np.float32)
    dense[rng.random(dense.shape) < draw(st.floats(0.0, 0.9))] = 0
    specials = [0.0, 1e-7, 3e-5, 1.5, 1e6, 1e30]
    if allow_negative:
        specials += [-0.25, -1e30]
    if allow_nonfinite:
        specials += [np.nan, np.inf, -np.inf]
    for _ in range(draw(st.integers(0, 6))):
        if dense.size:
            dense.flat[int(rng.integers(dense.size))] = draw(st.sampled_from(specials))
    if draw(st.booleans()):
        dense[int(rng.integers(vertex_count))] = 0  # an all-zero row
    return dense


def finite_rows(influences: Influences) -> np.ndarray:
    return np.isfinite(influences.weights).all(axis=1)


# influences_from_dense -----------------------------------------------------------------------------


@FAST
@given(dense_weights(), st.sampled_from(["WEIGHT", "COLUMN"]), st.integers(1, 3))
def test_influences_from_dense_round_trips_any_weights(dense, order, min_slots):
    inf = influences_from_dense(dense, min_slots=min_slots, order=order)
    nonzero = dense != 0  # NaN counts as a weight: it is not zero
    assert inf.slot_count == max(int(nonzero.sum(axis=1).max(initial=0)), min_slots)
    np.testing.assert_array_equal(inf.counts(), nonzero.sum(axis=1))
    # Every stored value comes back where it was (NaN included; -0 is "no weight").
    assert np.array_equal(inf.to_dense(dense.shape[1]), np.where(nonzero, dense, 0), equal_nan=True)
    used = inf.weights != 0
    assert np.all(inf.bone_indices[used] >= 0) and np.all(inf.bone_indices[~used] == -1)
    if order == "WEIGHT":
        w = np.where(used, inf.weights, np.float32(-1))
        finite = finite_rows(inf) & (inf.weights >= 0).all(axis=1)
        assert np.all(np.diff(w[finite], axis=1) <= 0)


# LinearBlendPlan -----------------------------------------------------------------------------------


@st.composite
def degenerate_matrices(draw, bone_count):
    """(B, 4, 4) finite affine matrices: rotations, zero and tiny scale, huge translation."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    m = np.tile(np.eye(4), (bone_count, 1, 1))
    m[:, :3, :] += rng.normal(0.0, 0.4, (bone_count, 3, 4))
    for b in range(bone_count):
        kind = draw(st.sampled_from(["plain", "zero_scale", "tiny_scale", "huge_translation", "flat"]))
        if kind == "zero_scale":
            m[b, :3, :3] = 0.0
        elif kind == "tiny_scale":
            m[b, :3, :3] *= 1e-12
        elif kind == "huge_translation":
            m[b, :3, 3] = rng.choice([-1.0, 1.0], 3) * 1e6
        elif kind == "flat":
            m[b, 2, :3] = 0.0  # rank 2: squashes onto a plane
    return m


def reference_blend(positions, dense, matrices):
    """Blender's rule in float64, the obvious way: p + sum w (D p - p) / total, only when total > 1e-4."""
    p = positions.astype(np.float64)
    total = dense.sum(axis=1, dtype=np.float32)
    moved = total > BLENDER_MIN_CONTRIB
    hom = np.concatenate([p, np.ones((len(p), 1))], axis=1)
    disp = np.einsum("bij,vj->vbi", matrices[:, :3, :], hom) - p[:, None, :]
    acc = np.einsum("vb,vbi->vi", dense.astype(np.float64), disp)
    out = p.copy()
    out[moved] += acc[moved] / total[moved, None].astype(np.float64)
    return out


@FAST
@given(st.data())
def test_linear_blend_finite_in_finite_out_and_matches_blenders_rule(data):
    dense = data.draw(dense_weights(allow_negative=False, allow_nonfinite=False))
    bone_count = dense.shape[1]
    matrices = data.draw(degenerate_matrices(bone_count))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    scale = data.draw(st.sampled_from([1.0, 1e3, 1e5]))
    positions = (rng.normal(size=(dense.shape[0], 3)) * scale).astype(np.float32)
    inf = influences_from_dense(dense)
    out = LinearBlendPlan(inf, bone_count).deform(positions, matrices)
    assert out.dtype == np.float32 and out.shape == positions.shape
    assert np.isfinite(out).all()
    # Vertices Blender leaves alone (total <= 1e-4, all-zero rows) are bit-identical.
    still = inf.totals() <= BLENDER_MIN_CONTRIB
    assert np.array_equal(out[still], positions[still])
    expected = reference_blend(positions, dense, matrices)
    magnitude = max(1.0, float(np.abs(expected).max(initial=0.0)), float(np.abs(positions).max(initial=0.0)))
    np.testing.assert_allclose(out, expected, rtol=0, atol=64 * F32_EPS * magnitude)


@FAST
@given(st.data())
def test_linear_blend_keeps_non_finite_weights_to_their_own_vertices(data):
    dense = data.draw(dense_weights(allow_negative=True, allow_nonfinite=True))
    bone_count = dense.shape[1]
    matrices = data.draw(degenerate_matrices(bone_count))
    positions = np.random.default_rng(0).normal(size=(dense.shape[0], 3)).astype(np.float32)
    with np.errstate(all="ignore"):
        out = LinearBlendPlan(influences_from_dense(dense), bone_count).deform(positions, matrices)
    # The operators refuse such weights (reading.read_rig); here a bad vertex never spoils another.
    clean = np.isfinite(dense).all(axis=1) & (dense >= 0).all(axis=1)
    assert np.isfinite(out[clean]).all()


def test_linear_blend_refuses_mismatched_input():
    inf = influences_from_dense(np.array([[0.5, 0.5]], np.float32))
    with pytest.raises(ValueError, match=r"bone index 1 is out of range for 1 bones\."):
        LinearBlendPlan(inf, 1)
    plan = LinearBlendPlan(inf, 2)
    with pytest.raises(ValueError, match=r"expected 2 deform matrices, got 3\."):
        plan.deform(np.zeros((1, 3), np.float32), np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(ValueError, match=r"positions must be \(1, 3\), got \(2, 3\)\."):
        plan.deform(np.zeros((2, 3), np.float32), np.tile(np.eye(4), (2, 1, 1)))


# cap_influences ------------------------------------------------------------------------------------


def test_cap_influences_refuses_counts_that_are_not_integers():
    inf = influences_from_dense(np.full((3, 4), 0.25, np.float32))
    for options, message in (
        ({"max_influences": 2.7}, "max_influences must be an integer, got 2.7."),
        ({"max_influences": True}, "max_influences must be an integer, got True."),
        ({"max_influences": 2, "candidate_count": 4.0}, "candidate_count must be an integer, got 4.0."),
        ({"max_influences": 2, "candidate_count": 0}, "candidate_count must be at least 1, got 0."),
    ):
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            cap_influences(inf, method="DROP_LOWEST", **options)
    assert cap_influences(inf, np.int64(2), "DROP_LOWEST").influences.slot_count == 2  # numpy integers are fine


def test_a_weight_in_a_slot_without_a_bone_counts_for_nothing_on_both_methods():
    # Blender skips a vertex group without a bone, in the sum too: 0.3 on bone 0 moves the vertex fully.
    inf = Influences(np.array([[-1, 0]], np.int32), np.array([[0.7, 0.3]], np.float32))
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    m = np.eye(4)[None].copy()
    m[0, :3, 3] = (0.5, 0.0, 0.0)
    alone = Influences(np.array([[0]], np.int32), np.array([[0.3]], np.float32))
    np.testing.assert_array_equal(LinearBlendPlan(inf, 1).deform(p, m), LinearBlendPlan(alone, 1).deform(p, m))
    np.testing.assert_allclose(LinearBlendPlan(inf, 1).deform(p, m), [[1.5, 2.0, 3.0]])
    np.testing.assert_allclose(DualQuaternionPlan(inf, 1).deform(p, m), [[1.5, 2.0, 3.0]], atol=1e-6)


def test_linear_plan_refuses_a_mask_of_the_wrong_shape():
    inf = influences_from_dense(np.full((3, 2), 0.5, np.float32))
    with pytest.raises(ValueError, match=r"^mask must be \(3,\), got \(4,\)\.$"):
        LinearBlendPlan(inf, 2, np.ones(4, np.float32))


@pytest.mark.parametrize("method", ["DROP_LOWEST", "OPTIMAL"])
@pytest.mark.parametrize("huge", [[3.4e38], [3e38, 3e38]], ids=["near_float_max", "total_overflows"])
def test_cap_influences_refuses_weights_blenders_float32_blend_overflows_on(method, huge):
    # Two weights of 3e38 once made an infinite total: the vertex came back with no weight at all.
    dense = np.full((5, 4), 0.25, np.float32)
    dense[3, : len(huge)] = huge
    positions = np.random.default_rng(1).normal(size=(5, 3)).astype(np.float32)
    poses = sample_bone_rotations(np.random.default_rng(2).normal(size=(4, 3)), 4, 0.8, seed=3)
    with pytest.raises(InvalidRigError, match=r"^vertex 3 has a weight above 1e\+32 \(1 vertices in all\): "):
        cap_influences(influences_from_dense(dense), 2, method, positions, poses)


@FAST
@given(dense_weights(max_bones=9), st.integers(1, 4), st.sampled_from(["DROP_LOWEST", "OPTIMAL"]))
def test_cap_influences_refuses_bad_weights_by_vertex_and_caps_the_rest(dense, k, method):
    inf = influences_from_dense(dense)
    bone_count = dense.shape[1]
    positions = np.random.default_rng(1).normal(size=(dense.shape[0], 3)).astype(np.float32)
    heads = np.random.default_rng(2).normal(size=(bone_count, 3))
    poses = sample_bone_rotations(heads, 4, 0.8, seed=3)
    nonfinite = ~np.isfinite(dense).all(axis=1)
    negative = (np.where(np.isfinite(dense), dense, 0) < 0).any(axis=1)
    if nonfinite.any():
        first = int(np.flatnonzero(nonfinite)[0])
        with pytest.raises(
            InvalidRigError, match=rf"^vertex {first} has a non-finite weight \({int(nonfinite.sum())} vertices in all\)\.$"
        ):
            cap_influences(inf, k, method, positions, poses)
        return
    if negative.any():
        first = int(np.flatnonzero(negative)[0])
        with pytest.raises(
            InvalidRigError, match=rf"^vertex {first} has a negative weight; vertex group weights must be >= 0\.$"
        ):
            cap_influences(inf, k, method, positions, poses)
        return
    capped = cap_influences(inf, k, method, positions, poses)
    w, idx = capped.weights, capped.bone_indices
    assert w.shape == (dense.shape[0], k) and np.isfinite(w).all() and (w >= 0).all()
    counts = (w > 0).sum(axis=1)
    assert counts.max(initial=0) <= k
    usable = inf.totals() > BLENDER_MIN_CONTRIB
    assert np.all(np.abs(w[usable].sum(axis=1, dtype=np.float64) - 1.0) <= 1e-6)
    assert np.all(counts[usable] >= 1)
    # Vertices Blender leaves alone come out with no influence at all.
    assert np.all(idx[~usable] == -1) and np.all(w[~usable] == 0)
    assert capped.report.vertices_without_weight == int((~usable).sum())
    # Kept bones are bones the vertex had.
    had = dense != 0
    rows, slots = np.nonzero(idx >= 0)
    assert had[rows, idx[rows, slots]].all()
    if capped.report.error is not None:
        assert np.isfinite(capped.report.error.max_error)


@FAST
@given(st.data())
def test_cap_influences_with_degenerate_poses(data):
    dense = data.draw(dense_weights(allow_negative=False, allow_nonfinite=False, max_bones=8))
    bone_count = dense.shape[1]
    poses = np.stack([data.draw(degenerate_matrices(bone_count)) for _ in range(3)])
    positions = np.random.default_rng(4).normal(size=(dense.shape[0], 3)).astype(np.float32)
    capped = cap_influences(influences_from_dense(dense), 2, "OPTIMAL", positions, poses)
    assert np.isfinite(capped.weights).all()
    assert ((capped.weights > 0).sum(axis=1) <= 2).all()
    assert np.isfinite(capped.report.error.max_error)


def test_cap_influences_refuses_non_finite_poses_and_bad_settings():
    inf = influences_from_dense(np.array([[0.5, 0.3, 0.2]], np.float32))
    positions = np.zeros((1, 3), np.float32)
    poses = np.tile(np.eye(4), (1, 3, 1, 1))
    poses[0, 1, 0, 3] = np.nan
    with pytest.raises(InvalidRigError, match=r"^the pose set has non-finite matrix entries\.$"):
        cap_influences(inf, 2, "OPTIMAL", positions, poses)
    with pytest.raises(InvalidRigError, match=r"^weights use bone 2 but the pose set has only 2 bones\.$"):
        cap_influences(inf, 2, "OPTIMAL", positions, np.tile(np.eye(4), (1, 2, 1, 1)))
    with pytest.raises(ValueError, match=r"^max_influences must be 1\.\.4, got 5\.$"):
        cap_influences(inf, 5, "DROP_LOWEST")
    with pytest.raises(ValueError, match=r"^OPTIMAL needs positions and pose_matrices"):
        cap_influences(inf, 2, "OPTIMAL")


# Random palettes with degenerate weights and matrices ----------------------------------------------


@st.composite
def palette_meshes(draw):
    vertex_count = draw(st.integers(3, 30))
    bone_count = draw(st.integers(1, 14))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    face_count = draw(st.integers(0, 30))
    sizes = np.minimum(rng.integers(3, 5, face_count), vertex_count)
    corner_verts = (
        np.concatenate([rng.choice(vertex_count, n, replace=False) for n in sizes]).astype(np.int32)
        if face_count
        else np.zeros(0, np.int32)
    )
    face_starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    dense = rng.random((vertex_count, bone_count)).astype(np.float32)
    dense[rng.random(dense.shape) < 0.7] = 0
    # Keep at most 4 per vertex (what the hardware blends), then add hostile rows.
    cut = np.sort(dense, axis=1)[:, -min(4, bone_count)][:, None]
    dense = np.where(dense >= cut, dense, 0).astype(np.float32)
    dense[rng.random(vertex_count) < 0.15] = 0  # unweighted vertices
    dense[rng.random(vertex_count) < 0.1] *= np.float32(1e-6)  # totals below 1e-4
    dense[rng.random(vertex_count) < 0.1] *= np.float32(1e20)  # huge, unnormalized
    return face_starts, corner_verts, influences_from_dense(dense), bone_count, rng


@FAST
@given(palette_meshes(), st.integers(0, 6), st.data())
def test_random_palettes_cover_every_face_once_and_blend_like_the_whole_mesh(mesh, extra, data):
    face_starts, corner_verts, influences, bone_count, rng = mesh
    idx, w = influences.bone_indices, influences.weights
    face_of_corner = np.repeat(np.arange(face_starts.size - 1), np.diff(face_starts))
    need = 0
    for f in range(face_starts.size - 1):  # test-side reference, a few faces
        v = corner_verts[face_starts[f] : face_starts[f + 1]]
        need = max(need, np.unique(idx[v][w[v] != 0]).size)
    palette_size = max(need, 1) + extra
    part = partition_palette(face_starts, corner_verts, influences, palette_size, bone_count=bone_count)
    # Every face in exactly one subset, within the palette.
    assert part.face_subset.shape == (face_starts.size - 1,)
    counts = np.bincount(part.face_subset, minlength=part.subset_count)
    assert counts.sum() == face_starts.size - 1 and (counts > 0).all()
    assert all(p.size <= palette_size for p in part.palettes)
    np.testing.assert_array_equal(part.subset_vertices[part.corner_subset_vertex], corner_verts)
    exported_subset = np.searchsorted(part.subset_vertex_starts, np.arange(part.exported_vertex_count), side="right") - 1
    np.testing.assert_array_equal(exported_subset[part.corner_subset_vertex], part.face_subset[face_of_corner])
    # Per subset, palette-local indices, the same blend as the whole mesh.
    matrices = data.draw(degenerate_matrices(bone_count))
    positions = (rng.normal(size=(influences.vertex_count, 3)) * data.draw(st.sampled_from([1.0, 1e4]))).astype(
        np.float32
    )
    whole = skin_linear(positions, influences, matrices)[part.subset_vertices]
    by_subset = skin_by_subset(positions, influences, matrices, part)
    assert np.isfinite(by_subset).all()
    magnitude = max(1.0, float(np.abs(whole).max(initial=0.0)))
    np.testing.assert_allclose(by_subset, whole, rtol=0, atol=16 * F32_EPS * magnitude)
