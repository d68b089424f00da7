"""Procedural skinned meshes for the palette benchmarks (numpy only).

`grid_rig` builds a triangulated n x n grid over a g x g lattice of bones,
each vertex weighted to its k nearest bones by inverse distance: smooth
weights like a painted rig, at any size.
"""

from __future__ import annotations

import numpy as np

from vblend_addon.influences import Influences


def grid_rig(quads: int, bone_grid: int, k: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray, Influences, int]:
    """A (quads x quads) grid split into 2 * quads**2 triangles.

    returns : positions (V, 3) float32, face_starts (F + 1,) int64,
              corner_verts (C,) int32, influences (V, k), bone count B
    """
    side = quads + 1
    u, v = np.meshgrid(np.linspace(0.0, 1.0, side), np.linspace(0.0, 1.0, side), indexing="ij")
    positions = np.stack([u.ravel(), v.ravel(), np.zeros(side * side)], axis=1).astype(np.float32)
    a = (np.arange(quads)[:, None] * side + np.arange(quads)[None, :]).ravel()
    tris = np.stack([a, a + side, a + side + 1, a, a + side + 1, a + 1], axis=1).reshape(-1, 3)
    corner_verts = tris.ravel().astype(np.int32)
    face_starts = np.arange(0, corner_verts.size + 1, 3, dtype=np.int64)
    # Bone heads on a lattice; weights fall off with distance.
    centres = (np.arange(bone_grid) + 0.5) / bone_grid
    bu, bv = np.meshgrid(centres, centres, indexing="ij")
    heads = np.stack([bu.ravel(), bv.ravel()], axis=1)
    cell = np.clip((positions[:, :2] * bone_grid).astype(np.int64), 0, bone_grid - 1)
    # The k <= 4 nearest bones lie among the 3x3 cells around the vertex's cell.
    offsets = np.stack(np.meshgrid(np.arange(-1, 2), np.arange(-1, 2), indexing="ij"), -1).reshape(-1, 2)
    nb = np.clip(cell[:, None, :] + offsets[None], 0, bone_grid - 1)
    ids = nb[..., 0] * bone_grid + nb[..., 1]
    dist = np.linalg.norm(heads[ids] - positions[:, None, :2], axis=2)
    # Clipping repeats border cells: keep each bone's first occurrence only.
    dist = np.where(
        np.arange(ids.shape[1])[None] == np.argmax(ids[:, :, None] == ids[:, None, :], axis=2), dist, np.inf
    )
    pick = np.argsort(dist, axis=1, kind="stable")[:, :k]
    bones = np.take_along_axis(ids, pick, axis=1)
    inv = 1.0 / (np.take_along_axis(dist, pick, axis=1) + 1e-3)
    weights = (inv / inv.sum(axis=1, keepdims=True)).astype(np.float32)
    order = np.argsort(-weights, axis=1, kind="stable")
    bones = np.take_along_axis(bones, order, axis=1).astype(np.int32)
    weights = np.take_along_axis(weights, order, axis=1)
    return positions, face_starts, corner_verts, Influences(bones, weights), bone_grid * bone_grid


def limb_rig(
    rings: int, sides: int, bone_count: int, k: int = 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Influences, int]:
    """A closed-ring tube along +Z, triangulated, skinned to a chain of bones.

    The shape of the issue's measurement (an 11k-vertex character with 93
    bones): a long limb-like surface whose weights blend neighbouring bones
    of a chain, k per vertex, falling off with the distance to each bone's
    centre. Rings are spaced evenly over the chain's length.

    returns : positions (V, 3) float32, face_starts (F + 1,) int64,
              corner_verts (C,) int32, influences (V, k), bone count B
    """
    z = np.linspace(0.0, 1.0, rings)
    angle = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring_z, ring_angle = np.meshgrid(z, angle, indexing="ij")
    positions = np.stack([0.05 * np.cos(ring_angle), 0.05 * np.sin(ring_angle), ring_z], axis=-1)
    positions = positions.reshape(-1, 3).astype(np.float32)
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(sides), indexing="ij")
    a = (r * sides + s).ravel()
    b = (r * sides + (s + 1) % sides).ravel()
    tris = np.stack([a, b, b + sides, a, b + sides, a + sides], axis=1).reshape(-1, 3)
    corner_verts = tris.ravel().astype(np.int32)
    face_starts = np.arange(0, corner_verts.size + 1, 3, dtype=np.int64)
    # The k bones whose centres are nearest each ring, Gaussian falloff.
    t = positions[:, 2].astype(np.float64) * bone_count - 0.5
    first = np.clip(np.floor(t).astype(np.int64) - (k // 2 - 1), 0, bone_count - k)
    bones = first[:, None] + np.arange(k)[None, :]
    weights = np.exp(-((np.abs(bones - t[:, None]) / 1.25) ** 2))
    weights /= weights.sum(axis=1, keepdims=True)
    return positions, face_starts, corner_verts, Influences(bones.astype(np.int32), weights.astype(np.float32)), bone_count
