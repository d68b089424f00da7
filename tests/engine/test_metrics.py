"""Displacement error statistics (numpy only)."""

import json
import math

import numpy as np
import pytest

from vblend_addon.metrics import ErrorAccumulator, bounding_diagonal, displacement_error, vertex_distances


def test_bounding_diagonal_of_a_box():
    pts = np.array([[0, 0, 0], [1, 2, 2], [0.5, 0.5, 0.5]], np.float32)
    assert bounding_diagonal(pts) == pytest.approx(3.0)


def test_bounding_diagonal_degenerate():
    assert bounding_diagonal(np.zeros((0, 3), np.float32)) == 0.0
    assert bounding_diagonal(np.ones((1, 3), np.float32)) == 0.0
    with pytest.raises(ValueError):
        bounding_diagonal(np.zeros((4, 2)))


def test_single_pose_statistics():
    ref = np.zeros((4, 3), np.float32)
    cand = ref.copy()
    cand[1] = [3, 4, 0]  # distance 5
    cand[2] = [0, 0, 1]  # distance 1
    s = displacement_error(ref, cand, diagonal=10.0)
    assert s.max_error == pytest.approx(5.0)
    assert s.mean_error == pytest.approx(1.5)
    assert s.rms_error == pytest.approx(math.sqrt(26 / 4))
    assert s.worst_vertex == 1 and s.worst_pose == 0
    assert s.max_error_relative == pytest.approx(0.5)
    assert s.mean_error_relative == pytest.approx(0.15)
    assert s.rms_error_relative == pytest.approx(math.sqrt(26 / 4) / 10)


def test_pose_set_takes_max_over_poses():
    rng = np.random.default_rng(1)
    ref = rng.normal(size=(5, 7, 3))
    cand = ref + rng.normal(scale=0.1, size=ref.shape)
    cand[3, 2] += 10.0
    s = displacement_error(ref, cand, 1.0)
    d = np.linalg.norm(cand - ref, axis=2)
    assert s.max_error == pytest.approx(d.max())
    assert (s.worst_pose, s.worst_vertex) == (3, 2)
    assert s.mean_error == pytest.approx(d.mean())
    assert s.rms_error == pytest.approx(np.sqrt((d**2).mean()))
    assert s.pose_count == 5 and s.vertex_count == 7


def test_accumulator_matches_stack_and_tracks_vertex_max():
    rng = np.random.default_rng(2)
    ref = rng.normal(size=(4, 6, 3))
    cand = ref + rng.normal(size=ref.shape)
    acc = ErrorAccumulator(6)
    for p in range(4):
        acc.add(ref[p], cand[p])
    assert acc.stats(2.0) == displacement_error(ref, cand, 2.0)
    np.testing.assert_allclose(acc.vertex_max, vertex_distances(ref, cand).max(axis=0))


def test_zero_diagonal_and_json():
    s = displacement_error(np.zeros((1, 3)), np.ones((1, 3)), 0.0)
    assert math.isinf(s.max_error_relative)
    d = s.to_dict()
    assert d["max_error_relative"] is None
    json.dumps(d)
    z = displacement_error(np.zeros((1, 3)), np.zeros((1, 3)), 0.0)
    assert z.max_error_relative == 0.0


def test_empty_mesh_and_shape_errors():
    s = displacement_error(np.zeros((0, 3)), np.zeros((0, 3)), 1.0)
    assert s.max_error == 0.0 and s.worst_vertex == -1
    with pytest.raises(ValueError):
        displacement_error(np.zeros((3, 3)), np.zeros((4, 3)), 1.0)
    with pytest.raises(ValueError):
        displacement_error(np.zeros((3, 3)), np.zeros((3, 3)), -1.0)


def test_frame_error_never_passes_nan():
    from vblend_addon.verification import frame_error

    reference = np.zeros((5, 3), np.float32)
    candidate = reference.copy()
    candidate[1, 0] = 0.5
    candidate[3, 2] = np.nan
    err = frame_error(7, reference, candidate, diagonal=2.0)
    assert err.worst_vertex == 3
    assert err.max_error == float("inf") and err.max_error_relative == float("inf")
    clean = frame_error(7, reference, reference.copy(), diagonal=2.0)
    assert (clean.max_error, clean.mean_error, clean.rms_error) == (0.0, 0.0, 0.0)
