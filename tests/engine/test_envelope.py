"""Envelope falloff and the per-frame influences: Blender's rule stated directly.

numpy only. The comparison with real Blender lives in tests/blender/scene/test_envelopes.py.
"""

import numpy as np

from vblend_addon.envelope import BoneEnvelopes, EnvelopeRig, envelope_factor
from vblend_addon.influences import Influences

HEAD, TAIL = np.array([0, 0, 0], np.float32), np.array([0, 0, 2], np.float32)


def test_factor_inside_falloff_and_beyond():
    # Radius 0.1 at the head to 0.3 at the tail, falloff distance 0.5.
    points = np.array(
        [[0.05, 0, 1], [0.2, 0, 1], [0.2 + 0.25, 0, 1], [0.8, 0, 1], [0, 0, -0.3], [0, 0, 2.5], [0, 0, 3]], np.float32
    )
    factor = envelope_factor(points, HEAD, TAIL, 0.1, 0.3, 0.5)
    # Along the axis at half length the radius is 0.2: inside, on it, half the falloff, beyond.
    # Past the head (tail) the distance is to it, with the head (tail) radius.
    expected = [1.0, 1.0, 1 - 0.25**2 / 0.5**2, 0.0, 1 - 0.2**2 / 0.5**2, 1 - 0.2**2 / 0.5**2, 0.0]
    np.testing.assert_allclose(factor, expected, atol=1e-6)


def test_zero_distance_and_zero_length_bone():
    points = np.array([[0.05, 0, 0], [0.15, 0, 0]], np.float32)
    np.testing.assert_array_equal(envelope_factor(points, HEAD, TAIL, 0.1, 0.1, 0.0), [1, 0])
    np.testing.assert_array_equal(envelope_factor(points, HEAD, HEAD, 0.1, 0.5, 0.0), [1, 0])


def _rig(by_envelope, multiply=(False, False)):
    envelopes = BoneEnvelopes(
        heads=np.array([[0, 0, 0], [0, 0, 2]], np.float32),
        tails=np.array([[0, 0, 2], [0, 0, 4]], np.float32),
        head_radius=np.full(2, 0.5, np.float32),
        tail_radius=np.full(2, 0.5, np.float32),
        distance=np.full(2, 1.0, np.float32),
        weight=np.array([1.0, 2.0], np.float32),
        multiply=np.array(multiply),
        order=np.array([1, 0], np.int32),  # pose order differs from the bone list
    )
    return EnvelopeRig(envelopes, np.array(by_envelope))


def test_envelope_vertices_take_every_bone_in_pose_order_and_group_vertices_keep_theirs():
    groups = Influences(np.array([[0, -1], [-1, -1]], np.int32), np.array([[0.7, 0], [0, 0]], np.float32))
    points = np.array([[0, 0, 1], [0, 0, 2]], np.float32)
    out = _rig([False, True]).influences(groups, points)
    np.testing.assert_array_equal(out.bone_indices, [[0, -1], [1, 0]])
    np.testing.assert_allclose(out.weights, [[0.7, 0], [2.0, 1.0]])


def test_multiply_scales_group_weights_without_envelope_weight():
    groups = Influences(np.array([[1, 0]], np.int32), np.array([[0.5, 0.5]], np.float32))
    points = np.array([[1.0, 0, 3]], np.float32)  # 0.5 past bone 1's radius: factor 1 - 0.25
    out = _rig([False], multiply=(False, True)).influences(groups, points)
    np.testing.assert_allclose(out.weights, [[0.5 * 0.75, 0.5]])
