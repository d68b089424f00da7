"""Capping each vertex at K <= 4 bone influences, Direct3D 8 style.

Letters in shapes: V vertices, B bones, K influences per vertex, P poses.
Matrix convention (as mathutils): column vectors, a point p maps to ``M @ p``;
a (P, B, 3, 4) pose stack holds the top three rows of each bone's deform
matrix in each pose.

Direct3D 8 vertex blending stores K - 1 weights per vertex and derives the last
one as ``1 - sum`` (D3DFVF_XYZB1..B3). `CappedInfluences` keeps the weights
normalized, sorted by weight descending (ties by bone index), and exposes that
explicit/implicit split.

Two methods:

- ``DROP_LOWEST`` keeps the K largest weights and renormalizes, as Blender's
  glTF exporter and Assimp's LimitBoneWeights do.
- ``OPTIMAL`` chooses which bones to keep among the vertex's largest
  ``candidate_count`` weights and refits the kept weights (non-negative,
  summing to 1) so that the blended position over a pose set stays as close as
  possible to the full-influence blend. Blender blends
  ``y_p = sum_i s_i D_pi x`` with ``s = w / total``; a capped weight vector c
  on the same bones gives the error ``e_p = sum_i c_i (D_pi x - y_p)`` (because
  ``sum c = 1``), so the squared error over the pose set is ``c^T M c`` with M
  the Gram matrix of the columns ``D_pi x - y_p``. Every support of at most K
  candidates is tried with a closed-form equality-constrained solve (batched
  over vertices); a support whose solution is non-negative is a feasible KKT
  point, and the best feasible one is the exact optimum of the cardinality-
  and simplex-constrained least squares. A tiny ridge toward the DROP_LOWEST
  weights makes the optimum unique when poses do not tell bones apart (a bone
  that never moves relative to another), so those vertices keep the familiar
  weights, scaled proportionally. The vertices whose max error is near the
  mesh's largest then get Lawson rounds (pose reweighting toward minimax),
  since they decide the mesh's max error. Finally each vertex keeps the
  DROP_LOWEST weights if they have a smaller max error over the pose set, so
  OPTIMAL is never worse per vertex on that pose set (off it, nothing is
  promised: a fit on sampled rotations can be worse on real animation).

A vertex whose weight total is at most 1e-4 is left undeformed by Blender; it
comes out with no influence at all (every slot unused), and the report counts
it. A vertex that already has at most K weights summing to 1 within 1e-6 is
kept bit for bit, which makes capping idempotent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from .errors import InvalidRigError
from .influences import UNUSED_SLOT, Influences, require_finite_weights, sort_slots
from .metrics import ErrorAccumulator, ErrorStats, bounding_diagonal
from .parallel import blas_threads, run_chunks
from .skinning import BLENDER_MIN_CONTRIB, LinearBlendPlan, affine_rows

__all__ = [
    "CAPPING_METHODS",
    "QUANTIZE_LEVELS",
    "MAX_BLEND_MATRICES",
    "SUM_TOLERANCE",
    "CappingReport",
    "CappedInfluences",
    "cap_influences",
    "capping_error",
    "quantize_weights",
    "sample_bone_rotations",
    "pack_d3dcolor_indices",
    "unpack_d3dcolor_indices",
]

CAPPING_METHODS = ("DROP_LOWEST", "OPTIMAL")
# Integer total each quantized weight vector sums to exactly.
QUANTIZE_LEVELS = {"NONE": 0, "UNORM8": 255, "UNORM16": 65535}
# D3D8 fixed-function blending: D3DTS_WORLD..WORLD3.
MAX_BLEND_MATRICES = 4
# A weight vector whose sum is off 1 by more than this is "not normalized".
SUM_TOLERANCE = 1e-6
# Refitted weights below this are dropped: they are under float32 resolution
# next to the vertex's largest weight and only cost an influence slot.
_MIN_REFIT_WEIGHT = 1e-7
# Ridge toward the DROP_LOWEST weights, relative to the Gram matrix's mean
# diagonal: invisible in the error, decisive only where poses are degenerate.
_RIDGE = 1e-8
# Budget of float64 elements per chunk of vertices in the OPTIMAL fit: large
# enough that numpy's passes, not its calls, dominate (twice the earlier 1 << 20:
# fewer, longer calls for the threads), and no larger, so the fit's peak memory
# stays where it was (493 B a vertex at 500k against 576 at 1 << 22).
_CHUNK_ELEMENTS = 1 << 21
# Poses per kernel call in the error pass: two (V, 3) frames per pose and plan are live,
# so 2 keeps OPTIMAL's peak memory where it was (8, the kernel's FRAME_BLOCK: +230 B a vertex).
_ERROR_POSES = 2
# Error columns by one product per bone when a slot's bones average at least this many vertices.
_VERTICES_PER_BONE_PRODUCT = 64
# Minimax pass: vertices whose max error is at least this share of the
# largest, at most this many, get this many Lawson rounds.
_MINIMAX_SHARE = 0.3
_MINIMAX_VERTICES = 2048
_MINIMAX_ROUNDS = 24


@dataclass(frozen=True)
class CappingReport:
    """What capping did, for the operator's report and the JSON file.

    vertices_over_cap        : vertices with more than K non-zero weights
    vertices_changed         : vertices whose stored (bone, weight) pairs differ
                               from the input (normalizing counts as a change)
    weights_dropped_total    : number of non-zero weights removed, over vertices
                               with usable weight
    weights_dropped_max      : largest normalized weight (share of its vertex's
                               total) that was removed
    vertices_not_normalized  : vertices with usable weight whose input sum is
                               off 1 by more than 1e-6
    vertices_without_weight  : vertices with total <= 1e-4 (Blender leaves them
                               undeformed; they come out with no influence)
    error                    : capped against full blend over the pose set,
                               None without positions and poses
    quantization_error       : quantized against unquantized capped blend over
                               the pose set, None without quantization or poses
    quantization_weight_error_max : largest |quantized - unquantized| weight
    """

    method: str
    max_influences: int
    quantize: str
    vertex_count: int
    pose_count: int
    vertices_over_cap: int
    vertices_changed: int
    weights_dropped_total: int
    weights_dropped_max: float
    vertices_not_normalized: int
    vertices_without_weight: int
    error: ErrorStats | None = None
    quantization_error: ErrorStats | None = None
    quantization_weight_error_max: float = 0.0

    def to_dict(self) -> dict:
        """Plain JSON-ready values (nested error statistics as dicts or None)."""
        return {
            "method": self.method,
            "max_influences": self.max_influences,
            "quantize": self.quantize,
            "vertex_count": self.vertex_count,
            "pose_count": self.pose_count,
            "vertices_over_cap": self.vertices_over_cap,
            "vertices_changed": self.vertices_changed,
            "weights_dropped_total": self.weights_dropped_total,
            "weights_dropped_max": self.weights_dropped_max,
            "vertices_not_normalized": self.vertices_not_normalized,
            "vertices_without_weight": self.vertices_without_weight,
            "error": None if self.error is None else self.error.to_dict(),
            "quantization_error": None if self.quantization_error is None else self.quantization_error.to_dict(),
            "quantization_weight_error_max": self.quantization_weight_error_max,
        }


@dataclass(frozen=True, eq=False)
class CappedInfluences:
    """At most K influences per vertex, normalized, in the D3D8 blend layout.

    influences   : (V, K) bone indices int32 and weights float32; used slots
                   first, weight descending, ties by bone index; unused slots
                   are (-1, 0); used weights are > 0 and sum to 1 within 1e-6
    report       : what capping did
    vertex_error : (V,) float64, each vertex's worst displacement of the capped
                   blend against the full one over the pose set (the heatmap);
                   None without positions and poses
    """

    influences: Influences
    max_influences: int
    report: CappingReport = field(repr=False)
    vertex_error: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.influences.slot_count != self.max_influences:
            raise ValueError(f"expected {self.max_influences} slots, got {self.influences.slot_count}.")

    @property
    def bone_indices(self) -> np.ndarray:
        """(V, K) int32, -1 in unused slots."""
        return self.influences.bone_indices

    @property
    def weights(self) -> np.ndarray:
        """(V, K) float32, the full stored weights (0 in unused slots)."""
        return self.influences.weights

    @property
    def has_influence(self) -> np.ndarray:
        """(V,) bool, False for vertices left without influence (total <= 1e-4)."""
        return self.influences.bone_indices[:, 0] >= 0

    @property
    def explicit_weights(self) -> np.ndarray:
        """(V, K - 1) float32, the weights D3D stores; (V, 0) for K = 1."""
        return np.ascontiguousarray(self.influences.weights[:, : self.max_influences - 1])

    @property
    def implicit_weight(self) -> np.ndarray:
        """(V,) float32, D3D's derived last weight ``1 - sum(explicit)``.

        It equals the stored last weight within 1e-6 (float32 rounding), is 1
        for K = 1, and is 0 for vertices without influence.
        """
        last = np.float32(1) - self.explicit_weights.sum(axis=1, dtype=np.float32)
        return np.where(self.has_influence, last, np.float32(0)).astype(np.float32)

    def blend_indices(self) -> np.ndarray:
        """(V, K) int32 indices with every slot valid, for a blend stream.

        Unused slots (weight 0) repeat the vertex's first bone, so the
        hardware reads a real matrix; vertices without influence get bone 0
        with all-zero weights, which an exporter must handle (for example with
        an identity palette entry).
        """
        idx = self.influences.bone_indices
        first = np.where(idx[:, :1] >= 0, idx[:, :1], 0)
        return np.where(idx >= 0, idx, first).astype(np.int32)


def _validate_influences(influences: Influences) -> None:
    require_finite_weights(influences)
    w, idx = influences.weights, influences.bone_indices
    if (w < 0).any():
        first = int(np.flatnonzero((w < 0).any(axis=1))[0])
        raise InvalidRigError(f"vertex {first} has a negative weight; vertex group weights must be >= 0.")
    orphan = (w > 0) & (idx < 0)
    if orphan.any():
        first = int(np.flatnonzero(orphan.any(axis=1))[0])
        raise InvalidRigError(f"vertex {first} has a weight in a slot without a bone index.")
    # Unused slots get distinct negative keys so only real bones can collide.
    keys = np.where(w > 0, idx, -1 - np.arange(idx.shape[1], dtype=np.int64))
    keys = np.sort(keys, axis=1)
    dup = (np.diff(keys, axis=1) == 0).any(axis=1)
    if dup.any():
        first = int(np.flatnonzero(dup)[0])
        raise InvalidRigError(f"vertex {first} lists one bone in two slots ({int(dup.sum())} vertices in all).")


def _pad_slots(idx: np.ndarray, w: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad or trim (V, k) slots to (V, width) with unused (-1, 0) slots."""
    k = idx.shape[1]
    if k >= width:
        return idx[:, :width], w[:, :width]
    pad = width - k
    idx = np.concatenate([idx, np.full((idx.shape[0], pad), UNUSED_SLOT, idx.dtype)], axis=1)
    w = np.concatenate([w, np.zeros((w.shape[0], pad), w.dtype)], axis=1)
    return idx, w


def quantize_weights(weights: np.ndarray, levels: int) -> np.ndarray:
    """Integer weights that sum exactly to ``levels`` (largest remainder).

    weights : (V, K) float >= 0; rows summing to 0 stay 0
    levels  : 255 for UNORM8, 65535 for UNORM16
    returns : (V, K) int64

    Each row is scaled to sum to ``levels`` and floored; the missing units go
    to the largest remainders (ties to the earlier slot). Already-quantized
    weights come back unchanged, because their remainders sit next to 0 or 1.
    """
    w = np.asarray(weights, dtype=np.float64)
    total = w.sum(axis=1, keepdims=True)
    scaled = np.divide(w * levels, total, out=np.zeros_like(w), where=total > 0)
    floor = np.floor(scaled)
    remainder = np.where(w > 0, scaled - floor, -1.0)
    used = (w > 0).sum(axis=1)
    deficit = np.clip(levels - floor.sum(axis=1).astype(np.int64), 0, used)
    deficit[total[:, 0] <= 0] = 0
    slot = np.broadcast_to(np.arange(w.shape[1]), w.shape)
    order = np.lexsort((slot, -remainder), axis=-1)
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, slot, axis=1)
    return floor.astype(np.int64) + (rank < deficit[:, None])


def _cholesky_solve(a: list[list[np.ndarray]], rhs: list[list]) -> list[np.ndarray]:
    """Solve many small SPD systems at once, unrolled over the matrix entries.

    a       : f x f nested lists of (S, C) float64 arrays, the lower triangle
              ``a[i][j]`` (i >= j) of each system; the upper triangle is unused
    rhs     : right-hand sides, each a length-f list of (S, C) float64 arrays
              or floats (a constant right-hand side)
    returns : one (f, S, C) float64 solution a right-hand side

    Each entry op runs over every system in one numpy pass, which beats
    LAPACK's per-matrix call overhead by far for f <= 4. Sums of products
    accumulate in place in preallocated arrays, in Python's ``sum`` order
    (the same values), instead of a new array per product and per addition
    (with the objective's sums, 7% of an OPTIMAL run at 500k).
    """
    f = len(a)
    shape = a[0][0].shape
    low = np.empty((f, f) + shape)  # entries i > j used
    inv_diag = np.empty((f,) + shape)
    acc = np.empty(shape)
    tmp = np.empty(shape)

    def minus_products(first, pairs, out) -> None:
        """out = first - sum(x * y for x, y in pairs), the sum accumulated first."""
        if not pairs:
            np.copyto(out, first)
            return
        np.subtract(first, _sum_of_products(pairs, acc, tmp), out=out)

    for j in range(f):
        s = inv_diag[j]
        minus_products(a[j][j], [(low[j, p], low[j, p]) for p in range(j)], s)
        # The ridge keeps s > 0 in exact arithmetic; the floor guards rounding.
        np.maximum(s, 1e-300, out=s)
        np.sqrt(s, out=s)
        np.divide(1.0, s, out=s)
        for i in range(j + 1, f):
            minus_products(a[i][j], [(low[i, p], low[j, p]) for p in range(j)], low[i, j])
            low[i, j] *= inv_diag[j]
    out = []
    for b in rhs:
        y = np.empty((f,) + shape)
        for i in range(f):
            minus_products(b[i], [(low[i, p], y[p]) for p in range(i)], y[i])
            y[i] *= inv_diag[i]
        x = np.empty((f,) + shape)
        for i in reversed(range(f)):
            minus_products(y[i], [(low[p, i], x[p]) for p in range(i + 1, f)], x[i])
            x[i] *= inv_diag[i]
        out.append(x)
    return out


def _error_columns(
    x: np.ndarray, bones: np.ndarray, share: np.ndarray, candidates: int, pose_rows: np.ndarray
) -> np.ndarray:
    """Each candidate's deviation from the full blend, ``D_pi x - y_p``.

    x          : (C, 3) float64 positions
    bones      : (C, n) int32 sorted bone indices (weight descending)
    share      : (C, n) float64 normalized weights (0 in unused slots)
    candidates : m, the leading slots that may be kept
    pose_rows  : (B, 4, P * 3) float64, each bone's matrix columns over the poses
    returns    : (m, P * 3, C) float64; a weight vector c on the candidates
                 (sum 1) misses the full blend by ``sum_i c_i cols[i]``

    The vertex axis comes last so every later step is a contiguous pass.
    """
    c_count = x.shape[0]
    xh = np.concatenate([x, np.ones((c_count, 1))], axis=1)
    rows_out = pose_rows.shape[2]
    blend = np.zeros((rows_out, c_count))
    moved = np.empty((candidates, rows_out, c_count))
    spare = np.empty((rows_out, c_count))
    xh_t = np.ascontiguousarray(xh.T)  # (4, C)
    for j in range(bones.shape[1]):
        weight = share[:, j]
        if j >= candidates and not (weight > 0).any():
            break
        t = moved[j] if j < candidates else spare
        slot_bones = np.where(weight > 0, bones[:, j], 0)
        present = np.flatnonzero(np.bincount(slot_bones, minlength=pose_rows.shape[0]))
        if present.size * _VERTICES_PER_BONE_PRODUCT <= c_count:
            # Few bones in this slot (coherent weights): one (P * 3, 4) @ (4, n) product per bone,
            # straight into place where the bone's vertices are consecutive (a mesh stored in order).
            for bone in present:
                at = np.flatnonzero(slot_bones == bone)
                first, last = int(at[0]), int(at[-1]) + 1
                if last - first == at.size:
                    np.matmul(pose_rows[bone].T, xh_t[:, first:last], out=t[:, first:last])
                else:
                    t[:, at] = pose_rows[bone].T @ xh_t[:, at]
        else:
            # Gathering whole per-bone rows and contracting with einsum is about
            # 3x faster than gathering matrices along a bones-last axis.
            gathered = np.take(pose_rows, slot_bones, axis=0)
            np.einsum("cjr,cj->rc", gathered, xh, out=t)
        np.multiply(t, weight, out=spare)
        blend += spare
    moved -= blend
    return moved


def _gram(cols: np.ndarray, row_weights: np.ndarray | None = None) -> np.ndarray:
    """(m, R, C) columns, optional (R, C) row weights -> (m, m, C) Gram matrices."""
    m, _, c_count = cols.shape
    weighted = cols if row_weights is None else cols * row_weights
    gram = np.empty((m, m, c_count))
    for i in range(m):
        for j in range(i + 1):
            gram[i, j] = gram[j, i] = np.einsum("rc,rc->c", weighted[i], cols[j])
    return gram


def _pose_errors(cols: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(m, P * 3, C) columns and (m, C) weights -> (P, C) error distance per pose."""
    e = np.einsum("mrc,mc->rc", cols, weights)
    e = e.reshape(-1, 3, e.shape[1])
    return np.sqrt((e * e).sum(axis=1))


def _best_simplex_fit(gram: np.ndarray, drop: np.ndarray, max_influences: int, subsets: list[np.ndarray]) -> np.ndarray:
    """min c^T M c + sum_i r_i (c_i - drop_i)^2 over c >= 0, sum c = 1, <= K non-zero.

    gram    : (m, m, C) float64 Gram matrices M
    drop    : (m, C) float64 DROP_LOWEST weights (the ridge's target)
    subsets : per support size f = 1..K, (S_f, f) int candidate indices
    returns : (m, C) float64 weights

    Every support is solved in closed form (KKT with only the equality):
    with Q = M + diag(r), c = Q^-1 (r drop) + nu Q^-1 1, nu from sum c = 1.
    The strictly convex objective makes the best non-negative solution over
    all supports the exact constrained optimum. The ridge r_i = mu / drop_i
    (candidates outside the top K count as the smallest kept weight) makes
    directions the poses cannot see scale the kept weights proportionally.
    """
    m, _, c_count = gram.shape
    k = max_influences
    mu = _RIDGE * np.trace(gram) / m
    mu[~(mu > 0)] = 1.0
    floor = np.where(drop > 0, drop, np.inf).min(axis=0)
    ridge = mu / np.maximum(drop, floor)
    target = ridge * drop
    ridge_const = (target * drop).sum(axis=0)
    best_obj = np.full(c_count, np.inf)
    best_c = np.zeros((k, c_count))
    best_sub = np.zeros((k, c_count), np.int64)
    lanes = np.arange(c_count)
    for size, subs in enumerate(subsets, start=1):
        # The lower triangle only: the solve and the objective read no other entry.
        a = [[gram[subs[:, i], subs[:, j]] if j <= i else None for j in range(size)] for i in range(size)]
        for i in range(size):
            a[i][i] += ridge[subs[:, i]]
        t_f = [target[subs[:, i]] for i in range(size)]
        z_one, z_drop = _cholesky_solve(a, [[1.0] * size, t_f])
        # nu = (1 - sum(z_drop)) / sum(z_one), each sum in order, in place.
        nu = _row_sum(z_drop)
        np.subtract(1.0, nu, out=nu)
        nu /= _row_sum(z_one)
        c = z_one  # (size, S, C): c_i = z_drop_i + nu z_one_i
        c *= nu
        c += z_drop
        feasible = (c >= -1e-12).all(axis=0)
        np.clip(c, 0.0, None, out=c)
        c /= c.sum(axis=0)
        # c^T Q c holds sum r c^2; the rest completes sum r (c - drop)^2.
        tmp = z_drop[0]  # z_drop is spent: its planes are scratch now
        plane = c.shape[1:]
        quad = _sum_of_products([(a[i][i], c[i], c[i]) for i in range(size)], np.empty(plane), tmp)
        if size > 1:
            cross = [(a[i][j], c[i], c[j]) for i in range(size) for j in range(i)]
            cross = _sum_of_products(cross, np.empty(plane), tmp)
            cross *= 2
            quad += cross
        t_dot = _sum_of_products(list(zip(t_f, c, strict=True)), np.empty(plane), tmp)
        t_dot *= 2
        quad -= t_dot
        quad += ridge_const
        obj = np.where(feasible, quad, np.inf)
        s = np.argmin(obj, axis=0)
        better = obj[s, lanes] < best_obj
        best_obj = np.where(better, obj[s, lanes], best_obj)
        best_c[:size, better] = c[:, s, lanes][:, better]
        best_c[size:, better] = 0.0
        best_sub[:size, better] = subs[s].T[:, better]
        best_sub[size:, better] = 0
    fit = np.zeros((m, c_count))
    # Padding entries add weight 0 to slot 0, so a plain scatter-add is exact.
    np.add.at(fit, (best_sub.ravel(), np.tile(lanes, k)), best_c.ravel())
    return fit


def _sum_of_products(terms: list[tuple], out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """``sum(x0 * x1 * ... for each term)`` into ``out``: the factors multiplied left to right, the
    terms added in order, as Python's ``sum`` gives it (up to the sign of a zero), with ``tmp``
    (same shape) the only scratch. Returns ``out``."""
    for index, (first, second, *more) in enumerate(terms):
        target = out if index == 0 else tmp
        np.multiply(first, second, out=target)
        for factor in more:
            target *= factor
        if index:
            out += tmp
    return out


def _row_sum(planes: np.ndarray) -> np.ndarray:
    """(f, ...) -> (...) float64: ``sum(planes)`` in Python's order, into one new array."""
    total = planes[0].copy()
    for plane in planes[1:]:
        total += plane
    return total


def _drop_weights(share: np.ndarray, candidates: int, max_influences: int) -> np.ndarray:
    """(C, n) sorted shares -> (m, C) DROP_LOWEST weights on the candidates."""
    k = max_influences
    drop = np.zeros((candidates, share.shape[0]))
    drop[:k] = share[:, :k].T / share[:, :k].sum(axis=1)
    return drop


def _minimax_fit(
    cols: np.ndarray, drop: np.ndarray, start: np.ndarray, max_influences: int, subsets: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Lower the max error over poses with Lawson's reweighting.

    cols  : (m, P * 3, C) error columns
    drop  : (m, C) DROP_LOWEST weights
    start : (m, C) weights to beat (their max error is the bar)
    returns (m, C) weights and (C,) their max error over the poses

    Each round refits with every pose's squared error weighted by u_p, then
    multiplies u_p by that pose's error, so the worst poses gain weight; the
    weights with the lowest max error seen are kept.
    """
    pose_count = cols.shape[1] // 3
    best = start.copy()
    best_err = _pose_errors(cols, best).max(axis=0)
    u = np.full((pose_count, cols.shape[2]), 1.0 / pose_count)
    for _ in range(_MINIMAX_ROUNDS):
        fit = _best_simplex_fit(_gram(cols, np.repeat(u, 3, axis=0)), drop, max_influences, subsets)
        err = _pose_errors(cols, fit)
        worst = err.max(axis=0)
        better = worst < best_err
        best[:, better] = fit[:, better]
        best_err = np.where(better, worst, best_err)
        u = u * err
        total = u.sum(axis=0)
        # A vertex fitted exactly has nothing left to reweight.
        u = np.where(total > 0, u / np.where(total > 0, total, 1.0), 1.0 / pose_count)
    return best, best_err


def _refit_optimal(
    positions: np.ndarray,
    bones: np.ndarray,
    share: np.ndarray,
    counts: np.ndarray,
    max_influences: int,
    candidate_count: int,
    poses: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """OPTIMAL weights for vertices with more than K influences.

    positions : (R, 3) float64
    bones     : (R, n) int32 sorted bone indices
    share     : (R, n) float64 normalized weights
    counts    : (R,) int, non-zero weights per vertex (all > K)
    poses     : (P, B, 3, 4) float64
    returns   : (R, K) int32 bones and (R, K) float64 weights

    Pass 1 fits every vertex in least squares over the poses. Pass 2 spends
    Lawson rounds on the vertices near the largest max error, since those
    decide the mesh's max error. Every vertex then keeps whichever of its
    fits and its DROP_LOWEST weights has the smallest max error.
    """
    k = max_influences
    row_count = positions.shape[0]
    pose_rows = np.ascontiguousarray(poses.transpose(1, 3, 0, 2).reshape(poses.shape[1], 4, -1))
    cand = np.minimum(counts, max(candidate_count, k))
    fits = np.zeros((row_count, int(cand.max(initial=k))))
    errors = np.zeros(row_count)

    def plan(m: int) -> tuple[list[np.ndarray], int]:
        """The supports of each size among m candidates, and the vertices per chunk (cache-sized)."""
        subsets = [np.array(list(combinations(range(m), f)), np.int64) for f in range(1, k + 1)]
        per_vertex = max(
            max(len(s) * (f + 1) * (f + 2) for f, s in enumerate(subsets, start=1)), 6 * m * poses.shape[0]
        )
        return subsets, int(np.clip(_CHUNK_ELEMENTS // per_vertex, 64, 16384))

    def columns(r: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
        n_used = int(counts[r].max())
        cols = _error_columns(positions[r], bones[r, :n_used], share[r, :n_used], m, pose_rows)
        return cols, _drop_weights(share[r], m, k)

    for m in np.unique(cand):
        m = int(m)
        # 1. Least squares over the pose set, guarded by DROP_LOWEST; chunks (fixed by m,
        # not by the thread count) on every core, each writing only its own rows.
        rows_m = np.flatnonzero(cand == m)
        subsets, size = plan(m)

        def least_squares(_index: int, start: int, end: int, rows_m=rows_m, m=m, subsets=subsets) -> None:
            r = rows_m[start:end]
            cols, drop = columns(r, m)
            fit = _best_simplex_fit(_gram(cols), drop, k, subsets)
            err_fit = _pose_errors(cols, fit).max(axis=0)
            err_drop = _pose_errors(cols, drop).max(axis=0)
            keep_drop = err_drop <= err_fit
            fit[:, keep_drop] = drop[:, keep_drop]
            fits[r, :m] = fit.T
            errors[r] = np.minimum(err_fit, err_drop)

        run_chunks(least_squares, rows_m.size, size)  # BLAS is on one thread (cap_influences)
    # 2. Minimax rounds for the vertices that may set the mesh's max error.
    if row_count and errors.max() > 0:
        near = np.flatnonzero(errors >= _MINIMAX_SHARE * errors.max())
        near = near[np.argsort(-errors[near], kind="stable")[:_MINIMAX_VERTICES]]
        for m in np.unique(cand[near]):
            m = int(m)
            rows_m = np.sort(near[cand[near] == m])
            subsets, size = plan(m)
            for start in range(0, rows_m.size, size):
                r = rows_m[start : start + size]
                cols, drop = columns(r, m)
                fit, err = _minimax_fit(cols, drop, fits[r, :m].T, k, subsets)
                fits[r, :m] = fit.T
                errors[r] = err
    # 3. The K largest weights (every support has at most K).
    order = np.argsort(-fits, axis=1, kind="stable")[:, :k]
    out_w = np.take_along_axis(fits, order, axis=1)
    m_max = fits.shape[1]
    out_idx = np.take_along_axis(_pad_slots(bones, share, m_max)[0], order, axis=1)
    return np.where(out_w > 0, out_idx, UNUSED_SLOT).astype(np.int32), out_w


def _pose_stack(pose_matrices: np.ndarray, bone_count_needed: int) -> np.ndarray:
    poses = affine_rows(pose_matrices)
    if poses.ndim != 4:
        raise ValueError(f"pose_matrices must be (P, B, 3, 4) or (P, B, 4, 4), got shape {poses.shape}.")
    if poses.shape[1] < bone_count_needed:
        raise InvalidRigError(
            f"weights use bone {bone_count_needed - 1} but the pose set has only {poses.shape[1]} bones."
        )
    if not np.isfinite(poses).all():
        raise InvalidRigError("the pose set has non-finite matrix entries.")
    return poses


def capping_error(
    positions: np.ndarray,
    full_influences: Influences,
    capped_influences: Influences | CappedInfluences,
    pose_matrices: np.ndarray,
    diagonal: float,
) -> ErrorStats:
    """Displacement of the capped blend against the full blend over a pose set.

    positions         : (V, 3) float32, the modifier's input coordinates
    full_influences   : (V, K_in) the original weights (Blender divides by the total)
    capped_influences : (V, K) the capped weights
    pose_matrices     : (P, B, 3, 4) or (P, B, 4, 4) float, deform matrices in
                        the space of ``positions``
    diagonal          : float, what relative errors divide by
    """
    return _capping_errors(positions, full_influences, capped_influences, pose_matrices).stats(diagonal)


def _capping_errors(
    positions: np.ndarray,
    full_influences: Influences,
    capped_influences: Influences | CappedInfluences,
    pose_matrices: np.ndarray,
) -> ErrorAccumulator:
    """`capping_error`'s accumulator (arguments as there): the statistics and each vertex's worst distance."""
    if isinstance(capped_influences, CappedInfluences):
        capped_influences = capped_influences.influences
    poses = affine_rows(pose_matrices)
    bone_count = poses.shape[1]
    full_plan = LinearBlendPlan(full_influences, bone_count)
    capped_plan = LinearBlendPlan(capped_influences, bone_count)
    acc = ErrorAccumulator(full_influences.vertex_count)
    # Both blends write into buffers kept for the whole pass (fresh ones per block are faulted in anew).
    frames = (min(_ERROR_POSES, len(poses)), full_influences.vertex_count, 3)
    full_out, capped_out = np.empty(frames, np.float32), np.empty(frames, np.float32)
    for first in range(0, len(poses), _ERROR_POSES):
        block = poses[first : first + _ERROR_POSES]
        full = full_plan.deform_frames(positions, block, out=full_out[: len(block)])
        capped = capped_plan.deform_frames(positions, block, out=capped_out[: len(block)])
        for f in range(len(block)):
            acc.add(full[f], capped[f])
    return acc


def _checked_inputs(
    influences: Influences,
    k: int,
    method: str,
    quantize: str,
    positions: np.ndarray | None,
    pose_matrices: np.ndarray | None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Phase 0: refuse bad arguments; returns the positions (V, 3) and the pose stack (P, B, 3, 4), or None each."""
    if not 1 <= k <= MAX_BLEND_MATRICES:
        raise ValueError(f"max_influences must be 1..{MAX_BLEND_MATRICES}, got {k}.")
    if method not in CAPPING_METHODS:
        raise ValueError(f"method must be one of {CAPPING_METHODS}, got {method!r}.")
    if quantize not in QUANTIZE_LEVELS:
        raise ValueError(f"quantize must be one of {tuple(QUANTIZE_LEVELS)}, got {quantize!r}.")
    _validate_influences(influences)
    pos = None
    if positions is not None:
        pos = np.asarray(positions)
        if pos.shape != (influences.vertex_count, 3):
            raise ValueError(f"positions must be ({influences.vertex_count}, 3), got {pos.shape}.")
    poses = None
    if pose_matrices is not None:
        poses = _pose_stack(pose_matrices, int(influences.bone_indices.max(initial=-1)) + 1)
    if method == "OPTIMAL" and (pos is None or poses is None):
        raise ValueError("OPTIMAL needs positions and pose_matrices (use sample_bone_rotations without animation).")
    return pos, poses


@dataclass(frozen=True)
class _Canonical:
    """Phase 1: sorted slots and Blender's normalized shares.

    idx, w  : (V, K_in) int32 / float32, slots by weight descending
    counts  : (V,) int, non-zero weights
    totals  : (V,) float32, weight totals as Blender sums them
    usable  : (V,) bool, total above Blender's 1e-4
    share   : (V, K_in) float64, w / total (0 where not usable)
    """

    idx: np.ndarray
    w: np.ndarray
    counts: np.ndarray
    totals: np.ndarray
    usable: np.ndarray
    share: np.ndarray


def _canonical(influences: Influences) -> _Canonical:
    idx_in, w_in = sort_slots(influences.bone_indices, influences.weights)
    totals = influences.totals()  # float32, as Blender and skin_linear sum
    usable = totals > BLENDER_MIN_CONTRIB
    share = np.zeros(w_in.shape)
    share[usable] = w_in[usable] / totals[usable, None].astype(np.float64)
    return _Canonical(idx_in, w_in, (w_in > 0).sum(axis=1), totals, usable, share)


def _target_weights(
    c: _Canonical, k: int, method: str, pos, poses, candidate_count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Phase 2: (V, k) int32 bones and float64 weights: DROP_LOWEST for everyone, then OPTIMAL's refit."""
    idx_k, share_k = _pad_slots(c.idx, c.share, k)
    kept_total = share_k.sum(axis=1, keepdims=True)
    target = np.divide(share_k, kept_total, out=np.zeros_like(share_k), where=kept_total > 0)
    target_idx = idx_k.copy()
    over = c.usable & (c.counts > k)
    if method == "OPTIMAL" and over.any():
        rows = np.flatnonzero(over)
        target_idx[rows], target[rows] = _refit_optimal(
            pos[rows].astype(np.float64), c.idx[rows], c.share[rows], c.counts[rows], k, int(candidate_count), poses
        )
        # Refitted dust costs a slot and is below float32 resolution.
        dust = target[rows] < _MIN_REFIT_WEIGHT
        target[rows] = np.where(dust, 0.0, target[rows])
        target[rows] /= target[rows].sum(axis=1, keepdims=True)
    return target_idx, target


def _stored_weights(c: _Canonical, k: int, target_idx: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phase 3: float32 weights, sorted; already-valid vertices keep their weights bit for bit."""
    w_out = target.astype(np.float32)
    _, w_in_k = _pad_slots(c.idx, c.w, k)
    exact = c.usable & (c.counts <= k) & (np.abs(c.totals - np.float32(1)) <= SUM_TOLERANCE)
    w_out[exact] = w_in_k[exact]
    w_out[~c.usable] = 0
    target_idx = np.where(c.usable[:, None], target_idx, UNUSED_SLOT)
    return sort_slots(target_idx, w_out)


def _quantized(idx_out: np.ndarray, w_out: np.ndarray, quantize: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Phase 4: integers summing exactly to the level, stored exactly; returns bones, weights, largest change."""
    levels = QUANTIZE_LEVELS[quantize]
    if not levels:
        return idx_out, w_out, 0.0
    q = quantize_weights(w_out, levels)
    w_q = (q / levels).astype(np.float32)
    change = float(np.abs(w_q - w_out).max(initial=0.0))
    idx_q, w_q = sort_slots(idx_out, w_q)
    return idx_q, w_q, change


def _report(
    c: _Canonical,
    influences: Influences,
    capped: Influences,
    unquantized: Influences,
    k: int,
    method: str,
    quantize: str,
    pos,
    poses,
    quantization_weight_error: float,
) -> tuple[CappingReport, np.ndarray | None]:
    """Phase 5: the report and each vertex's worst error over the pose set (None without poses)."""
    idx_out, w_out = capped.bone_indices, capped.weights
    width = max(k, c.idx.shape[1])
    a_idx, a_w = _pad_slots(c.idx, c.w, width)
    b_idx, b_w = _pad_slots(idx_out, w_out, width)
    changed = ((a_idx != b_idx) | (a_w != b_w)).any(axis=1)
    present = (c.idx[:, :, None] == idx_out[:, None, :]).any(axis=2)
    dropped = (c.w > 0) & ~present & c.usable[:, None]
    error = quantization_error = vertex_error = None
    if pos is not None and poses is not None:
        diagonal = bounding_diagonal(pos)
        errors = _capping_errors(pos, influences, capped, poses)
        error, vertex_error = errors.stats(diagonal), errors.vertex_max
        if QUANTIZE_LEVELS[quantize]:
            quantization_error = capping_error(pos, unquantized, capped, poses, diagonal)
    report = CappingReport(
        method=method,
        max_influences=k,
        quantize=quantize,
        vertex_count=influences.vertex_count,
        pose_count=0 if poses is None else poses.shape[0],
        vertices_over_cap=int((c.counts > k).sum()),
        vertices_changed=int(changed.sum()),
        weights_dropped_total=int(dropped.sum()),
        weights_dropped_max=float(c.share[dropped].max(initial=0.0)),
        vertices_not_normalized=int((c.usable & (np.abs(c.totals - np.float32(1)) > SUM_TOLERANCE)).sum()),
        vertices_without_weight=int((~c.usable).sum()),
        error=error,
        quantization_error=quantization_error,
        quantization_weight_error_max=quantization_weight_error,
    )
    return report, vertex_error


def cap_influences(
    influences: Influences,
    max_influences: int,
    method: str,
    positions: np.ndarray | None = None,
    pose_matrices: np.ndarray | None = None,
    quantize: str = "NONE",
    candidate_count: int = 8,
) -> CappedInfluences:
    """Cap every vertex at ``max_influences`` bones.

    influences      : (V, K_in) bone indices int32 and weights float32 as Blender
                      stores them (not necessarily normalized)
    max_influences  : K in 1..4
    method          : 'DROP_LOWEST' or 'OPTIMAL'
    positions       : (V, 3) float32 or None, the modifier's input coordinates;
                      required for OPTIMAL, and with pose_matrices for the
                      report's error statistics
    pose_matrices   : (P, B, 3, 4) or (P, B, 4, 4) float or None, deform matrices
                      per pose per bone in the space of ``positions``
    quantize        : 'NONE', 'UNORM8' or 'UNORM16'; quantized weights are
                      stored exactly (integers / 255 or / 65535 in float32)
    candidate_count : OPTIMAL considers each vertex's this many largest weights

    Phases: check the arguments, canonical slots and shares, the target
    weights (DROP_LOWEST, then OPTIMAL's refit), float32 storage, quantization,
    the report.
    """
    for name, value in (("max_influences", max_influences), ("candidate_count", candidate_count)):
        # int() would take 2.7 as 2 and True as 1: a caller's mistake, said by name.
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {value!r}.")
    if candidate_count < 1:
        raise ValueError(f"candidate_count must be at least 1, got {candidate_count}.")
    # BLAS on one thread throughout: the heavy phases run their chunks on every core already, and
    # a multi-threaded call anywhere (the minimax rounds, a plan's build) leaves OpenBLAS's
    # workers spinning in sched_yield on the cores those chunks need.
    with blas_threads(1):
        return _cap_influences(influences, int(max_influences), method, positions, pose_matrices, quantize, int(candidate_count))


def _cap_influences(influences, k, method, positions, pose_matrices, quantize, candidate_count) -> CappedInfluences:
    """`cap_influences`' phases (its arguments; k = max_influences), BLAS on one thread."""
    pos, poses = _checked_inputs(influences, k, method, quantize, positions, pose_matrices)
    canonical = _canonical(influences)
    target_idx, target = _target_weights(canonical, k, method, pos, poses, candidate_count)
    idx_out, w_out = _stored_weights(canonical, k, target_idx, target)
    unquantized = Influences(idx_out, w_out)
    idx_out, w_out, quantization_weight_error = _quantized(idx_out, w_out, quantize)
    capped = Influences(np.ascontiguousarray(idx_out), np.ascontiguousarray(w_out))
    report, vertex_error = _report(
        canonical, influences, capped, unquantized, k, method, quantize, pos, poses, quantization_weight_error
    )
    return CappedInfluences(capped, k, report, vertex_error)


def sample_bone_rotations(
    bone_heads: np.ndarray,
    count: int,
    max_angle_radians: float,
    seed: int,
    bone_parents: np.ndarray | None = None,
) -> np.ndarray:
    """Random poses for rigs without animation: each bone rotates about its head.

    bone_heads        : (B, 3) float, heads in the space of the mesh positions
    count             : P, the number of poses
    max_angle_radians : angles are uniform in [-max, max] about uniform axes
    seed              : numpy Generator seed; the same seed gives the same poses
    bone_parents      : (B,) int or None, each bone's parent (-1 for a root);
                        with it each rotation is local and children follow
                        their parents, as in an armature
    returns           : (P, B, 3, 4) float64 deform matrices; without parents
                        ``[R | h - R h]`` per bone

    This only approximates the space of real poses: it exercises the bones a
    vertex blends, not the motions an animator would choose, so a fit on it
    can be worse than DROP_LOWEST on the real animation (more so without
    parents).
    """
    heads = np.asarray(bone_heads, dtype=np.float64)
    if heads.ndim != 2 or heads.shape[1] != 3:
        raise ValueError(f"bone_heads must be (B, 3), got shape {heads.shape}.")
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}.")
    rng = np.random.default_rng(seed)
    bone_count = heads.shape[0]
    axis = rng.normal(size=(count, bone_count, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-max_angle_radians, max_angle_radians, size=(count, bone_count))
    # Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2, K the axis' cross matrix.
    cross = np.zeros((count, bone_count, 3, 3))
    cross[..., 0, 1], cross[..., 0, 2] = -axis[..., 2], axis[..., 1]
    cross[..., 1, 0], cross[..., 1, 2] = axis[..., 2], -axis[..., 0]
    cross[..., 2, 0], cross[..., 2, 1] = -axis[..., 1], axis[..., 0]
    sin, cos = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    rot = np.eye(3) + sin * cross + (1 - cos) * (cross @ cross)
    out = np.empty((count, bone_count, 3, 4))
    out[..., :3] = rot
    out[..., 3] = heads - (rot @ heads[..., None])[..., 0]
    if bone_parents is None:
        return out
    parents = np.asarray(bone_parents, dtype=np.int64)
    if parents.shape != (bone_count,) or ((parents < -1) | (parents >= bone_count)).any():
        raise ValueError(f"bone_parents must be ({bone_count},) ints in -1..{bone_count - 1}.")
    # Compose parents first: a bone is ready once its parent is.
    world = out.copy()
    done = parents < 0
    while not done.all():
        ready = np.flatnonzero(~done & done[np.maximum(parents, 0)])
        if ready.size == 0:
            raise InvalidRigError("bone_parents contains a cycle.")
        for b in ready:
            parent = world[:, parents[b]]
            world[:, b, :, :3] = parent[..., :3] @ out[:, b, :, :3]
            world[:, b, :, 3] = (parent[..., :3] @ out[:, b, :, 3, None])[..., 0] + parent[..., 3]
        done[ready] = True
    return world


def pack_d3dcolor_indices(bone_indices: np.ndarray) -> np.ndarray:
    """Pack up to 4 bone indices per vertex into one 32-bit D3DCOLOR value.

    bone_indices : (V, 4) int in 0..255 (fewer columns are padded with 0);
                   replace unused slots first, e.g. with
                   `CappedInfluences.blend_indices`
    returns      : (V,) uint32, B = index0 (bits 0-7), G = index1 (8-15),
                   R = index2 (16-23), A = index3 (24-31)
    """
    idx = np.asarray(bone_indices)
    if idx.ndim != 2 or not 1 <= idx.shape[1] <= 4 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"bone_indices must be (V, 1..4) integers, got shape {idx.shape} and {idx.dtype}.")
    bad = (idx < 0) | (idx > 255)
    if bad.any():
        v = int(np.flatnonzero(bad.any(axis=1))[0])
        raise InvalidRigError(
            f"vertex {v} uses bone index {int(idx[v][bad[v]][0])}; a D3DCOLOR packs indices 0..255 only "
            "(split the mesh into palettes, and fill unused slots with a valid index)."
        )
    idx = idx.astype(np.uint32)
    packed = np.zeros(idx.shape[0], np.uint32)
    for slot in range(idx.shape[1]):
        packed |= idx[:, slot] << np.uint32(8 * slot)
    return packed


def unpack_d3dcolor_indices(packed: np.ndarray) -> np.ndarray:
    """Inverse of `pack_d3dcolor_indices`.

    packed  : (V,) uint32
    returns : (V, 4) int32, index0..index3 from bytes B, G, R, A
    """
    p = np.asarray(packed)
    if p.ndim != 1 or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"packed must be (V,) integers, got shape {p.shape} and {p.dtype}.")
    p = p.astype(np.uint32)
    shifts = np.arange(4, dtype=np.uint32) * np.uint32(8)
    return ((p[:, None] >> shifts) & np.uint32(0xFF)).astype(np.int32)
