"""Comparing vblend's deformation with Blender's, frame by frame.

Errors are Euclidean vertex displacements between Blender's evaluated
positions and the kernel's. The tolerance is relative to the bounding-box
diagonal of the undeformed mesh (default 1e-5). Float32 coordinates far from
the origin cannot agree better than their own spacing, so the allowed error
also has a floor of `FLOAT32_ULPS` float32 epsilons of the largest coordinate
(Blender's mesh tests use 60 epsilons; `metrics.float32_floor`); the report
states both numbers. On a zero diagonal (one vertex, or all at one point) the
relative error is undefined: it is None in the report, with the reason, and
the floor alone decides.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .errors import InvalidRigError
from .metrics import (
    FLOAT32_ULPS,
    ZERO_DIAGONAL,
    bounding_diagonal,
    finite_or_none,
    float32_floor,
    relative_error,
    worst_distance,
)

__all__ = [
    "DEFAULT_TOLERANCE",
    "FLOAT32_ULPS",
    "FrameError",
    "VerifyReport",
    "frame_error",
    "displacements",
    "allowed_error",
    "require_tolerance",
    "build_report",
]

DEFAULT_TOLERANCE = 1e-5


def allowed_error(diagonal: float, max_abs_coordinate: float, tolerance: float) -> float:
    """Absolute error allowed: tolerance x diagonal, never below float32's own spacing (`float32_floor`)."""
    return max(tolerance * diagonal, float32_floor(max_abs_coordinate))


def require_tolerance(tolerance: float, where: str) -> float:
    """The tolerance, if it is a finite number >= 0; else InvalidRigError naming ``where`` and the value.

    NaN passes a property's ``min=0`` (every comparison with it is false) and
    would make every check fail; infinity would pass everything.
    """
    number = isinstance(tolerance, (int, float, np.integer, np.floating))  # np.float32(1e-5) is a number too
    if not (number and math.isfinite(tolerance) and tolerance >= 0):
        shown = tolerance.item() if isinstance(tolerance, np.generic) else tolerance  # numpy 2 prints np.float32(nan)
        raise InvalidRigError(
            f"{where}: tolerance = {shown!r} is not a finite number >= 0; give the allowed error as a "
            f"fraction of the bounding-box diagonal (default {DEFAULT_TOLERANCE:g})."
        )
    return float(tolerance)


@dataclass(frozen=True)
class FrameError:
    """One frame's displacement error between Blender and vblend.

    max_error is infinite where a distance is NaN; max_error_relative is None
    where undefined (zero diagonal, or a non-finite error).
    """

    frame: int
    max_error: float
    mean_error: float
    rms_error: float
    worst_vertex: int
    max_error_relative: float | None

    def to_dict(self) -> dict:
        """Strict-JSON values (non-finite numbers as None)."""
        values = asdict(self)
        for key in ("max_error", "mean_error", "rms_error"):
            values[key] = finite_or_none(values[key])
        return values


def displacements(reference: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """(V,) float32 distance of each vertex. reference, candidate : (V, 3) float32.

    Float32 throughout (verify's per-frame cost: 1.3 ms instead of 6 at 500k):
    two float32 coordinates differ exactly to half an ulp, and the squares sum
    to within an ulp of the float64 sum. A square overflows float32 past a
    distance of 1.8e19; those rows (infinite where the difference is finite)
    are summed again in float64, so an error of 1e20 reads as 1e20. Distances
    below about 1e-19 (squares under float32's range) lose digits or read as
    0, far below any tolerance.
    """
    diff = np.subtract(candidate, reference, dtype=np.float32)
    # Column by column: 3x faster than einsum("ij,ij->i"), whose inner loop is 3 long.
    with np.errstate(over="ignore", invalid="ignore"):  # overflowed squares are summed again below
        squares = np.multiply(diff[:, 0], diff[:, 0])
        term = np.empty_like(squares)
        for axis in (1, 2):
            squares += np.multiply(diff[:, axis], diff[:, axis], out=term)
    distances = np.sqrt(squares, out=squares)
    if distances.size and not np.isfinite(distances.max()):  # NaN, infinity or an overflowed square somewhere
        overflowed = np.flatnonzero(np.isinf(distances) & np.isfinite(diff).all(axis=1))
        if overflowed.size:
            wide = diff[overflowed].astype(np.float64)
            distances[overflowed] = np.sqrt(np.einsum("ij,ij->i", wide, wide))  # past 3.4e38 still infinite
    return distances


def frame_error(
    frame: int, reference: np.ndarray, candidate: np.ndarray, diagonal: float, distances: np.ndarray | None = None
) -> FrameError:
    """
    reference, candidate : (V, 3) float32 positions of the same vertices
    distances            : (V,) float, `displacements` of the two if already computed
    """
    d = displacements(reference, candidate) if distances is None else distances
    if d.size == 0:
        return FrameError(frame, 0.0, 0.0, 0.0, -1, 0.0)
    worst, max_error = worst_distance(d)  # NaN anywhere is a failure, never a pass
    relative = relative_error(max_error, diagonal)[0]
    mean = float(d.mean(dtype=np.float64))
    # Squares in float64: float32 ones overflow past about 1.8e19 (coordinates past 1e26).
    rms = float(np.sqrt(np.einsum("i,i->", d, d, dtype=np.float64) / d.size))
    return FrameError(frame, max_error, mean, rms, worst, relative)


@dataclass(frozen=True)
class VerifyReport:
    """The result of `vblend.verify`; `to_dict` is the JSON report's schema."""

    object_name: str
    modifiers: tuple[str, ...]
    vertex_count: int
    diagonal: float
    tolerance: float
    allowed_error: float
    frames: tuple[FrameError, ...]
    ignored_groups: tuple[dict, ...] = field(default_factory=tuple)
    # Modifiers after the armatures, turned off while comparing (they do not change the armature's result).
    modifiers_not_compared: tuple[str, ...] = ()
    # Per Preserve Volume modifier: {"modifier", "vertices" (count), "first_vertices", "order_read"} of the
    # vertices whose result could depend on the order they joined their groups (vblend_addon/dq_order.py);
    # order_read: that order was read from the mesh, so they are reproduced as Blender adds them.
    preserve_volume_order: tuple[dict, ...] = ()
    # (V,) float32, each vertex's worst error over the frames (for the heatmap; not in the JSON).
    vertex_max_error: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def max_error(self) -> float:
        return max((f.max_error for f in self.frames), default=0.0)

    @property
    def max_error_relative(self) -> float | None:
        """max_error / diagonal; None where undefined (`relative_error_undefined` says why)."""
        return relative_error(self.max_error, self.diagonal)[0]

    @property
    def relative_error_undefined(self) -> str | None:
        return relative_error(self.max_error, self.diagonal)[1]

    @property
    def allowed_error_basis(self) -> str:
        """What set the allowed error: the tolerance, or the float32 floor (always so on a zero diagonal)."""
        by_tolerance = self.diagonal > 0 and self.tolerance * self.diagonal >= self.allowed_error
        return "tolerance x diagonal" if by_tolerance else "float32 floor"

    @property
    def worst_frame(self) -> FrameError | None:
        return max(self.frames, key=lambda f: f.max_error, default=None)

    @property
    def passed(self) -> bool:
        return bool(self.frames) and self.max_error <= self.allowed_error

    def to_dict(self) -> dict:
        worst = self.worst_frame
        return {
            "object": self.object_name,
            "modifiers": list(self.modifiers),
            "vertex_count": self.vertex_count,
            "diagonal": finite_or_none(self.diagonal),
            "tolerance": finite_or_none(self.tolerance),
            "allowed_error": finite_or_none(self.allowed_error),
            "allowed_error_basis": self.allowed_error_basis,
            "max_error": finite_or_none(self.max_error),
            "max_error_relative": self.max_error_relative,
            "relative_error_undefined": self.relative_error_undefined,
            "worst_frame": worst.frame if worst else None,
            "passed": self.passed,
            "ignored_groups": list(self.ignored_groups),
            "modifiers_not_compared": list(self.modifiers_not_compared),
            "preserve_volume_order": list(self.preserve_volume_order),
            "frames": [f.to_dict() for f in self.frames],
        }

    def summary(self) -> str:
        verdict = "passed" if self.passed else "FAILED"
        worst = self.worst_frame
        where = f" (frame {worst.frame}, vertex {worst.worst_vertex})" if worst else ""
        error = f"{self.max_error:.3g}" if math.isfinite(self.max_error) else "not finite (NaN or infinite positions)"
        head = f"verify {verdict} on '{self.object_name}': {len(self.frames)} frames, max error {error}{where}"
        if self.relative_error_undefined == ZERO_DIAGONAL:
            return (
                f"{head}; the {ZERO_DIAGONAL} (one vertex, or all at one point), so it is judged against the "
                f"absolute float32 floor {self.allowed_error:.3g} ({FLOAT32_ULPS} float32 epsilons of the largest "
                "coordinate)"
            )
        relative = "" if self.max_error_relative is None else f" = {self.max_error_relative:.3g} of the diagonal"
        return f"{head}{relative}, allowed {self.allowed_error:.3g}{self._order_note()}"

    def _order_note(self) -> str:
        """Names the vertices a Preserve Volume mismatch could come from, if any."""
        notes = [
            f"{entry['vertices']} vertices of {entry['modifier']} (first: "
            f"{', '.join(str(v) for v in entry['first_vertices'][:5])})"
            for entry in self.preserve_volume_order
            if entry["vertices"] and not entry.get("order_read")
        ]
        if not notes:
            return ""
        return (
            "; with Preserve Volume, " + ", ".join(notes) + " blend 3 bones whose quaternions are more than "
            "90 degrees apart in an odd number of pairs, so Blender's result depends on the order each vertex "
            "joined its groups, which vblend could not read from the mesh (it added them in group order)"
        )


def build_report(
    object_name: str,
    modifiers: tuple[str, ...],
    rest_positions: np.ndarray,
    frames: list[FrameError],
    tolerance: float,
    ignored_groups: list[dict],
    max_abs_coordinate: float,
    vertex_max_error: np.ndarray | None = None,
) -> VerifyReport:
    """
    rest_positions     : (V, 3) float32, the undeformed mesh that sets the diagonal
    max_abs_coordinate : the largest |coordinate| seen in any compared frame
    """
    diagonal = bounding_diagonal(rest_positions)
    return VerifyReport(
        object_name=object_name,
        modifiers=tuple(modifiers),
        vertex_count=int(len(rest_positions)),
        diagonal=diagonal,
        tolerance=tolerance,
        allowed_error=allowed_error(diagonal, max_abs_coordinate, tolerance),
        frames=tuple(frames),
        ignored_groups=tuple(ignored_groups),
        vertex_max_error=vertex_max_error,
    )
