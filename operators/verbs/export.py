"""`vblend.export_frames`: the baked frames of a mesh as GLB morph targets or an NPZ archive.

The frames come from the ``vblend_<frame>`` shape keys that `vblend.bake_shape_keys`
wrote; nothing is re-evaluated except the bone matrices stored in the NPZ.

- GLB: Blender's bundled glTF exporter writes the mesh once (no skin: the
  frames are already deformed) and the Key's action as the weights animation
  (on a stand-in); vblend writes every exported shape key as a morph target
  into that file (operators/verbs/export_morphs.py). The user's own shape keys are
  exported too, as Blender's exporter always does.
- NPZ follows the schema in ``vblend_addon/frames.py``.

Paths: the file the user names and nothing else. Its suffix must match the
format, its folder must exist, and an existing file is only replaced when
``overwrite`` is on. Both formats are written to a temporary file in the same
folder and renamed into place (operators/files.py): a failed or refused export
leaves the previous file intact, and without ``overwrite`` exactly one of two
racing exports to one new path wins.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

import bpy
import numpy as np
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ...vblend_addon.budgets import PrimitiveCounts, clip_ranges, morph_budget, require_max_targets, weighted_at_once
from ...vblend_addon.capping import pack_d3dcolor_indices, unpack_d3dcolor_indices
from ...vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError
from ...vblend_addon.frames import BakedFrames, only_frames, save_frames
from .. import bridge, compat, files, vertex_groups
from ..common import (
    guarded,
    require_no_time_remapping,
    restored_frame,
    stderr_kept_on_success,
    traceback_error_line,
    ui_message,
)
from ..jobs import StepJob, beating_while
from ..names import (
    BAKED_PREFIX,
    BAKED_REST_ATTRIBUTE,
    BAKED_VERTICES_PROPERTY,
    PALETTE_SOURCE_PROPERTY,
    PALETTES_PROPERTY,
    STREAM_BONES,
    STREAM_INDICES,
    STREAM_MAX_INFLUENCES,
    STREAM_SOURCE,
    STREAM_WEIGHTS,
    SUBSET_ATTRIBUTE,
)
from ..scene.baked import baked_keys
from ..scene.discovery import deforming_armatures
from ..scene.polls import poll_with_message, refusal
from ..scene.reading import mesh_space_bone_matrices, rest_matrices
from ..scene.refusals import require_armatures_present, require_mesh, topology_modifiers_after_armature
from . import export_morphs, formats
from . import registry as verbs
from .action_clips import action_outputs
from .bake import (
    BakeRecord,
    basis_fingerprint,
    frame_bones_digest,
    stored_record,
    weights_fingerprint,
)
from .options import Option, OptionGroups

__all__ = [
    "FORMATS",
    "check_output_path",
    "collect_frames",
    "export_glb",
    "export_npz",
    "plan_export",
    "apply_export",
    "VBLEND_OT_export_frames",
]


class _Suffixes(Mapping):
    """format name -> the suffix it writes, read from the format registry (operators/verbs/formats/) when asked."""

    def __getitem__(self, name: str) -> str:
        return formats.get(name).suffix

    def __iter__(self) -> Iterator[str]:
        return iter(formats.names())

    def __len__(self) -> int:
        return len(formats.names())


FORMATS = _Suffixes()

def check_output_path(filepath: str, format: str, overwrite: bool) -> str:
    """The absolute target path, or OutputPathError saying why it cannot be written."""
    if not filepath:
        raise OutputPathError("No file path given for the export.")
    target = files.absolute_path(filepath)
    fmt = formats.get(format)
    suffix = formats.suffix_text(fmt)
    if not fmt.accepts(target):
        raise OutputPathError(f"'{target}' does not end in {suffix}, the suffix of the {format} format.")
    resolved = os.path.realpath(target)  # what os.replace will replace: a symlink's own file
    if not fmt.accepts(resolved):
        raise OutputPathError(
            f"'{target}' is a symlink to '{resolved}', which does not end in {suffix}: vblend does not write "
            f"a {format} file over it."
        )
    directory = os.path.dirname(target)
    if not os.path.isdir(directory):
        raise OutputPathError(f"Folder '{directory}' does not exist.")
    if os.path.isdir(target):
        raise OutputPathError(f"'{target}' is a folder, not a file.")
    if os.path.exists(target) and not overwrite:
        raise OutputPathError(f"'{target}' already exists: turn on Overwrite (--overwrite on the command line) to replace it.")
    if not os.access(directory, os.W_OK) or (os.path.exists(target) and not os.access(target, os.W_OK)):
        raise OutputPathError(f"Cannot write '{target}': permission denied.")
    return target


def require_bake(obj: bpy.types.Object) -> list[tuple[int, bpy.types.ShapeKey]]:
    require_mesh(obj)
    require_armatures_present(obj, enabled_only=False)
    keys = baked_keys(obj)
    if not keys:
        raise InvalidRigError(f"Mesh '{obj.name}' has no baked frames ({BAKED_PREFIX}#### shape keys): bake it first.")
    _require_no_vertices_added(obj)
    _require_shown_vertices(obj)
    return keys


def _require_no_vertices_added(obj: bpy.types.Object) -> None:
    """InvalidRigError when the mesh has more vertices than at the bake (a mesh joined in, geometry added).

    Blender gives a new vertex its Basis position in every key: the frames would hold it still
    while Blender deforms it (a joined mesh's half stood still in the GLB). Vertices deleted
    leave every key without them: the frames of the others stay right.
    """
    baked = obj.data.shape_keys.get(BAKED_VERTICES_PROPERTY)
    count = len(obj.data.vertices)
    if isinstance(baked, int) and count > baked:
        raise InvalidRigError(
            f"Mesh '{obj.name}' has {count} vertices, {count - baked} more than when its frames were baked (a mesh "
            "joined in, or geometry added, after the bake): they would stand still at their rest position on every "
            "baked frame while Blender deforms them; bake again before exporting."
        )


def _require_shown_vertices(obj: bpy.types.Object) -> None:
    """UnsupportedFeatureError naming a modifier after the armature that gives Blender's mesh other vertices.

    Both formats hold the mesh's own vertices, as the baked keys do (the glTF exporter applies no
    modifier: ``export_apply`` would drop the shape keys); a Mirror after the armature shows twice
    as many in Blender, and the file would silently hold half the model.
    """
    found = topology_modifiers_after_armature(obj)
    if not found:
        # Geometry Nodes (or any type not known to keep or change the vertices) decide at evaluation.
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
        if len(evaluated.vertices) != len(obj.data.vertices):
            stack = list(obj.modifiers)
            last = max((i for i, m in enumerate(stack) if m.type == "ARMATURE"), default=-1)
            found = [m for m in stack[last + 1 :] if m.show_viewport] or [m for m in stack if m.show_viewport]
    if found:
        names = ", ".join(f"'{m.name}' ({m.type})" for m in found)
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
        count = len(evaluated.vertices)
        # A Triangulate (or a Subdivision at level 0) keeps the vertex count: say what it changes, or may.
        shown = (
            f"the vertices Blender shows ({count} where the mesh and its baked frames have {len(obj.data.vertices)})"
            if count != len(obj.data.vertices)
            else f"the faces Blender shows, or may (a type that adds, removes or merges vertices or faces: {count} "
            f"vertices and {len(evaluated.polygons)} faces shown, the mesh has {len(obj.data.polygons)} faces)"
        )
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': modifier{'s' if len(found) > 1 else ''} {names} after the Armature modifier "
            f"change{'' if len(found) > 1 else 's'} {shown}, and the export holds the mesh's own vertices and faces: apply "
            f"{'them' if len(found) > 1 else 'it'} before baking (Ctrl+A, then bake again), or turn "
            f"{'them' if len(found) > 1 else 'it'} off in the viewport if the exported model should not have "
            f"{'them' if len(found) > 1 else 'it'}."
        )


# NPZ -------------------------------------------------------------------------------------------------


def _baked_armatures(obj: bpy.types.Object, record: BakeRecord | None) -> list[bpy.types.Object]:
    """The armatures that deformed the baked frames, in stack order, once each.

    The bake's record names them: an Armature modifier turned off before the bake (a second
    armature kept for later, say) deformed nothing, while Turn Off Armature turned off the ones
    that did. A bake made before records: the armatures that deform now, else (Turn Off Armature)
    every one the stack names.
    """
    candidates = []
    for deform in deforming_armatures(obj, include_disabled=True):
        if deform.armature is not None and deform.armature.type == "ARMATURE" and deform.armature not in candidates:
            candidates.append(deform.armature)
    if record is not None:
        # The record names them as the bake's file did: a Key linked from a library was baked there, where
        # that library's own armatures had no " [library]" suffix (a linked rig's NPZ was refused).
        library = obj.data.shape_keys.library
        by_name = {
            armature.name if library is not None and armature.library == library else armature.name_full: armature
            for armature in candidates
        }
        missing = [name for name in record.armatures if name not in by_name]
        if missing:
            raise InvalidRigError(
                f"Mesh '{obj.name}': armature '{missing[0]}', which deformed its baked frames, no longer deforms it "
                "(renamed, removed or its modifier deleted), so the NPZ's bones would not be the frames' bones: "
                "bake again before exporting."
            )
        return [by_name[name] for name in record.armatures]
    deforming = [d.armature for d in deforming_armatures(obj) if d.armature is not None]
    return [armature for armature in candidates if armature in deforming] or candidates


def _require_frames_current(obj: bpy.types.Object, record: BakeRecord, armatures: list[bpy.types.Object], current) -> None:
    """InvalidRigError when the weights or the Basis the frames were deformed from have changed since the bake.

    The NPZ puts the mesh's current blend stream and Basis beside the frames; frames baked before
    Limit Influences rewrote the weights re-skin far from their own positions (0.76 units on a
    probe) while the stream looks valid.

    current : armature -> its `weights_fingerprint` now (`_CurrentSources`)
    """
    changed = [armature.name for armature, stored in zip(armatures, record.weights, strict=True) if current(armature) != stored]
    if changed:
        raise InvalidRigError(
            f"Mesh '{obj.name}': its vertex groups or faces (for armature '{changed[0]}') changed after the bake, "
            "so the baked frames were deformed with other weights than the NPZ would carry (Limit Influences "
            "rewrites them): rebake after Limit (Bake Shape Keys again) before exporting."
        )
    basis = bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    if record.basis and basis_fingerprint(basis) != record.basis:
        raise InvalidRigError(
            f"Mesh '{obj.name}': its Basis shape key changed after the bake, so the baked frames were deformed "
            "from another rest shape than the NPZ would carry: bake again before exporting."
        )


def _require_bones_current(obj: bpy.types.Object, record: BakeRecord, frames: np.ndarray, matrices: np.ndarray) -> None:
    """InvalidRigError when the bones on the baked frames are not those the frames were deformed with.

    The NPZ's bone_matrices are read at the export; after a change to the pose (the action's keys,
    a constraint) or the rest (Edit Mode) they re-skinned 0.52 units off the baked positions.

    frames : (N,) int32; matrices : (N, B, 4, 4) float32, as the NPZ holds them
    """
    current = {int(f): frame_bones_digest(m) for f, m in zip(frames, matrices, strict=True)}
    changed = [frame for frame, digest in current.items() if record.bones.get(frame, digest) != digest]
    if changed:
        raise InvalidRigError(
            f"Mesh '{obj.name}': the bones of armature '{record.armatures[0]}' on baked frame {changed[0]} "
            f"({len(changed)} of {len(frames)} frames) are not the ones the frames were deformed with (the pose, its "
            "action or the rest changed after the bake), so the NPZ's bone matrices would not describe its frames: "
            "bake again before exporting."
        )


def _rest_and_provenance(obj: bpy.types.Object, record: BakeRecord | None) -> tuple[np.ndarray, dict]:
    """rest_positions (V, 3) float32 and the NPZ's provenance members (frames.PROVENANCE_KEYS).

    The rest is the armature's input the frames were skinned from: the Basis, or, when modifiers
    before the armature or the user's shape keys moved it the same way on every baked frame, that
    moved shape (the bake stored it). When they moved it differently per frame no single rest
    reproduces the frames: the Basis, and ``rest_varies_by`` names what moved it.
    """
    mesh = obj.data
    rest = bridge.read_shape_key_positions(mesh.shape_keys.reference_key)
    provenance: dict[str, np.ndarray] = {}
    if record is None:
        return rest, provenance
    provenance["frames_source"] = np.array(record.weights, dtype=str) if record.weights else np.zeros(0, "<U1")
    if record.moved_by:
        stored = BAKED_REST_ATTRIBUTE in mesh.attributes
        if stored:
            rest = np.ascontiguousarray(bridge.read_attribute(mesh, BAKED_REST_ATTRIBUTE)[2], np.float32).reshape(-1, 3)
        provenance["rest_moved_by" if stored else "rest_varies_by"] = np.array(record.moved_by, dtype=str)
    return rest, provenance


def _bone_matrices(obj: bpy.types.Object, rigs: list[tuple[bpy.types.Object, list[str], np.ndarray]], depsgraph) -> np.ndarray:
    """(B, 4, 4) float64: each deform bone's skinning matrix in the mesh's local space (frames.py).

    rigs : per armature, its deform bones' names and their rest matrices' inverse (`_deform_bones`)
    """
    out = [mesh_space_bone_matrices(obj, armature, names, depsgraph, inverse) for armature, names, inverse in rigs]
    return np.concatenate(out) if out else np.zeros((0, 4, 4))


def _deform_bones(armatures: list[bpy.types.Object]) -> list[tuple[bpy.types.Object, list[str], np.ndarray]]:
    """Per armature its deform bones' names and the inverse of their ``matrix_local``: read once, not every frame."""
    rigs = []
    for armature in armatures:
        names = [b.name for b in armature.data.bones if b.use_deform]
        rigs.append((armature, names, rest_matrices(armature, names)[1]))
    return rigs


@contextmanager
def baked_key_curves_muted(obj: bpy.types.Object, blocks: list[bpy.types.ShapeKey]) -> Iterator[None]:
    """The baked keys' own value F-Curves muted while `collect_frames` sets frames, unmuted after.

    A frame change evaluates every one of them (the bake keys each key's value), so reading
    N frames' bone matrices cost N x N curve evaluations: 9 ms a frame at 500 keys, 1000
    frames in 52 s (RiggedFigure, 2026-12-23). Only the bones are read there, and no bone
    depends on a baked key's value.
    """
    key = obj.data.shape_keys
    owner = compat.assigned_fcurves_owner(key.animation_data) if key is not None and key.animation_data else None
    paths = {f'key_blocks["{bpy.utils.escape_identifier(block.name)}"].value' for block in blocks}
    muted = [] if owner is None else [fc for fc in owner.fcurves if fc.data_path in paths and not fc.mute]
    try:
        for fcurve in muted:
            fcurve.mute = True
        yield
    finally:
        for fcurve in muted:
            fcurve.mute = False


def collect_frames(obj: bpy.types.Object, scene: bpy.types.Scene) -> BakedFrames:
    """The baked keys as arrays, with each frame's bone matrices; the scene frame is restored."""
    keys = require_bake(obj)
    require_no_time_remapping(scene, "Export Frames")
    frames = np.array([f for f, _kb in keys], np.int32)
    vertex_count = len(obj.data.vertices)
    positions = np.empty((len(keys), vertex_count, 3), np.float32)
    for i, (_frame, block) in enumerate(keys):
        positions[i] = bridge.read_shape_key_positions(block)
    record = stored_record(obj)
    armatures = _baked_armatures(obj, record)
    rest, provenance = _rest_and_provenance(obj, record)
    rigs = _deform_bones(armatures)
    bone_names = tuple(f"{arm.name}/{name}" for arm, names, _inverse in rigs for name in names)
    # The stream and palettes first: after a repaint, Limit and Build Palette come before the rebake.
    current = _CurrentSources(obj, scene)
    optional = _stream_and_palette(obj, armatures, bone_names, provenance, current)
    if record is not None:
        _require_frames_current(obj, record, armatures, current)
    matrices = np.empty((len(keys), len(bone_names), 4, 4), np.float32)
    with restored_frame(scene), baked_key_curves_muted(obj, [block for _frame, block in keys]):
        for i, frame in enumerate(frames):
            scene.frame_set(int(frame))
            matrices[i] = _bone_matrices(obj, rigs, bpy.context.evaluated_depsgraph_get())
    if record is not None and record.bones:
        _require_bones_current(obj, record, frames, matrices)
    return BakedFrames(
        object_name=obj.name,
        frames=frames,
        positions=positions,
        rest_positions=rest,
        bone_names=bone_names,
        bone_matrices=matrices,
        optional=optional,
        provenance=provenance,
    )


class _CurrentSources:
    """Each armature's `weights_fingerprint` as the mesh is now, computed once (a weight read each: 0.4 s at 500k vertices)."""

    def __init__(self, obj: bpy.types.Object, scene: bpy.types.Scene):
        self._obj, self._scene, self._found = obj, scene, {}

    def __call__(self, armature: bpy.types.Object) -> str:
        if armature.name_full not in self._found:
            with vertex_groups.DeformInputReader(self._obj, self._scene) as reader:
                self._found[armature.name_full] = weights_fingerprint(self._obj, reader, armature)
        return self._found[armature.name_full]


def _require_current(obj: bpy.types.Object, stored, current: str, what: str, operator: str, remedy: str) -> None:
    if stored != current:
        raise InvalidRigError(
            f"Mesh '{obj.name}': its vertex groups or faces changed after {operator} wrote the {what}, "
            f"so the NPZ would not match the mesh; {remedy} before exporting."
        )


def _stream_and_palette(obj, armatures, bone_names: tuple[str, ...], provenance: dict, current_sources) -> dict[str, np.ndarray]:
    """The capped blend stream and the palette table, when limit_influences / build_palette wrote them.

    Indices are re-expressed in the NPZ's own bone order (``bone_names``).
    InvalidRigError when either was written for other weights or faces than
    the mesh has now, or when more than one armature deformed the frames (a
    stream and palettes are for one skeleton). ``provenance`` gets the stream's
    fingerprint (``stream_source``). current_sources : as `_require_frames_current`'s ``current``
    """
    optional: dict[str, np.ndarray] = {}
    mesh = obj.data
    has_stream = STREAM_BONES in mesh and STREAM_WEIGHTS in mesh.attributes and STREAM_INDICES in mesh.attributes
    has_palette = PALETTES_PROPERTY in mesh and SUBSET_ATTRIBUTE in mesh.attributes
    if len(armatures) != 1:
        if has_stream or has_palette:
            names = ", ".join(f"'{armature.name}'" for armature in armatures)
            raise InvalidRigError(
                f"Mesh '{obj.name}': {len(armatures)} armatures ({names}) deformed its baked frames, while its "
                f"{'blend stream' if has_stream else 'palettes'} describe one skeleton, so the NPZ cannot carry "
                "them: turn off all Armature modifiers but one in the viewport, then bake and export again "
                "(or Restore Influences to remove the stream)."
            )
        return optional
    prefix = armatures[0].name + "/"
    position = {name: i for i, name in enumerate(bone_names)}
    if has_stream or has_palette:
        current = current_sources(armatures[0])
    if has_stream:
        _require_current(
            obj, mesh.get(STREAM_SOURCE), current, "blend stream", "Limit Influences",
            "run Limit Influences again (or Restore Influences to remove the stream)",
        )
        stream_bones = [prefix + name for name in mesh[STREAM_BONES]]
        if all(name in position for name in stream_bones):
            k = int(mesh[STREAM_MAX_INFLUENCES])
            to_npz = np.array([position[name] for name in stream_bones], np.int32)
            packed = bridge.read_point_attribute(mesh, STREAM_INDICES, np.int32).view(np.uint32)
            indices = to_npz[unpack_d3dcolor_indices(packed)[:, :k]]
            _domain, _type, explicit = bridge.read_attribute(mesh, STREAM_WEIGHTS)
            optional["blend_indices"] = indices.astype(np.int32)
            optional["blend_weights"] = np.ascontiguousarray(explicit[:, : k - 1], np.float32)
            provenance["stream_source"] = np.array(current)
            if len(bone_names) <= 256:
                padded = np.zeros((len(indices), 4), np.int64)
                padded[:, :k] = indices
                optional["packed_indices"] = pack_d3dcolor_indices(padded)
    if has_palette:
        _require_current(obj, mesh.get(PALETTE_SOURCE_PROPERTY), current, "palettes", "Build Palette", "run Build Palette again")
        palettes = [[prefix + name for name in subset] for subset in mesh[PALETTES_PROPERTY]]
        if all(name in position for subset in palettes for name in subset):
            width = max((len(subset) for subset in palettes), default=0)
            table = np.full((len(palettes), width), -1, np.int32)
            remaps = np.full((len(palettes), len(bone_names)), -1, np.int32)
            for s, subset in enumerate(palettes):  # one step per subset (draw call)
                slots = [position[name] for name in subset]
                table[s, : len(slots)] = slots
                remaps[s, slots] = np.arange(len(slots), dtype=np.int32)
            optional["palette"] = table
            optional["subset_remaps"] = remaps
            optional["face_subsets"] = bridge.read_attribute(mesh, SUBSET_ATTRIBUTE)[2].astype(np.int32)
    return optional


def export_npz(
    obj: bpy.types.Object,
    scene: bpy.types.Scene,
    filepath: str,
    overwrite: bool,
    precision: str = "FLOAT32",
    clip: tuple[int, int] | None = None,
) -> tuple[str, int, int, dict]:
    """Write the NPZ atomically (operators/files.py), its positions in ``precision``; returns (path, frames, vertices, rest).

    rest : ``rest_moved_by`` and ``rest_varies_by``, the NPZ's lists of what moved the armature's
           input (empty when nothing did), and ``npz_precision`` (the encoding's worst error and bound), for the report
    """
    target = check_output_path(filepath, "NPZ", overwrite)
    baked = collect_frames(obj, scene)
    if clip is not None:  # {action}: only the baked frames of one action or NLA strip (operators/verbs/action_clips.py)
        baked = only_frames(baked, clip)
    # Without overwrite the name is claimed exclusively: of two racing exports one wins.
    with files.atomic_writer(target, overwrite=overwrite, suffix=".npz") as handle:
        cost = save_frames(handle, baked, precision)  # np.savez on a handle adds no suffix
    rest = {key: [str(name) for name in baked.provenance.get(key, ())] for key in ("rest_moved_by", "rest_varies_by")}
    rest["npz_precision"] = cost.report()
    return target, baked.frame_count, baked.vertex_count, rest


# GLB -------------------------------------------------------------------------------------------------


def exported_key_names(obj: bpy.types.Object) -> list[str]:
    """The shape keys Blender's glTF exporter turns into morph targets, in order.

    Its rule (io_scene_gltf2 blender/com/data_path.py, skip_sk): every key but
    the first, a muted one, or one relative to itself. So the user's own keys
    are exported too, as extra targets beside the baked frames.
    """
    blocks = obj.data.shape_keys.key_blocks
    return [k.name for i, k in enumerate(blocks) if i > 0 and not k.mute and k.relative_key != k]


def _glb_document(path: str) -> dict:
    """The JSON chunk of a GLB (glTF 2.0 binary header), or {} when the file is no GLB."""
    with open(path, "rb") as handle:
        header = handle.read(20)
        if len(header) < 20 or header[:4] != b"glTF" or header[16:20] != b"JSON":
            return {}
        length = int.from_bytes(header[12:16], "little")
        try:
            return json.loads(handle.read(length))
        except ValueError:
            return {}


def _check_glb(path: str, obj: bpy.types.Object, baked_names: list[str], expected: list[str]) -> None:
    """OutputPathError unless the GLB holds a mesh whose morph targets are ``expected`` (baked ones included)."""
    document = _glb_document(path)
    for mesh in document.get("meshes", []):
        names = (mesh.get("extras") or {}).get("targetNames", [])
        counts = {len(p.get("targets", [])) for p in mesh.get("primitives", [])}
        if names == expected and counts == {len(expected)} and set(baked_names) <= set(names):
            return
    found = [len(p.get("targets", [])) for mesh in document.get("meshes", []) for p in mesh.get("primitives", [])]
    raise OutputPathError(
        f"Blender's glTF exporter left mesh '{obj.name}' or some of its {len(baked_names)} baked frames out "
        f"(expected {len(expected)} morph targets, {len(expected) - len(baked_names)} of them the mesh's own "
        f"shape keys; found {found or 'no mesh'}); nothing was written."
    )


def glb_budget(path: str) -> dict:
    """The morph-target budget of the GLB at ``path`` (vblend_addon/budgets.py), from its JSON chunk's own counts
    and its weights animations (how many targets are weighted at once)."""
    document = _glb_document(path)
    accessors = document.get("accessors", [])
    active = _targets_weighted_at_once(path, document)
    counts = []
    for m, mesh in enumerate(document.get("meshes", [])):
        for p, primitive in enumerate(mesh.get("primitives", [])):
            targets = primitive.get("targets", [])
            position = primitive.get("attributes", {}).get("POSITION")
            vertices = accessors[position]["count"] if position is not None else 0
            attributes = tuple(sorted(set().union(*targets))) if targets else ()
            stored = sum(_accessor_bytes(document, index) for target in targets for index in target.values())
            counts.append(PrimitiveCounts(m, p, vertices, len(targets), attributes, active.get(m), stored))
    return morph_budget(counts)


_GLTF_FLOAT = 5126  # accessor componentType FLOAT
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _accessor_bytes(document: dict, index: int) -> int:
    """The bytes one accessor's elements take in its bufferView (its stride, as KHR_mesh_quantization pads them)."""
    accessor = document["accessors"][index]
    element = _COMPONENT_BYTES[accessor["componentType"]] * _COMPONENTS.get(accessor["type"], 1)
    if "bufferView" in accessor:
        element = document["bufferViews"][accessor["bufferView"]].get("byteStride", element)
    return accessor["count"] * element


def _targets_weighted_at_once(path: str, document: dict) -> dict[int, int]:
    """Per glTF mesh, the most targets its weights animations (or, unanimated, its default weights) weight at once.

    The sampler outputs are read from the GLB's BIN chunk alone (a few floats per frame and target), not the file.
    """
    meshes = document.get("meshes", [])
    found: dict[int, int] = {
        m: int(np.count_nonzero(mesh.get("weights", []))) for m, mesh in enumerate(meshes) if mesh.get("weights")
    }
    with open(path, "rb") as handle:
        json_length = int.from_bytes(handle.read(16)[12:16], "little")
    binary_start = 12 + 8 + json_length + 8  # the GLB header, the JSON chunk, the BIN chunk's header
    nodes = document.get("nodes", [])
    for animation in document.get("animations", []):
        for channel in animation.get("channels", []):
            target = channel.get("target", {})
            node = target.get("node")
            if target.get("path") != "weights" or node is None or "mesh" not in nodes[node]:
                continue
            mesh = nodes[node]["mesh"]
            count = len(meshes[mesh]["primitives"][0].get("targets", []))
            sampler = animation["samplers"][channel["sampler"]]
            accessor = document["accessors"][sampler["output"]]
            view = document["bufferViews"][accessor.get("bufferView", -1)] if "bufferView" in accessor else {}
            if accessor.get("componentType") != _GLTF_FLOAT or view.get("buffer", 0) != 0 or "byteStride" in view:
                weighted = count  # not the exporter's plain float weights: count every target
            else:
                offset = binary_start + view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
                weights = np.fromfile(path, "<f4", accessor["count"], offset=offset)
                weighted = weighted_at_once(weights, sampler.get("interpolation", "LINEAR"), count)
            found[mesh] = max(found.get(mesh, 0), weighted)
    return found


def exporter_reason(error: RuntimeError) -> str:
    """The exporter's own error without its Python traceback (Blender printed that already): its last line."""
    text = str(error).strip()
    for prefix in ("Error: ", "Python: "):
        text = text.removeprefix(prefix)
    return traceback_error_line(text)


def _gltf_export(filepath: str, clip: bool = False) -> set[str]:
    """Blender's glTF exporter with vblend's options: the one call of it.

    clip: only the scene's frame range (`_only_clip` sets it), slid to start at time 0.
    """
    return bpy.ops.export_scene.gltf(**compat.gltf_export_options(  # only options this Blender has
        filepath=filepath,
        export_format="GLB",
        use_selection=True,
        export_apply=False,  # True would drop the shape keys
        export_skins=False,  # the frames are already deformed
        export_morph=True,
        export_morph_normal=True,
        export_animations=True,
        export_morph_animation=True,
        export_attributes=True,  # _VBLEND_VERTEX (operators/verbs/export_morphs.py); the file keeps no "_" attribute
        export_animation_mode="ACTIONS",
        export_frame_range=clip,
        export_anim_slide_to_zero=clip,
        # glTF time = frame / fps; the playback key one step before frame 0 or 1
        # must not slide the whole animation (baked frames below 0 are cropped).
        export_negative_frame="CROP",
        export_force_sampling=True,
        export_optimize_animation_size=False,
        # Shape-key weights sampled with F-Curve evaluation, not a frame change per frame: 65 s -> 1.9 s at 838
        # keys x 838 frames, the same file (operators/verbs/export_morphs.py's stand-in has no drivers).
        export_optimize_disable_viewport=True,
        export_sampling_interpolation_fallback="STEP",
    ))


@contextmanager
def _only_clip(scene: bpy.types.Scene, outside: list[bpy.types.ShapeKey], clip: tuple[int, int] | None) -> Iterator[None]:
    """For a clip's export: the baked keys ``outside`` it muted (the exporter leaves muted keys out) and the
    scene's frame range set to the clip (the exporter samples only that range); both put back after."""
    if clip is None:
        yield
        return
    muted = [block.mute for block in outside]
    frame_range = (scene.frame_start, scene.frame_end)
    try:
        for block in outside:
            block.mute = True
        scene.frame_start, scene.frame_end = clip  # (start first: the clip is within Blender's limits)
        yield
    finally:
        scene.frame_start, scene.frame_end = frame_range
        for block, was in zip(outside, muted, strict=True):
            block.mute = was


def glb_clips(obj: bpy.types.Object, clip_frames: int) -> list[tuple[int, int]]:
    """The first and last Blender frame of each GLB file ``--clip-frames`` makes of ``obj``'s baked frames."""
    return clip_ranges([frame for frame, _block in baked_keys(obj)], clip_frames)


def export_glb(
    context,
    obj: bpy.types.Object,
    filepath: str,
    overwrite: bool,
    max_targets: int = 0,
    clip: tuple[int, int] | None = None,
    quantize_morphs: str = "NONE",
    details: dict | None = None,
) -> tuple[str, int, int]:
    """Write the GLB: exported to a temporary file beside the target, checked, then renamed (operators/files.py).

    A failed export or check leaves the previous file as it was; more morph targets than
    ``max_targets`` (0: no maximum) are refused before the exporter runs. ``clip`` (first, last):
    only the baked frames in it, played from time 0. Blender's exporter writes the mesh once and vblend the
    morph targets (operators/verbs/export_morphs.py); ``quantize_morphs`` "SHORT": KHR_mesh_quantization deltas.
    ``details`` gets the report's ``morphs`` fields. Returns (path, frames, vertices).
    """
    target = check_output_path(filepath, "GLB", overwrite)
    keys = require_bake(obj)
    outside = [] if clip is None else [block for frame, block in keys if not clip[0] <= frame <= clip[1]]
    require_no_time_remapping(context.scene, "Export Frames")
    if len(obj.data.polygons) == 0:
        raise InvalidRigError(
            f"Mesh '{obj.name}' has no faces: Blender's glTF exporter leaves out a mesh without faces, "
            "so the GLB would hold no morph targets; export NPZ instead."
        )
    if obj.name not in context.view_layer.objects:
        raise InvalidRigError(f"Mesh '{obj.name}' is not in the current view layer, so the glTF exporter cannot see it.")
    negative = [frame for frame, _block in keys if frame < 0]
    if negative:
        # Refused, not shifted: a GLB whose times are not frame / fps would silently retime the frames.
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': baked frame{'s' if len(negative) > 1 else ''} {negative[0]}"
            f"{f' to {negative[-1]}' if len(negative) > 1 else ''} come{'' if len(negative) > 1 else 's'} before "
            "frame 0, where glTF animation time cannot go: Blender's glTF exporter crops them, so their morph "
            "targets would be in the GLB but never play. Bake frames 0 and later (move the action's keys), or "
            "export NPZ, which keeps negative frames."
        )
    muted = [block.name for _frame, block in keys if block.mute]
    if muted:
        raise InvalidRigError(
            f"Mesh '{obj.name}': baked key{'s' if len(muted) > 1 else ''} {', '.join(repr(n) for n in muted[:5])} "
            "muted; Blender's glTF exporter leaves muted keys out: unmute them before exporting."
        )
    left_out = {block.name for block in outside}
    baked_names = [block.name for _frame, block in keys if block.name not in left_out]
    expected = [name for name in exported_key_names(obj) if name not in left_out]
    require_max_targets(obj.name, len(expected), max_targets)
    scene = context.scene

    written = {}

    def produce(temp: str) -> None:
        with restored_frame(scene), _only_clip(scene, outside, clip):
            try:
                # The heartbeat first: it writes to stderr as it is before the exporter's output is held back.
                with beating_while(f"Export Frames '{obj.name}'", "Blender's glTF exporter"), stderr_kept_on_success():
                    result, written["morphs"] = export_morphs.export_morph_glb(
                        context, obj, temp, quantize_morphs, lambda path: _gltf_export(path, clip is not None)
                    )
            except RuntimeError as error:
                raise OutputPathError(
                    f"Blender's glTF exporter failed on '{target}' ({exporter_reason(error)}); the previous file, "
                    "if any, is as it was."
                ) from error
        if result != {"FINISHED"}:
            raise OutputPathError(f"Blender's glTF exporter wrote nothing to '{target}' ({result}).")

    files.write_via(
        target, produce, suffix=".glb", overwrite=overwrite, check=lambda temp: _check_glb(temp, obj, baked_names, expected)
    )
    if details is not None:
        details["morphs"] = export_morphs.report_fields(written["morphs"], quantize_morphs)
    return target, len(baked_names), len(obj.data.vertices)


def _format_changed(self, context) -> None:
    """Switching the format in the file browser switches the file name's suffix (as the glTF exporter does)."""
    space = getattr(context, "space_data", None)
    if not isinstance(space, bpy.types.SpaceFileBrowser) or space.active_operator is None:
        return
    if space.active_operator.bl_idname != "VBLEND_OT_export_frames":
        return
    name = space.params.filename
    if name:
        space.params.filename = bpy.path.ensure_ext(os.path.splitext(name)[0], formats.get(self.format).suffix)


def _format_property():
    """The Format enum: the registry's formats, the first (GLB) by default."""
    items = formats.enum_items()
    return EnumProperty(name="Format", items=items, default=items[0][0], update=_format_changed)


class VBLEND_OT_export_frames(bpy.types.Operator, ExportHelper):
    """Export the baked frames (vblend_#### shape keys) as GLB morph targets or an NPZ archive"""

    bl_idname = "vblend.export_frames"
    bl_label = "Export Pre-skinned Frames"
    bl_options = {"REGISTER"}

    # ExportHelper's: the browser opens on every invoke, starting from the last
    # path or the .blend's name, and warns before replacing a file.
    filepath: StringProperty(
        name="File Path", subtype="FILE_PATH", maxlen=1024, default="", options=compat.blend_relative_path_options()
    )
    filter_glob: StringProperty(default="*.glb;*.npz", options={"HIDDEN"})
    # The formats of the registry (operators/verbs/formats/); a format registered later registers the
    # operator again with it (`_refresh_formats`).
    format: _format_property()
    # overwrite and each format's options (quantize, max_targets, ...): from the verb's options (below;
    # `verbs.add_option_properties`).

    @property
    def filename_ext(self) -> str:
        """The suffix ExportHelper gives the file name: the chosen format's."""
        return formats.get(self.format).suffix

    def invoke(self, context, event):
        self.filter_glob = formats.filter_glob()  # every registered format's files show in the browser
        return ExportHelper.invoke(self, context, event)

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        # Export reads the baked keys only: linked data and a turned-off armature are fine.
        message = refusal(obj, armature=False, editable=False)
        if message is None and obj.type == "MESH":
            missing = formats.missing_prerequisites(obj)  # none: some format has what it needs
            message = f"Mesh '{obj.name}' {missing}." if missing else None
        return poll_with_message(cls, message)

    def execute(self, context):
        def work():
            obj = context.active_object
            _plan, report = verbs.VERBS["export_frames"].run(obj, context.scene, self)
            warned = report.get("rest_varies_by") or report.get("warnings")
            self.report({"WARNING"} if warned else {"INFO"}, ui_message(_summary(obj, report)))
            return {"FINISHED"}

        return guarded(self, work)


# The class's own properties (filepath, filter_glob, format), before the options' are added.
_OWN_ANNOTATIONS = dict(inspect.get_annotations(VBLEND_OT_export_frames))


@dataclass(frozen=True)
class ExportPlan:
    """One export that passed the path checks: the object, the absolute target, the format, overwrite."""

    obj: bpy.types.Object
    scene: bpy.types.Scene
    filepath: str
    format: str
    overwrite: bool
    quantize: str = "NONE"
    max_targets: int = 0
    clip: tuple[int, int] | None = None  # --clip-frames: this file's first and last Blender frame
    clip_number: int = 0  # 1, 2, ... in frame order (0: not clipped)
    values: object = None  # the operator or the command line's namespace: the format's own settings
    settings: dict = field(default_factory=dict)  # the report's echo of the options


def plan_export(obj, scene, values) -> StepJob:
    """Check the target (values: filepath, format, overwrite); the format's writer checks what it reads.

    One step (nothing long to compute before the write): its result is the ExportPlan.
    """
    target = check_output_path(values.filepath, values.format, values.overwrite)
    plan = ExportPlan(
        obj, scene, target, values.format, bool(values.overwrite), getattr(values, "quantize", "NONE"),
        int(getattr(values, "max_targets", 0)), getattr(values, "clip", None), int(getattr(values, "clip_number", 0)),
        values,
        verbs.settings_echo("export_frames", values),
    )
    return StepJob.of_result(plan, label=f"Export Frames '{obj.name}'")


def apply_export(plan: ExportPlan) -> dict:
    """Write the file through its format's writer (operators/verbs/formats); the report dict (output, format,
    bytes, then the format's own fields)."""
    target = formats.ExportTarget(
        plan.obj, plan.scene, bpy.context, plan.filepath, plan.overwrite, plan.values, plan.clip, plan.clip_number
    )
    fields = formats.get(plan.format).write(target)
    if plan.clip is not None and "clip" not in fields:
        held = [frame for frame, _block in baked_keys(plan.obj) if plan.clip[0] <= frame <= plan.clip[1]]
        fields["clip"] = {"number": plan.clip_number, "frames": held, "first_frame": plan.clip[0]}
    source = getattr(plan.values, "clip_source", None)  # {action} in --output (operators/verbs/action_clips.py)
    if plan.clip is not None and source is not None:
        fields["clip"] |= {"action": source["action"], "strip": source["strip"]}
        warnings = source["warnings"] + fields.get("warnings", [])
        fields.pop("warnings", None)
        if warnings:
            fields["warnings"] = warnings
    return {
        "output": plan.filepath, "format": plan.format, "bytes": os.path.getsize(plan.filepath), **fields,
        "settings": plan.settings,
    }


def _summary(obj, report: dict) -> str:
    fmt = formats.get(report["format"])
    if fmt.summary is not None:
        return fmt.summary(obj, report)
    return f"Exported '{obj.name}' to '{report['output']}' ({report['format']}, {report['bytes'] / 1e6:.2f} MB)."


def frames_summary(obj, report: dict) -> str:
    """The summary of an export of baked frames (GLB, NPZ): frames, vertices, file, and what the report adds."""
    text = (
        f"Exported {report['frames']} baked frames of '{obj.name}' ({report['vertices']} vertices) to "
        f"'{report['output']}' ({report['format']}, {report['bytes'] / 1e6:.2f} MB)"
    )
    if report.get("clip"):
        clip = report["clip"]
        text += f", clip {clip['number']}: frames {clip['frames'][0]} to {clip['frames'][-1]}"
        text += f" of action '{clip['action']}'" if "action" in clip else ""
        text += " played from time 0" if report["format"] == "GLB" else ""
    if report.get("rest_moved_by"):
        text += f"; rest_positions is the armature's input as {', '.join(report['rest_moved_by'])} moved it"
    if report.get("rest_varies_by"):
        text += (
            f"; {', '.join(report['rest_varies_by'])} moved the armature's input differently per frame, so no "
            "single rest reproduces the frames: rest_positions is the Basis"
        )
    if report.get("npz_precision", {}).get("encoding", "FLOAT32") != "FLOAT32":
        cost = report["npz_precision"]
        relative = "" if cost["worst_error_relative"] is None else f", {cost['worst_error_relative']:.2g} of the diagonal"
        text += f"; positions {cost['encoding']}, worst error {cost['worst_error']:.3g}{relative} (bound {cost['bound']:.3g})"
    if "budget" in report:
        budget = report["budget"]
        text += f"; {budget['morph_targets']} morph targets, about {budget['gpu_bytes'] / 1e6:.1f} MB of GPU memory in three.js"
    broken = [limit["name"] for limit in report.get("budget", {}).get("limits", []) if not limit["passed"]]
    if broken:
        text += "; over engine limits: " + ", ".join(broken)
    others = [w.split(":", 1)[0] for w in report.get("warnings", []) if w.split(":", 1)[0] not in broken]
    if others:
        text += "; warnings: " + ", ".join(others)
    return text + "."


# The placeholders --output knows; {clip} also when the format writes parts (GLB's --clip-frames).
OUTPUT_PLACEHOLDERS = ("{stem}", "{object}")


def _check_outputs(values) -> None:
    """--output and --format before any file loads: a path each, of its format's suffix, known placeholders."""
    if not values.output:
        raise OutputPathError("the export needs --output PATH (a file; it may contain {stem} and {object})")
    for template in values.output:
        fmt = formats.for_output(template, values.format)
        # {clip} numbers the files a format writes in parts (`_outputs`).
        parted = fmt.split_asked(values)
        # {action}: one file per action or NLA strip, for the formats of baked frames (operators/verbs/action_clips.py).
        per_action = ("{action}",) if fmt.by_action else ()
        verbs.check_template("--output", template, OUTPUT_PLACEHOLDERS + (("{clip}",) if parted else ()) + per_action)
        if not fmt.accepts(template):
            raise OutputPathError(
                f"--output '{template}' does not end in {formats.suffix_text(fmt)}, the suffix of {fmt.name}"
            )
    if len(set(values.output)) != len(values.output):
        raise OutputPathError("--output: the same path is given twice")
    _require_format_options_used(values)


def _require_format_options_used(values) -> None:
    """A format's option set away from its default while no --output is of that format did nothing: refused
    (``--npz-precision INT16 --output a.glb`` would write a float GLB and pass)."""
    written = {formats.for_output(template, values.format).name for template in values.output}
    used = {id(option) for name in written for option in formats.get(name).options}  # an Option shared by formats
    for fmt in formats.registered().values():
        for option in fmt.options:
            if option.flag is None or id(option) in used:
                continue
            if getattr(values, option.name, option.cli_default) != option.cli_default:
                raise OutputPathError(
                    f"{option.flag} is a setting of the {fmt.name} format, and no --output here is {fmt.name} "
                    f"({', '.join(sorted(written))}): it would change nothing"
                )


def _outputs(values, obj, stem: str) -> Iterator[argparse.Namespace]:
    """The export's runs on ``obj``: one per file each --output makes (its path, format and part filled in).

    OutputPathError when a format's parts would make several files and the template has no {clip}.
    """
    for template in values.output:
        filled = template.replace("{stem}", stem).replace("{object}", bpy.path.clean_name(obj.name))
        fmt = formats.for_output(template, values.format)
        if "{action}" in filled:  # one file per action or NLA strip (operators/verbs/action_clips.py)
            clip_frames = int(getattr(values, "clip_frames", 0) or 0) if fmt.parts is not None else 0
            for part, number, name, source in action_outputs(obj, filled, fmt.name, clip_frames):
                given = {
                    "filepath": files.absolute_path(name), "format": fmt.name, "clip": part, "clip_number": number,
                    "clip_source": source,
                }
                yield argparse.Namespace(**{**vars(values), **given})
            continue
        parts = fmt.parts(obj, values) if fmt.parts is not None else []
        if len(parts) > 1 and "{clip}" not in filled:
            raise OutputPathError(
                f"--clip-frames {values.clip_frames} splits the baked frames of mesh '{obj.name}' into {len(parts)} "
                f"files, but --output '{filled}' has no {{clip}} to number them: put {{clip}} in it (1, 2, ...); "
                "nothing was written."
            )
        width = len(str(len(parts)))
        numbered = [(part, n, filled.replace("{clip}", f"{n:0{width}d}")) for n, part in enumerate(parts, start=1)]
        for part, number, name in numbered or [(None, 0, filled)]:
            path = files.absolute_path(name)
            given = {"filepath": path, "format": fmt.name, "clip": part, "clip_number": number}
            # The files a format writes beside its target, for the command line to claim too.
            given["companion_paths"] = fmt.companions(path, values) if fmt.companions is not None else []
            yield argparse.Namespace(**{**vars(values), **given})


def _export_menu_entry(self, context) -> None:
    for text, format in formats.menu_entries():
        props = self.layout.operator(VBLEND_OT_export_frames.bl_idname, text=text)
        if format is not None:
            props.format = format


def _refresh_formats() -> None:
    """A format was added or removed: register the operator again, its Format enum holding the registry's formats
    and its properties the registered formats' options (a removed format's go)."""
    VBLEND_OT_export_frames.__annotations__ = {**_OWN_ANNOTATIONS, "format": _format_property()}
    verbs.add_option_properties([VBLEND_OT_export_frames])
    if getattr(VBLEND_OT_export_frames, "is_registered", False):
        bpy.utils.unregister_class(VBLEND_OT_export_frames)
        bpy.utils.register_class(VBLEND_OT_export_frames)


formats.LISTENERS.append(_refresh_formats)


def register() -> None:
    bpy.types.TOPBAR_MT_file_export.append(_export_menu_entry)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(_export_menu_entry)


# The export verb's own options; each format brings its own (`ExportFormat.options`, added after these).
# The command line's --output and --format: the operator's file browser gives filepath and format.
_OUTPUT = Option(
    "output",
    "path",
    "Output",
    "",  # `_output_help`, from the registry
    repeat=True,
    prop=False,
    echo_in_report=False,  # the report's own "output"
)
_FORMAT = Option(
    "format",
    "enum",
    "Format",
    "the export format (default: from each --output's suffix)",
    items=lambda: tuple((name, name, "") for name in FORMATS),  # the registry's, read when asked
    prop=False,
    echo_in_report=False,  # the report's own "format"
)
_OVERWRITE = Option(
    "overwrite",
    "bool",
    "Overwrite",
    "Replace the file if it exists (vblend never replaces a file without this)",
    default=False,
    cli_help="replace an existing output file (and an existing --save-as file)",
)
# No format's option may take these names or flags: the operator's own properties and the verb's options.
formats.reserve(
    {*inspect.get_annotations(ExportHelper), *_OWN_ANNOTATIONS}
    | {key for option in (_OUTPUT, _FORMAT, _OVERWRITE) for key in (option.name, option.flag) if key}
)


def _names(names: list[str]) -> str:
    """'A', 'A and B', 'A, B and C'."""
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def _output_help() -> str:
    """--output's help, from the registry: the formats {action} splits, each suffix's format, the others by name."""
    registered = list(formats.registered().values())
    by_action = [fmt.name for fmt in registered if fmt.by_action]
    placeholders = "{stem} (the input's name) and {object}"
    if by_action:
        placeholders = f"{{stem}} (the input's name), {{object}} and {{action}} (a file per action or NLA strip, {_names(by_action)})"
    picked: dict[str, str] = {}  # suffix -> the format it picks (the first by_suffix format with it, `for_output`)
    for fmt in registered:
        for suffix in fmt.suffixes if fmt.by_suffix else ():
            picked.setdefault(suffix, fmt.name)
    by_name: dict[str, list[str]] = {}  # suffix text -> the formats --format alone chooses
    for fmt in registered:
        if not fmt.by_suffix:
            by_name.setdefault(formats.suffix_text(fmt), []).append(fmt.name)
    named = "; ".join(
        f"{_names(names)} write{'s' if len(names) == 1 else ''} {text}{' too' if any(s in picked for s in text.split(' or ')) else ''}"
        for text, names in by_name.items()
    )
    return (
        f"file to write, repeat for several; may contain {placeholders}; "
        f"the format follows the suffix ({', '.join(f'{s}: {n}' for s, n in picked.items())}) unless --format says it"
        + (f" ({named})" if named else "")
    )


def _own_options() -> tuple[Option, ...]:
    """The verb's own options as the registry stands now (--output's help names its formats)."""
    return _OUTPUT.variant(help=_output_help()), _FORMAT, _OVERWRITE


verbs.declare(
    verbs.Verb(
        "export_frames",
        "Export Frames",
        "EXPORT",
        settings={"quantize": "quantize"},
        menus={"panel": 60, "shape_key": 20},
        cli="export",
        help="export the baked frames of each mesh (vblend.export_frames)",
        options=OptionGroups(_own_options, formats.option_groups),  # its own, then each format's
        plan=plan_export,
        apply=apply_export,
        summary=lambda plan, report: _summary(plan.obj, report),
        check=_check_outputs,
        outputs=_outputs,
    )
)

classes = (VBLEND_OT_export_frames,)
