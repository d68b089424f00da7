"""Vertex animation textures (the VAT export format): layout, quantization, normal encoding, decoding.

Pure numpy; operators/verbs/export_vat.py reads the baked frames and writes the files.

Layout (docs/vat.md)
    One texel per vertex and frame. Vertex ``v`` of frame ``k`` is at column
    ``v % width`` and row ``k * rows_per_frame + v // width``, rows counted
    from the image's top. ``width`` is at most the maximum side; a mesh with
    more vertices wraps onto ``rows_per_frame`` rows per frame, and the width
    is then the smallest that still fits (``ceil(V / rows_per_frame)``), so
    the last row of a frame wastes fewer texels. ``TEXCOORD_1`` addresses the
    centre of frame 0's texel: ``u = (column + 0.5) / width``,
    ``v = (row + 0.5) / height`` (glTF's convention, origin at the top-left).

Positions
    Mesh-local in glTF's axes, remapped per axis over that axis's tight
    min/max across every frame: ``t = (p - min) / (max - min)``, stored as
    UNORM16 (``round(t * 65535)``) or FLOAT16 (half of ``t``). Decoding:
    ``p = min + t * (max - min)``. An axis with ``min == max`` (a flat mesh)
    stores 0 and decodes to ``min``.

Normals
    Octahedral (Cigolle et al. 2014, "A Survey of Efficient Representations
    for Independent Unit Vectors"): the unit vector projected onto the
    octahedron ``|x| + |y| + |z| = 1``, the lower half folded over, two
    components in [-1, 1] mapped to [0, 1] like positions; the third texture
    channel is 0.

Letters: F frames, V vertices, W width, H height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidRigError, UnsupportedFeatureError

__all__ = [
    "UNORM16_LEVELS",
    "PRECISIONS",
    "VatLayout",
    "plan_layout",
    "texel_uv",
    "vertex_of_uv",
    "to_gltf_axes",
    "position_bounds",
    "require_finite",
    "encode_positions",
    "decode_positions",
    "encode_octahedral",
    "decode_octahedral",
    "store",
    "texture_rows",
    "vertex_texels",
    "quantization_bound",
    "DecodeErrors",
    "decode_errors",
]

UNORM16_LEVELS = 65535
# --vat-precision: what a texel holds (t in [0, 1] either way).
PRECISIONS = ("UINT16", "FLOAT16")
# float32 arithmetic (the source's, a shader's min + t * range): a few units in the last place of the largest coordinate.
_FLOAT32_ULPS = 4.0


@dataclass(frozen=True)
class VatLayout:
    """Where each vertex and frame is in the textures."""

    vertex_count: int
    frame_count: int
    width: int
    rows_per_frame: int

    @property
    def height(self) -> int:
        return self.rows_per_frame * self.frame_count


def plan_layout(vertex_count: int, frame_count: int, max_size: int, object_name: str) -> VatLayout:
    """The layout of ``vertex_count`` vertices by ``frame_count`` frames in textures of at most ``max_size`` a side.

    InvalidRigError naming the counts and the limit when it does not fit (before anything is written).
    """
    if vertex_count < 1 or frame_count < 1:
        raise InvalidRigError(f"Mesh '{object_name}': {vertex_count} vertices and {frame_count} frames make no texture.")
    rows_per_frame = -(-vertex_count // max_size)
    height = rows_per_frame * frame_count
    if height > max_size:
        most = max_size // rows_per_frame
        raise InvalidRigError(
            f"Mesh '{object_name}': {vertex_count} vertices by {frame_count} baked frames do not fit a vertex "
            f"animation texture of at most {max_size} x {max_size} texels (--vat-max-size): each frame takes "
            f"{rows_per_frame} row{'s' if rows_per_frame > 1 else ''} of at most {max_size} vertices, so "
            f"{height} rows are needed; at most {most} frames fit. Bake fewer frames (a step) or raise the maximum "
            "size; nothing was written."
        )
    width = -(-vertex_count // rows_per_frame)
    return VatLayout(vertex_count, frame_count, width, rows_per_frame)


def texel_uv(layout: VatLayout) -> np.ndarray:
    """(V, 2) float64: each vertex's TEXCOORD_1, the centre of its texel in frame 0, glTF's convention (top-left origin)."""
    v = np.arange(layout.vertex_count)
    return np.stack([(v % layout.width + 0.5) / layout.width, (v // layout.width + 0.5) / layout.height], axis=1)


def vertex_of_uv(uv: np.ndarray, layout: VatLayout) -> np.ndarray:
    """(G,) int64: the vertex (column in frame 0's rows) each TEXCOORD_1 (G, 2) float addresses (a shader's texelFetch)."""
    uv = np.asarray(uv, np.float64)
    column = np.floor(uv[:, 0] * layout.width).astype(np.int64)
    row = np.floor(uv[:, 1] * layout.height).astype(np.int64)
    return row * layout.width + column


def to_gltf_axes(vectors: np.ndarray) -> np.ndarray:
    """(..., 3) in glTF's axes (+Y up) from Blender's (+Z up): glTF (x, y, z) = Blender (x, z, -y); same dtype."""
    out = np.empty_like(vectors)
    out[..., 0], out[..., 1], out[..., 2] = vectors[..., 0], vectors[..., 2], -vectors[..., 1]
    return out


def require_finite(positions: np.ndarray, frames: list[int], object_name: str) -> None:
    """UnsupportedFeatureError naming the first baked frame of ``positions`` (F, V, 3) float32 with a NaN or inf.

    Its bounds would be NaN or infinite: no texel decodes to it, and the metadata file is strict JSON.
    """
    for i, frame in enumerate(positions):  # a frame at a time, as `position_bounds`
        if not np.isfinite(frame).all():
            vertex = int(np.flatnonzero(~np.isfinite(frame).all(axis=1))[0])
            raise UnsupportedFeatureError(
                f"Mesh '{object_name}': baked frame {frames[i]} has a position that is not a finite number (vertex "
                f"{vertex}), which a vertex animation texture cannot hold; bake again; nothing was written."
            )


def position_bounds(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) float64 min and max per axis over every frame and vertex of ``positions`` (F, V, 3) float32."""
    low = np.min([frame.min(axis=0) for frame in positions], axis=0)  # a frame at a time: 3x faster at 100k x 100
    high = np.max([frame.max(axis=0) for frame in positions], axis=0)
    return low.astype(np.float64), high.astype(np.float64)


def encode_positions(positions: np.ndarray, bounds_min: np.ndarray, bounds_max: np.ndarray) -> np.ndarray:
    """(F, V, 3) float32 t in [0, 1]: each coordinate remapped over its axis's bounds (0 where min == max).

    In float32 (a third of float64's time and memory at 500k vertices x 100 frames): ``p - min`` is
    exact or within an ulp of the difference, the scale within an ulp, so t is off by ~1e-7, a
    hundredth of a 16-bit step (inside `quantization_bound`'s float32 floor).

    positions : (F, V, 3) float32; bounds_min, bounds_max : (3,) float64, float32 values (`position_bounds`)
    """
    extent = bounds_max - bounds_min
    scale = np.divide(1.0, extent, out=np.zeros(3), where=extent > 0).astype(np.float32)
    t = np.subtract(positions, bounds_min.astype(np.float32), dtype=np.float32)
    t *= scale
    return np.clip(t, 0.0, 1.0, out=t)


def decode_positions(texels: np.ndarray, bounds_min: np.ndarray, bounds_max: np.ndarray) -> np.ndarray:
    """(..., 3) float64 positions from t (..., 3) in [0, 1]: ``min + t * (max - min)``, the documented formula."""
    return bounds_min + np.asarray(texels, np.float64) * (bounds_max - bounds_min)


def encode_octahedral(normals: np.ndarray) -> np.ndarray:
    """(..., 2) float32 in [0, 1]: unit normals (..., 3) float on the octahedron, folded, mapped to [0, 1].

    A zero normal (a vertex without faces) is stored as +Z. float32 is ample: a 16-bit step is 1.5e-5.
    """
    n = np.asarray(normals, np.float32)
    norm = np.abs(n).sum(axis=-1, keepdims=True)
    zero = norm[..., 0] == 0
    p = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    p[zero] = (0.0, 0.0, 1.0)
    xy = p[..., :2]
    sign = np.where(xy >= 0, np.float32(1), np.float32(-1))
    folded = (1 - np.abs(xy[..., ::-1])) * sign
    xy = np.where((p[..., 2] < 0)[..., None], folded, xy)
    return xy * np.float32(0.5) + np.float32(0.5)


def decode_octahedral(texels: np.ndarray) -> np.ndarray:
    """(..., 3) float64 unit normals from the octahedral texels (..., 2) in [0, 1] (the docs' shader, in numpy)."""
    f = np.asarray(texels, np.float64) * 2.0 - 1.0
    n = np.empty(f.shape[:-1] + (3,))
    n[..., :2] = f
    n[..., 2] = 1.0 - np.abs(f[..., 0]) - np.abs(f[..., 1])
    t = np.maximum(-n[..., 2], 0.0)
    n[..., 0] -= np.where(n[..., 0] >= 0, t, -t)
    n[..., 1] -= np.where(n[..., 1] >= 0, t, -t)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def store(texels: np.ndarray, precision: str) -> np.ndarray:
    """(...) float32: t in [0, 1] as the file holds it, made exact: k / 65535 (UINT16) or the nearest half (FLOAT16).

    Blender writes a k / 65535 float as exactly k in a 16-bit PNG and a half value as itself in a half
    EXR (measured on 4.2, 5.0 and 5.2 with a Non-Color image), so what this returns is what decodes.
    """
    if precision == "UINT16":
        levels = np.rint(np.multiply(texels, np.float32(UNORM16_LEVELS), dtype=np.float32))
        return np.divide(levels, np.float32(UNORM16_LEVELS), out=levels)  # correctly rounded k / 65535
    return np.asarray(texels).astype(np.float16).astype(np.float32)


def texture_rows(values: np.ndarray, layout: VatLayout) -> np.ndarray:
    """(H, W, 3) float32 image, rows from the top: per-frame values (F, V, C) float32, C <= 3, zero-padded.

    Texels past the last vertex of a frame's last row are 0.
    """
    frames, vertices, channels = values.shape
    padded = np.zeros((frames, layout.rows_per_frame * layout.width, 3), np.float32)
    padded[:, :vertices, :channels] = values
    return padded.reshape(layout.height, layout.width, 3)


def vertex_texels(image: np.ndarray, layout: VatLayout, vertices: np.ndarray) -> np.ndarray:
    """(F, G, 3): the texels of ``vertices`` (G,) int at every frame, read from an image (H, W, 3), rows from the top."""
    vertices = np.asarray(vertices, np.int64)
    rows = vertices // layout.width + layout.rows_per_frame * np.arange(layout.frame_count)[:, None]
    return image[rows, (vertices % layout.width)[None, :]]


def quantization_bound(bounds_min: np.ndarray, bounds_max: np.ndarray, precision: str) -> float:
    """The worst distance a decoded position can be from the stored one: each axis's rounding step, halved, then a float32 floor.

    UINT16 rounds t to a multiple of 1/65535 (at most half of that); FLOAT16's half in [0.5, 1] has
    steps of 2**-11 (at most 2**-12). The floor: float32 rounding of the largest coordinate.
    """
    extent = bounds_max - bounds_min
    half_step = 0.5 / UNORM16_LEVELS if precision == "UINT16" else 2.0**-12
    floor = _FLOAT32_ULPS * np.finfo(np.float32).eps * float(np.max(np.abs([bounds_min, bounds_max]), initial=0.0))
    return float(np.linalg.norm(extent * half_step)) + floor


@dataclass(frozen=True)
class DecodeErrors:
    """The worst decode error of the textures against the frames they store."""

    position: float  # the largest distance, in the mesh's units
    position_frame: int  # index into the frames
    position_vertex: int
    normal_degrees: float
    normal_frame: int
    normal_vertex: int


def decode_errors(
    positions: np.ndarray, normals: np.ndarray, stored_positions: np.ndarray, stored_normals: np.ndarray,
    bounds_min: np.ndarray, bounds_max: np.ndarray,
) -> DecodeErrors:
    """Decode the stored texels as a shader would and compare with the source frames.

    positions : (F, V, 3) float32, glTF axes; normals : (F, V, 3) float32 unit (or zero) normals, glTF axes
    stored_positions : (F, V, 3) float32 t as stored (`store`); stored_normals : (F, V, 2) float32 as stored
    """
    worst = [0.0, 0, 0, 0.0, 0, 0]
    for f in range(positions.shape[0]):  # a frame at a time: float64 (V, 3) arrays, not (F, V, 3)
        decoded = decode_positions(stored_positions[f], bounds_min, bounds_max)
        distance = np.linalg.norm(decoded - positions[f], axis=-1)
        v = int(np.argmax(distance))
        if distance[v] > worst[0] or f == 0:
            worst[:3] = float(distance[v]), f, v
        source = np.asarray(normals[f], np.float64)  # (float32 arccos near 1 reads 0.02 degrees of noise)
        length = np.linalg.norm(source, axis=-1)
        cosine = (decode_octahedral(stored_normals[f]) * source).sum(axis=-1) / np.where(length > 0, length, 1.0)
        angle = np.where(length > 0, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), 0.0)
        v = int(np.argmax(angle))
        if angle[v] > worst[3] or f == 0:
            worst[3:] = float(angle[v]), f, v
    return DecodeErrors(*worst)
