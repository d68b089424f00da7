"""Displacement error between two deformations of one mesh.

Letters in shapes: V vertices, P poses. The error of a vertex in a pose is the
Euclidean distance between its reference and candidate positions. Over a pose
set the statistics run over every (pose, vertex) pair: the max is the worst
pair, the mean and RMS average over all P x V distances.

Relative values divide by the bounding-box diagonal of the mesh, so that one
tolerance works for a ring and for a building. They are undefined (None, with
the reason in `relative_error_undefined`) when the diagonal is 0 (one vertex,
or all vertices at one point) or the error is not finite; a pass/fail decision
then rests on the absolute float32 floor alone (`float32_floor`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FLOAT32_ULPS",
    "ZERO_DIAGONAL",
    "NOT_FINITE",
    "float32_floor",
    "relative_error",
    "finite_or_none",
    "error_within_tolerance",
    "ErrorStats",
    "ErrorAccumulator",
    "bounding_diagonal",
    "first_non_finite",
    "worst_distance",
    "displacement_error",
    "vertex_distances",
]


# Float32 coordinates cannot agree more closely than their own spacing, about
# eps x |coordinate|; a few float32 roundings separate two implementations of
# one deformation, so errors up to 16 epsilons of the largest coordinate are
# noise (Blender's own mesh tests allow 60). This floor is absolute: it is all
# that is left to judge by when the diagonal is 0.
FLOAT32_ULPS = 16

ZERO_DIAGONAL = "bounding-box diagonal is 0"
NOT_FINITE = "the error is not finite (NaN or infinite positions)"


def float32_floor(max_abs_coordinate: float) -> float:
    """The smallest error worth reporting for coordinates up to this size: `FLOAT32_ULPS` float32 epsilons of it."""
    return FLOAT32_ULPS * float(np.finfo(np.float32).eps) * float(max_abs_coordinate)


def relative_error(value: float, diagonal: float) -> tuple[float | None, str | None]:
    """(value / diagonal, None), or (None, the reason) when that is undefined: a zero diagonal or a non-finite value."""
    if not math.isfinite(value):
        return None, NOT_FINITE
    if not math.isfinite(diagonal):
        return None, "bounding-box diagonal is not finite (NaN or infinite positions)"
    if not diagonal > 0:
        return None, ZERO_DIAGONAL
    return float(value / diagonal), None  # a Python float: numpy 2 keeps np.float32 / np.float32 a numpy scalar


def finite_or_none(value: float) -> float | None:
    """A float for strict JSON (RFC 8259 has no NaN or Infinity): None when not finite."""
    return float(value) if math.isfinite(value) else None


def error_within_tolerance(error: dict | None, tolerance: float) -> bool:
    """Whether an `ErrorStats.to_dict` error passes ``tolerance`` (a fraction of the diagonal).

    Allowed: tolerance x diagonal, never below the float32 floor, which alone
    decides on a zero diagonal. No error, or a non-finite one, fails.
    """
    if not error or error.get("max_error") is None:
        return False
    allowed = max(tolerance * error["diagonal"], float32_floor(error.get("max_abs_coordinate", 0.0)))
    return error["max_error"] <= allowed


def worst_distance(distances: np.ndarray) -> tuple[int, float]:
    """(vertex, distance) of the largest of (V,) distances, V > 0; a NaN distance is an infinite one, never skipped.

    argmax stops at the first NaN (nanargmax would hide it).
    """
    v = int(np.argmax(distances))
    worst = float(distances[v])
    return v, worst if not math.isnan(worst) else math.inf


def bounding_diagonal(positions: np.ndarray) -> float:
    """Length of the axis-aligned bounding box diagonal.

    positions : (V, 3) float
    returns   : float, 0.0 for no vertices or a single point
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (V, 3), got shape {p.shape}.")
    if p.shape[0] == 0:
        return 0.0
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


@dataclass(frozen=True)
class ErrorStats:
    """Displacement error statistics, absolute and relative to a diagonal.

    worst_vertex and worst_pose locate the max (-1 when there are no vertices);
    for a single deformation worst_pose is 0. A NaN distance counts as an
    infinite max error (never a pass). max_abs_coordinate is the largest
    finite |coordinate| of the reference positions (for `float32_floor`).
    Relative values are None where undefined (`relative_error_undefined`).
    """

    max_error: float
    mean_error: float
    rms_error: float
    worst_vertex: int
    worst_pose: int
    diagonal: float
    vertex_count: int
    pose_count: int
    max_abs_coordinate: float = 0.0

    def __post_init__(self) -> None:
        if not (self.diagonal >= 0 and math.isfinite(self.diagonal)):
            raise ValueError(f"diagonal must be finite and >= 0, got {self.diagonal}.")

    @property
    def max_error_relative(self) -> float | None:
        return relative_error(self.max_error, self.diagonal)[0]

    @property
    def mean_error_relative(self) -> float | None:
        return relative_error(self.mean_error, self.diagonal)[0]

    @property
    def rms_error_relative(self) -> float | None:
        return relative_error(self.rms_error, self.diagonal)[0]

    @property
    def relative_error_undefined(self) -> str | None:
        """Why the relative values are None, or None when they are defined."""
        return relative_error(self.max_error, self.diagonal)[1]

    def to_dict(self) -> dict:
        """Strict-JSON values: a non-finite number becomes None, and relative_error_undefined says why."""
        return {
            "max_error": finite_or_none(self.max_error),
            "mean_error": finite_or_none(self.mean_error),
            "rms_error": finite_or_none(self.rms_error),
            "max_error_relative": self.max_error_relative,
            "mean_error_relative": self.mean_error_relative,
            "rms_error_relative": self.rms_error_relative,
            "relative_error_undefined": self.relative_error_undefined,
            "worst_vertex": self.worst_vertex,
            "worst_pose": self.worst_pose,
            "diagonal": self.diagonal,
            "max_abs_coordinate": finite_or_none(self.max_abs_coordinate),
            "vertex_count": self.vertex_count,
            "pose_count": self.pose_count,
        }


def vertex_distances(reference: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """Per-vertex distance, computed in float64.

    reference, candidate : (..., V, 3) float, same shape
    returns              : (..., V) float64
    """
    r = np.asarray(reference)
    c = np.asarray(candidate)
    if r.shape != c.shape or r.ndim < 2 or r.shape[-1] != 3:
        raise ValueError(f"reference and candidate must be (..., V, 3) of one shape, got {r.shape} and {c.shape}.")
    diff = np.empty(r.shape, np.float64)
    squares = np.empty(r.shape[:-1], np.float64)
    return _distances_into(r, c, diff, squares, np.empty_like(squares))


def _distances_into(r: np.ndarray, c: np.ndarray, diff: np.ndarray, squares: np.ndarray, term: np.ndarray) -> np.ndarray:
    """`vertex_distances` into given buffers (r, c and diff (..., V, 3); squares, returned, and term (..., V) float64)."""
    np.subtract(c, r, out=diff, dtype=np.float64)
    # Coordinate by coordinate: einsum over a last axis of 3 spends its time in 3-long inner loops.
    np.multiply(diff[..., 0], diff[..., 0], out=squares)
    squares += np.multiply(diff[..., 1], diff[..., 1], out=term)
    squares += np.multiply(diff[..., 2], diff[..., 2], out=term)
    return np.sqrt(squares, out=squares)


class ErrorAccumulator:
    """Builds `ErrorStats` one pose at a time, so P x V x 3 stacks never exist.

    Add each pose's (V, 3) reference and candidate with `add`; `stats` gives
    the statistics so far. `vertex_max` is each vertex's worst distance.
    """

    def __init__(self, vertex_count: int):
        self.vertex_count = int(vertex_count)
        self.vertex_max = np.zeros(self.vertex_count, np.float64)
        # One pose's buffers, kept between poses: fresh (V, 3) float64 arrays per pose were
        # faulted in (zeroed by the kernel) every time, a third of a 500k error pass's time.
        self._buffers: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pose_count = 0
        self._sum = 0.0
        self._sum_sq = 0.0
        self._max = -1.0
        self._worst = (-1, -1)
        self._max_abs = 0.0

    def add(self, reference: np.ndarray, candidate: np.ndarray) -> None:
        """reference, candidate : (V, 3) float, one pose."""
        r, c = np.asarray(reference), np.asarray(candidate)
        if r.shape != (self.vertex_count, 3) or c.shape != r.shape:
            raise ValueError(f"expected ({self.vertex_count}, 3) poses, got shapes {r.shape} and {c.shape}.")
        if self._buffers is None:
            self._buffers = (np.empty((self.vertex_count, 3)), np.empty(self.vertex_count), np.empty(self.vertex_count))
        d = _distances_into(r, c, *self._buffers)
        if d.size:
            v, worst = worst_distance(d)
            if worst > self._max:
                self._max = worst
                self._worst = (v, self._pose_count)
            # max |x| as max(|max x|, |min x|): no (V, 3) temporary; a NaN or inf takes the slow path.
            largest = max(abs(float(r.max())), abs(float(r.min())))
            if not math.isfinite(largest):
                finite = np.abs(r[np.isfinite(r)])
                largest = float(finite.max()) if finite.size else 0.0
            self._max_abs = max(self._max_abs, largest)
            np.maximum(self.vertex_max, d, out=self.vertex_max)
            self._sum += float(d.sum())
            # Not np.dot: OpenBLAS splits long dots over its threads, and the bits with them.
            self._sum_sq += float(np.einsum("i,i->", d, d))
        self._pose_count += 1

    def stats(self, diagonal: float) -> ErrorStats:
        count = self.vertex_count * self._pose_count
        if count == 0:
            return ErrorStats(0.0, 0.0, 0.0, -1, -1, float(diagonal), self.vertex_count, self._pose_count)
        return ErrorStats(
            max_error=self._max,
            mean_error=self._sum / count,
            rms_error=math.sqrt(self._sum_sq / count),
            worst_vertex=self._worst[0],
            worst_pose=self._worst[1],
            diagonal=float(diagonal),
            vertex_count=self.vertex_count,
            pose_count=self._pose_count,
            max_abs_coordinate=self._max_abs,
        )


def displacement_error(reference: np.ndarray, candidate: np.ndarray, diagonal: float) -> ErrorStats:
    """Error statistics of one deformation or of a pose set.

    reference, candidate : (V, 3) float for one pose, or (P, V, 3) float for a
                           pose set (max over poses, mean/RMS over all pairs)
    diagonal             : float >= 0, the length relative values divide by
    """
    r = np.asarray(reference)
    c = np.asarray(candidate)
    if r.shape != c.shape or r.ndim not in (2, 3) or r.shape[-1] != 3:
        raise ValueError(f"reference and candidate must both be (V, 3) or (P, V, 3), got {r.shape} and {c.shape}.")
    if r.ndim == 2:
        r, c = r[None], c[None]
    acc = ErrorAccumulator(r.shape[1])
    for pose in range(r.shape[0]):
        acc.add(r[pose], c[pose])
    return acc.stats(diagonal)


def first_non_finite(positions: np.ndarray) -> tuple[int, int]:
    """(first vertex, count) of the vertices with a NaN or infinite coordinate, (-1, 0) for none.

    positions : (V, 3) float32
    """
    # A finite sum (one pass, no (V, 3) bool array) means every value is finite.
    with np.errstate(invalid="ignore"):  # inf + -inf is NaN: not finite either way
        if positions.size == 0 or np.isfinite(positions.sum(dtype=np.float64)):
            return -1, 0
    bad = ~np.isfinite(positions).all(axis=1)
    return (int(np.argmax(bad)), int(bad.sum())) if bad.any() else (-1, 0)
