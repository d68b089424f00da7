"""Displacement error statistics (numpy only)."""

import json
import math

import numpy as np
import pytest

from vblend_addon.metrics import (
    FLOAT32_ULPS,
    ErrorAccumulator,
    bounding_diagonal,
    displacement_error,
    error_within_tolerance,
    float32_floor,
    vertex_distances,
    worst_distance,
)
from vblend_addon.verification import frame_error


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


def strict_json(payload) -> dict:
    """Serialize and parse as RFC 8259 JSON: NaN or Infinity anywhere fails."""
    text = json.dumps(payload, allow_nan=False)
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def test_zero_diagonal_relative_error_is_undefined_with_the_reason():
    s = displacement_error(np.zeros((1, 3)), np.ones((1, 3)), 0.0)
    assert s.max_error_relative is None and s.relative_error_undefined == "bounding-box diagonal is 0"
    d = strict_json(s.to_dict())
    assert d["max_error_relative"] is None and d["relative_error_undefined"] == "bounding-box diagonal is 0"
    assert d["max_error"] == pytest.approx(math.sqrt(3))
    z = displacement_error(np.zeros((1, 3)), np.zeros((1, 3)), 0.0)
    assert z.max_error == 0.0 and z.max_error_relative is None  # 0 / 0 is no number either
    defined = displacement_error(np.zeros((1, 3)), np.ones((1, 3)), 2.0)
    assert defined.relative_error_undefined is None and strict_json(defined.to_dict())["relative_error_undefined"] is None


def test_nan_distance_is_an_infinite_error_never_skipped():
    reference = np.zeros((2, 4, 3))
    candidate = reference.copy()
    candidate[0, 1, 0] = 0.5
    candidate[1, 2, 2] = np.nan  # argmax stopped here, and NaN > max is false: the old code kept 0.5
    s = displacement_error(reference, candidate, 1.0)
    assert s.max_error == math.inf and (s.worst_vertex, s.worst_pose) == (2, 1)
    d = strict_json(s.to_dict())
    assert d["max_error"] is None and d["relative_error_undefined"] == "the error is not finite (NaN or infinite positions)"
    assert not error_within_tolerance(d, 1.0)


def test_error_within_tolerance_uses_the_float32_floor_on_a_zero_diagonal():
    point = np.full((3, 3), 100.0)
    floor = float32_floor(100.0)
    assert floor == FLOAT32_ULPS * float(np.finfo(np.float32).eps) * 100.0
    just_under = displacement_error(point, point + [0.5 * floor, 0, 0], 0.0).to_dict()
    assert just_under["max_abs_coordinate"] == 100.0
    assert error_within_tolerance(just_under, 0.0)
    over = displacement_error(point, point + [2 * floor, 0, 0], 0.0).to_dict()
    assert not error_within_tolerance(over, 1e6)  # no tolerance helps: 1e6 x 0 is 0
    scaled = displacement_error(np.zeros((1, 3)), np.full((1, 3), 0.1), 1.0).to_dict()
    assert error_within_tolerance(scaled, 0.2) and not error_within_tolerance(scaled, 0.1)
    assert not error_within_tolerance(None, 1.0)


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
    assert err.max_error == float("inf") and err.max_error_relative is None
    clean = frame_error(7, reference, reference.copy(), diagonal=2.0)
    assert (clean.max_error, clean.mean_error, clean.rms_error) == (0.0, 0.0, 0.0)


def test_worst_distance_counts_a_nan_as_infinite_for_verify_and_the_pose_set():
    # One rule for verify's frames (frame_error) and the pose set (ErrorAccumulator).
    distances = np.array([0.5, 3.0, np.nan, 1.0], np.float32)
    assert worst_distance(distances) == (2, math.inf)
    assert worst_distance(np.array([0.5, 3.0, 1.0])) == (1, 3.0)
    frame = frame_error(7, np.zeros((4, 3), np.float32), np.zeros((4, 3), np.float32), 1.0, distances)
    assert (frame.worst_vertex, frame.max_error) == (2, math.inf)
    accumulator = ErrorAccumulator(4)
    accumulator.add(np.zeros((4, 3)), np.array([[0.5, 0, 0], [3, 0, 0], [np.nan, 0, 0], [1, 0, 0]]))
    stats = accumulator.stats(1.0)
    assert (stats.worst_vertex, stats.max_error) == (2, math.inf)


def test_accumulator_keeps_its_buffers_between_poses_and_matches_a_fresh_computation():
    # The kept buffers must not carry one pose into the next: each pose is checked alone.
    rng = np.random.default_rng(7)
    ref = rng.normal(size=(6, 50, 3)).astype(np.float32)
    cand = ref + rng.normal(scale=0.01, size=ref.shape).astype(np.float32)
    acc = ErrorAccumulator(50)
    for p in range(6):
        acc.add(ref[p], cand[p])
        buffers = acc._buffers
        np.testing.assert_array_equal(acc.vertex_max, vertex_distances(ref[: p + 1], cand[: p + 1]).max(axis=0))
    assert acc._buffers is buffers  # the same arrays every pose
    stats = acc.stats(1.0)
    assert stats.max_abs_coordinate == float(np.abs(ref).max())
    assert stats.max_error == float(vertex_distances(ref, cand).max())


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_accumulator_largest_coordinate_skips_non_finite_values(bad):
    ref = np.array([[1.0, -7.0, 2.0], [bad, 0.0, 3.0]])
    acc = ErrorAccumulator(2)
    acc.add(ref, np.zeros_like(ref))
    assert acc.stats(1.0).max_abs_coordinate == 7.0


def test_accumulator_names_the_shapes_it_refuses():
    acc = ErrorAccumulator(3)
    with pytest.raises(ValueError, match=r"expected \(3, 3\) poses, got shapes \(4, 3\) and \(4, 3\)"):
        acc.add(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="got shapes"):
        acc.add(np.zeros((3, 3)), np.zeros((3, 2)))


def test_accumulator_statistics_do_not_depend_on_blas_threads():
    # A sum of squares through np.dot is split over OpenBLAS's threads from about 20k values,
    # and its last bits with it; the statistics must be the same on any BLAS thread count.
    from vblend_addon.parallel import blas_threads

    rng = np.random.default_rng(3)
    ref = rng.normal(size=(2, 60000, 3))
    cand = ref + rng.normal(scale=1e-3, size=ref.shape)
    stats = []
    for threads in (1, 64):
        with blas_threads(threads):
            acc = ErrorAccumulator(60000)
            for p in range(2):
                acc.add(ref[p], cand[p])
            stats.append(acc.stats(1.0))
    assert stats[0] == stats[1]


def test_accumulator_takes_nested_lists_with_non_finite_values():
    acc = ErrorAccumulator(2)
    acc.add([[1.0, np.inf, 0.0], [-3.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert acc.stats(1.0).max_abs_coordinate == 3.0
