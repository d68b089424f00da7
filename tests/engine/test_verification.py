"""The verify report on degenerate input: strict JSON, undefined relative errors named, the float32 floor (numpy only)."""

import json
import math

import numpy as np
import pytest

from vblend_addon.errors import InvalidRigError
from vblend_addon.metrics import FLOAT32_ULPS, float32_floor
from vblend_addon.verification import build_report, frame_error, require_tolerance


def strict(payload: dict) -> dict:
    """Write and read back as RFC 8259 JSON: NaN or Infinity anywhere fails."""
    text = json.dumps(payload, allow_nan=False)
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def _report(rest, reference, candidate, tolerance=1e-5):
    frames = [frame_error(1, reference, candidate, float(np.linalg.norm(np.ptp(np.asarray(rest, np.float64), axis=0))))]
    max_abs = float(np.abs(reference[np.isfinite(reference)]).max(initial=0.0))
    return build_report("Point", ("modifier 'Armature'",), rest, frames, tolerance, [], max_abs)


@pytest.mark.parametrize("vertices", [1, 5])
def test_zero_diagonal_is_judged_against_the_float32_floor_and_says_so(vertices):
    rest = np.full((vertices, 3), 2.0, np.float32)
    reference = rest + np.float32(1.0)  # deformed to 3, 3, 3
    floor = float32_floor(3.0)
    close = reference.copy()
    close[-1, 0] += np.float32(4 * np.finfo(np.float32).eps * 3.0)  # a few ulps: inside the floor
    report = _report(rest, reference, close)
    assert report.diagonal == 0.0 and report.allowed_error == pytest.approx(floor)
    assert report.passed and report.max_error > 0
    data = strict(report.to_dict())
    assert data["max_error_relative"] is None and data["frames"][0]["max_error_relative"] is None
    assert data["relative_error_undefined"] == "bounding-box diagonal is 0"
    assert data["allowed_error_basis"] == "float32 floor"
    summary = report.summary()
    assert "inf" not in summary and "of the diagonal" not in summary
    assert summary.startswith(f"verify passed on 'Point': 1 frames, max error {report.max_error:.3g} (frame 1, vertex {vertices - 1})")
    assert summary.endswith(
        f"; the bounding-box diagonal is 0 (one vertex, or all at one point), so it is judged against the absolute "
        f"float32 floor {floor:.3g} ({FLOAT32_ULPS} float32 epsilons of the largest coordinate)"
    )
    far = reference.copy()
    far[0, 1] += np.float32(0.01)
    failed = _report(rest, reference, far)
    assert not failed.passed and failed.summary().startswith("verify FAILED on 'Point'")
    strict(failed.to_dict())


def test_a_point_at_the_origin_is_judged_by_a_floor_of_0():
    rest = np.zeros((3, 3), np.float32)
    same = _report(rest, rest.copy(), rest.copy())
    assert same.allowed_error == 0.0 and same.passed
    assert strict(same.to_dict())["allowed_error_basis"] == "float32 floor"
    moved = rest.copy()
    moved[2, 0] = np.float32(1e-10)
    assert not _report(rest, rest.copy(), moved).passed


def test_huge_finite_coordinates_give_a_finite_error():
    rest = np.array([[0, 0, 0], [1e30, 1e30, 1e30]], np.float32)
    candidate = rest.copy()
    candidate[1] = np.nextafter(rest[1], np.float32(np.inf))  # one ulp off: about 7.6e22 per axis
    report = _report(rest, rest.copy(), candidate)
    ulp = float(np.spacing(np.float32(1e30)))
    assert report.max_error == pytest.approx(ulp * math.sqrt(3), rel=1e-6)  # old: float32 squares overflowed to inf
    assert report.passed and strict(report.to_dict())["relative_error_undefined"] is None


def test_nan_and_infinite_positions_make_a_strict_failing_report():
    rest = np.array([[0, 0, 0], [1, 1, 1], [2, 0, 0]], np.float32)
    candidate = rest.copy()
    candidate[1] = (np.nan, 0, 0)
    candidate[2, 2] = np.inf
    report = _report(rest, rest.copy(), candidate)
    assert not report.passed
    data = strict(report.to_dict())
    assert data["max_error"] is None and data["max_error_relative"] is None
    assert data["relative_error_undefined"] == "the error is not finite (NaN or infinite positions)"
    assert data["frames"][0]["max_error"] is None and data["frames"][0]["mean_error"] is None
    assert data["frames"][0]["worst_vertex"] == 1
    assert "max error not finite (NaN or infinite positions) (frame 1, vertex 1)" in report.summary()
    assert "nan" not in report.summary() and "inf " not in report.summary()


def test_a_normal_report_keeps_its_relative_error():
    rest = np.array([[0, 0, 0], [3, 4, 0]], np.float32)
    candidate = rest.copy()
    candidate[1, 2] = 1e-5
    report = _report(rest, rest.copy(), candidate)
    data = strict(report.to_dict())
    assert data["relative_error_undefined"] is None and data["allowed_error_basis"] == "tolerance x diagonal"
    assert data["max_error_relative"] == pytest.approx(1e-5 / 5, rel=1e-3)
    assert report.summary().endswith(f" = {report.max_error_relative:.3g} of the diagonal, allowed {report.allowed_error:.3g}")


@pytest.mark.parametrize("tolerance", [math.nan, math.inf, -math.inf, -1e-9, -1])
def test_tolerance_must_be_a_finite_number_at_least_0(tolerance):
    with pytest.raises(InvalidRigError) as caught:
        require_tolerance(tolerance, "vblend.verify")
    assert str(caught.value) == (
        f"vblend.verify: tolerance = {tolerance!r} is not a finite number >= 0; give the allowed error as a "
        "fraction of the bounding-box diagonal (default 1e-05)."
    )


@pytest.mark.parametrize("tolerance", [np.float32(1e-5), np.float64(0.0), np.int64(0)])
def test_numpy_numbers_are_tolerances_too(tolerance):
    # Refused before with the self-contradicting "1e-05 is not a finite number >= 0" (found by a review helper).
    assert require_tolerance(tolerance, "x") == float(tolerance) and type(require_tolerance(tolerance, "x")) is float
    with pytest.raises(InvalidRigError, match=r"tolerance = nan is not a finite number"):
        require_tolerance(np.float32("nan"), "x")


def test_a_numpy_diagonal_gives_a_json_report():
    # numpy 2 keeps np.float32 / np.float32 a numpy scalar, which json cannot write (found by a review helper).
    reference = np.zeros((4, 3), np.float32)
    candidate = reference + np.float32(1e-3)
    error = frame_error(1, reference, candidate, np.float32(2.0))
    assert type(error.max_error_relative) is float
    json.dumps(error.to_dict(), allow_nan=False)


def test_tolerance_zero_and_positive_are_kept():
    assert require_tolerance(0.0, "x") == 0.0 and require_tolerance(1e-3, "x") == 1e-3 and require_tolerance(1, "x") == 1.0
