"""The VAT export format: the baked frames as vertex animation textures beside a GLB of the mesh at rest.

For ``hero.glb`` `export_vat` writes, as one set (operators/files.py `write_set`: all or none):

- ``hero.glb``: the mesh at rest (its Basis) by Blender's glTF exporter, on a
  temporary copy without shape keys, with no skin, morph targets or
  animation. The copy has a second UV map (``TEXCOORD_1``) set on each corner
  to the centre of its vertex's texel (vblend_addon/vat.py), so the exporter's
  splitting of vertices at seams and hard edges keeps the address, and the
  attribute ``_VBLEND_VERTEX`` (the Blender vertex, as in SKINNED);
- ``hero.vat-position.png`` / ``.exr``: positions, mesh-local in glTF's axes;
- ``hero.vat-normal.png`` / ``.exr``: Blender's vertex normals of each baked
  key (``ShapeKey.normals_vertex_get``: the deformed frame's own normals),
  octahedral;
- ``hero.vat.json``: the layout, the bounds and the decode formula
  (docs/schemas/vat.schema.json, docs/vat.md).

The textures are written by Blender's image API (``Image.save_render`` with a
temporary scene's image settings, a Non-Color float image): measured on 4.2,
5.0 and 5.2 to store k / 65535 as exactly k in a 16-bit PNG and a half value as
itself in a half-float EXR (tests read them with pypng and OpenEXR). Before
the set is renamed into place the GLB is read back: every vertex's
``TEXCOORD_1`` must address its own column.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager

import bpy
import numpy as np

from ...vblend_addon import vat
from ...vblend_addon.errors import InvalidRigError, OutputPathError
from ...vblend_addon.gltf_skin import MAX_VERTEX_ID, VERTEX_ATTRIBUTE, accessor_floats, read_glb
from ...vblend_addon.metrics import relative_error
from ...vblend_addon.reports import stamped_report
from .. import bridge, compat, files
from ..common import require_no_time_remapping, restored_frame, stderr_kept_on_success
from ..names import TEMP_PREFIX
from .export_skinned import only_these_selected
from .mesh_copy import temporary_object
from .options import Option

__all__ = ["VAT", "VAT_MAX_SIZE", "VAT_PRECISION", "export_vat", "set_paths", "summary"]

VAT = "VAT"
# The VAT format's options (operators/verbs/formats/vat.py declares them among its options).
VAT_MAX_SIZE = Option(
    "vat_max_size",
    "int",
    "VAT Max Size",
    "VAT: the largest texture side, in texels (vertices wrap onto more rows per frame past it)",
    default=8192,
    min=1,
    # Blender 4.2's PNG writer refuses a 65536-texel row ("Could not write image", measured 4.2.23; 4.5 to 5.2
    # write it): the largest side every supported Blender writes.
    max=65535,
    units="texels",
    cli_help="VAT: the largest texture side in texels (default: 8192); vertices wrap onto more rows per frame past it",
)
VAT_PRECISION = Option(
    "vat_precision",
    "enum",
    "VAT Precision",
    "VAT: how the textures store positions and normals",
    default="UINT16",
    items=(
        ("UINT16", "16-bit PNG", "Positions and normals as 16-bit unsigned normalized PNG texels"),
        ("FLOAT16", "OpenEXR half", "Positions and normals as half floats in OpenEXR (coarser: 11 bits of mantissa)"),
    ),
    cli_help="VAT: UINT16 (16-bit PNG) or FLOAT16 (OpenEXR half)",
)
_SUFFIX = {"UINT16": ".png", "FLOAT16": ".exr"}
_POSITION_ENCODING = {"UINT16": "UNORM16", "FLOAT16": "FLOAT16"}
_NORMAL_ENCODING = {"UINT16": "OCTAHEDRAL_UNORM16", "FLOAT16": "OCTAHEDRAL_FLOAT16"}
TEXCOORD = "TEXCOORD_1"
_UV_NAME = "VAT"


def set_paths(target: str, precision: str) -> dict[str, str]:
    """The files of the set for the GLB ``target``: glb, position, normal, metadata."""
    stem = target[: -len(".glb")]
    suffix = _SUFFIX[precision]
    return {
        "glb": target,
        "position": f"{stem}.vat-position{suffix}",
        "normal": f"{stem}.vat-normal{suffix}",
        "metadata": f"{stem}.vat.json",
    }


def _protected_files() -> list[str]:
    """The open .blend and every file it reads (images, libraries): never written over."""
    paths = [bpy.data.filepath] if bpy.data.filepath else []
    for block in (*bpy.data.images, *bpy.data.libraries):
        path = getattr(block, "filepath", "")
        if path:
            paths.append(bpy.path.abspath(path, library=getattr(block, "library", None)))
    return [os.path.realpath(p) for p in paths]


def require_set_writable(paths: dict[str, str], overwrite: bool) -> None:
    """OutputPathError for a file of the set that cannot be written (the GLB is `check_output_path`'s)."""
    protected = _protected_files()
    for role, path in paths.items():
        resolved = os.path.realpath(path)
        if resolved in protected:
            raise OutputPathError(f"'{path}' (the VAT {role} file) is a file the open .blend reads; vblend never writes over it.")
        if role == "glb":
            continue
        suffix = os.path.splitext(path)[1]
        if not resolved.lower().endswith(suffix):
            raise OutputPathError(
                f"'{path}' (the VAT {role} file) is a symlink to '{resolved}', which does not end in {suffix}: vblend "
                "does not write over it."
            )
        if os.path.isdir(path):
            raise OutputPathError(f"'{path}' (the VAT {role} file) is a folder, not a file.")
        if os.path.lexists(path) and not overwrite:
            raise OutputPathError(
                f"'{path}' (the VAT {role} file of '{paths['glb']}') already exists: turn on Overwrite (--overwrite on "
                "the command line) to replace it; nothing was written."
            )
        if os.path.exists(path) and not os.access(path, os.W_OK):
            raise OutputPathError(f"Cannot write '{path}' (the VAT {role} file): permission denied.")


def _read_frames(obj, scene, keys) -> tuple[np.ndarray, np.ndarray, int]:
    """(F, V, 3) float32 positions of the baked keys and (F, V, 3) float32 normals, both in glTF's axes, and how
    many frames' normals are the baked key's own.

    The normals are Blender's evaluated ones at each baked frame, with the baked keys muted (what the
    Armature modifier shows: custom normals it rotates included, up to 28 degrees from the key
    shape's own on RiggedFigure). Where the evaluated positions are not the baked ones (the armature
    turned off for playback, the pose changed since the bake), the key's own vertex normals
    (``ShapeKey.normals_vertex_get``) instead. One frame at a time: (V, 3) arrays stay in cache.
    """
    from .export import baked_key_curves_muted

    count = len(obj.data.vertices)
    positions = np.empty((len(keys), count, 3), np.float32)
    normals = np.empty((len(keys), count, 3), np.float32)
    blocks = [block for _frame, block in keys]
    muted = [block.mute for block in blocks]
    from_keys = 0
    try:
        with restored_frame(scene), baked_key_curves_muted(obj, blocks):
            for block in blocks:
                block.mute = True
            for i, (frame, block) in enumerate(keys):
                baked = bridge.read_shape_key_positions(block)
                tolerance = 1e-5 * float(np.linalg.norm(baked.max(axis=0) - baked.min(axis=0))) + 1e-6
                scene.frame_set(frame)
                depsgraph = bpy.context.evaluated_depsgraph_get()
                evaluated = bridge.read_evaluated_positions(obj, depsgraph)
                if evaluated.shape == baked.shape and np.abs(evaluated - baked).max() <= tolerance:
                    normal = bridge.read_evaluated_normals(obj, depsgraph)
                else:
                    normal = np.asarray(block.normals_vertex_get(), np.float32).reshape(-1, 3)
                    from_keys += 1
                positions[i] = vat.to_gltf_axes(baked)
                normals[i] = vat.to_gltf_axes(normal)
    finally:
        for block, was in zip(blocks, muted, strict=True):
            block.mute = was
    return positions, normals, from_keys


@contextmanager
def _rest_copy(obj: bpy.types.Object, scene: bpy.types.Scene, uv: np.ndarray) -> Iterator[bpy.types.Object]:
    """A copy of the mesh object without shape keys, its second UV map ``uv`` per vertex (V, 2) float64 in glTF's
    convention, and ``_VBLEND_VERTEX``; removed afterwards, whatever happens."""
    with temporary_object(obj, scene, "vat", obj.data.copy) as copy:
        mesh = copy.data
        if mesh.shape_keys is not None:
            copy.shape_key_clear()
        layers = mesh.uv_layers
        # TEXCOORD_0 is the mesh's UV map shown in renders (or an empty one), ours is TEXCOORD_1.
        render = next((layer for layer in layers if layer.active_render), layers[0] if len(layers) else None)
        for layer in [layer for layer in layers if layer != render]:
            layers.remove(layer)
        if not len(layers):
            layers.new(name="UVMap")
        layer = layers.new(name=_UV_NAME)
        corner_vertices = bridge.read_face_corners(mesh)[1]
        per_corner = uv[corner_vertices].astype(np.float32)
        per_corner[:, 1] = 1.0 - per_corner[:, 1]  # Blender's v is glTF's 1 - v (the exporter flips it)
        layer.data.foreach_set("uv", per_corner.ravel())
        bridge.write_attribute(mesh, VERTEX_ATTRIBUTE, "POINT", "INT", np.arange(len(mesh.vertices), dtype=np.int32))
        yield copy


def _gltf_export_rest(filepath: str) -> set[str]:
    """Blender's glTF exporter for the VAT format: the mesh alone, at rest, with its UV maps and custom attributes."""
    return bpy.ops.export_scene.gltf(**compat.gltf_export_options(
        filepath=filepath,
        export_format="GLB",
        use_selection=True,
        export_apply=False,
        export_skins=False,
        export_morph=False,
        export_animations=False,
        export_attributes=True,  # _VBLEND_VERTEX
        export_texcoords=True,
        export_normals=True,
        export_yup=True,
    ))


def check_glb(path: str, layout: vat.VatLayout, obj_name: str) -> int:
    """OutputPathError unless every glTF vertex's TEXCOORD_1 addresses its own Blender vertex's column; the glTF vertices."""
    with open(path, "rb") as handle:
        glb = read_glb(handle.read(), "Blender's glTF export")
    document = glb.document
    primitives = [p for mesh in document.get("meshes", []) for p in mesh.get("primitives", [])]
    if not primitives or document.get("skins") or document.get("animations"):
        raise OutputPathError(
            f"Blender's glTF exporter wrote no mesh for '{obj_name}', or a skin or an animation; nothing was written."
        )
    written = 0
    for primitive in primitives:
        attributes = primitive.get("attributes", {})
        if TEXCOORD not in attributes or VERTEX_ATTRIBUTE not in attributes or primitive.get("targets"):
            raise OutputPathError(
                f"Blender's glTF exporter left {TEXCOORD} or {VERTEX_ATTRIBUTE} out of mesh '{obj_name}' (it wrote "
                f"{sorted(attributes)}); nothing was written."
            )
        uv = accessor_floats(glb, attributes[TEXCOORD])
        vertex = accessor_floats(glb, attributes[VERTEX_ATTRIBUTE])[:, 0].astype(np.int64)
        addressed = vat.vertex_of_uv(uv, layout)
        wrong = np.flatnonzero(addressed != vertex)
        if wrong.size:
            g = int(wrong[0])
            raise OutputPathError(
                f"Mesh '{obj_name}': the GLB's {TEXCOORD} of vertex {int(vertex[g])} addresses texel column "
                f"{int(addressed[g])}, not its own ({wrong.size} glTF vertices in all); nothing was written."
            )
        written += len(vertex)
    return written


def _save_texture(rows: np.ndarray, path: str, precision: str, target: str) -> None:
    """Write ``rows`` (H, W, 3) float32, rows from the top, as a Non-Color float image through Blender's image API
    at ``path`` (the temporary file of ``target``, which the errors name)."""
    height, width, _ = rows.shape
    image = bpy.data.images.new(TEMP_PREFIX + "_vat", width, height, alpha=False, float_buffer=True)
    try:
        image.colorspace_settings.name = "Non-Color"  # stored as given: no view or display transform
        rgba = np.ones((height, width, 4), np.float32)
        rgba[..., :3] = rows[::-1]  # Blender's pixel rows start at the bottom
        image.pixels.foreach_set(rgba.ravel())
        del rgba
        try:
            compat.save_image_linear(image, path, "PNG" if precision == "UINT16" else "OPEN_EXR")
        except RuntimeError as error:  # Blender's image writer: a refusal of ours, not a traceback
            reason = str(error).splitlines()[0].removeprefix("Error: ")
            raise OutputPathError(
                f"Blender {bpy.app.version_string} could not write a {width} x {height} texture ({reason}) for '{target}'; "
                "no file of the VAT set was written."
            ) from error
        if precision == "UINT16":
            _require_whole_png(path, width, height, target)
    finally:
        bpy.data.images.remove(image)


# A PNG's last 12 bytes: the IEND chunk (length 0, type, CRC).
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def _require_whole_png(path: str, width: int, height: int, target: str) -> None:
    """OutputPathError naming ``target`` unless the PNG at ``path`` (its temporary file) ends in its IEND chunk.

    Blender's PNG writer reports no error when a write fails part way: on a full disk or past a file-size
    limit (``ulimit -f``) it left a truncated texture, and the set passed with it.
    """
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(size - len(_PNG_END), 0))
            whole = handle.read() == _PNG_END
    except FileNotFoundError:
        return  # no file at all: the set's writer says nothing was written for it
    if not whole:
        raise OutputPathError(
            f"Blender {bpy.app.version_string} wrote '{target}', a {width} x {height} texture, only in part ({size} bytes, no PNG "
            "end: a full disk or a file-size limit); no file of the VAT set was written."
        )


def _metadata(obj, layout: vat.VatLayout, frames: list[int], fps: float, paths: dict, precision: str, bounds) -> dict:
    levels = "t = texel value in [0, 1] (a UNORM16 texel k reads as k / 65535)" if precision == "UINT16" else (
        "t = texel value (half float)")
    return stamped_report("vat", {
        "object": obj.name,
        "vertex_count": layout.vertex_count,
        "frame_count": layout.frame_count,
        "frames": frames,
        "fps": fps,
        "width": layout.width,
        "height": layout.height,
        "rows_per_frame": layout.rows_per_frame,
        "texcoord": TEXCOORD,
        "space": "mesh-local, glTF axes (+Y up): glTF (x, y, z) = Blender (x, z, -y)",
        "position": {
            "file": os.path.basename(paths["position"]),
            "encoding": _POSITION_ENCODING[precision],
            "bounds_min": [float(x) for x in bounds[0]],
            "bounds_max": [float(x) for x in bounds[1]],
        },
        "normal": {"file": os.path.basename(paths["normal"]), "encoding": _NORMAL_ENCODING[precision]},
        "decode": {
            "texel": (
                f"frame k (0-based, frames[k] in Blender) of the vertex at {TEXCOORD} (u, v), origin top-left: "
                "column = floor(u * width), row = floor(v * height) + k * rows_per_frame; no filtering"
            ),
            "position": f"{levels}; position = bounds_min + t.rgb * (bounds_max - bounds_min)",
            "normal": (
                f"{levels}; f = t.rg * 2 - 1; n = (f.x, f.y, 1 - |f.x| - |f.y|); s = max(-n.z, 0); "
                "n.x -= s * sign(n.x); n.y -= s * sign(n.y) (sign(0) = 1); normal = normalize(n)"
            ),
        },
    })


def export_vat(context, obj, target: str, overwrite: bool, max_size: int, precision: str) -> dict:
    """Write the VAT set for the GLB ``target`` (checked by `export.check_output_path`); returns the report fields."""
    from .export import exporter_reason, require_bake  # export.py dispatches here: imported late

    if precision not in vat.PRECISIONS:
        raise InvalidRigError(f"VAT precision '{precision}' is not one of {', '.join(vat.PRECISIONS)}.")
    # Every file of the set is checked first (before the mesh's refusals) and before any is written.
    paths = set_paths(target, precision)
    require_set_writable(paths, overwrite)
    keys = require_bake(obj)
    scene = context.scene
    require_no_time_remapping(scene, "Export Frames")
    if len(obj.data.polygons) == 0:
        raise InvalidRigError(f"Mesh '{obj.name}' has no faces: Blender's glTF exporter leaves out a mesh without faces.")
    if obj.name not in context.view_layer.objects:
        raise InvalidRigError(f"Mesh '{obj.name}' is not in the current view layer, so the glTF exporter cannot see it.")
    if len(obj.data.vertices) >= MAX_VERTEX_ID:
        raise InvalidRigError(f"Mesh '{obj.name}' has {len(obj.data.vertices)} vertices; the VAT format holds fewer than {MAX_VERTEX_ID}.")
    layout = vat.plan_layout(len(obj.data.vertices), len(keys), max_size, obj.name)  # before anything is read or written
    positions, normals, normals_from_keys = _read_frames(obj, scene, keys)
    frames = [int(frame) for frame, _block in keys]
    vat.require_finite(positions, frames, obj.name)
    bounds = vat.position_bounds(positions)
    stored_positions = np.empty_like(positions)
    stored_normals = np.empty(normals.shape[:2] + (2,), np.float32)
    for f in range(layout.frame_count):  # a frame at a time: the temporaries stay in cache
        stored_positions[f] = vat.store(vat.encode_positions(positions[f], *bounds), precision)
        stored_normals[f] = vat.store(vat.encode_octahedral(normals[f]), precision)
    errors = vat.decode_errors(positions, normals, stored_positions, stored_normals, *bounds)
    fps = scene.render.fps / scene.render.fps_base
    metadata = _metadata(obj, layout, frames, fps, paths, precision, bounds)
    outcome: dict = {}

    def produce_glb(temp: str) -> None:
        with restored_frame(scene), _rest_copy(obj, scene, vat.texel_uv(layout)) as copy:
            with only_these_selected(context, [copy]):
                try:
                    with stderr_kept_on_success():
                        result = _gltf_export_rest(temp)
                except RuntimeError as error:
                    raise OutputPathError(
                        f"Blender's glTF exporter failed on '{target}' ({exporter_reason(error)}); nothing was written."
                    ) from error
        if result != {"FINISHED"}:
            raise OutputPathError(f"Blender's glTF exporter wrote nothing to '{target}' ({result}).")

    def check_rest(temp: str) -> None:
        outcome["gltf_vertices"] = check_glb(temp, layout, obj.name)

    def texture(values: np.ndarray, target: str):
        return lambda temp: _save_texture(vat.texture_rows(values, layout), temp, precision, target)

    def produce_metadata(temp: str) -> None:
        with open(temp, "w", encoding="utf-8") as handle:
            handle.write(json.dumps(metadata, indent=2, allow_nan=False) + "\n")

    suffix = _SUFFIX[precision]
    files.write_set(
        [
            (paths["glb"], produce_glb, ".glb", check_rest),
            (paths["position"], texture(stored_positions, paths["position"]), suffix, None),
            (paths["normal"], texture(stored_normals, paths["normal"]), suffix, None),
            (paths["metadata"], produce_metadata, ".json", None),
        ],
        overwrite=overwrite,
    )
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    bound = vat.quantization_bound(*bounds, precision)
    position_relative, undefined = relative_error(errors.position, diagonal)
    bound_relative = relative_error(bound, diagonal)[0]
    return {
        "frames": layout.frame_count,
        "vertices": len(obj.data.vertices),
        "vat": {
            "precision": precision,
            "width": layout.width,
            "height": layout.height,
            "rows_per_frame": layout.rows_per_frame,
            "gltf_vertices": outcome["gltf_vertices"],
            "files": {role: {"path": path, "bytes": os.path.getsize(path)} for role, path in paths.items()},
            "bounds_min": metadata["position"]["bounds_min"],
            "bounds_max": metadata["position"]["bounds_max"],
            "diagonal": diagonal,
            "position_error": errors.position,
            "position_error_relative": position_relative,
            "relative_error_undefined": undefined,
            "worst_position": {"frame": frames[errors.position_frame], "vertex": errors.position_vertex},
            "quantization_bound": bound,
            "quantization_bound_relative": bound_relative,
            "normal_error_degrees": errors.normal_degrees,
            "worst_normal": {"frame": frames[errors.normal_frame], "vertex": errors.normal_vertex},
            "normals_from_keys": normals_from_keys,
        },
    }


def summary(obj, report: dict) -> str:
    info = report["vat"]
    shown = (
        f"{info['position_error_relative']:.2e} of the diagonal" if info["position_error_relative"] is not None
        else info["relative_error_undefined"]
    )
    total = sum(f["bytes"] for f in info["files"].values())
    return (
        f"Exported {report['frames']} baked frames of '{obj.name}' ({report['vertices']} vertices) as vertex animation "
        f"textures {info['width']} x {info['height']} ({info['precision']}) beside '{report['output']}' "
        f"({total / 1e6:.2f} MB in 4 files); decoded worst {shown}, normals {info['normal_error_degrees']:.3f} degrees."
    )
