"""Which vertices' Preserve Volume result could depend on the order of their weights.

Blender adds a vertex's dual quaternions in the order the vertex joined its
groups (its weight list), flipping each one whose real part has a negative
dot product with the running sum (add_weighted_dq_dq_pivot). vblend adds them
in group-index order, because the Python API has no bulk reader of that list.

The order cannot matter when the signs of the dot products between the real
parts of a vertex's bones are consistent: when some choice of sign per bone
makes every pair's dot product non-negative (a balanced signed graph: every
triple of bones has an even number of negative pairs). Then, in any order,
the running sum stays plus or minus the same sum, the same transform. So a
vertex can depend on the order only when three of its bones have an odd
number of pairs more than 90 degrees apart in quaternion space (for example
bones turned 0, 100 and 200 degrees): `order_sensitive_vertices` finds those,
frame by frame. Two-bone vertices never do.
"""

from __future__ import annotations

import numpy as np

from .influences import Influences
from .skinning import BLENDER_MIN_CONTRIB

__all__ = ["order_sensitive_vertices"]


def order_sensitive_vertices(influences: Influences, quaternions: np.ndarray) -> np.ndarray:
    """(V,) bool: the vertices whose dual-quaternion sum may depend on the order of their weights.

    influences  : (V, K) over the B bones the quaternions belong to
    quaternions : (B, 4) float64, each bone's real part (w, x, y, z) as Blender builds it
    """
    idx, w = influences.bone_indices, influences.weights
    used = (w != 0) & (idx >= 0)
    candidates = (used.sum(axis=1) >= 3) & (influences.totals() > BLENDER_MIN_CONTRIB)
    if not candidates.any():
        return candidates
    rows = np.flatnonzero(candidates)
    idx, used = idx[rows], used[rows]
    opposed = (np.asarray(quaternions, np.float64) @ np.asarray(quaternions, np.float64).T) < 0  # (B, B)
    safe = np.maximum(idx, 0)
    k = idx.shape[1]
    # Each slot pair's "more than 90 degrees apart", over all candidate vertices at once.
    pair = {(j, m): opposed[safe[:, j], safe[:, m]] for j in range(k) for m in range(j + 1, k)}
    unbalanced = np.zeros(rows.size, bool)
    for a in range(k):  # K^3 / 6 slot triples
        for b in range(a + 1, k):
            for c in range(b + 1, k):
                odd = pair[a, b] ^ pair[b, c] ^ pair[a, c]
                unbalanced |= used[:, a] & used[:, b] & used[:, c] & odd
    apart = unbalanced
    out = np.zeros(influences.vertex_count, bool)
    out[rows[apart]] = True
    return out
