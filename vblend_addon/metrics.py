"""Displacement error between two deformations of one mesh.

Letters in shapes: V vertices, P poses. The error of a vertex in a pose is the
Euclidean distance between its reference and candidate positions. Over a pose
set the statistics run over every (pose, vertex) pair: the max is the worst
pair, the mean and RMS average over all P x V distances.

Relative values divide by the bounding-box diagonal of the mesh, so that one
tolerance works for a ring and for a building.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ErrorStats",
    "ErrorAccumulator",
    "bounding_diagonal",
    "displacement_error",
    "vertex_distances",
]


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


def _relative(value: float, diagonal: float) -> float:
    # A zero diagonal (one point) leaves only "no error" meaningful.
    if diagonal > 0:
        return value / diagonal
    return 0.0 if value == 0 else math.inf


@dataclass(frozen=True)
class ErrorStats:
    """Displacement error statistics, absolute and relative to a diagonal.

    worst_vertex and worst_pose locate the max (-1 when there are no vertices);
    for a single deformation worst_pose is 0.
    """

    max_error: float
    mean_error: float
    rms_error: float
    worst_vertex: int
    worst_pose: int
    diagonal: float
    vertex_count: int
    pose_count: int

    def __post_init__(self) -> None:
        if not (self.diagonal >= 0 and math.isfinite(self.diagonal)):
            raise ValueError(f"diagonal must be finite and >= 0, got {self.diagonal}.")

    @property
    def max_error_relative(self) -> float:
        return _relative(self.max_error, self.diagonal)

    @property
    def mean_error_relative(self) -> float:
        return _relative(self.mean_error, self.diagonal)

    @property
    def rms_error_relative(self) -> float:
        return _relative(self.rms_error, self.diagonal)

    def to_dict(self) -> dict:
        """Plain JSON-ready values; a non-finite number becomes None."""

        def clean(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "max_error": clean(self.max_error),
            "mean_error": clean(self.mean_error),
            "rms_error": clean(self.rms_error),
            "max_error_relative": clean(self.max_error_relative),
            "mean_error_relative": clean(self.mean_error_relative),
            "rms_error_relative": clean(self.rms_error_relative),
            "worst_vertex": self.worst_vertex,
            "worst_pose": self.worst_pose,
            "diagonal": self.diagonal,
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
    diff = c.astype(np.float64) - r.astype(np.float64)
    return np.sqrt(np.einsum("...i,...i->...", diff, diff))


class ErrorAccumulator:
    """Builds `ErrorStats` one pose at a time, so P x V x 3 stacks never exist.

    Add each pose's (V, 3) reference and candidate with `add`; `stats` gives
    the statistics so far. `vertex_max` is each vertex's worst distance.
    """

    def __init__(self, vertex_count: int):
        self.vertex_count = int(vertex_count)
        self.vertex_max = np.zeros(self.vertex_count, np.float64)
        self._pose_count = 0
        self._sum = 0.0
        self._sum_sq = 0.0
        self._max = -1.0
        self._worst = (-1, -1)

    def add(self, reference: np.ndarray, candidate: np.ndarray) -> None:
        """reference, candidate : (V, 3) float, one pose."""
        d = vertex_distances(reference, candidate)
        if d.shape != (self.vertex_count,):
            raise ValueError(f"expected {self.vertex_count} vertices, got shape {d.shape}.")
        if d.size:
            v = int(np.argmax(d))
            if d[v] > self._max:
                self._max = float(d[v])
                self._worst = (v, self._pose_count)
            np.maximum(self.vertex_max, d, out=self.vertex_max)
            self._sum += float(d.sum())
            self._sum_sq += float(np.dot(d, d))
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
