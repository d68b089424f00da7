"""Fingerprints of the weights (and faces) that derived data was computed from.

The capped blend stream and the palette table are written once and exported
later; if the artist repaints weights or edits faces in between, they no
longer describe the mesh. Each writer stores a fingerprint of its inputs, and
the exporter recomputes it from what the mesh holds now: a different value
means the data is stale, which the exporter refuses rather than writing a
file whose parts disagree.

The fingerprint is a SHA-256 over, per bone in the given order, the bone's
name, the vertices with a non-zero weight on it (ascending) and those
weights (float32 bits), then the vertex count and optionally the faces. It
can be computed from `Influences` (what the operators hold) or from one
weight row per bone (what a vertex-group read gives), with equal results
for equal weights.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence

import numpy as np

from .influences import Influences

__all__ = ["fingerprint_from_influences", "fingerprint_from_rows"]


class _Fingerprint:
    def __init__(self) -> None:
        self._hash = hashlib.sha256(b"vblend-weights/1")

    def add_bone(self, name: str, vertices: np.ndarray, weights: np.ndarray) -> None:
        """vertices : (n,) ascending vertex ids; weights : (n,) their non-zero weights"""
        encoded = name.encode("utf-8")
        self._hash.update(np.array([len(encoded), vertices.size], np.int64).tobytes())
        self._hash.update(encoded)
        self._hash.update(np.ascontiguousarray(vertices, np.int32).tobytes())
        self._hash.update(np.ascontiguousarray(weights, np.float32).tobytes())

    def finish(self, vertex_count: int, faces: tuple[np.ndarray, np.ndarray] | None) -> str:
        self._hash.update(np.array([vertex_count, faces is not None], np.int64).tobytes())
        if faces is not None:
            face_starts, corner_verts = faces
            self._hash.update(np.ascontiguousarray(face_starts, np.int64).tobytes())
            self._hash.update(np.ascontiguousarray(corner_verts, np.int32).tobytes())
        return self._hash.hexdigest()


def fingerprint_from_influences(
    influences: Influences,
    bone_names: Sequence[str],
    faces: tuple[np.ndarray, np.ndarray] | None = None,
) -> str:
    """The fingerprint of these influences.

    influences : (V, K) bone indices int32 into ``bone_names`` and weights float32
    bone_names : B names, the order the fingerprint visits the bones in
    faces      : (face_starts (F + 1,) int64, corner_verts (C,) int32), or None
    """
    idx, w = influences.bone_indices, influences.weights
    used = (idx >= 0) & (w != 0)
    vertex_of = np.broadcast_to(np.arange(idx.shape[0], dtype=np.int32)[:, None], idx.shape)[used]
    bone_of, weight_of = idx[used], w[used]
    # Stable by bone: row-major flattening already has vertices ascending within each bone.
    order = np.argsort(bone_of, kind="stable")
    bone_of, vertex_of, weight_of = bone_of[order], vertex_of[order], weight_of[order]
    bounds = np.searchsorted(bone_of, np.arange(len(bone_names) + 1))
    digest = _Fingerprint()
    for b, name in enumerate(bone_names):  # one step per bone
        s, e = bounds[b], bounds[b + 1]
        digest.add_bone(name, vertex_of[s:e], weight_of[s:e])
    return digest.finish(influences.vertex_count, faces)


def fingerprint_from_rows(
    row_blocks: Iterable[np.ndarray],
    bone_names: Sequence[str],
    vertex_count: int,
    faces: tuple[np.ndarray, np.ndarray] | None = None,
) -> str:
    """The fingerprint of per-bone weight rows, read a block at a time.

    row_blocks   : (g, V) float32 blocks whose rows, in order, are the weights
                   of ``bone_names`` (0 where a vertex has none)
    vertex_count : V
    faces        : as in `fingerprint_from_influences`
    """
    digest = _Fingerprint()
    names = iter(bone_names)
    for block in row_blocks:
        for row in block:  # one step per bone
            vertices = np.flatnonzero(row != 0)
            digest.add_bone(next(names), vertices, row[vertices])
    return digest.finish(vertex_count, faces)
