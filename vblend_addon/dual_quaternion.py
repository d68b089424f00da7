"""Dual quaternion skinning, as Blender's Armature modifier computes it with
Preserve Volume (``use_deform_preserve_volume``).

Matrix convention (as mathutils): column vectors, a point p maps to ``M @ p``.
Quaternions are (w, x, y, z). A dual quaternion is stored as 8 numbers: the
real part ``quat`` then the dual part ``trans`` (0.5 * t * quat).

What Blender does, and what this module reproduces
(armature_deform.cc, math_rotation.cc; reimplemented here, float64 inside):

1. Per bone (mat4_to_dquat, with ``basemat = bone.matrix_local`` A and
   ``mat = chan_mat`` D): if D is not orthonormal, or det(D) < 0, or the
   columns of ``P = D @ A`` are not all of length 1 (within 1e-4), the pose
   matrix P is split into a rotation (P orthogonalized around its Y axis,
   i.e. the bone's length axis) and a remainder S, giving a rigid part
   ``R = rot(P) @ inverse(A)`` and a scale/shear matrix ``A @ S @ inverse(A)``.
   Otherwise R = D and there is no scale matrix. The dual quaternion is
   built from R.
2. Per vertex p and influence (add_weighted_dq_dq_pivot): a weight of exactly
   0 is skipped. A bone with a scale matrix X first has its scale folded into
   the translation at the pivot p, ``t += R (X p - p)``, so that bone alone
   maps p exactly to ``D @ p``; the scale matrix itself is then dropped
   (Blender only keeps it when it also needs deform matrices, which the
   modifier does not). The bone's dual quaternion is added with its weight,
   negated when its real part has a negative dot product with the sum so far
   (the first one never is: the sum starts at 0, and ``0 < 0`` is false).
3. ``contrib`` is the float32 sum of the non-zero weights. Only when
   ``contrib > 1e-4`` is the vertex moved: the sum is divided by contrib
   (normalize_dq) and applied (mul_v3m3_dq), which divides by the squared
   length of the real part, so scaling all weights together changes nothing.
4. The modifier's vertex-group factor ``mask`` (Blender's armature_weight):
   0 leaves the vertex alone; otherwise ``p + (p' - p) * mask``.

Accumulation order. Blender adds a vertex's influences in its dvert order
(the order the vertex joined its groups). Because of the sign flip in step 2
the order can matter: for positive weights and at most two influences it never
does, nor when the bone quaternions can be signed to lie pairwise in one
hemisphere (every pair of bones less than 180 degrees apart in relative
rotation); otherwise, e.g. three bones 120 degrees apart about one axis, or
with negative weights, the sum depends on the order. This module adds the
influences in slot order, whatever it is. With `Influences` in its usual
weight-descending order it reproduces Blender exactly in the cases above; to
reproduce Blender in every case pass an `Influences` whose slots are in dvert
order (``mesh.vertices[i].groups`` order) instead: nothing here assumes the
slots are sorted.

Speed. `DualQuaternionPlan` prepares a rig once and deforms each frame with
planar float64 arrays in cache-sized chunks (see the class);
`skin_dual_quaternion` builds one and deforms once. The sign test there takes
the dot product with the running sum from the bones' Gram matrix; it equals
the direct product up to float64 rounding, so the two could only disagree
where that product is within rounding of 0, which Blender's float32 does not
decide either.

Not covered (the caller's job): B-Bone segments, envelopes and
``use_envelope_multiply``, Multi Modifier, and the object transforms (premat
before, postmat after).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .influences import Influences
from .parallel import Scratch, blas_threads, run_chunks
from .skinning import BLENDER_MIN_CONTRIB

__all__ = [
    "BoneDualQuaternions",
    "DualQuaternionPlan",
    "bone_dual_quaternions",
    "matrix_to_quaternion",
    "skin_dual_quaternion",
]

# Blender's thresholds in mat4_to_dquat and is_orthonormal_m3.
_SCALE_EPSILON_SQUARED = 1e-4**2
_ORTHONORMAL_EPSILON = 1e-5
_IDENTITY3 = np.eye(3)
_IDENTITY_ROWS = np.eye(3, 4)


@dataclass(frozen=True, eq=False)
class BoneDualQuaternions:
    """Each bone's dual quaternion, as Blender's pchan deform_dual_quat.

    quat      : (B, 4) float64, real part (w, x, y, z), unit length
    trans     : (B, 4) float64, dual part
    scale     : (B, 3, 4) float64, affine rows of the scale/shear matrix;
                the identity for bones without one
    has_scale : (B,) bool, whether Blender split off a scale matrix
    """

    quat: np.ndarray
    trans: np.ndarray
    scale: np.ndarray
    has_scale: np.ndarray

    @property
    def bone_count(self) -> int:
        return self.quat.shape[0]


def _normalized(v: np.ndarray) -> np.ndarray:
    """(..., 3) float64 -> unit vectors; zero stays zero (as normalize_v3)."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, length, out=np.zeros_like(v), where=length > 1e-35)


def matrix_to_quaternion(matrices: np.ndarray) -> np.ndarray:
    """Blender's mat4_to_quat: the rotation of each matrix, w >= 0.

    matrices : (N, 3, 3) or (N, 4, 4) float, columns need not be unit length
    returns  : (N, 4) float64 unit quaternions (w, x, y, z)

    Columns are normalized first; a negative determinant negates the matrix
    and a non-finite one gives the identity, as Blender does. The sign rule
    (w >= 0, and on w == 0 the largest component's own rule) matters only
    where Blender's sign flip sees a dot product of exactly 0.
    """
    m = np.array(np.asarray(matrices, np.float64)[..., :3, :3])
    n = m.shape[0]
    m /= np.maximum(np.sqrt(np.einsum("nij,nij->nj", m, m))[:, None, :], 1e-35)
    det = _det3(m)
    finite = np.isfinite(det)
    if not finite.all():
        m[~finite] = np.eye(3)
    negative = det < 0
    if negative.any():
        m[negative] *= -1.0
    m9 = m.reshape(n, 9)
    m00, m11, m22 = m9[:, 0], m9[:, 4], m9[:, 8]
    # Divide by the largest of |w|, |x|, |y|, |z| (Mike Day's branches): 0 w, 1 x, 2 y, 3 z.
    branch = np.where(m22 < 0, np.where(m00 > m11, 1, 2), np.where(m00 < -m11, 3, 0))
    lanes = np.arange(n)
    # The branch's trace, 1 + m00 + m11 + m22 with the branch's signs: x - y is x + (-y) exactly.
    signs = _TRACE_SIGNS[branch]
    trace = 1 + signs[:, 0] * m00
    trace += signs[:, 1] * m11
    trace += signs[:, 2] * m22
    # The branch's other three numerators (its own is 0 here and set to s / 4 below).
    q = (m9 @ _BRANCH_NUMERATORS).reshape(n, 4, 4)[lanes, branch]
    s = 2.0 * np.sqrt(np.maximum(trace, 0.0))
    # A negative w numerator would give w < 0: flip s so w >= 0 (branch w's own is 0: never flips).
    np.negative(s, out=s, where=q[:, 0] < 0)
    # Plain divisions where nothing is 0 (every rotation: the branch's trace is its largest, >= 1).
    q *= (1.0 / s if s.all() else np.divide(1.0, s, out=np.zeros_like(s), where=s != 0))[:, None]
    q[lanes, branch] = 0.25 * s
    norm = np.sqrt(np.einsum("ni,ni->n", q, q))[:, None]
    if norm.all():
        q /= norm
        return q
    return np.divide(q, norm, out=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), where=norm > 0)


def _branch_numerators() -> np.ndarray:
    """mat3_normalized_to_quat's numerators as a linear map of a 3x3 matrix's 9 entries (3 row + column).

    returns : (9, 16) float64, column 4 branch + c the numerator of component
              c (w, x, y, z) in branch (w, x, y, z): the skew parts m21 - m12,
              m02 - m20, m10 - m01 and the symmetric parts m01 + m10, m02 +
              m20, m12 + m21 (each exact: one sum of two entries, the rest 0)
    """
    skew = {1: ((7, 1), (5, -1)), 2: ((2, 1), (6, -1)), 3: ((3, 1), (1, -1))}  # x, y, z
    symmetric = {(1, 2): (1, 3), (1, 3): (2, 6), (2, 3): (5, 7)}
    numerators = np.zeros((9, 16))
    for branch in range(4):
        for component in range(4):
            if component == branch:
                continue
            pair = tuple(sorted((branch, component)))
            if 0 in pair:
                for entry, sign in skew[pair[1]]:
                    numerators[entry, 4 * branch + component] = sign
            else:
                numerators[list(symmetric[pair]), 4 * branch + component] = 1.0
    return numerators


_BRANCH_NUMERATORS = _branch_numerators()
# Signs of m00, m11, m22 in each branch's trace (w, x, y, z).
_TRACE_SIGNS = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def _det3(m: np.ndarray) -> np.ndarray:
    """(N, 3, 3) float64 -> (N,) determinants, by cofactors (no LAPACK call: its BLAS workers would wake).

    ``m00 (m11 m22 - m12 m21) - m01 (m10 m22 - m12 m20) + m02 (m10 m21 - m11 m20)``, each
    element in that order; the three cofactors as (N, 3) arrays: 9 numpy calls, not 32 (for
    a rig's few bones, the calls are the cost).
    """
    m9 = m.reshape(-1, 9)
    factors = np.take(m9, _COFACTOR_ENTRIES, axis=1).reshape(-1, 4, 3)
    cofactors = factors[:, 0] * factors[:, 1]
    cofactors -= factors[:, 2] * factors[:, 3]
    terms = m9[:, :3] * cofactors
    det = terms[:, 0] - terms[:, 1]
    det += terms[:, 2]
    return det


# Cofactor k of the first row is m[1, a] m[2, b] - m[1, b] m[2, a], (a, b) = (1, 2), (0, 2), (0, 1):
# its four factors' flat indices (3 row + column), each factor for the three cofactors at once.
_COFACTOR_ENTRIES = np.array([[4, 3, 3], [8, 8, 7], [5, 5, 4], [7, 6, 6]]).ravel()


def _quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) float64 quaternions (w, x, y, z) -> (N, 3, 3) float64 rotations.

    Not normalized: for a quaternion of squared length L the result is L times
    a rotation, which is what mul_v3m3_dq relies on.
    """
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3), np.float64)
    r[:, 0, 0] = w * w + x * x - y * y - z * z
    r[:, 1, 1] = w * w + y * y - x * x - z * z
    r[:, 2, 2] = w * w + z * z - x * x - y * y
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 1] = 2 * (y * z + w * x)
    return r


def _orthogonalize_around_y(basis: np.ndarray) -> np.ndarray:
    """Blender's orthogonalize_m4(m, 1), up to column lengths.

    basis   : (N, 3, 3) float64, columns are the axes
    returns : (N, 3, 3) float64, a right-handed orthonormal frame keeping
              the direction of the Y column. (Blender then rescales the
              columns, which the quaternion that follows ignores.)
    """
    c0, c1, c2 = basis[:, :, 0], basis[:, :, 1], basis[:, :, 2]
    y = _normalized(c1)
    # Blender compares the raw (unnormalized) X column with 1 to choose the
    # helper axis; keep the same choice.
    from_x = np.einsum("ij,ij->i", y, c0) < 1
    from_z = ~from_x & (np.einsum("ij,ij->i", c0, c2) < 1)
    cycled = np.stack([y[:, 1], y[:, 2], y[:, 0]], axis=1)

    z_a = _normalized(np.cross(c0, y))
    x_a = np.cross(y, z_a)
    x_b = _normalized(np.cross(y, c2))
    x_c = _normalized(np.cross(y, cycled))
    x = np.where(from_x[:, None], x_a, np.where(from_z[:, None], x_b, x_c))
    z = np.where(from_x[:, None], z_a, np.cross(x, y))
    return np.stack([x, y, z], axis=2)


def _affine_inverse(m: np.ndarray) -> np.ndarray:
    """(N, 4, 4) float64 -> (N, 4, 4) float64 inverses (as invert_m4_m4)."""
    return np.linalg.inv(m)


def _dual_part(quat: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """0.5 * (0, t) * q: the dual part for rotation ``quat`` then translation t.

    quat        : (N, 4) float64
    translation : (N, 3) float64
    returns     : (N, 4) float64
    """
    v = quat[:, 1:]
    out = np.empty_like(quat)
    dot = translation * v
    real = dot[:, 0] + dot[:, 1]
    real += dot[:, 2]
    np.multiply(-0.5, real, out=out[:, 0])
    # 0.5 * (t w + t x v), the cross product written out as np.cross computes it (which cost
    # more than the rest together), its three components at once.
    cross = translation[:, _NEXT] * v[:, _AFTER_NEXT]
    cross -= translation[:, _AFTER_NEXT] * v[:, _NEXT]
    vector = translation * quat[:, :1]
    vector += cross
    np.multiply(0.5, vector, out=out[:, 1:])
    return out


# Component i of a x b is a[_NEXT[i]] b[_AFTER_NEXT[i]] - a[_AFTER_NEXT[i]] b[_NEXT[i]].
_NEXT = np.array([1, 2, 0])
_AFTER_NEXT = np.array([2, 0, 1])


def _to_4x4(matrices: np.ndarray, name: str) -> np.ndarray:
    """(B, 3, 4) float -> (B, 4, 4) float64 with a 0 0 0 1 last row; (B, 4, 4) as float64 (maybe the input itself: read only)."""
    m = np.asarray(matrices, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"{name} must be (B, 4, 4) or (B, 3, 4), got shape {m.shape}.")
    if m.shape[1] == 4:
        # Already what the copy below would be (callers only read it); another layout is copied,
        # since matrix products' bits depend on it.
        return m if m.flags.c_contiguous else np.ascontiguousarray(m)
    out = np.zeros((m.shape[0], 4, 4), np.float64)
    out[:, :3, :] = m[:, :3, :]
    out[:, 3, 3] = 1.0
    if m.shape[1] == 4:
        out[:, 3, :] = m[:, 3, :]
    return out


def bone_dual_quaternions(deform_matrices: np.ndarray, rest_matrices: np.ndarray | None = None) -> BoneDualQuaternions:
    """Blender's mat4_to_dquat for every bone.

    deform_matrices : (B, 4, 4) or (B, 3, 4) float, chan_mat
                      ``pose_bone.matrix @ bone.matrix_local.inverted()``
    rest_matrices   : (B, 4, 4) or (B, 3, 4) float, ``bone.matrix_local``
                      (Blender's basemat), or None. Needed only for bones whose
                      deform matrix carries scale or shear: the split into
                      rotation and scale is made in the bone's own frame.

    Raises ValueError when a bone needs the split and ``rest_matrices`` is None.
    """
    mat = _to_4x4(deform_matrices, "deform_matrices")
    bone_count = mat.shape[0]
    if rest_matrices is None:
        base = None
    else:
        base = _to_4x4(rest_matrices, "rest_matrices")
        if base.shape[0] != bone_count:
            raise ValueError(f"expected {bone_count} rest matrices, got {base.shape[0]}.")

    # 1. Does Blender split off scale? D must be orthonormal with det >= 0 and
    # P = D @ A must have unit columns. A bone's rest matrix is rigid, so
    # without A the column lengths of D stand in for those of P.
    lin = mat[:, :3, :3]
    gram = lin.transpose(0, 2, 1) @ lin  # column dot products
    gram -= _IDENTITY3
    # any(), not max(): a NaN entry must not hide another entry's deviation.
    not_orthonormal = (np.abs(gram, out=gram) > _ORTHONORMAL_EPSILON).reshape(bone_count, 9).any(axis=1)
    pose = mat if base is None else mat @ base
    col_len = np.sqrt(np.einsum("nij,nij->nj", pose[:, :3, :3], pose[:, :3, :3]))
    col_len -= 1.0
    scaled = np.einsum("nj,nj->n", col_len, col_len) > _SCALE_EPSILON_SQUARED
    has_scale = not_orthonormal | (_det3(lin) < 0) | scaled

    rigid = mat
    scale = np.empty((bone_count, 3, 4), np.float64)
    scale[:] = _IDENTITY_ROWS
    if has_scale.any():
        split = np.flatnonzero(has_scale)
        if base is None:
            raise ValueError(
                f"{split.size} deform matrices carry scale or shear (first: bone {int(split[0])}); "
                "Blender splits it off in the bone's rest frame, so rest_matrices are required."
            )
        # 2. Rotation of the pose matrix, orthogonalized around the bone's Y
        # axis ("to avoid flipping with stretched bones"), keeping its origin.
        p = pose[split]
        base_rot = np.zeros_like(p)
        base_rot[:, :3, :3] = _quaternion_to_matrix(matrix_to_quaternion(_orthogonalize_around_y(p[:, :3, :3])))
        base_rot[:, :3, 3] = p[:, :3, 3]
        base_rot[:, 3, 3] = 1.0
        base_inv = _affine_inverse(base[split])
        rigid = mat.copy()
        rigid[split] = base_rot @ base_inv
        remainder = _affine_inverse(base_rot) @ p
        scale[split] = (base[split] @ remainder @ base_inv)[:, :3, :]

    quat = matrix_to_quaternion(rigid)
    trans = _dual_part(quat, rigid[:, :3, 3])
    return BoneDualQuaternions(quat, trans, scale, has_scale)


def skin_dual_quaternion(
    positions: np.ndarray,
    influences: Influences,
    deform_matrices: np.ndarray,
    mask: np.ndarray | None = None,
    rest_matrices: np.ndarray | None = None,
) -> np.ndarray:
    """Blender-exact Preserve Volume skinning, one shot.

    positions       : (V, 3) float32, in armature space (after premat)
    influences      : (V, K) bone indices int32 (-1 unused) and weights
                      float32 (unnormalized); added in slot order
    deform_matrices : (B, 4, 4) or (B, 3, 4) float, chan_mat per bone, in
                      armature space
    mask            : (V,) float32 or None, the modifier's vertex-group factor
                      (already ``1 - w`` when Invert is set)
    rest_matrices   : (B, 4, 4) or (B, 3, 4) float or None, ``bone.matrix_local``;
                      required when a deform matrix has scale or shear
    returns         : (V, 3) float32, in armature space (apply postmat after)

    Builds a `DualQuaternionPlan` without grouping (a one-shot call would not
    earn the sort back) and deforms once; deforming many frames of one rig,
    build the plan once instead.
    """
    p = np.asarray(positions)
    if p.shape != (influences.vertex_count, 3):
        raise ValueError(f"positions must be ({influences.vertex_count}, 3), got {p.shape}.")
    bone_count = _to_4x4(deform_matrices, "deform_matrices").shape[0]
    plan = DualQuaternionPlan(influences, bone_count, mask, grouped=False)
    return plan.deform(p, deform_matrices, rest_matrices)


def _pivot_dual_parts(dq: BoneDualQuaternions) -> np.ndarray:
    """Each bone's dual part at a pivot p, as an affine map of p.

    returns : (B, 4, 4) float64 H with ``dual(p) = H @ (p, 1)``:
              ``trans + 0.5 * q * (0, X p - p)``, X the bone's scale matrix.
              That adds ``R (X p - p)`` to the bone's translation, so a bone
              alone maps its pivot exactly to ``D @ p``. For a bone without
              scale X - I is 0 and H is the constant ``trans``.
    """
    w, v = dq.quat[:, 0], dq.quat[:, 1:]
    # left[b] @ d == 0.5 * q_b * (0, d), a (4, 3) matrix per bone.
    left = np.zeros((dq.bone_count, 4, 3), np.float64)
    left[:, 0, :] = -0.5 * v
    left[:, 1:, :] = 0.5 * w[:, None, None] * np.eye(3)
    left[:, 1, 1] -= 0.5 * v[:, 2]
    left[:, 1, 2] += 0.5 * v[:, 1]
    left[:, 2, 0] += 0.5 * v[:, 2]
    left[:, 2, 2] -= 0.5 * v[:, 0]
    left[:, 3, 0] -= 0.5 * v[:, 1]
    left[:, 3, 1] += 0.5 * v[:, 0]
    shift = dq.scale - np.eye(3, 4)  # (X - I), affine rows
    h = np.empty((dq.bone_count, 4, 4), np.float64)
    h[:, :, :3] = left @ shift[:, :, :3]
    h[:, :, 3] = dq.trans + np.einsum("bij,bj->bi", left, shift[:, :, 3])
    return h


# Vertices per chunk of the per-frame work: a chunk's float64 temporaries
# then stay in the L2 cache.
_CHUNK = 16384

# Runs of vertices with one bone combination are blended with one small
# matrix product each when they are on average at least this long; shorter,
# each slot's table columns are gathered instead.
_MIN_MEAN_RUN = 256

# Bone pairs are found through a (B + 1)^2 table up to this size, else sorted.
_MAX_PAIR_TABLE = 1 << 24

# Runs whose (r, C) tables a grouped chunk gathers at once.
_RUN_TABLES = 256

# Rows of the per-bone table: real part (4), dual part's constant (4), then
# the dual part's dependence on the pivot (4 x 3, zero for unscaled bones).
_RIGID_ROWS = 8
_ALL_ROWS = 20


class DualQuaternionPlan:
    """Blender-exact Preserve Volume skinning of a fixed set of influences.

    Build once per rig (weights and mask fixed), then call `deform` per frame.
    The result is the module's rule (see the module docstring), in float64
    inside, slots added in the order the Influences give.

    Built once: the vertices Blender moves (weight total above 1e-4, mask not
    0), each with its used slots (weight not 0) moved to the front in their
    original order (unused slots add nothing and flip nothing, so no sum
    changes), as planar (C, M) bone and weight arrays. The vertices keep the
    mesh's order: no permutation to gather or scatter. Where consecutive
    vertices share their bone combination in long runs (meshes are usually
    stored that way) the plan keeps the runs.

    Per frame:
    1. Each bone's dual quaternion (B small) as columns of an (r, B + 1)
       table (r = 8, or 20 when a bone used by a vertex has scale); column B
       is zero and serves unused slots.
    2. Sign flips: the dot product of slot k's real part with the running sum
       is ``sum_j s_j w_j G[b_j, b_k]`` over the earlier slots j, with
       G = Q^T Q the (B + 1, B + 1) Gram matrix of the bones' real parts. When
       no pair of bones sharing a vertex has G < 0 and no weight is negative,
       no dot product can be negative and nothing flips: that is decided per
       run (or for the whole rig) from G alone, and the per-vertex step runs
       only for the vertices that need it.
    3. In chunks of `_CHUNK` vertices, the blend (one (r, c) @ (c, n) product
       per run, or one gathered (r, n) table per slot) and then the point
       transform (mul_v3m3_dq) and the mask as planar float64 elementwise work.
    """

    def __init__(
        self,
        influences: Influences,
        bone_count: int,
        mask: np.ndarray | None = None,
        grouped: bool | None = None,
    ):
        """
        influences : (V, K) bone indices int32 (-1 unused) and weights float32,
                     added in slot order
        bone_count : B, the number of deform matrices `deform` will receive
        mask       : (V,) float32 or None, the modifier's vertex-group factor
        grouped    : blend runs of one bone combination with a matrix product:
                     None decides from the mean run length (for tests: True
                     or False forces the choice)
        """
        self.vertex_count = influences.vertex_count
        self.bone_count = int(bone_count)
        mask = self._checked_mask(influences, mask)
        rows, used, idx, weights = self._moved_vertices(influences, mask)
        self._slots_in_front(used, idx, weights)
        self._runs(grouped)
        self._bone_pairs()
        self._factor = None
        self._scratch = Scratch()
        if mask is not None:
            factor = mask if rows is None else mask[rows]
            if (factor != 1).any():
                self._factor = factor.astype(np.float64)  # (M,)

    @property
    def scratch_bytes(self) -> int:
        """Memory the plan keeps between frames for its chunks' buffers: per worker, float64 rows
        of a chunk (blend 2r + points and result 6, and C + 3 for per-chunk sign flips; r = 8 or
        20 rows of the bone table, C slots). The bench adds it to each frame's peak."""
        return self._scratch.nbytes

    def _checked_mask(self, influences: Influences, mask: np.ndarray | None) -> np.ndarray | None:
        """Phase 0: bone indices in range; the mask as (V,) float32 or None."""
        idx = influences.bone_indices
        if idx.size and idx.max(initial=-1) >= self.bone_count:
            raise ValueError(f"bone index {int(idx.max())} is out of range for {self.bone_count} bones.")
        if mask is None:
            return None
        mask = np.asarray(mask, np.float32)
        if mask.shape != (self.vertex_count,):
            raise ValueError(f"mask must be ({self.vertex_count},), got {mask.shape}.")
        return mask

    def _moved_vertices(self, influences: Influences, mask: np.ndarray | None):
        """Phase 1: the vertices Blender moves (float32 contrib above 1e-4, mask not 0).

        returns : rows ((M,) intp, or None for every vertex), and their used
                  (M, K) bool, bone indices (M, K) and weights (M, K) float32
        """
        idx = influences.bone_indices
        weights = influences.weights
        used = (idx >= 0) & (weights != 0)
        # Blender's contrib: float32, in slot order, only used weights.
        contrib = np.zeros(self.vertex_count, np.float32)
        for k in range(influences.slot_count):
            contrib += np.where(used[:, k], weights[:, k], np.float32(0))
        moved = contrib > BLENDER_MIN_CONTRIB
        if mask is not None:
            moved &= mask != 0
        if moved.all():
            rows = None  # every vertex: slices instead of gathers
        else:
            rows = np.flatnonzero(moved)
            used, idx, weights = used[rows], idx[rows], weights[rows]
        self._rows = rows  # (M,) intp, the vertices moved; None for all
        self._count = self.vertex_count if rows is None else rows.size
        return rows, used, idx, weights

    def _slots_in_front(self, used: np.ndarray, idx: np.ndarray, weights: np.ndarray) -> None:
        """Phase 2: used slots first, keeping their order; slots no vertex uses dropped; planar (C, M) arrays."""
        bones = np.where(used, idx, self.bone_count).astype(np.intp)
        w = np.where(used, weights, np.float32(0))
        if not (used[:, 1:] <= used[:, :-1]).all():
            front = np.argsort(~used, axis=1, kind="stable")
            bones = np.take_along_axis(bones, front, axis=1)
            w = np.take_along_axis(w, front, axis=1)
        slots = int(used.sum(axis=1).max(initial=0))
        self._bones = np.ascontiguousarray(bones[:, :slots].T)  # (C, M) intp, B where unused
        self._weights = np.ascontiguousarray(w[:, :slots].T, dtype=np.float64)  # (C, M)
        self._bone_used = np.bincount(bones[:, :slots].ravel(), minlength=self.bone_count + 1)[:-1] > 0  # (B,)
        self._any_negative = bool((w < 0).any())
        self._pairs = [(j, k) for k in range(slots) for j in range(k)]

    def _runs(self, grouped: bool | None) -> None:
        """Phase 3: runs of one bone combination, cut at chunk bounds, when they are long enough to pay."""
        count, slots = self._count, self._bones.shape[0]
        change = np.flatnonzero((self._bones[:, 1:] != self._bones[:, :-1]).any(axis=0)) + 1
        run_count = change.size + 1
        self._grouped = bool(slots) and (grouped if grouped is not None else count >= _MIN_MEAN_RUN * run_count)
        if not self._grouped:
            return
        cuts = np.union1d(change, np.arange(0, count, _CHUNK)[1:])
        starts = np.concatenate(([0], cuts, [count])).astype(np.intp)
        self._starts = starts  # (R + 1,) segment bounds
        self._run_bones = np.ascontiguousarray(self._bones[:, starts[:-1]].T)  # (R, C)
        self._run_slots = (self._run_bones < self.bone_count).sum(axis=1)
        self._run_negative = np.logical_or.reduceat((self._weights < 0).any(axis=0), starts[:-1])
        # Segments of each chunk: chunk i holds segments first[i] .. first[i + 1] - 1.
        self._chunk_first = np.searchsorted(starts[:-1], np.arange(0, count + _CHUNK, _CHUNK))

    def _bone_pairs(self) -> None:
        """Phase 4: the bone pairs (j before k) that share a vertex, as flat Gram indices (the sign test's)."""
        base = self.bone_count + 1
        pair_source = self._run_bones.T if self._grouped else self._bones
        if base * base <= _MAX_PAIR_TABLE:
            present = np.zeros(base * base, bool)
            for j, k in self._pairs:
                present[pair_source[j] * base + pair_source[k]] = True
            self._pair_codes = np.flatnonzero(present)
        else:
            codes = [pair_source[j] * base + pair_source[k] for j, k in self._pairs]
            self._pair_codes = np.unique(np.concatenate(codes)) if codes else np.zeros(0, np.intp)

    def deform(
        self,
        positions: np.ndarray,
        deform_matrices: np.ndarray,
        rest_matrices: np.ndarray | None = None,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Skin the vertices.

        positions       : (V, 3) float32, in armature space (after premat)
        deform_matrices : (B, 4, 4) or (B, 3, 4) float, chan_mat per bone
        rest_matrices   : (B, 4, 4) or (B, 3, 4) float or None,
                          ``bone.matrix_local``; required when a deform matrix
                          has scale or shear
        out             : (V, 3) float32 or None, written and returned (not
                          ``positions`` itself); None allocates it
        returns         : (V, 3) float32; vertices Blender leaves alone are
                          copied unchanged
        """
        # BLAS on one thread for the whole frame: the chunks run on every core already, and even
        # the (B + 1, 4) @ (4, B + 1) Gram product woke OpenBLAS's workers from 256 bones up.
        with blas_threads(1):
            return self._deform(positions, deform_matrices, rest_matrices, out)

    def _deform(self, positions, deform_matrices, rest_matrices, out) -> np.ndarray:
        """`deform`'s work, BLAS on one thread."""
        p = np.asarray(positions)
        if p.shape != (self.vertex_count, 3):
            raise ValueError(f"positions must be ({self.vertex_count}, 3), got {p.shape}.")
        dq = bone_dual_quaternions(deform_matrices, rest_matrices)
        if dq.bone_count != self.bone_count:
            raise ValueError(f"expected {self.bone_count} deform matrices, got {dq.bone_count}.")
        p = np.asarray(p, np.float32)
        count = self._count
        if out is None:
            out = np.empty((self.vertex_count, 3), np.float32)
        elif (
            not isinstance(out, np.ndarray)
            or out.shape != (self.vertex_count, 3)
            or out.dtype != np.float32
            or np.shares_memory(out, p)
        ):
            raise ValueError(f"out must be a separate ({self.vertex_count}, 3) float32 array.")
        # Vertices Blender leaves alone keep their input; the moved ones are written per chunk.
        if self._rows is not None or count == 0 or not self._bones.shape[0]:
            out[:] = p
        if count == 0 or not self._bones.shape[0]:
            return out

        scaled = bool((dq.has_scale & self._bone_used).any())
        table = np.zeros((_ALL_ROWS if scaled else _RIGID_ROWS, self.bone_count + 1), np.float64)
        table[0:4, :-1] = dq.quat.T
        if scaled:
            h = _pivot_dual_parts(dq)  # (B, 4, 4): dual part = h @ (p, 1)
            table[4:8, :-1] = h[:, :, 3].T
            table[8:20, :-1] = h[:, :, :3].reshape(-1, 12).T
        else:
            table[4:8, :-1] = dq.trans.T
        real = np.zeros((self.bone_count + 1, 4), np.float64)
        real[:-1] = dq.quat
        signed, flat = self._signed_weights(real @ real.T)  # the Gram matrix in float64: it decides the flips

        with self._scratch.borrowed() as scratch:
            # Chunks write disjoint rows of out: safe on every core.
            run_chunks(lambda chunk, s, e: self._skin_chunk(chunk, s, e, p, table, signed, flat, out, scratch), count, _CHUNK)
        return out

    def _skin_chunk(self, chunk, s, e, p, table, signed, flat, out, scratch) -> None:
        """Vertices s..e-1 of the moved ones: blend, apply, mask, write to out.

        p      : (V, 3) float32 input positions
        table  : (r, B + 1) float64, the bones' dual quaternion rows (`deform`)
        signed : (C, M) float64, the weights with Blender's sign flips (see `_signed_weights`)
        flat   : the flattened Gram matrix when this chunk applies the flips itself, else None
        out    : (V, 3) float32
        scratch: the plan's `parallel.Scratch` for this call
        """
        rows, factor, n = self._rows, self._factor, e - s
        # Contiguous (r, n) buffers: np.take into them (indices known
        # valid, so mode="clip") is about twice as fast as into a slice.
        blended = scratch.array("blended", (table.shape[0], n), np.float64)
        if self._grouped:
            starts, run_slots = self._starts, self._run_slots
            first, last = self._chunk_first[chunk], self._chunk_first[chunk + 1]
            # The runs' (r, C) tables gathered _RUN_TABLES runs at a time, not one gather per run
            # (7-11% of a frame at 100k / 256 bones), and at most _RUN_TABLES tables held.
            for batch in range(first, last, _RUN_TABLES):
                run_tables = np.take(table, self._run_bones[batch : min(batch + _RUN_TABLES, last)], axis=1)
                for g in range(batch, min(batch + _RUN_TABLES, last)):
                    a, b, c = starts[g], starts[g + 1], run_slots[g]
                    np.matmul(run_tables[:, g - batch, :c], signed[:c, a:b], out=blended[:, a - s : b - s])
        else:
            term = scratch.array("term", blended.shape, np.float64)
            weights = signed[:, s:e] if flat is None else self._chunk_signs(flat, s, e, scratch)
            np.take(table, self._bones[0, s:e], axis=1, out=blended, mode="clip")
            blended *= weights[0]
            for k in range(1, self._bones.shape[0]):
                np.take(table, self._bones[k, s:e], axis=1, out=term, mode="clip")
                term *= weights[k]
                blended += term
        # Planar float64 points straight from the (V, 3) input: 1-D strided copies, no (3, V) transpose.
        points = scratch.array("points", (3, n), np.float64)
        for j in range(3):
            points[j] = p[s:e, j] if rows is None else p[rows[s:e], j]
        # The blend's second buffer ("term": spent once blended is complete) serves as the point
        # transform's scratch, and its first 3 rows as the mask's after that.
        work = scratch.array("term", blended.shape, np.float64)
        moved = _apply_planar(blended, points, scratch.array("moved", (3, n), np.float64), work)
        if factor is not None:
            f = factor[s:e]
            partial = work[:3]
            np.subtract(moved, points, out=partial)
            partial *= f
            partial += points
            np.copyto(moved, partial, where=f != 1)  # a factor of 1 keeps the moved bits exactly
        for j in range(3):
            if rows is None:
                out[s:e, j] = moved[j]
            else:
                out[rows[s:e], j] = moved[j]

    def _signed_weights(self, gram: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The weights with Blender's sign flips applied, or what each chunk needs to apply them.

        gram    : (B + 1, B + 1) float64, dot products of the bones' real parts
        returns : the (C, M) float64 weights to blend (the plan's own array
                  when nothing flips), and None; or, for a plan that gathers
                  (not grouped) and may flip, the plan's weights and the
                  flattened Gram matrix, for `_chunk_signs` per chunk (on
                  every core, in cache, without a (C, M) copy)
        """
        weights = self._weights
        flat = gram.ravel()
        if not self._pairs or (not self._any_negative and not (flat[self._pair_codes] < 0).any()):
            return weights, None
        if not self._grouped:
            return weights, flat
        base = self.bone_count + 1
        need = self._run_negative.copy()
        for j, k in self._pairs:
            need |= flat[self._run_bones[:, j] * base + self._run_bones[:, k]] < 0
        sel = None if need.all() else np.flatnonzero(np.repeat(need, np.diff(self._starts)))
        bones = self._bones if sel is None else self._bones[:, sel]
        w = weights if sel is None else weights[:, sel]
        count = bones.shape[1]
        signed = np.empty_like(w)
        _apply_sign_flips(flat, base, bones, w, signed, np.empty(count), np.empty(count), np.empty(count, np.intp))
        if sel is None:
            return signed, None
        out = weights.copy()
        out[:, sel] = signed
        return out, None

    def _chunk_signs(self, flat: np.ndarray, s: int, e: int, scratch: Scratch) -> np.ndarray:
        """Moved vertices s..e-1's weights with the sign flips (`_apply_sign_flips`, as `_signed_weights`).

        flat    : ((B + 1)^2,) float64, the flattened Gram matrix
        returns : (C, e - s) float64, a scratch array
        """
        w = self._weights[:, s:e]
        signed = scratch.array("signed", w.shape, np.float64)
        _apply_sign_flips(
            flat,
            self.bone_count + 1,
            self._bones[:, s:e],
            w,
            signed,
            scratch.array("dot", (e - s,), np.float64),
            scratch.array("dot_term", (e - s,), np.float64),
            scratch.array("pair_code", (e - s,), np.intp),
        )
        return signed


def _apply_sign_flips(flat, base, bones, weights, signed, dot, term, code) -> None:
    """Blender's sign flips in slot order: slot k's weight is negated where its bone's real part has a
    negative dot product with the sum of the earlier (signed) slots, ``sum_j s_j w_j G[b_j, b_k]``.

    flat      : ((B + 1)^2,) float64, the flattened Gram matrix G; base = B + 1
    bones     : (C, n) intp, B where a slot is unused
    weights   : (C, n) float64
    signed    : (C, n) float64, written: the weights with the flips
    dot, term : (n,) float64 scratch; code : (n,) intp scratch
    """
    signed[:] = weights
    for k in range(1, bones.shape[0]):
        dot[:] = 0.0
        for j in range(k):
            np.multiply(bones[j], base, out=code)
            code += bones[k]
            np.take(flat, code, out=term, mode="clip")
            term *= signed[j]
            dot += term
        np.negative(weights[k], out=signed[k], where=dot < 0)


def _apply_planar(dq: np.ndarray, points: np.ndarray, out: np.ndarray, work: np.ndarray) -> np.ndarray:
    """Blender's mul_v3m3_dq without scale, on planar arrays.

    dq      : (8, n) or (20, n) float64, an unnormalized dual quaternion per
              point: real part (w, x, y, z), dual part's constant, and (20
              rows) the dual part's dependence on the point, row 8 + 3 i + j
              the coefficient of coordinate j in dual component i
    points  : (3, n) float64
    out     : (3, n) float64, written and returned: ``(rotate(q, p) + 2 vec(t q*)) / |q|^2``;
              0 where the real part is 0, as in Blender
    work    : (8, n) float64 scratch, (12, n) for 20-row dq; nothing else is allocated

    Dividing by |q|^2 makes normalize_dq's division by contrib irrelevant
    here, so it is skipped. With v the real part's vector part and t the dual
    part: ``rotate(q, p) + 2 vec(t q*) = p (w^2 - |v|^2)
    + 2 (v (v.p - t0) + v x (w p + t_v) + w t_v)``.

    The three coordinates go through one (3, n) call where the formula allows (32 calls, not
    52: at 10k vertices a call's overhead is a third of its time); each element still sees the
    same operations, operands in the same order, as coordinate by coordinate: the same bits.
    """
    w, v = dq[0], dq[1:4]
    t0, t_v = dq[4], dq[5:8]
    tmp, half, inverse, a = work[0:3], work[3], work[4], work[5]
    if dq.shape[0] == _ALL_ROWS:
        # The dual part at each point: t_i = c_i0 px + t_i + c_i1 py + c_i2 pz.
        dual, term = work[8:12], work[0:4]
        coefficients = dq[8:20].reshape(4, 3, -1)
        np.multiply(coefficients[:, 0], points[0], out=dual)
        dual += dq[4:8]
        dual += np.multiply(coefficients[:, 1], points[1], out=term)
        dual += np.multiply(coefficients[:, 2], points[2], out=term)
        t0, t_v = dual[0], dual[1:4]
    np.multiply(w, w, out=half)
    np.multiply(v, v, out=tmp)  # |v|^2 = x^2 + y^2 + z^2, then |q|^2 and (w^2 - |v|^2) / 2
    vv = np.add(tmp[0], tmp[1], out=a)
    vv += tmp[2]
    np.add(half, vv, out=inverse)
    half -= vv
    half *= 0.5
    np.divide(2.0, inverse, out=inverse, where=inverse > 0)  # 2 / |q|^2 (0 stays 0)
    np.multiply(v, points, out=tmp)  # a = v.p - t0
    np.add(tmp[0], tmp[1], out=a)
    a += tmp[2]
    a -= t0
    # (p (w^2 - |v|^2) / 2 + v a + v x r + w t) * 2 / |q|^2, with r = w p + t_v
    np.multiply(points, half, out=out)
    out += np.multiply(v, a, out=tmp)
    r = np.multiply(w, points, out=tmp)
    r += t_v
    cross = a  # spent: the cross product's scratch row
    for o, (c1, r2, c2, r1) in zip(out, ((1, 2, 2, 1), (2, 0, 0, 2), (0, 1, 1, 0)), strict=True):
        o += np.multiply(v[c1], r[r2], out=cross)
        o -= np.multiply(v[c2], r[r1], out=cross)
    out += np.multiply(w, t_v, out=tmp)
    out *= inverse
    return out
