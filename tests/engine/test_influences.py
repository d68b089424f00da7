"""Packing weights into the fixed-K form, from dense (V, B) and from group rows (G, V)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vblend_addon.influences import (
    UNUSED_SLOT,
    influences_from_dense,
    influences_from_entries,
    influences_from_group_weights,
    sort_slots,
)


@st.composite
def sparse_weights(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    vertex_count, group_count = draw(st.integers(0, 40)), draw(st.integers(0, 9))
    dense = rng.random((vertex_count, group_count)).astype(np.float32)
    dense[rng.random(dense.shape) < draw(st.floats(0.0, 1.0))] = 0
    # Ties, NaN and -inf: the packers keep them for the caller to refuse.
    special = rng.random(dense.shape)
    dense[special < 0.05] = 0.5
    dense[(special > 0.97) & (special < 0.985)] = np.nan
    dense[special > 0.985] = -np.inf
    rows = [int(r) for r in rng.permutation(group_count)[: draw(st.integers(0, group_count))]]
    return dense, sorted(rows)


@settings(max_examples=200, deadline=None)
@given(sparse_weights(), st.sampled_from(["WEIGHT", "COLUMN"]), st.integers(1, 3))
def test_group_rows_pack_as_the_dense_columns(weights, order, min_slots):
    dense, rows = weights
    expected = influences_from_dense(dense[:, rows], min_slots=min_slots, order=order)
    got = influences_from_group_weights(np.ascontiguousarray(dense.T), rows=rows, min_slots=min_slots, order=order)
    np.testing.assert_array_equal(got.bone_indices, expected.bone_indices)
    np.testing.assert_array_equal(got.weights, expected.weights)  # NaN compares equal here


def test_slots_hold_every_non_zero_weight_once():
    group_weights = np.array([[0.5, 0.0, 1.0], [0.25, 0.75, 0.0], [0.25, 0.25, 0.0]], np.float32)
    packed = influences_from_group_weights(group_weights, order="COLUMN")
    np.testing.assert_array_equal(packed.bone_indices, [[0, 1, 2], [1, 2, UNUSED_SLOT], [0, UNUSED_SLOT, UNUSED_SLOT]])
    np.testing.assert_array_equal(packed.weights, [[0.5, 0.25, 0.25], [0.75, 0.25, 0], [1.0, 0, 0]])
    by_weight = influences_from_group_weights(group_weights)
    np.testing.assert_array_equal(by_weight.bone_indices[0], [0, 1, 2])  # ties keep bone order
    np.testing.assert_array_equal(by_weight.bone_indices[1], [1, 2, UNUSED_SLOT])


def test_sort_slots_by_weight_then_bone_with_unused_last():
    idx = np.array([[5, 2, -1, 7], [3, 1, 4, 0], [2, 9, 6, 8]], np.int32)
    w = np.array([[0.25, 0.25, 0.0, 0.5], [0.0, np.nan, 0.4, -np.inf], [0.1, 0.0, 0.1, 0.8]], np.float32)
    sorted_idx, sorted_w = sort_slots(idx, w)
    np.testing.assert_array_equal(sorted_idx, [[7, 2, 5, -1], [4, 0, 1, -1], [8, 2, 6, -1]])
    np.testing.assert_array_equal(sorted_w, np.array([[0.5, 0.25, 0.25, 0], [0.4, -np.inf, np.nan, 0], [0.8, 0.1, 0.1, 0]], np.float32))
    assert sorted_idx.dtype == np.int32 and sorted_w.dtype == np.float32
    assert sort_slots(idx.astype(np.int64), w.astype(np.float64))[1].dtype == np.float64


@pytest.mark.parametrize("seed", range(40))
def test_the_keyed_row_sort_equals_the_lexsort_bit_for_bit(monkeypatch, seed):
    """sort_slots' fast path (one uint64 key a slot) against its general lexsort, on ties, signs, infinities, unused slots."""
    import vblend_addon.influences as influences

    rng = np.random.default_rng(seed)
    v, k = int(rng.integers(1, 400)), int(rng.integers(1, 19))  # 17 and 18 columns take numpy's row sort
    idx = rng.integers(-1, 60, (v, k)).astype(np.int32)
    special = np.array([0, 0.5, 0.25, 1, -0.5, np.inf, 1e-40, -0.0, 3e38, -3e38], np.float32)
    w = np.where(rng.random((v, k)) < 0.5, rng.random((v, k)), rng.choice(special, (v, k))).astype(np.float32)
    fast = sort_slots(idx, w)
    monkeypatch.setattr(influences, "_sort_slots_by_key", lambda *_: None)
    general = sort_slots(idx, w)
    np.testing.assert_array_equal(fast[0], general[0])
    np.testing.assert_array_equal(fast[1].view(np.uint32), general[1].view(np.uint32))
    assert fast[0].dtype == np.int32 and fast[1].dtype == np.float32


@pytest.mark.parametrize("seed", range(30))
def test_entries_pack_as_the_dense_weights(seed):
    """influences_from_entries (a .blend's per-vertex lists) against influences_from_dense of the same weights.

    Entries come shuffled within each vertex, with left-out ones mixed in (bone -1, weight 0).
    """
    rng = np.random.default_rng(seed)
    v, b = int(rng.integers(1, 60)), int(rng.integers(1, 9))
    dense = np.where(rng.random((v, b)) < 0.4, rng.random((v, b)), 0).astype(np.float32)
    if seed % 5 == 0:
        dense[: v // 2] = 0  # vertices with no weight
    rows, cols = np.nonzero(dense != 0)
    extra = rng.integers(0, v, 6)
    vertices = np.concatenate([rows, extra])
    bones = np.concatenate([cols, np.where(rng.random(6) < 0.5, -1, rng.integers(0, b, 6))])
    weights = np.concatenate([dense[rows, cols], np.where(bones[-6:] < 0, 0.7, 0)]).astype(np.float32)
    listed = np.lexsort((rng.random(vertices.size), vertices))
    vertices, bones, weights = vertices[listed], bones[listed], weights[listed]
    for order in ("WEIGHT", "COLUMN"):
        got, want = influences_from_entries(v, vertices, bones, weights, order=order), influences_from_dense(dense, order=order)
        np.testing.assert_array_equal(got.bone_indices, want.bone_indices)
        np.testing.assert_array_equal(got.weights, want.weights)
    # LISTED keeps each vertex's order: the same entries, slot by slot as given.
    kept = (bones >= 0) & (weights != 0)
    got = influences_from_entries(v, vertices, bones, weights, order="LISTED")
    for vertex in range(v):
        mine = kept & (vertices == vertex)
        n = int(mine.sum())
        np.testing.assert_array_equal(got.bone_indices[vertex, :n], bones[mine])
        assert (got.bone_indices[vertex, n:] == UNUSED_SLOT).all()


def test_entries_of_a_capped_rig_are_the_table():
    """Every vertex with exactly K entries takes the reshape shortcut: the same table as the general path."""
    vertices = np.repeat(np.arange(5), 3)
    bones = np.tile([2, 0, 1], 5)
    weights = np.linspace(0.1, 0.9, 15).astype(np.float32)
    got = influences_from_entries(5, vertices, bones, weights, order="LISTED")
    np.testing.assert_array_equal(got.bone_indices, bones.reshape(5, 3))
    np.testing.assert_array_equal(got.weights, weights.reshape(5, 3))
