"""The panel's live counts from stored weights alone (facts.weight_facts_from_entries) equal weight_facts."""

import numpy as np

from vblend_addon.facts import weight_facts, weight_facts_from_entries


def _entries(dense: np.ndarray, rng: np.random.Generator):
    """(vertices, weights) as Blender stores them: each vertex's members in some order, zero-weight members too."""
    vertices, weights = [], []
    for v, row in enumerate(dense):
        members = np.flatnonzero(row != 0)
        extra = rng.choice(dense.shape[1], size=1) if rng.random() < 0.2 else np.zeros(0, np.int64)
        extra = [g for g in extra if row[g] == 0]  # a member with weight 0
        order = rng.permutation(np.concatenate([members, extra]).astype(np.int64))
        vertices += [v] * order.size
        weights += [row[g] for g in order]
    return np.array(vertices, np.int32), np.array(weights, np.float32)


def test_the_counts_from_entries_are_the_dense_counts():
    rng = np.random.default_rng(3)
    dense = np.zeros((400, 12), np.float32)
    for v in range(400):
        k = rng.integers(0, 7)
        dense[v, rng.choice(12, size=k, replace=False)] = rng.random(k)
    dense[:150] /= np.maximum(dense[:150].sum(axis=1, keepdims=True), 1e-9)  # normalized ones
    dense[7, 3] = np.nan
    dense[8, 2] = -0.25
    dense[9] = 0  # no weight at all
    vertices, weights = _entries(dense, rng)
    assert weight_facts_from_entries(len(dense), vertices, weights) == weight_facts(dense)


def test_no_weights_at_all():
    empty_vertices, empty_weights = np.zeros(0, np.int32), np.zeros(0, np.float32)
    assert weight_facts_from_entries(5, empty_vertices, empty_weights) == weight_facts(np.zeros((5, 3), np.float32))
    assert weight_facts_from_entries(0, empty_vertices, empty_weights) == weight_facts(np.zeros((0, 3), np.float32))
