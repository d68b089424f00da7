"""What a morph-target GLB costs an engine, and which engine limits it passes or breaks.

Pure logic on counts read from the file written (operators/verbs/export.py): per glTF
primitive its vertices, its morph targets and the attributes each target
morphs (POSITION, NORMAL). The limits are data with their sources
(../shared/REFERENCE.md, "Engines, skins and vertex animation textures"):

- glTF 2.0 (specification, "Morph Targets" implementation note): clients should
  support at least 8 morphed attributes, i.e. 8 targets with POSITION, 4 with
  POSITION and NORMAL; a client at that minimum may use only the 8 most
  significant targets by weight.
- three.js on mobile: a mesh with more than about 241 morph targets went
  invisible (three.js #24545).
- OpenGL ES 3.0 guarantees only 256 texture array layers
  (GL_MAX_ARRAY_TEXTURE_LAYERS); three.js (WebGL2) keeps one layer per target.

GPU memory is three.js's (WebGL2): the targets live in a float RGBA texture,
16 bytes per vertex per target for each morphed attribute (REFERENCE.md); the
file's own accessors hold 12 bytes (FLOAT VEC3) per vertex per target each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidRigError

__all__ = [
    "LIMITS",
    "clip_ranges",
    "FILE_BYTES_PER_VALUE",
    "GPU_BYTES_PER_VALUE",
    "Limit",
    "PrimitiveCounts",
    "morph_budget",
    "require_max_targets",
    "weighted_at_once",
]

FILE_BYTES_PER_VALUE = 12  # one FLOAT VEC3 per vertex per target per morphed attribute (glTF accessor)
GPU_BYTES_PER_VALUE = 16  # three.js's morph texture: one float RGBA texel per vertex per target per attribute


@dataclass(frozen=True)
class Limit:
    """An engine limit: ``measure`` of one primitive may be at most ``maximum``.

    measure : "active_morphed_attributes" (targets weighted at once x attributes per target) or "targets"
    """

    name: str
    maximum: int
    measure: str
    what: str
    source: str


LIMITS = (
    Limit(
        "gltf_morphed_attributes",
        8,
        "active_morphed_attributes",
        "glTF guarantees 8 morphed attributes (8 targets with POSITION, 4 with POSITION and NORMAL); a client at that "
        "minimum uses only the 8 most significant targets by weight, so what counts is the targets weighted at once",
        "glTF 2.0 specification, Morph Targets (implementation note)",
    ),
    Limit(
        "threejs_mobile_targets",
        241,
        "targets",
        "three.js hid meshes with more than about 241 morph targets on mobile GPUs",
        "three.js #24545",
    ),
    Limit(
        "gles3_array_layers",
        256,
        "targets",
        "OpenGL ES 3.0 guarantees 256 texture array layers, and three.js (WebGL2) keeps one layer per morph target",
        "OpenGL ES 3.0 GL_MAX_ARRAY_TEXTURE_LAYERS; three.js morph texture",
    ),
)


@dataclass(frozen=True)
class PrimitiveCounts:
    """One glTF primitive: its mesh and primitive index, vertices, targets and the attributes its targets morph."""

    mesh: int
    primitive: int
    vertices: int
    targets: int
    attributes: tuple[str, ...]  # per target, e.g. ("NORMAL", "POSITION")
    # The most targets with a non-zero weight at one time (weighted_at_once); None: not known, all of them.
    active_targets: int | None = None
    # The bytes of its targets' accessors as stored (KHR_mesh_quantization: 8 per SHORT VEC3); None: FLOAT VEC3's 12.
    morph_bytes: int | None = None


def morph_budget(primitives: list[PrimitiveCounts]) -> dict:
    """The export report's ``budget``: per-primitive counts and bytes, each limit passed or broken, the warnings.

    Returns {"primitives": [...], "morph_targets" (the most on one primitive), "morph_bytes", "gpu_bytes",
    "limits": [{name, maximum, measure, value, passed, what, source}], "warnings": [str]}.
    """
    rows = []
    for p in primitives:
        values = p.vertices * p.targets * len(p.attributes)  # vertex-target-attribute triples
        active = p.targets if p.active_targets is None else min(p.active_targets, p.targets)
        rows.append({
            "mesh": p.mesh,
            "primitive": p.primitive,
            "vertices": p.vertices,
            "targets": p.targets,
            "attributes": sorted(p.attributes),
            "morphed_attributes": p.targets * len(p.attributes),
            "active_targets": active,
            "active_morphed_attributes": active * len(p.attributes),
            "morph_bytes": values * FILE_BYTES_PER_VALUE if p.morph_bytes is None else p.morph_bytes,
            "gpu_bytes": values * GPU_BYTES_PER_VALUE,
        })
    limits, warnings = [], []
    for limit in LIMITS:
        value = max((row[limit.measure] for row in rows), default=0)
        passed = value <= limit.maximum
        limits.append({
            "name": limit.name, "maximum": limit.maximum, "measure": limit.measure, "value": value,
            "passed": passed, "what": limit.what, "source": limit.source,
        })
        if not passed:
            warnings.append(
                f"{limit.name}: {value} {_MEASURE_WORDS[limit.measure]} on one primitive, over {limit.maximum} "
                f"({limit.what}; {limit.source}): split the frames with --clip-frames, or bake fewer"
            )
    return {
        "primitives": rows,
        "morph_targets": max((row["targets"] for row in rows), default=0),
        "morph_bytes": sum(row["morph_bytes"] for row in rows),
        "gpu_bytes": sum(row["gpu_bytes"] for row in rows),
        "limits": limits,
        "warnings": warnings,
    }


_MEASURE_WORDS = {"active_morphed_attributes": "morphed attributes weighted at once", "targets": "targets"}


def weighted_at_once(weights: np.ndarray, interpolation: str, targets: int) -> int:
    """The most morph targets a weights animation gives a non-zero weight at one time.

    weights       : (K, T) float, the sampler's output: each key's T target weights
                    (CUBICSPLINE: in-tangent, value, out-tangent per key, (3K, T))
    interpolation : "STEP" (each key holds until the next), "LINEAR" (two neighbouring keys blend), "CUBICSPLINE"
    targets       : T, the primitive's target count
    """
    weights = np.asarray(weights, np.float64).reshape(-1, targets) if targets else np.zeros((0, 0))
    if interpolation == "CUBICSPLINE":
        weights = weights[1::3]
    weighted = weights != 0
    if weighted.shape[0] == 0:
        return 0
    if interpolation != "STEP" and weighted.shape[0] > 1:
        weighted = weighted[1:] | weighted[:-1]  # between two keys both may count
    return int(weighted.sum(axis=1).max())


def require_max_targets(name: str, targets: int, max_targets: int) -> None:
    """InvalidRigError when ``targets`` morph targets exceed ``max_targets`` (0: no maximum); ``name`` is the mesh."""
    if max_targets and targets > max_targets:
        raise InvalidRigError(
            f"Mesh '{name}': the GLB would hold {targets} morph targets, more than --max-targets {max_targets} "
            "(Max Targets); nothing was written. Split the frames into files of at most that many with --clip-frames, "
            "bake fewer frames, or raise the maximum."
        )


def clip_ranges(frames: list[int], clip_frames: int) -> list[tuple[int, int]]:
    """Each clip's first and last Blender frame: the baked ``frames`` in order, at most ``clip_frames`` per clip.

    0: one clip of every frame. A clip holds the baked frames from its first to its last, so
    files made from consecutive ranges hold every baked frame once.
    """
    frames = sorted(frames)
    size = clip_frames or max(len(frames), 1)
    return [(chunk[0], chunk[-1]) for chunk in (frames[i : i + size] for i in range(0, len(frames), size))]
