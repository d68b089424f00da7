"""Two pure helpers the Blender layer used to hold (issue 28), tested without bpy.

`blend_file.scatter_weights` lays the weights parsed from a .blend out per group or per vertex;
`metrics.first_non_finite` finds the first vertex with a NaN or infinite coordinate.
"""

import numpy as np
import pytest

from vblend_addon.blend_file import DeformWeights, scatter_weights
from vblend_addon.metrics import first_non_finite


def _weights(lists: list[list[tuple[int, float]]]) -> DeformWeights:
    """Each vertex's (group index, weight) list, in dvert order."""
    counts = np.array([len(entries) for entries in lists], np.int64)
    groups = np.array([g for entries in lists for g, _w in entries], np.int32)
    weights = np.array([w for entries in lists for _g, w in entries], np.float32)
    return DeformWeights(counts, groups, weights)


LISTS = [[(0, 0.5), (2, 0.5)], [], [(1, 1.0)], [(2, 0.25), (0, 0.75)]]


@pytest.mark.parametrize("by_group", [True, False])
def test_scatter_puts_each_wanted_weight_at_its_group_and_vertex(by_group):
    found = _weights(LISTS)
    rows = np.array([1, -1, 0], np.int32)  # group 0 -> row 1, group 1 not wanted, group 2 -> row 0
    out = np.zeros((2, 4) if by_group else (4, 2), np.float32)
    assert scatter_weights(found, rows, out, by_group)
    expected = np.zeros((2, 4), np.float32)
    for vertex, entries in enumerate(LISTS):
        for group, weight in entries:
            if rows[group] >= 0:
                expected[rows[group], vertex] = weight
    assert np.array_equal(out, expected if by_group else expected.T)


def test_scatter_says_when_a_vertex_lists_a_group_twice():
    found = _weights([[(0, 0.5), (0, 0.25)], [(1, 1.0)]])
    out = np.zeros((2, 2), np.float32)
    assert not scatter_weights(found, np.array([0, 1], np.int32), out, by_group=True)
    # The same weight twice cannot be told from once, and reads the same either way.
    same = _weights([[(0, 0.5), (0, 0.5)]])
    assert scatter_weights(same, np.array([0], np.int32), np.zeros((1, 1), np.float32), by_group=True)


def test_first_non_finite_names_the_first_vertex_and_the_count():
    positions = np.zeros((6, 3), np.float32)
    assert first_non_finite(positions) == (-1, 0)
    assert first_non_finite(np.zeros((0, 3), np.float32)) == (-1, 0)
    positions[4, 1] = np.nan
    positions[2, 0] = np.inf
    assert first_non_finite(positions) == (2, 2)
    # +inf and -inf in different vertices sum to NaN: both are found.
    opposite = np.zeros((3, 3), np.float32)
    opposite[0, 0], opposite[2, 2] = np.inf, -np.inf
    assert first_non_finite(opposite) == (0, 2)
