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

Not covered (the caller's job): B-Bone segments, envelopes and
``use_envelope_multiply``, Multi Modifier, and the object transforms (premat
before, postmat after).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .influences import Influences
from .skinning import BLENDER_MIN_CONTRIB

__all__ = [
    "BoneDualQuaternions",
    "bone_dual_quaternions",
    "matrix_to_quaternion",
    "skin_dual_quaternion",
]

# Blender's thresholds in mat4_to_dquat and is_orthonormal_m3.
_SCALE_EPSILON_SQUARED = 1e-4**2
_ORTHONORMAL_EPSILON = 1e-5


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
    m /= np.maximum(np.linalg.norm(m, axis=-2, keepdims=True), 1e-35)
    det = np.linalg.det(m)
    m[~np.isfinite(det)] = np.eye(3)
    m[det < 0] *= -1.0
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # Skew parts (w-carrying) and symmetric parts of the matrix.
    kx, ky, kz = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    sxy, sxz, syz = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]

    # Pick the largest of |w|, |x|, |y|, |z| to divide by (Mike Day's branches).
    use_x = (m22 < 0) & (m00 > m11)
    use_y = (m22 < 0) & ~(m00 > m11)
    use_z = (m22 >= 0) & (m00 < -m11)
    trace = np.select(
        [use_x, use_y, use_z],
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        1 + m00 + m11 + m22,
    )
    s = 2.0 * np.sqrt(np.maximum(trace, 0.0))
    # A negative skew part would give w < 0: flip s so w >= 0.
    skew = np.select([use_x, use_y, use_z], [kx, ky, kz], 1.0)
    s = np.where(skew < 0, -s, s)
    inv = np.divide(1.0, s, out=np.zeros_like(s), where=s != 0)
    big = 0.25 * s
    q = np.empty((m.shape[0], 4), np.float64)
    q[:, 0] = np.select([use_x, use_y, use_z], [kx * inv, ky * inv, kz * inv], big)
    q[:, 1] = np.select([use_x, use_y, use_z], [big, sxy * inv, sxz * inv], kx * inv)
    q[:, 2] = np.select([use_x, use_y, use_z], [sxy * inv, big, syz * inv], ky * inv)
    q[:, 3] = np.select([use_x, use_y, use_z], [sxz * inv, syz * inv, big], kz * inv)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return np.divide(q, norm, out=np.tile([1.0, 0.0, 0.0, 0.0], (q.shape[0], 1)), where=norm > 0)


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
    w, v = quat[:, :1], quat[:, 1:]
    out = np.empty_like(quat)
    out[:, 0] = -0.5 * np.einsum("ij,ij->i", translation, v)
    out[:, 1:] = 0.5 * (translation * w + np.cross(translation, v))
    return out


def _to_4x4(matrices: np.ndarray, name: str) -> np.ndarray:
    """(B, 3, 4) or (B, 4, 4) float -> (B, 4, 4) float64 with a 0 0 0 1 last row."""
    m = np.asarray(matrices, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"{name} must be (B, 4, 4) or (B, 3, 4), got shape {m.shape}.")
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
    gram = np.einsum("nji,njk->nik", lin, lin)  # column dot products
    off_diagonal = np.abs(gram - np.eye(3)) > _ORTHONORMAL_EPSILON
    not_orthonormal = off_diagonal.any(axis=(1, 2))
    pose = mat if base is None else mat @ base
    col_len = np.linalg.norm(pose[:, :3, :3], axis=1)
    scaled = ((col_len - 1.0) ** 2).sum(axis=1) > _SCALE_EPSILON_SQUARED
    has_scale = not_orthonormal | (np.linalg.det(mat) < 0) | scaled

    rigid = mat.copy()
    scale = np.tile(np.eye(4), (bone_count, 1, 1))
    split = np.flatnonzero(has_scale)
    if split.size:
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
        rigid[split] = base_rot @ base_inv
        remainder = _affine_inverse(base_rot) @ p
        scale[split] = base[split] @ remainder @ base_inv

    quat = matrix_to_quaternion(rigid)
    trans = _dual_part(quat, rigid[:, :3, 3])
    return BoneDualQuaternions(quat, trans, np.ascontiguousarray(scale[:, :3, :]), has_scale)


def skin_dual_quaternion(
    positions: np.ndarray,
    influences: Influences,
    deform_matrices: np.ndarray,
    mask: np.ndarray | None = None,
    rest_matrices: np.ndarray | None = None,
) -> np.ndarray:
    """Blender-exact Preserve Volume skinning.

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
    """
    p = np.asarray(positions)
    vertex_count = influences.vertex_count
    if p.shape != (vertex_count, 3):
        raise ValueError(f"positions must be ({vertex_count}, 3), got {p.shape}.")
    dq = bone_dual_quaternions(deform_matrices, rest_matrices)
    idx = influences.bone_indices
    if idx.size and idx.max(initial=-1) >= dq.bone_count:
        raise ValueError(f"bone index {int(idx.max())} is out of range for {dq.bone_count} bones.")
    if mask is not None:
        mask = np.asarray(mask, np.float32)
        if mask.shape != (vertex_count,):
            raise ValueError(f"mask must be ({vertex_count},), got {mask.shape}.")

    p64 = p.astype(np.float64)
    # One gathered row per influence: the real part, then the dual part as an
    # affine function of the pivot (columns for x, y, z and the constant).
    table = np.concatenate([dq.quat, _pivot_dual_parts(dq).transpose(0, 2, 1).reshape(-1, 16)], axis=1)
    x, y, z = p64[:, 0:1], p64[:, 1:2], p64[:, 2:3]
    sum_quat = np.zeros((vertex_count, 4), np.float64)
    sum_trans = np.zeros((vertex_count, 4), np.float64)
    contrib = np.zeros(vertex_count, np.float32)
    for k in range(influences.slot_count):
        w32 = influences.weights[:, k]
        used = (idx[:, k] >= 0) & (w32 != 0)
        if not used.any():
            continue
        row = table[np.where(used, idx[:, k], 0)]
        quat = row[:, 0:4]
        trans = row[:, 4:8] * x + row[:, 8:12] * y + row[:, 12:16] * z + row[:, 16:20]
        w = np.where(used, w32.astype(np.float64), 0.0)
        # Interpolate the short way round: negate against the running sum.
        w[(quat * sum_quat).sum(axis=1) < 0] *= -1.0
        sum_quat += w[:, None] * quat
        sum_trans += w[:, None] * trans
        # Blender sums in float32, in this order; only used weights count.
        contrib[used] += w32[used]

    moved = contrib > BLENDER_MIN_CONTRIB
    if mask is not None:
        moved &= mask != 0
    out = p64.copy()
    if moved.any():
        blended = _apply_dual_quaternion(sum_quat[moved], sum_trans[moved], p64[moved])
        if mask is None:
            out[moved] = blended
        else:
            factor = mask[moved].astype(np.float64)
            partial = p64[moved] + (blended - p64[moved]) * factor[:, None]
            out[moved] = np.where((mask[moved] == 1)[:, None], blended, partial)
    return out.astype(np.float32)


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


def _apply_dual_quaternion(quat: np.ndarray, trans: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Blender's mul_v3m3_dq without scale: ``(M p + t) / |q|^2``.

    quat, trans : (N, 4) float64, an unnormalized dual quaternion per point
    points      : (N, 3) float64
    returns     : (N, 3) float64; 0 where the real part is 0, as in Blender

    Dividing by |q|^2 makes normalize_dq's division by contrib irrelevant
    here, so it is skipped.
    """
    w, qx, qy, qz = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    t0, t1, t2, t3 = trans[:, 0], trans[:, 1], trans[:, 2], trans[:, 3]
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty_like(points)
    # Rotation by the unnormalized quaternion (|q|^2 times a rotation), plus
    # 2 * vector part of trans * conjugate(quat).
    out[:, 0] = (
        (w * w + qx * qx - qy * qy - qz * qz) * px
        + 2 * (qx * qy - w * qz) * py
        + 2 * (qx * qz + w * qy) * pz
        + 2 * (w * t1 - t0 * qx - t2 * qz + t3 * qy)
    )
    out[:, 1] = (
        2 * (qx * qy + w * qz) * px
        + (w * w + qy * qy - qx * qx - qz * qz) * py
        + 2 * (qy * qz - w * qx) * pz
        + 2 * (w * t2 - t0 * qy - t3 * qx + t1 * qz)
    )
    out[:, 2] = (
        2 * (qx * qz - w * qy) * px
        + 2 * (qy * qz + w * qx) * py
        + (w * w + qz * qz - qx * qx - qy * qy) * pz
        + 2 * (w * t3 - t0 * qz - t1 * qy + t2 * qx)
    )
    len2 = (quat * quat).sum(axis=1)
    inv_len2 = np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 > 0)
    return out * inv_len2[:, None]
