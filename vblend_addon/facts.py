"""The artist panel's weight facts, computed from a mesh's weights (the panel caches and draws them).

Letters in shapes: V vertices, G deforming vertex groups, F faces, C face corners.
"""

from __future__ import annotations

import numpy as np

from .errors import VBlendError
from .influences import MAX_WEIGHT, influences_from_dense
from .palette import partition_palette
from .profiles import CUSTOM_ID, effective_palette_size, list_profiles
from .skinning import BLENDER_MIN_CONTRIB

__all__ = ["NORMALIZED_TOLERANCE", "TOO_BIG_FACES", "weight_facts", "weight_facts_from_entries", "subsets_per_profile"]

# |sum - 1| above this counts a weighted vertex as unnormalized.
NORMALIZED_TOLERANCE = 1e-4
# `subsets_per_profile`'s entry for a profile whose palette some face does not fit without Fit Faces.
TOO_BIG_FACES = "faces need more bones (Fit Faces)"


def weight_facts(weights: np.ndarray) -> tuple[tuple[int, ...], int, int, int]:
    """(histogram, unnormalized, undeformed, invalid) of deforming weights.

    weights : (V, G) float32, one column per deforming group, 0 = not in it
    returns : histogram[k] = vertices with exactly k non-zero weights (k = 0 .. max found);
              the counts of weighted vertices whose total is off 1 by more than
              `NORMALIZED_TOLERANCE`, of vertices Blender leaves undeformed (total at most
              `BLENDER_MIN_CONTRIB`), and of vertices with a NaN, infinite, negative or
              too large (above `MAX_WEIGHT`) weight
    """
    weights = np.asarray(weights, np.float32)
    finite = np.isfinite(weights)
    invalid_rows = ~finite.all(axis=1) | (weights < 0).any(axis=1) | (weights > MAX_WEIGHT).any(axis=1)
    counts = np.count_nonzero(weights, axis=1)
    histogram = np.bincount(counts, minlength=1) if counts.size else np.zeros(1, np.int64)
    totals = np.where(finite, weights, 0).sum(axis=1, dtype=np.float32)
    weighted = counts > 0
    unnormalized = weighted & (np.abs(totals - 1) > NORMALIZED_TOLERANCE) & ~invalid_rows
    undeformed = ~(totals > BLENDER_MIN_CONTRIB)
    return (
        tuple(int(n) for n in histogram),
        int(unnormalized.sum()),
        int(undeformed.sum()),
        int(invalid_rows.sum()),
    )


def weight_facts_from_entries(
    vertex_count: int, vertices: np.ndarray, weights: np.ndarray
) -> tuple[tuple[int, ...], int, int, int]:
    """`weight_facts` from each vertex's stored weights alone (no (V, G) array: the panel's live counts).

    vertex_count : V
    vertices     : (N,) int32, each stored weight's vertex, ascending (a vertex's weights in Blender's order)
    weights      : (N,) float32, the deforming groups' weights; 0 for a member with weight 0
    returns      : as `weight_facts` of the dense weights; a vertex's total is summed in its stored order
    """
    vertices = np.asarray(vertices, np.int64)
    per_vertex = np.bincount(vertices, minlength=vertex_count) if vertices.size else np.zeros(vertex_count, np.int64)
    slots = int(per_vertex.max()) if per_vertex.size else 0
    # (V, K): each vertex's weights in its first slots, zeros after (zeros count as no weight).
    compact = np.zeros((vertex_count, max(slots, 1)), np.float32)
    if vertices.size:
        starts = np.concatenate(([0], np.cumsum(per_vertex)[:-1]))
        compact[vertices, np.arange(vertices.size) - starts[vertices]] = weights
    return weight_facts(compact)


def subsets_per_profile(
    face_starts: np.ndarray, corner_verts: np.ndarray, weights: np.ndarray
) -> tuple[tuple[str, int | str], ...]:
    """Draw calls each fixed profile would need for these weights (no face fitting).

    face_starts  : (F + 1,) int64, face f's corners are ``face_starts[f]:face_starts[f + 1]``
    corner_verts : (C,) int32, the vertex of each corner
    weights      : (V, G) float32 finite, non-negative deforming weights
    returns      : (profile id, subset count, or `TOO_BIG_FACES`) per profile but CUSTOM
    """
    influences = influences_from_dense(weights)
    found = []
    for profile in list_profiles():
        if profile.id == CUSTOM_ID:
            continue
        try:
            size = effective_palette_size(profile, blend_normals=False)
            partition = partition_palette(face_starts, corner_verts, influences, size, bone_count=weights.shape[1])
            found.append((profile.id, int(partition.subset_count)))
        except VBlendError:
            found.append((profile.id, TOO_BIG_FACES))
    return tuple(found)
