"""Baked frames as arrays, and the NPZ archive that carries them.

Letters in shapes: N frames, V vertices, B bones, K influences per vertex,
S palette subsets, L palette slots. Matrix convention (as mathutils): column
vectors, a point p maps to ``M @ p``; matrices are stored row-major.

NPZ schema (``vblend-frames``, version 1, or 2 when ``positions`` is encoded),
one array per key, readable with ``numpy.load(path, allow_pickle=False)``:

Always present
    schema          () str, ``"vblend-frames/1"``: positions float32 (the
                    default, byte for byte what earlier versions wrote);
                    ``"vblend-frames/2"``: positions encoded as
                    ``positions_encoding`` says (a version-1 reader refuses it
                    by its schema instead of misreading it)
    object_name     () str, the mesh object the frames were baked from
    frames          (N,) int32, the scene frame of each baked frame, ascending
    positions       (N, V, 3) float32, mesh-local vertex positions at each
                    frame (Blender's deformation, shape keys and armature);
                    version 2: float16 or int16 (`load_frames` decodes them
                    to float32)

Version 2 only (vblend_addon/frame_precision.py: the formulas and bounds)
    positions_encoding  () str, ``"FLOAT16"`` or ``"INT16"``
    positions_min   (N, 3) float64, INT16: each frame's per-axis minimum
    positions_max   (N, 3) float64, INT16: each frame's per-axis maximum; a
                    value decodes as ``min + (q + 32768) * (max - min) / 65535``
    rest_positions  (V, 3) float32, the armature's input the frames were
                    skinned from: the Basis (reference) shape key, or, when
                    modifiers before the armature or the user's shape keys
                    moved it the same way on every baked frame, that moved
                    shape (``rest_moved_by`` then names what moved it)
    bone_names      (B,) str, ``"<armature>/<bone>"`` for every deform bone of
                    every armature that deforms the mesh, in stack order
    bone_matrices   (N, B, 4, 4) float32, each bone's skinning matrix in the
                    mesh's local space at each frame:
                    ``inv(mesh.matrix_world) @ arm.matrix_world @ pose_bone.matrix
                    @ inv(bone.matrix_local) @ inv(arm.matrix_world) @ mesh.matrix_world``
                    (so ``M @ rest`` is where the bone alone would put a vertex)

Optional (written once ``limit_influences`` / the palette builder have run;
a loader must accept their absence)
    blend_indices   (V, K) int32, bone index per influence slot (into bone_names)
    blend_weights   (V, K - 1) float32, the explicit D3D weights; the last is
                    ``1 - sum``
    packed_indices  (V,) uint32, the D3DCOLOR-packed indices (index0 in bits 0-7)
    palette         (S, L) int32, the bones of each palette subset, -1 unused
    subset_remaps   (S, B) int32, bone -> palette slot per subset, -1 absent
    face_subsets    (F,) int32, the subset each face belongs to

Provenance (written by exports of bakes that recorded it; a loader must accept
their absence)
    frames_source   (A,) str, per armature that deformed the frames, the
                    fingerprint of the weights and faces they were baked from
                    (vblend_addon/provenance.py)
    stream_source   () str, with the blend stream: the fingerprint of the
                    weights and faces it was capped to; with one armature it
                    equals ``frames_source[0]``, else the frames were baked
                    from other weights and `load_frames` refuses the archive
    rest_moved_by   (M,) str, what moved the vertices before the armature, the
                    same on every frame (``"modifier 'Displace'"``, ``"shape
                    key 'Smile'"``): ``rest_positions`` is the moved shape
    rest_varies_by  (M,) str, the same, but moving them differently per frame:
                    no single rest reproduces the frames, ``rest_positions``
                    is the Basis
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field, replace
from typing import BinaryIO

import numpy as np

from .errors import InvalidRigError, UnsupportedFeatureError
from .frame_precision import ENCODING_KEYS, PRECISIONS, Precision, decode_positions, encode_positions

__all__ = ["SCHEMA", "SCHEMA_ENCODED", "OPTIONAL_KEYS", "PROVENANCE_KEYS", "BakedFrames", "only_frames", "save_frames", "load_frames"]

SCHEMA = "vblend-frames/1"
SCHEMA_ENCODED = "vblend-frames/2"  # positions as FLOAT16 or INT16 (positions_encoding)

# Optional arrays: key -> (ndim, dtype).
OPTIONAL_KEYS: dict[str, tuple[int, type]] = {
    "blend_indices": (2, np.int32),
    "blend_weights": (2, np.float32),
    "packed_indices": (1, np.uint32),
    "palette": (2, np.int32),
    "subset_remaps": (2, np.int32),
    "face_subsets": (1, np.int32),
}
# Provenance arrays, all str: key -> ndim.
PROVENANCE_KEYS: dict[str, int] = {"frames_source": 1, "stream_source": 0, "rest_moved_by": 1, "rest_varies_by": 1}


@dataclass(frozen=True, eq=False)
class BakedFrames:
    """The baked frames of one mesh; see the module docstring for every array."""

    object_name: str
    frames: np.ndarray
    positions: np.ndarray
    rest_positions: np.ndarray
    bone_names: tuple[str, ...]
    bone_matrices: np.ndarray
    optional: dict[str, np.ndarray] = field(default_factory=dict)
    provenance: dict[str, np.ndarray] = field(default_factory=dict)
    precision: str = "FLOAT32"  # how the archive it was loaded from stored positions (frame_precision.PRECISIONS)

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got '{self.precision}'.")
        n = self.frames.shape[0] if self.frames.ndim == 1 else -1
        if self.frames.ndim != 1 or self.frames.dtype != np.int32:
            raise ValueError(f"frames must be (N,) int32, got {self.frames.shape} {self.frames.dtype}.")
        if np.any(np.diff(self.frames) <= 0):
            raise ValueError("frames must be strictly ascending.")
        if self.positions.dtype != np.float32 or self.positions.ndim != 3 or self.positions.shape[0] != n \
                or self.positions.shape[2] != 3:
            raise ValueError(f"positions must be ({n}, V, 3) float32, got {self.positions.shape} {self.positions.dtype}.")
        v = self.positions.shape[1]
        if self.rest_positions.shape != (v, 3) or self.rest_positions.dtype != np.float32:
            raise ValueError(f"rest_positions must be ({v}, 3) float32, got {self.rest_positions.shape}.")
        b = len(self.bone_names)
        if self.bone_matrices.shape != (n, b, 4, 4) or self.bone_matrices.dtype != np.float32:
            raise ValueError(f"bone_matrices must be ({n}, {b}, 4, 4) float32, got {self.bone_matrices.shape}.")
        for key, array in self.optional.items():
            if key not in OPTIONAL_KEYS:
                raise ValueError(f"unknown optional array '{key}'; known: {', '.join(OPTIONAL_KEYS)}.")
            ndim, dtype = OPTIONAL_KEYS[key]
            if array.ndim != ndim or array.dtype != dtype:
                raise ValueError(f"{key} must be {ndim}-D {np.dtype(dtype).name}, got {array.shape} {array.dtype}.")
        for key, array in self.provenance.items():
            if key not in PROVENANCE_KEYS:
                raise ValueError(f"unknown provenance array '{key}'; known: {', '.join(PROVENANCE_KEYS)}.")
            if array.ndim != PROVENANCE_KEYS[key] or array.dtype.kind != "U":
                raise ValueError(f"{key} must be {PROVENANCE_KEYS[key]}-D str, got {array.shape} {array.dtype}.")
        sources = self.provenance.get("frames_source")
        stream = self.provenance.get("stream_source")
        if stream is not None and "blend_indices" in self.optional and sources is not None and sources.size == 1 \
                and str(stream) != str(sources[0]):
            raise ValueError(
                "its blend stream was capped from other weights than its frames were baked from (stream_source "
                "differs from frames_source): the frames are stale; rebake after Limit and export again."
            )

    @property
    def frame_count(self) -> int:
        return int(self.frames.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.positions.shape[1])


def only_frames(baked: BakedFrames, clip: tuple[int, int]) -> BakedFrames:
    """The frames of ``baked`` from ``clip``'s first to its last Blender frame (both included), all else as it is."""
    keep = (baked.frames >= clip[0]) & (baked.frames <= clip[1])
    return replace(baked, frames=baked.frames[keep], positions=baked.positions[keep], bone_matrices=baked.bone_matrices[keep])


def save_frames(handle: BinaryIO, baked: BakedFrames, precision: str = "FLOAT32") -> Precision:
    """Write the archive to an open binary file, its positions in ``precision``; what that precision cost.

    The caller chose and opened the path; vblend's export hands in a temporary
    file that replaces the target only once complete (operators/files.py).
    UnsupportedFeatureError for positions the precision cannot hold (frame_precision.py).
    """
    encoded, cost = encode_positions(baked.positions, precision, baked.object_name, baked.frames)
    arrays = {
        "schema": np.array(SCHEMA if precision == "FLOAT32" else SCHEMA_ENCODED),
        "object_name": np.array(baked.object_name),
        "frames": baked.frames,
        **encoded,
        "rest_positions": baked.rest_positions,
        "bone_names": np.array(baked.bone_names, dtype=str) if baked.bone_names else np.zeros(0, "<U1"),
        "bone_matrices": baked.bone_matrices,
    }
    arrays.update(baked.optional)
    arrays.update(baked.provenance)
    # What np.savez writes (stored .npy members, zip64), but with the archive closed on failure too:
    # np.savez leaves its ZipFile open when a write fails, and its __del__ later prints a traceback.
    with zipfile.ZipFile(handle, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for key, array in arrays.items():
            with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    return cost


def load_frames(source) -> BakedFrames:
    """Read an archive written by `save_frames`.

    InvalidRigError naming what is missing from a file that is not such an
    archive; UnsupportedFeatureError for another schema version.

    source : a path or an open binary file
    """
    try:
        archive = np.load(source, allow_pickle=False)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as error:  # truncated, a text file, a lone .npy
        raise InvalidRigError(f"not a readable vblend frames archive: {error}") from error
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise InvalidRigError("not a vblend frames archive: a single .npy array, not an .npz archive.")
    with archive:
        keys = set(archive.files)
        required = {"schema", "object_name", "frames", "positions", "rest_positions", "bone_names", "bone_matrices"}
        missing = sorted(required - keys)
        if missing:
            raise InvalidRigError(f"not a vblend frames archive: missing {', '.join(missing)}.")

        def member(key: str) -> np.ndarray:
            try:
                return archive[key]
            except (OSError, EOFError, ValueError, zipfile.BadZipFile) as error:  # a damaged or pickled member
                raise InvalidRigError(f"vblend frames archive: member '{key}' cannot be read: {error}") from error

        schema = str(member("schema"))
        if schema not in (SCHEMA, SCHEMA_ENCODED):
            raise UnsupportedFeatureError(f"unsupported schema '{schema}', expected '{SCHEMA}' or '{SCHEMA_ENCODED}'.")
        names = member("bone_names")
        try:
            # Version 1 has no encoding members: its positions are float32 (whatever else a file adds is not read).
            encoding_keys = [key for key in ENCODING_KEYS if key in keys] if schema == SCHEMA_ENCODED else []
            if schema == SCHEMA_ENCODED and "positions_encoding" not in keys:
                raise ValueError(f"schema '{SCHEMA_ENCODED}' needs positions_encoding, which is missing.")
            positions, precision = decode_positions({key: member(key) for key in ("positions", *encoding_keys)})
            return BakedFrames(
                object_name=str(member("object_name")),
                frames=member("frames"),
                positions=positions,
                rest_positions=member("rest_positions"),
                bone_names=tuple(str(n) for n in np.atleast_1d(names)),
                bone_matrices=member("bone_matrices"),
                optional={key: member(key) for key in OPTIONAL_KEYS if key in keys},
                provenance={key: member(key) for key in PROVENANCE_KEYS if key in keys},
                precision=precision,
            )
        except ValueError as error:  # BakedFrames' own checks of shapes and dtypes
            raise InvalidRigError(f"vblend frames archive: {error}") from error
