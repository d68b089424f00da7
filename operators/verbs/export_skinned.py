"""The SKINNED export format: a skinned glTF whose every draw call fits the palette.

`export_skinned` writes one GLB holding:

- what Blender's bundled glTF exporter writes for the mesh (positions,
  normals, UVs, materials, the user's own shape keys as morph targets) and
  for its armature (the joint nodes, each action as one glTF animation of
  node TRS, named after it). vblend encodes no mesh or animation itself;
- one glTF mesh, node and skin per palette subset (draw call) of Build
  Palette, or one with every deform bone of the stream without a palette:
  a skin's joints are the subset's palette in slot order, JOINTS_0 the
  subset-local slots (UNSIGNED_BYTE), WEIGHTS_0 Limit Influences' capped
  stream (normalized UNSIGNED_BYTE summing to 255 with ``quantize`` UNORM8,
  UNSIGNED_SHORT summing to 65535 with UNORM16, FLOAT with NONE). With Fit
  Faces each subset's copy of a vertex carries the subset's fitted weights.

Why the exporter runs on a temporary copy of the mesh, and the split happens
on its output (vblend_addon/gltf_skin.py): the exporter has no option to
split by bone count, and splitting in Blender (one object per subset) would
still leave its JOINTS_0 indexing the whole armature and its WEIGHTS_0
re-normalized and re-sorted by its own rule. So vblend gives the copy two
custom attributes (``_VBLEND_VERTEX``: the vertex, ``_VBLEND_SUBSET``: the
face's subset), which the exporter carries per glTF vertex, and rewrites only
skins, JOINTS_0 and WEIGHTS_0 from them: the stream arrives exactly. The
copy also drops the baked ``vblend_####`` keys (the format needs no bake).

Before the file is renamed into place it is read back (engine code), skinned
with glTF's rule at the armature action's frames and compared with Blender's
Armature modifier on the capped mesh; over the tolerance nothing is written.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import bpy
import numpy as np

from ...vblend_addon.capping import QUANTIZE_LEVELS, unpack_d3dcolor_indices
from ...vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError
from ...vblend_addon.gltf_skin import (
    MAX_VERTEX_ID,
    SUBSET_ATTRIBUTE,
    VERTEX_ATTRIBUTE,
    DrawCalls,
    SkinnedGlb,
    encode_weights,
    read_glb,
    split_draw_calls,
    write_glb,
)
from ...vblend_addon.influences import Influences, sort_slots
from ...vblend_addon.metrics import bounding_diagonal, finite_or_none, relative_error
from ...vblend_addon.palette import FittingErrorMeter, partition_palette
from ...vblend_addon.provenance import fingerprint_from_rows
from .. import bridge, compat, files, vertex_groups
from ..common import require_no_time_remapping, restored_frame, stderr_kept_on_success
from ..names import (
    PALETTE_FIT_FACES_PROPERTY,
    PALETTE_SIZE_PROPERTY,
    PALETTE_SOURCE_PROPERTY,
    PALETTES_PROPERTY,
    STREAM_BONES,
    STREAM_INDICES,
    STREAM_MAX_INFLUENCES,
    STREAM_SOURCE,
    STREAM_WEIGHTS,
    is_baked_key_name,
)
from ..names import SUBSET_ATTRIBUTE as PALETTE_SUBSET_ATTRIBUTE
from ..scene.discovery import action_frames
from ..scene.reading import MeshRig, deform_group_names, read_rig
from ..scene.refusals import require_mesh, require_one_weighted_armature
from .mesh_copy import temporary_object

__all__ = ["SKINNED", "TOLERANCE", "export_skinned", "has_stream", "summary"]

SKINNED = "SKINNED"
# The check's tolerance, relative to the bounding-box diagonal (Fit Faces adds its fitting error).
TOLERANCE = 1e-5
_INSTEAD = "; the pre-skinned GLB format (Bake Shape Keys, then Export Frames as GLB) carries it instead"
_ACTION = "export a skinned glTF (SKINNED)"


def has_stream(mesh: bpy.types.Mesh) -> bool:
    """Whether Limit Influences wrote its blend stream on the mesh."""
    return STREAM_BONES in mesh and STREAM_WEIGHTS in mesh.attributes


@dataclass(eq=False)
class SkinnedSource:
    """What the SKINNED export writes, read and checked before anything is exported.

    calls       : the stream per draw call
    face_subset : (F,) int32, each face's subset (zeros without a palette)
    frames      : the frames the check compares
    meter       : Fit Faces' error meter on the written weights, or None (no face fitted)
    """

    obj: bpy.types.Object
    armature: bpy.types.Object
    calls: DrawCalls
    face_subset: np.ndarray
    frames: list[int]
    quantize: str
    has_palette: bool
    fitted_faces: int
    meter: FittingErrorMeter | None


def _refuse_beyond_linear(obj, rig: MeshRig) -> None:
    """What glTF's linear skin cannot carry, named by its setting (Limit's ``not_in_stream`` and the stack)."""
    deform = rig.stack.modifiers[0]
    label = rig.sources[0].label
    if deform.preserve_volume:
        raise UnsupportedFeatureError(
            f"{label} of '{obj.name}' has Preserve Volume on (use_deform_preserve_volume): Blender blends dual "
            f"quaternions, glTF skins blend linearly{_INSTEAD}."
        )
    if deform.mask is not None:
        raise UnsupportedFeatureError(
            f"{label} of '{obj.name}' scales the deformation by its vertex group (vertex_group): a glTF skin "
            f"has no per-vertex factor{_INSTEAD}."
        )
    if rig.modifiers_before is not None:
        names = ", ".join(f"'{n}'" for n in rig.modifiers_before.names)
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': modifier{'s' if len(rig.modifiers_before.names) > 1 else ''} {names} come before "
            f"the armature: a glTF skin deforms the mesh as stored (shape keys only){_INSTEAD}."
        )
    if rig.trailing_modifiers:
        names = ", ".join(f"'{n}'" for n in rig.trailing_modifiers)
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': modifier{'s' if len(rig.trailing_modifiers) > 1 else ''} {names} come after the "
            f"armature: Blender's glTF exporter leaves them out of a skinned mesh (apply them first){_INSTEAD}."
        )


def _weights_fingerprint(obj, scene, armature) -> str:
    """The fingerprint Limit Influences and Build Palette store, of the deform groups and faces as they are now.

    The NPZ export computes the same (vblend_addon.provenance): rows of the groups ``armature`` deforms with.
    """
    names = deform_group_names(obj, armature)
    with vertex_groups.DeformInputReader(obj, scene) as reader:
        return fingerprint_from_rows(
            reader.group_weight_blocks(names), names, len(obj.data.vertices), bridge.read_face_corners(obj.data)
        )


def _require_current(obj, stored, current: str, what: str, operator: str) -> None:
    if stored != current:
        raise InvalidRigError(
            f"Mesh '{obj.name}': its vertex groups or faces changed after {operator} wrote the {what}, so the "
            f"{what} no longer describes the mesh; run {operator} again before exporting SKINNED."
        )


def _stream_rows(obj, deform) -> tuple[np.ndarray, np.ndarray, int]:
    """The capped stream: (V, 4) int64 indices into ``deform.bone_names``, (V, 4) float64 weights (the last made explicit), K.

    Over 256 bones Limit writes no packed 8-bit indices; the capped vertex groups (the same weights,
    the fingerprint says) give each vertex's bones then, strongest first.
    """
    mesh = obj.data
    bone_names = deform.bone_names
    stream_bones = [str(name) for name in mesh[STREAM_BONES]]
    missing = [name for name in stream_bones if name not in bone_names]
    if missing:
        raise InvalidRigError(
            f"Mesh '{obj.name}': its blend stream names bone '{missing[0]}', which no longer deforms it; "
            "run Limit Influences again."
        )
    k = int(mesh[STREAM_MAX_INFLUENCES])
    if STREAM_INDICES not in mesh.attributes:
        indices, weights = _four_slots(deform.influences.bone_indices, deform.influences.weights)
        return indices, weights, k
    position = {name: i for i, name in enumerate(bone_names)}
    to_bones = np.array([position[name] for name in stream_bones], np.int64)
    packed = bridge.read_point_attribute(mesh, STREAM_INDICES, np.int32).view(np.uint32)
    indices = np.zeros((len(packed), 4), np.int64)
    indices[:, :k] = to_bones[unpack_d3dcolor_indices(packed)[:, :k]]
    explicit = bridge.read_attribute(mesh, STREAM_WEIGHTS)[2][:, : k - 1].astype(np.float32)
    weights = np.zeros((len(packed), 4), np.float64)
    weights[:, : k - 1] = explicit
    # The implicit last weight; float rounding can leave it a hair below 0 where a vertex has fewer than K bones.
    weights[:, k - 1] = np.maximum(1.0 - explicit.astype(np.float64).sum(axis=1), 0.0)
    return indices, weights, k


def _require_levels(obj, weights: np.ndarray, k: int, quantize: str) -> np.ndarray:
    """The stream's weights encoded at ``quantize``; InvalidRigError naming a vertex the stream does not hold at those levels."""
    encoded = encode_weights(weights, quantize)
    levels = QUANTIZE_LEVELS[quantize]
    if levels:
        back = (encoded[:, : k - 1] / levels).astype(np.float32)
        off = np.flatnonzero((back != weights[:, : k - 1].astype(np.float32)).any(axis=1))
        if off.size:
            v = int(off[0])
            raise InvalidRigError(
                f"Mesh '{obj.name}': vertex {v}'s capped weights {weights[v, :k].round(6).tolist()} are not multiples "
                f"of 1/{levels} ({off.size} vertices in all): run Limit Influences with Quantize {quantize} "
                "(--quantize on the command line), or export with the stream's own Quantize."
            )
    return encoded


def _four_slots(bones: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E, 4) int64 bones and (E, 4) float64 weights: each row's weighted slots, strongest first.

    bones, weights : (E, K) as read (K may exceed 4 where a vertex is also in groups with weight 0)
    """
    order = np.argsort(-weights, axis=1, kind="stable")
    bones = np.take_along_axis(bones, order, axis=1).astype(np.int64)
    weights = np.take_along_axis(weights, order, axis=1).astype(np.float64)
    if weights.shape[1] > 4 and (weights[:, 4:] != 0).any():
        raise AssertionError("a fitted vertex has more than 4 influences")
    out_bones, out_weights = np.zeros((len(bones), 4), np.int64), np.zeros((len(bones), 4))
    k = min(4, weights.shape[1])
    out_bones[:, :k], out_weights[:, :k] = bones[:, :k], weights[:, :k]
    return out_bones, out_weights


def _slots(remap_rows: np.ndarray, bones: np.ndarray, encoded: np.ndarray) -> np.ndarray:
    """(E, 4) uint8 subset-local slots; 0 where the weight is 0 (glTF's rule for unused influences)."""
    slots = np.take_along_axis(remap_rows, bones, axis=1)
    used = encoded > 0
    if (slots[used] < 0).any():
        raise AssertionError("a weighted bone is missing from its subset's palette")
    return np.where(used, slots, 0).astype(np.uint8)


def _one_draw_call(obj, bone_names, indices, encoded) -> DrawCalls:
    """Without Build Palette: every deform bone of the stream in one skin."""
    stream_bones = tuple(str(name) for name in obj.data[STREAM_BONES])
    if len(stream_bones) > 256:
        raise InvalidRigError(
            f"Mesh '{obj.name}' has {len(stream_bones)} deform bones, more than the 256 an UNSIGNED_BYTE "
            "JOINTS_0 indexes: run Build Palette to split it into draw calls."
        )
    position = {name: i for i, name in enumerate(bone_names)}
    remap = np.full(len(bone_names), -1, np.int64)
    remap[[position[name] for name in stream_bones]] = np.arange(len(stream_bones))
    vertex_count = len(indices)
    return DrawCalls(
        palettes=(stream_bones,),
        subset_vertex_starts=np.array([0, vertex_count], np.int64),
        subset_vertices=np.arange(vertex_count, dtype=np.int64),
        joints=_slots(np.broadcast_to(remap, (vertex_count, remap.size)), indices, encoded),
        weights=encoded,
    )


def _palette_draw_calls(obj, rig: MeshRig, indices, encoded, quantize):
    """With Build Palette: its subsets, re-partitioned from the same weights and compared with what it stored.

    Returns the DrawCalls, the face subsets, the fitted face count and the fitting meter (or None).
    """
    mesh = obj.data
    deform = rig.stack.modifiers[0]
    bone_names = deform.bone_names
    influences = Influences(*sort_slots(deform.influences.bone_indices, deform.influences.weights))
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    fit_faces = bool(mesh.get(PALETTE_FIT_FACES_PROPERTY, False))
    part = partition_palette(
        face_starts,
        corner_verts,
        influences,
        int(mesh[PALETTE_SIZE_PROPERTY]),
        bone_count=len(bone_names),
        fit_faces=fit_faces,
        bone_names=bone_names,
    )
    stored_subsets = bridge.read_attribute(mesh, PALETTE_SUBSET_ATTRIBUTE)[2].astype(np.int32)
    stored_palettes = [tuple(str(n) for n in subset) for subset in mesh[PALETTES_PROPERTY]]
    palettes = tuple(tuple(bone_names[b] for b in pal) for pal in part.palettes)
    if not np.array_equal(stored_subsets, part.face_subset) or list(palettes) != stored_palettes:
        raise InvalidRigError(
            f"Mesh '{obj.name}': Build Palette's subsets ('{PALETTE_SUBSET_ATTRIBUTE}', '{PALETTES_PROPERTY}') no "
            "longer match the mesh's weights and faces; run Build Palette again before exporting SKINNED."
        )
    rows = part.subset_vertices.astype(np.int64)
    subset_of_row = np.repeat(np.arange(part.subset_count), np.diff(part.subset_vertex_starts))
    before_idx, before_w = influences.bone_indices[rows], influences.weights[rows]
    fitted = part.vertex_influences
    changed = (fitted.bone_indices != before_idx).any(axis=1) | (fitted.weights != before_w).any(axis=1)
    row_bones, row_encoded = indices[rows].copy(), encoded[rows].copy()
    meter = None
    if changed.any():
        # Fitted copies: the subset's own weights, at the stream's levels.
        fitted_bones, fitted_w = _four_slots(fitted.bone_indices[changed], fitted.weights[changed])
        fitted_encoded = encode_weights(fitted_w, quantize)
        row_bones[changed], row_encoded[changed] = fitted_bones, fitted_encoded
        # What the file carries, for Fit Faces' error: the partition with the written weights.
        # Each written weight goes back to its bone's column (the meter compares column by column).
        levels = QUANTIZE_LEVELS[quantize] or 1
        columns = fitted.bone_indices[changed]
        same_bone = (columns[:, :, None] == fitted_bones[:, None, :]) & (fitted.weights[changed][:, :, None] > 0)
        written_w = fitted.weights.copy()
        written_w[changed] = (same_bone * (fitted_encoded / levels)[:, None, :]).sum(axis=2)
        written = dataclasses.replace(part, vertex_influences=Influences(fitted.bone_indices, written_w.astype(np.float32)))
        meter = FittingErrorMeter(influences, written, bounding_diagonal(bridge.read_positions(mesh)))
    calls = DrawCalls(
        palettes=palettes,
        subset_vertex_starts=part.subset_vertex_starts.astype(np.int64),
        subset_vertices=rows,
        joints=_slots(part.remap[subset_of_row].astype(np.int64), row_bones, row_encoded),
        weights=row_encoded,
    )
    return calls, part.face_subset, int(part.fitted_faces.size), meter


def read_skinned_source(obj, scene, rig: MeshRig, quantize: str) -> SkinnedSource:
    """Everything the export needs, with every refusal before anything is written."""
    mesh = obj.data
    if not has_stream(mesh):
        raise InvalidRigError(
            f"Mesh '{obj.name}' has no blend stream: run Limit Influences first (the SKINNED format writes its "
            "capped weights)."
        )
    try:
        deform = require_one_weighted_armature(rig, _ACTION, "a glTF skin indexes one skeleton")
    except UnsupportedFeatureError as error:
        raise UnsupportedFeatureError(f"{error}{_INSTEAD.replace('; ', ' Or: ', 1)}.") from None
    _refuse_beyond_linear(obj, rig)
    if len(mesh.vertices) >= MAX_VERTEX_ID:
        raise InvalidRigError(f"Mesh '{obj.name}' has {len(mesh.vertices)} vertices; the SKINNED format holds fewer than {MAX_VERTEX_ID}.")
    armature = rig.armatures[0]
    if obj.parent is not None and obj.parent_type == "BONE":
        # Measured (5.0): Blender's glTF exporter writes a bone's child as a plain mesh under that joint, unskinned.
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}' is parented to bone '{obj.parent_bone}' of '{obj.parent.name}' (Parent Type Bone): "
            "Blender's glTF exporter writes it as an unskinned child of that joint; parent it to the armature "
            f"object (Parent Type Object or Armature) or to nothing before exporting SKINNED{_INSTEAD}."
        )
    current = _weights_fingerprint(obj, scene, armature)
    _require_current(obj, mesh.get(STREAM_SOURCE), current, "blend stream", "Limit Influences")
    indices, weights, k = _stream_rows(obj, deform)
    encoded = _require_levels(obj, weights, k, quantize)
    has_palette = PALETTES_PROPERTY in mesh and PALETTE_SUBSET_ATTRIBUTE in mesh.attributes
    if has_palette:
        _require_current(obj, mesh.get(PALETTE_SOURCE_PROPERTY), current, "palettes", "Build Palette")
        calls, face_subset, fitted_faces, meter = _palette_draw_calls(obj, rig, indices, encoded, quantize)
    else:
        calls = _one_draw_call(obj, deform.bone_names, indices, encoded)
        face_subset, fitted_faces, meter = np.zeros(len(mesh.polygons), np.int32), 0, None
    if armature.data.pose_position == "REST":
        raise InvalidRigError(
            f"Armature '{armature.name}' is in Rest Position, so Blender deforms '{obj.name}' by nothing while the "
            "glTF file plays its actions: switch it to Pose Position before exporting SKINNED."
        )
    frames = action_frames(obj, 1, "Export Frames") or [scene.frame_current]
    if frames[0] < 0:
        # glTF time starts at 0, and Blender's exporter crops (or slides) what comes before.
        raise InvalidRigError(
            f"The action of '{armature.name}' starts at frame {frames[0]}: a glTF animation starts at time 0 "
            "(frame 0), so frames before it would be lost; move the action's keys to frame 0 or later."
        )
    return SkinnedSource(obj, armature, calls, face_subset, frames, quantize, has_palette, fitted_faces, meter)


# The exporter's run ---------------------------------------------------------------------------------------


@contextmanager
def _temporary_copy(obj: bpy.types.Object, scene: bpy.types.Scene, face_subset: np.ndarray) -> Iterator[bpy.types.Object]:
    """A copy of the mesh object for the exporter: without baked keys, with ``_VBLEND_VERTEX`` and ``_VBLEND_SUBSET``.

    The copy (object, mesh and shape-key datablocks) is removed afterwards, whatever happens (`mesh_copy`).
    """
    with temporary_object(obj, scene, "skinned", obj.data.copy) as copy:
        mesh = copy.data
        if mesh.shape_keys is not None:
            for block in [b for b in mesh.shape_keys.key_blocks if is_baked_key_name(b.name)]:
                copy.shape_key_remove(block)
        bridge.write_attribute(mesh, VERTEX_ATTRIBUTE, "POINT", "INT", np.arange(len(mesh.vertices), dtype=np.int32))
        bridge.write_attribute(mesh, SUBSET_ATTRIBUTE, "FACE", "INT", face_subset.astype(np.int32))
        yield copy


def _disabled_collections(obj: bpy.types.Object, scene: bpy.types.Scene) -> list[str]:
    """The collections holding ``obj`` (or holding those) that are disabled in viewports (the exporter skips them).

    Measured: an armature there gave a file without a skinned mesh; hidden in the view layer it is exported.
    """
    parents = {}
    for collection in (scene.collection, *scene.collection.children_recursive):
        for child in collection.children:
            parents.setdefault(child, collection)
    found = []
    for collection in obj.users_collection:
        while collection is not None:
            if collection.hide_viewport and collection.name not in found:
                found.append(collection.name)
            collection = parents.get(collection)
    return found


@contextmanager
def only_these_selected(context, objects: list[bpy.types.Object]) -> Iterator[None]:
    """Select just ``objects``, visible and selectable (the exporter skips others); put everything back afterwards."""
    view_layer = context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    flags = [(o, o.hide_get(), o.hide_viewport, o.hide_select) for o in objects]
    try:
        for o in selected:
            o.select_set(False)
        for o in objects:
            o.hide_viewport = False
            o.hide_set(False)
            o.hide_select = False
            o.select_set(True)
        view_layer.objects.active = objects[0]
        for o in objects:
            disabled = _disabled_collections(o, context.scene)
            if disabled:
                raise InvalidRigError(
                    f"Object '{o.name}' is in a collection that is disabled in viewports "
                    f"({', '.join(repr(name) for name in disabled)}), and Blender's glTF exporter leaves it out: "
                    "enable the collection in viewports before exporting SKINNED."
                )
        yield
    finally:
        for o, hidden, hide_viewport, hide_select in flags:
            o.select_set(False)
            o.hide_set(hidden)
            o.hide_viewport, o.hide_select = hide_viewport, hide_select
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active


_TRANSFORM = ("rotation_mode", "location", "rotation_quaternion", "rotation_euler", "rotation_axis_angle", "scale")


@contextmanager
def _pose_kept(armature: bpy.types.Object) -> Iterator[None]:
    """The armature's transform, action (and slot) and every pose bone's transform put back after the exporter.

    The exporter assigns each action in turn while it samples ACTIONS, and was measured leaving
    the armature's own transform changed by another action's channels (tests: a second export
    after importing one); one loop over the bones, no vertex work.
    """
    def saved(owner) -> list:
        return [(name, tuple(value) if hasattr(value, "__len__") and not isinstance(value, str) else value)
                for name in _TRANSFORM for value in [getattr(owner, name)]]

    anim = armature.animation_data
    action = (anim.action, getattr(anim, "action_slot", None)) if anim is not None else None
    kept = [(armature, saved(armature))] + [(bone, saved(bone)) for bone in armature.pose.bones]
    try:
        yield
    finally:
        if anim is not None and armature.animation_data is not None:
            if armature.animation_data.action != action[0]:
                armature.animation_data.action = action[0]
            if action[1] is not None and armature.animation_data.action_slot != action[1]:
                armature.animation_data.action_slot = action[1]
        for owner, values in kept:
            for name, value in values:
                setattr(owner, name, value)


def _gltf_export_skinned(filepath: str) -> set[str]:
    """Blender's glTF exporter for the SKINNED format: skins, morph targets, each action as node TRS."""
    return bpy.ops.export_scene.gltf(**compat.gltf_export_options(
        filepath=filepath,
        export_format="GLB",
        use_selection=True,
        export_apply=False,  # True would drop the shape keys
        export_skins=True,
        export_morph=True,
        export_morph_normal=True,
        export_attributes=True,  # _VBLEND_VERTEX and _VBLEND_SUBSET
        export_try_sparse_sk=False,
        export_animations=True,
        export_morph_animation=True,
        export_animation_mode="ACTIONS",
        export_frame_range=False,
        export_force_sampling=True,  # a key at every frame: the check samples exactly there
        export_optimize_animation_size=False,
        export_negative_frame="CROP",
        export_yup=True,
        # Bones an action does not key keep their pose in Blender: the exporter must not reset them
        # to rest before it samples each action (it samples every bone).
        export_reset_pose_bones=False,
    ))


# The check ------------------------------------------------------------------------------------------------


_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@dataclass(frozen=True)
class CheckResult:
    """The read-back check: the worst distance between glTF's skinning and Blender's deformation."""

    max_error: float
    diagonal: float
    tolerance: float
    worst_frame: int | None
    worst_vertex: int | None
    frames: tuple[int, int]
    animations: tuple[str, ...]
    fitting_error_relative: float | None

    def to_dict(self) -> dict:
        relative, undefined = relative_error(self.max_error, self.diagonal)
        return {
            "max_error": finite_or_none(self.max_error),
            "max_error_relative": relative,
            "relative_error_undefined": undefined,
            "tolerance": self.tolerance,
            "worst_frame": self.worst_frame,
            "worst_vertex": self.worst_vertex,
            "frames": list(self.frames),
            "animations": list(self.animations),
            "fitting_error_relative": self.fitting_error_relative,
        }


@contextmanager
def _baked_keys_muted(obj: bpy.types.Object) -> Iterator[None]:
    """The baked ``vblend_####`` keys muted while Blender deforms the capped mesh for the check, unmuted after.

    The file leaves them out (the format needs no bake); a bake with the armature still on
    would otherwise count twice in Blender's result.
    """
    key = obj.data.shape_keys
    blocks = [] if key is None else [b for b in key.key_blocks if is_baked_key_name(b.name) and not b.mute]
    try:
        for block in blocks:
            block.mute = True
        yield
    finally:
        for block in blocks:
            block.mute = False


@contextmanager
def _rest_pose_without_action(armature: bpy.types.Object) -> Iterator[None]:
    """An armature without an assigned action is compared in Rest Position: no animation plays, and the
    file's joint nodes hold the rest pose (Blender's exporter writes the armature at rest)."""
    anim = armature.animation_data
    switch = (anim is None or anim.action is None) and armature.data.pose_position != "REST"
    try:
        if switch:
            armature.data.pose_position = "REST"
        yield
    finally:
        if switch:
            armature.data.pose_position = "POSE"


def _exported_animation_names(owner) -> list[str]:
    """The names Blender's glTF exporter may give ``owner``'s active action's animation, likeliest first; [] without one.

    ACTIONS mode names it after the action (5.0, measured); 4.2's names an action that is also the one
    unmuted strip of an NLA track after the track (io_scene_gltf2 gather_action: what Blender's glTF
    importer leaves, track 'Anim_0' holding action 'Anim_0_Armature').
    """
    anim = getattr(owner, "animation_data", None)
    if anim is None or anim.action is None:
        return []
    names = [anim.action.name]
    for track in anim.nla_tracks:
        strips = [strip for strip in track.strips if strip.action is not None and not strip.mute]
        if len(strips) == 1 and strips[0].action == anim.action and track.name not in names:
            names.append(track.name)
    return names


def _animation_names(obj, armature, found: list[str]) -> list[str]:
    """The glTF animations that play at the scene's frames: the armature's action's and the shape keys' action's.

    found : the animations the file has; OutputPathError when one is missing (the check would compare
            Blender's animation with a still file).
    """
    names = []
    key = obj.data.shape_keys
    # The file's morph targets are the user's own keys (the copy drops the baked ones): with none, the shape
    # keys' action (a bake's, keying only vblend_#### keys) has nothing in the file to play.
    user_keys = key is not None and any(
        block != key.reference_key and not is_baked_key_name(block.name) for block in key.key_blocks
    )
    for owner in (armature, key if user_keys else None):
        candidates = _exported_animation_names(owner)
        if not candidates:
            continue
        present = [name for name in candidates if name in found]
        if not present:
            raise OutputPathError(
                f"Blender's glTF exporter wrote no animation '{candidates[0]}' for the action of '{owner.name}' "
                f"(it wrote {found}); nothing was written."
            )
        names.append(present[0])
    return names


def check_skinned(path: str, source: SkinnedSource, scene, rig: MeshRig) -> CheckResult:
    """Read the GLB back, skin it with glTF's rule at each frame, compare with Blender's Armature modifier.

    OutputPathError naming the frame and the vertex when the error is over the tolerance
    (TOLERANCE of the diagonal, plus Fit Faces' error of the written weights).
    """
    obj = source.obj
    with open(path, "rb") as handle:
        glb = SkinnedGlb(read_glb(handle.read(), f"'{path}'"))
    names = _animation_names(obj, source.armature, glb.animation_names())
    glb.use_animations(names)
    fps = scene.render.fps / scene.render.fps_base
    world = np.array(obj.matrix_world, np.float64)
    rest = bridge.read_positions(obj.data).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    diagonal = bounding_diagonal(rest)
    worst = (0.0, None, None)
    mask = rig.stack.modifiers[0].mask
    relative_first = None
    with restored_frame(scene), _baked_keys_muted(obj), _rest_pose_without_action(source.armature):
        for frame in source.frames:
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            matrix = np.array(obj.evaluated_get(depsgraph).matrix_world, np.float64)
            relative = np.linalg.solve(np.array(source.armature.evaluated_get(depsgraph).matrix_world, np.float64), matrix)
            relative_first = relative if relative_first is None else relative_first
            if not np.allclose(relative, relative_first, rtol=0.0, atol=1e-6 * max(1.0, np.abs(relative_first).max())):
                # glTF ignores a skinned mesh node's transform: only the joints move it.
                raise UnsupportedFeatureError(
                    f"Mesh '{obj.name}' moves against its armature '{source.armature.name}' (frame {frame} differs "
                    f"from frame {source.frames[0]}: animation, constraints or drivers of the mesh, the armature "
                    "object or their parents): a glTF skin ignores the mesh's transform, only the joints move it; "
                    f"parent the mesh to the armature object so it moves with it. Nothing was written{_INSTEAD}."
                )
            blender = bridge.read_evaluated_positions(obj, depsgraph).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
            ours = glb.positions_at(frame / fps) @ _Y_UP_TO_Z_UP.T
            distance = np.linalg.norm(ours - blender[glb.vertex_ids], axis=1)
            g = int(np.argmax(distance)) if distance.size else 0
            value = float(distance[g]) if distance.size and not np.isnan(distance[g]) else (np.inf if distance.size else 0.0)
            if worst[1] is None or value > worst[0]:
                worst = (value, frame, int(glb.vertex_ids[g]) if distance.size else None)
            if source.meter is not None:
                source.meter.add(frame, rig.input_positions(depsgraph), rig.mesh_space_matrices(depsgraph), mask)
    fitting = None
    if source.meter is not None:
        fit = source.meter.result(source.frames)
        fitting = relative_error(fit.max_error, fit.diagonal)[0]
        fitting = np.inf if fitting is None else fitting
    tolerance = TOLERANCE + (fitting or 0.0)
    result = CheckResult(
        worst[0], diagonal, float(tolerance), worst[1], worst[2], (source.frames[0], source.frames[-1]), tuple(names),
        finite_or_none(fitting) if fitting is not None else None,
    )
    relative = relative_error(worst[0], diagonal)[0]
    if relative is None and worst[0] <= 1e-6:
        relative = 0.0
    if relative is None or relative > tolerance:
        shown = "not finite" if relative is None else f"{relative:.3g} of the diagonal"
        raise OutputPathError(
            f"Mesh '{obj.name}': the skinned glTF read back deforms vertex {worst[2]} at frame {worst[1]} "
            f"{worst[0]:.3g} away from Blender's Armature modifier ({shown}, tolerance {tolerance:.3g}); "
            "nothing was written."
        )
    return result


# The export -----------------------------------------------------------------------------------------------


def export_skinned(context, obj, target: str, overwrite: bool, quantize: str) -> dict:
    """Write the SKINNED GLB at ``target`` (checked by `export.check_output_path`); returns the report fields."""
    from .export import exporter_reason  # export.py dispatches here: imported late

    require_mesh(obj)
    scene = context.scene
    require_no_time_remapping(scene, "Export Frames")
    if len(obj.data.polygons) == 0:
        raise InvalidRigError(f"Mesh '{obj.name}' has no faces: a glTF skinned mesh draws triangles.")
    if obj.name not in context.view_layer.objects:
        raise InvalidRigError(f"Mesh '{obj.name}' is not in the current view layer, so the glTF exporter cannot see it.")
    if scene.render.fps_base != 1.0:
        # Measured in io_scene_gltf2 (5.0): its samplers time frame f at f / (fps * fps_base), not Blender's
        # f * fps_base / fps, so the file would play at another speed than Blender's timeline.
        raise InvalidRigError(
            f"Scene '{scene.name}' has a frame rate Base of {scene.render.fps_base:g} (Output Properties > Frame "
            "Rate): Blender's glTF exporter times frames by fps x Base, not fps / Base, so the animation would "
            "play at another speed; set Base to 1 (and FPS to the rate) before exporting SKINNED."
        )
    outcome: dict = {}
    with read_rig(obj, scene) as rig:
        source = read_skinned_source(obj, scene, rig, quantize)
        if source.armature.name not in context.view_layer.objects:
            raise InvalidRigError(
                f"Armature '{source.armature.name}' is not in the current view layer, so the glTF exporter cannot see it."
            )

        def produce(temp: str) -> None:
            with restored_frame(scene), _temporary_copy(obj, scene, source.face_subset) as copy:
                with only_these_selected(context, [copy, source.armature]), _pose_kept(source.armature):
                    try:
                        with stderr_kept_on_success():
                            result = _gltf_export_skinned(temp)
                    except RuntimeError as error:
                        raise OutputPathError(
                            f"Blender's glTF exporter failed on '{target}' ({exporter_reason(error)}); the previous "
                            "file, if any, is as it was."
                        ) from error
            if result != {"FINISHED"}:
                raise OutputPathError(f"Blender's glTF exporter wrote nothing to '{target}' ({result}).")
            with open(temp, "rb") as handle:
                exported = read_glb(handle.read(), "Blender's glTF export")
            split = split_draw_calls(exported, source.calls, len(obj.data.vertices), obj.name, obj.data.name)
            with open(temp, "wb") as handle:
                handle.write(write_glb(split.glb))
            outcome["split"] = split

        def check(temp: str) -> None:
            outcome["check"] = check_skinned(temp, source, scene, rig)

        files.write_via(target, produce, suffix=".glb", overwrite=overwrite, check=check)
    split = outcome["split"]
    return {
        "frames": len(source.frames),
        "vertices": split.vertices_written,
        "mesh_vertices": len(obj.data.vertices),
        "duplicated_vertices": split.duplicated,
        "draw_calls": len(split.joints_per_skin),
        "joints_per_skin": list(split.joints_per_skin),
        "palette": source.has_palette,
        "fitted_faces": source.fitted_faces,
        "quantize": quantize,
        "check": outcome["check"].to_dict(),
    }


def summary(obj, report: dict) -> str:
    check = report["check"]
    error = check["max_error_relative"]
    shown = f"{error:.2e} of the diagonal" if error is not None else check["relative_error_undefined"]
    return (
        f"Exported '{obj.name}' as a skinned glTF to '{report['output']}': {report['draw_calls']} draw call"
        f"{'s' if report['draw_calls'] != 1 else ''} (at most {max(report['joints_per_skin'])} joints), "
        f"{report['vertices']} vertices ({report['duplicated_vertices']} duplicated by the palette), "
        f"{report['bytes'] / 1e6:.2f} MB; read back {shown} from Blender over frames "
        f"{check['frames'][0]}-{check['frames'][1]}."
    )
