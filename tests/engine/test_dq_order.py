"""Which vertices the order of dual quaternions can matter for (numpy only; Blender's side: test_preserve_volume_order.py)."""

import numpy as np

from vblend_addon.dq_order import order_sensitive_vertices
from vblend_addon.influences import Influences


def about_x(degrees):
    """Unit quaternions (w, x, y, z) with w >= 0, as Blender's mat4_to_quat gives them."""
    half = np.radians(np.asarray(degrees, np.float64)) / 2
    q = np.stack([np.cos(half), np.sin(half), 0 * half, 0 * half], axis=1)
    return q * np.where(q[:, :1] < 0, -1, 1)


def test_a_triple_with_an_odd_number_of_opposed_pairs_is_named_and_nothing_else():
    quats = about_x([0, 150, 300, 150])  # bones 0-1, 1-2 close; 0-2 opposed; bone 3 turns with bone 1
    idx = np.array([[0, 1, 2], [0, 1, -1], [0, 2, -1], [1, 3, 0], [0, 1, 2]], np.int32)
    w = np.array([[0.5, 0.3, 0.2], [0.5, 0.5, 0], [0.5, 0.5, 0], [0.4, 0.3, 0.3], [0.5, 0.5, 0.0]], np.float32)
    found = order_sensitive_vertices(Influences(idx, w), quats)
    # Two bones never; 0, 1, 3 all close; the last vertex's third weight is 0.
    np.testing.assert_array_equal(found, [True, False, False, False, False])


def test_two_ways_of_turning_are_balanced():
    quats = about_x([0, 0, 200, 200])  # two groups opposed to each other: a sign per group fixes every pair
    idx = np.array([[0, 1, 2, 3]], np.int32)
    w = np.full((1, 4), 0.25, np.float32)
    assert not order_sensitive_vertices(Influences(idx, w), quats).any()
