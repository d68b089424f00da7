"""The GLB format's fast route: Blender's glTF exporter writes the mesh once, vblend writes the morph targets.

Blender's exporter writing every baked key as a morph target took 204 s and
5 GB at 838 frames of 34k vertices (issue 30). `export_morph_glb` runs it twice
on small inputs instead, through the same exporter call and options as before
(``export._gltf_export``):

1. a temporary copy of the mesh object without shape keys, its positions the
   base the exporter subtracts (the first exported key's relative key), and
   the ``_VBLEND_VERTEX`` point attribute (``export_attributes``): the file
   holds the mesh as Blender encodes it (normals, UVs, materials, vertex
   splits) and which Blender vertex each glTF vertex is;
2. a one-triangle stand-in whose shape keys have the mesh's names, mute
   flags, relative keys, values and ranges, animated by the mesh's Key action
   (and slot): the exporter samples the same weights animation it did before
   (times, STEP or LINEAR per Blender version, a clip slid to time 0), cheaply.

The original mesh is turned off in viewports while the stand-in is sampled,
so the exporter's frame changes do not deform it on every frame. Then
vblend_addon/gltf_morphs.py streams one target per exported key into the
final file: POSITION = key minus base, NORMAL = the key's corner normals
(Blender's, computed on the copy's mesh with the key's positions) minus the
base's, both as the exporter prepared them.

Blender's exporter writing morph normals also split a vertex whose corners
have one normal in the base but different ones in some key (flat faces,
sharp edges, custom normals): for such meshes (normals not per vertex) a
pass over the keys' corner normals gives the copy a corner attribute
``_VBLEND_SPLIT`` that makes the same splits, and is dropped from the file.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import bpy
import numpy as np

from ...vblend_addon.errors import OutputPathError, UnsupportedFeatureError
from ...vblend_addon.gltf_morphs import (
    SPLIT_ATTRIBUTE,
    MorphResult,
    exporter_normals,
    hash_normals,
    morph_primitives,
    normal_split_ids,
    weights_animation,
    write_morph_glb,
)
from ...vblend_addon.gltf_skin import VERTEX_ATTRIBUTE, read_glb
from ...vblend_addon.metrics import bounding_diagonal
from .. import bridge, compat
from ..names import TEMP_PREFIX
from .export_skinned import only_these_selected
from .mesh_copy import temporary_object
from .options import Option

__all__ = ["QUANTIZE_MORPHS", "MAX_RELATIVE_ERROR", "export_morph_glb", "exported_blocks", "report_fields"]

# The operator's Quantize Morphs and the CLI's --quantize-morphs (GLB).
# The GLB format's option (operators/verbs/formats/glb.py declares it among its options).
QUANTIZE_MORPHS = Option(
    "quantize_morphs",
    "enum",
    "Quantize Morphs",
    "GLB: the morph targets' encoding (SHORT: KHR_mesh_quantization, smaller, an engine must support it)",
    default="NONE",
    items=(
        ("NONE", "None", "FLOAT morph target deltas, as Blender's glTF exporter writes them"),
        (
            "SHORT",
            "Short",
            "KHR_mesh_quantization: normalized SHORT morph deltas with a per-target scale folded into the weights",
        ),
    ),
    cli_help="GLB: SHORT writes the morph deltas as KHR_mesh_quantization normalized SHORT with a per-target scale "
    "in the weights (NONE: FLOAT)",
)
# A quantized target's half step may be at most this fraction of the mesh's bounding diagonal; else it stays FLOAT.
MAX_RELATIVE_ERROR = 1e-5


def exported_blocks(obj: bpy.types.Object) -> list[bpy.types.ShapeKey]:
    """The shape keys Blender's glTF exporter turns into morph targets, in order (export.exported_key_names's rule)."""
    blocks = obj.data.shape_keys.key_blocks
    return [k for i, k in enumerate(blocks) if i > 0 and not k.mute and k.relative_key != k]


@contextmanager
def _mesh_copy(obj: bpy.types.Object, scene: bpy.types.Scene, base: np.ndarray) -> Iterator[bpy.types.Object]:
    """A copy of the object without shape keys, positions ``base`` (V, 3) float32, with ``_VBLEND_VERTEX``; removed after."""
    # The original object's mesh as stored, without its Key: Mesh.copy() would copy every baked key first
    # (343 MB at 838 keys of 34k vertices, measured as the export's peak), to be cleared at once.
    with temporary_object(
        obj, scene, "morphs", lambda: bpy.data.meshes.new_from_object(obj, preserve_all_data_layers=True)
    ) as copy:
        mesh = copy.data
        bridge.write_positions(mesh, base)
        bridge.write_attribute(mesh, VERTEX_ATTRIBUTE, "POINT", "INT", np.arange(len(mesh.vertices), dtype=np.int32))
        yield copy


@contextmanager
def _stand_in(obj: bpy.types.Object, scene: bpy.types.Scene) -> Iterator[bpy.types.Object]:
    """A one-triangle object whose Key mirrors the mesh's (names, mute, relative keys, ranges, values, action)."""
    source = obj.data.shape_keys
    keys_before = set(bpy.data.shape_keys)
    mesh = bpy.data.meshes.new(TEMP_PREFIX + "_weights")
    mesh.from_pydata([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)], [], [(0, 1, 2)])
    proxy = bpy.data.objects.new(TEMP_PREFIX + "_weights", mesh)
    try:
        scene.collection.objects.link(proxy)
        for block in source.key_blocks:
            proxy.shape_key_add(name=block.name, from_mix=False)
        key = mesh.shape_keys
        key.use_relative = source.use_relative
        blocks = key.key_blocks
        for mine, theirs in zip(blocks, source.key_blocks, strict=True):
            mine.slider_min, mine.slider_max = theirs.slider_min, theirs.slider_max
            mine.value, mine.mute = theirs.value, theirs.mute
            mine.relative_key = blocks[theirs.relative_key.name]
        anim = source.animation_data
        if anim is not None and anim.action is not None:
            compat.assign_action(key.animation_data_create(), anim.action, compat.assigned_slot(anim))
        yield proxy
    finally:
        bpy.data.objects.remove(proxy)
        bpy.data.meshes.remove(mesh)
        leftover = [made for made in set(bpy.data.shape_keys) - keys_before if made.user is None]
        if leftover:
            bpy.data.batch_remove(leftover)


@contextmanager
def _off_in_viewports(obj: bpy.types.Object) -> Iterator[None]:
    """``obj`` out of the depsgraph (Disable in Viewports) while the stand-in is sampled; put back after."""
    was = obj.hide_viewport
    try:
        obj.hide_viewport = True
        yield
    finally:
        obj.hide_viewport = was


def _normal_splits(mesh: bpy.types.Mesh, blocks: list[bpy.types.ShapeKey], corner_vertices: np.ndarray,
                   base: np.ndarray) -> np.ndarray:
    """(C,) int32 `normal_split_ids` of the keys' corner normals, written on ``mesh`` as ``_VBLEND_SPLIT`` (CORNER).

    Only for meshes whose normals are not per vertex (flat faces, sharp edges, custom normals): there a
    key can give two corners of a vertex different normals where the base gave them one, and Blender's
    exporter writing morph normals split them. One pass over the keys' normals before the export;
    ``mesh`` is left at the ``base`` positions (V, 3) float32.
    """
    hashes = np.zeros(len(corner_vertices), np.uint64)
    for block in blocks:
        bridge.write_positions(mesh, bridge.read_shape_key_positions(block))
        hashes = hash_normals(hashes, exporter_normals(bridge.read_corner_normals(mesh), base=False))
    bridge.write_positions(mesh, base)
    splits = normal_split_ids(corner_vertices, hashes)
    bridge.write_attribute(mesh, SPLIT_ATTRIBUTE, "CORNER", "INT", splits)
    return splits


def _require_finite(obj: bpy.types.Object, block: bpy.types.ShapeKey, positions: np.ndarray) -> None:
    """UnsupportedFeatureError naming the shape key and the first vertex of ``positions`` (V, 3) float32 that is NaN.

    No morph target holds it: the writer's nan_to_num made it a zero delta, the vertex silently at its rest
    position on that frame (a script's key, an importer's; Blender clamps an inf to float32's largest).
    """
    finite = np.isfinite(positions).all(axis=1)
    if not finite.all():
        vertex = int(np.flatnonzero(~finite)[0])
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': shape key '{block.name}' has a position that is not a finite number (vertex {vertex}, "
            f"{int(np.count_nonzero(~finite))} vertices in all), which a GLB morph target cannot hold: bake again (or "
            "fix or delete the key); nothing was written."
        )


def _finished(result: set[str], path: str) -> None:
    if result != {"FINISHED"}:
        raise _NotFinished(result)
    if not os.path.isfile(path):
        raise OutputPathError("Blender's glTF exporter wrote no file.")


class _NotFinished(Exception):
    def __init__(self, result):
        super().__init__(str(result))
        self.result = result


def export_morph_glb(
    context, obj: bpy.types.Object, temp: str, quantize: str, exporter: Callable[[str], set[str]]
) -> tuple[set[str], MorphResult | None]:
    """Write the morph GLB of ``obj`` at ``temp``; (the exporter's result, what was written or None when it failed).

    exporter(path): Blender's glTF exporter with vblend's options on the selection (export._gltf_export).
    Muted keys (a clip's others) are left out, as the exporter leaves them out.
    """
    scene = context.scene
    folder = os.path.dirname(temp)
    mesh_path, weights_path = os.path.join(folder, "mesh.glb"), os.path.join(folder, "weights.glb")
    blocks = exported_blocks(obj)
    base = bridge.read_shape_key_positions(blocks[0].relative_key)
    _require_finite(obj, blocks[0].relative_key, base)
    corner_vertices = bridge.read_corner_vertices(obj.data).astype(np.int64)
    try:
        with _mesh_copy(obj, scene, base) as copy:
            splits = None
            if obj.data.normals_domain != "POINT":
                splits = _normal_splits(copy.data, blocks, corner_vertices, base)
            with only_these_selected(context, [copy]):
                _finished(exporter(mesh_path), mesh_path)
            scene.collection.objects.unlink(copy)  # out of the depsgraph while the stand-in's frames are set
            with _stand_in(obj, scene) as proxy, _off_in_viewports(obj), only_these_selected(context, [proxy]):
                _finished(exporter(weights_path), weights_path)
            with open(mesh_path, "rb") as handle:
                glb = read_glb(handle.read(), "Blender's glTF export of the mesh")
            with open(weights_path, "rb") as handle:
                # glTF time = frame * fps_base / fps as Blender plays it (its exporter writes frame / (fps * fps_base)),
                # each key just below it, not the nearest float32, so a player at a frame's own time shows that frame
                # (tests/blender/export/test_three_playback.py, test_review_s12.py).
                render = scene.render
                animation = weights_animation(read_glb(handle.read(), "Blender's glTF export of the weights"),
                                              render.fps / render.fps_base, render.fps * render.fps_base)
            names = [block.name for block in blocks]
            if animation.names != names:
                raise OutputPathError(
                    f"Blender's glTF exporter named {len(animation.names)} morph targets for mesh '{obj.name}' "
                    f"where vblend expected {len(names)}; nothing was written."
                )
            mesh = copy.data
            base_normals = bridge.read_corner_normals(mesh)
            mesh_index = next(n["mesh"] for n in glb.document.get("nodes", []) if "mesh" in n)
            primitives = morph_primitives(
                glb, mesh_index, len(base), corner_vertices, base_normals, f"mesh '{obj.name}'", splits
            )
            with_normals = all(p.corners is not None for p in primitives)

            def targets():
                for block in blocks:
                    positions = bridge.read_shape_key_positions(block)
                    _require_finite(obj, block, positions)
                    normals = None
                    if with_normals:
                        bridge.write_positions(mesh, positions)
                        normals = bridge.read_corner_normals(mesh)
                    yield positions - base, normals

            diagonal = bounding_diagonal(base)
            with open(temp, "wb") as handle:
                result = write_morph_glb(
                    handle, glb, obj.name, obj.data.name, primitives, animation, targets(), quantize,
                    MAX_RELATIVE_ERROR * diagonal,
                )
            result.diagonal = diagonal
            return {"FINISHED"}, result
    except _NotFinished as stopped:
        return stopped.result, None
    finally:
        for path in (mesh_path, weights_path):
            if os.path.exists(path):
                os.unlink(path)


def report_fields(result: MorphResult, quantize: str) -> dict:
    """The export report's ``morphs``: the encoding, and under SHORT the worst decode error against its bounds."""
    fields = {"quantize": quantize}
    if quantize == "SHORT":
        relative = result.max_error / result.diagonal if result.diagonal > 0 else None
        fields |= {
            "max_error": result.max_error,
            "max_error_relative": relative,
            "worst_target": result.worst_target,
            "max_half_step": result.max_half_step,
            "bound_relative": MAX_RELATIVE_ERROR,
            "normal_max_error": result.normal_max_error,
            "float_targets": list(result.float_targets),
        }
    return fields
