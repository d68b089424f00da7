"""How the NPZ stores its ``positions``: FLOAT32 as baked, FLOAT16, or INT16 quantized per frame and axis.

The encodings (`frames.py`'s schema ``vblend-frames/2`` names them in ``positions_encoding``;
FLOAT32 archives stay ``vblend-frames/1``, byte for byte as before):

FLOAT32  positions (N, V, 3) float32, the baked keys exactly. Error 0.
FLOAT16  positions (N, V, 3) float16, each value rounded to nearest. Error at most half a
         float16 step at the value: ``|x| * 2**-11`` (``2**-25`` in float16's subnormals).
         Refused when a value is past float16's largest, 65504. Half the bytes.
INT16    positions (N, V, 3) int16 and ``positions_min``/``positions_max`` (N, 3) float64,
         each frame's own per-axis bounds; a value decodes as
         ``min + (q + 32768) * (max - min) / 65535`` (float64, then float32).
         Error at most half a step of its frame and axis, ``(max - min) / 131070``, plus
         float32's rounding of the decoded value (``|x| * 2**-24``). Half the bytes,
         plus 48 bytes a frame. Per-frame bounds, not one box for the clip: a character
         walking 20 m keeps its own size's steps on every frame (a clip-wide box
         would make every step as coarse as the walk's length), for 0.05 % more bytes
         at 30,000 vertices.

`encode_positions` also measures what it wrote: it decodes and compares, so the
export report's worst error is the file's, not a formula's (`Precision`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import UnsupportedFeatureError

__all__ = ["PRECISIONS", "Precision", "decode_positions", "encode_positions", "ENCODING_KEYS"]

PRECISIONS = ("FLOAT32", "FLOAT16", "INT16")
# The archive members an encoding adds beside ``positions`` (besides ``positions_encoding``).
ENCODING_KEYS = ("positions_encoding", "positions_min", "positions_max")

_INT16_STEPS = 65535  # q + 32768 in 0..65535
_FLOAT16_MAX = float(np.finfo(np.float16).max)


@dataclass(frozen=True)
class Precision:
    """What an encoding of the positions costs: its worst decode error and the bound it stays within.

    diagonal : the bounding-box diagonal of every frame's positions together (the clip's extent),
               the length the errors are stated relative to
    """

    encoding: str
    worst_error: float  # the largest |decoded - baked| over every frame, vertex and axis
    bound: float  # the encoding's own bound on it (module docstring)
    diagonal: float

    def report(self) -> dict:
        """The export report's ``npz_precision`` (docs/reports.md)."""
        relative = (lambda value: value / self.diagonal) if self.diagonal > 0 else (lambda value: 0.0 if value == 0 else None)
        return {
            "encoding": self.encoding,
            "worst_error": self.worst_error,
            "worst_error_relative": relative(self.worst_error),
            "bound": self.bound,
            "bound_relative": relative(self.bound),
            "diagonal": self.diagonal,
        }


def encode_positions(
    positions: np.ndarray, encoding: str, object_name: str = "", frames: np.ndarray | None = None
) -> tuple[dict[str, np.ndarray], Precision]:
    """The archive members for ``positions`` in ``encoding``, and what the encoding costs.

    positions : (N, V, 3) float32, the baked frames; frames : (N,) int, their Blender frames (for messages)
    Returns ({"positions": ..., and for FLOAT16/INT16 "positions_encoding", INT16 "positions_min"/"positions_max"},
    Precision). UnsupportedFeatureError, naming ``object_name``, for a value FLOAT16 or INT16 cannot hold.
    """
    if encoding not in PRECISIONS:
        raise ValueError(f"unknown NPZ precision '{encoding}'; known: {', '.join(PRECISIONS)}.")
    positions = np.asarray(positions)
    diagonal = _diagonal(positions)
    if encoding == "FLOAT32":
        return {"positions": positions}, Precision("FLOAT32", 0.0, 0.0, diagonal)
    _require_finite(positions, encoding, object_name, frames)
    if encoding == "FLOAT16":
        largest = float(np.abs(positions).max(initial=0.0))
        if largest > _FLOAT16_MAX:
            raise UnsupportedFeatureError(
                f"Mesh '{object_name}': a baked position is {largest:g} from the origin, past float16's largest value "
                f"{_FLOAT16_MAX:g}, so --npz-precision FLOAT16 cannot hold it; use INT16 (bounds per frame) or FLOAT32."
            )
        encoded = np.empty(positions.shape, np.float16)
        worst = 0.0
        for f in range(positions.shape[0]):  # a frame at a time: no (N, V, 3) temporary
            encoded[f] = positions[f]
            worst = max(worst, float(np.abs(encoded[f].astype(np.float64) - positions[f]).max(initial=0.0)))
        bound = max(largest * 2.0**-11, 2.0**-25) if positions.size else 0.0
        members = {"positions": encoded, "positions_encoding": np.array("FLOAT16")}
        return members, Precision("FLOAT16", worst, bound, diagonal)
    frames = positions.shape[0]
    low = np.zeros((frames, 3), np.float64)
    high = np.zeros((frames, 3), np.float64)
    encoded = np.empty(positions.shape, np.int16)
    worst = bound = 0.0
    for f in range(frames):
        frame = positions[f].astype(np.float64)
        if frame.shape[0]:
            low[f], high[f] = frame.min(axis=0), frame.max(axis=0)
        span = high[f] - low[f]
        scale = np.divide(_INT16_STEPS, span, out=np.zeros(3), where=span > 0)
        steps = np.rint((frame - low[f]) * scale)
        encoded[f] = (np.clip(steps, 0, _INT16_STEPS) - 32768).astype(np.int16)
        decoded = _decode_frame(encoded[f], low[f], high[f])
        worst = max(worst, float(np.abs(decoded.astype(np.float64) - positions[f]).max(initial=0.0)))  # exact
        magnitude = np.maximum(np.abs(low[f]), np.abs(high[f]))
        bound = max(bound, float((span / (2 * _INT16_STEPS) + magnitude * 2.0**-24).max()))
    members = {
        "positions": encoded,
        "positions_encoding": np.array("INT16"),
        "positions_min": low,
        "positions_max": high,
    }
    return members, Precision("INT16", worst, bound, diagonal)


def decode_positions(members: dict[str, np.ndarray]) -> tuple[np.ndarray, str]:
    """(positions (N, V, 3) float32, encoding) from an archive's members (`encode_positions`' keys).

    ValueError saying what is wrong with members that do not form an encoding (`load_frames` words it).
    """
    encoded = members["positions"]
    encoding = str(members["positions_encoding"]) if "positions_encoding" in members else "FLOAT32"
    if encoding not in PRECISIONS:
        raise ValueError(f"positions_encoding '{encoding}' is none of {', '.join(PRECISIONS)}")
    if encoding == "FLOAT32":
        return encoded, encoding  # (BakedFrames checks its shape and dtype, as for version 1)
    expected = {"FLOAT16": np.float16, "INT16": np.int16}[encoding]
    if encoded.dtype != expected or encoded.ndim != 3 or encoded.shape[2] != 3:
        raise ValueError(f"{encoding} positions must be (N, V, 3) {np.dtype(expected).name}, got {encoded.shape} {encoded.dtype}")
    if encoding == "FLOAT16":
        return encoded.astype(np.float32), encoding
    low, high = members.get("positions_min"), members.get("positions_max")
    shape = (encoded.shape[0], 3)
    for key, bounds in (("positions_min", low), ("positions_max", high)):
        if bounds is None or bounds.shape != shape or bounds.dtype != np.float64 or not np.all(np.isfinite(bounds)):
            got = "missing" if bounds is None else f"{bounds.shape} {bounds.dtype}"
            raise ValueError(f"INT16 positions need {key} {shape} float64, finite; got {got}")
    if np.any(high < low):
        raise ValueError("INT16 positions: positions_max is below positions_min")
    decoded = np.empty(encoded.shape, np.float32)
    for f in range(encoded.shape[0]):
        decoded[f] = _decode_frame(encoded[f], low[f], high[f])
    return decoded, encoding


def _decode_frame(encoded: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(V, 3) float32 from one frame's (V, 3) int16 and its (3,) float64 bounds."""
    return (low + (encoded.astype(np.float64) + 32768) * ((high - low) / _INT16_STEPS)).astype(np.float32)


def _diagonal(positions: np.ndarray) -> float:
    """The bounding-box diagonal of the finite positions of every frame, float64; 0 for none."""
    if positions.size == 0:
        return 0.0
    low, high = positions.min(axis=(0, 1)).astype(np.float64), positions.max(axis=(0, 1)).astype(np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):  # (FLOAT32 keeps what it is given)
        finite = [frame[np.isfinite(frame).all(axis=1)] for frame in positions]
        finite = [frame for frame in finite if frame.shape[0]]
        if not finite:
            return 0.0
        low = np.min([frame.min(axis=0) for frame in finite], axis=0).astype(np.float64)
        high = np.max([frame.max(axis=0) for frame in finite], axis=0).astype(np.float64)
    return float(np.linalg.norm(high - low))


def _require_finite(positions: np.ndarray, encoding: str, object_name: str, frames) -> None:
    bad = ~np.isfinite(positions).all(axis=(1, 2))
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        which = f"baked frame {int(frames[first])}" if frames is not None else f"frame {first} (in archive order)"
        raise UnsupportedFeatureError(
            f"Mesh '{object_name}': {which} has a position that "
            f"is not a finite number, which --npz-precision {encoding} cannot encode; export FLOAT32, or bake again."
        )
