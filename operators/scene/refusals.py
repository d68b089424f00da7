"""What vblend refuses about a mesh and its rig, by name, before it reads or writes anything.

The mesh (present, a mesh, outside Edit Mode, editable, finite), the armatures (present, one
skeleton with weights on its deforming bones where a verb needs that), the modifier stack
(modifiers before the armature that change the topology or the weights, Render and Viewport
shown differently), and settings Blender reads each frame but vblend once (keyed or driven).
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import bpy
import numpy as np

from ...vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from ...vblend_addon.metrics import first_non_finite
from .. import bridge, compat
from ..names import TEMP_PREFIX, is_baked_key_name
from .discovery import deforming_armatures

if TYPE_CHECKING:
    from ...vblend_addon.deform_stack import ArmatureDeform
    from .reading import MeshRig

__all__ = [
    "require_mesh",
    "require_no_temporary_names",
    "require_editable",
    "require_present",
    "no_armature_error",
    "require_finite_positions",
    "require_one_skeleton",
    "require_one_weighted_armature",
    "require_render_as_viewport",
    "topology_modifiers_after_armature",
    "CHECKED_EACH_FRAME",
    "missing_library",
    "refuse_modifier_before",
    "require_armatures_present",
    "require_deform_settings_not_animated",
    "require_deformable_mesh",
]


def missing_library(datablock) -> bpy.types.Library | None:
    """The library a linked datablock should come from, when that file could not be read (else None).

    Blender keeps such a datablock as a placeholder: an object becomes an
    Empty without data, whatever it was.
    """
    library = getattr(datablock, "library", None)
    if library is not None and (library.is_missing or getattr(datablock, "is_missing", False)):
        return library
    return None


def _missing_library_error(what: str, datablock, library: bpy.types.Library, needed_by: str) -> InvalidRigError:
    # What to do first: Blender's status bar shows one line of it (paths last, common.ui_message shortens them).
    return InvalidRigError(
        f"Put back the library file of {what.lower()} '{datablock.name}'{needed_by} (or relink it with File > "
        "External Data > Find Missing Files, or Relocate in the Outliner's Blender File view) and reopen the file: "
        f"Blender keeps only a placeholder without data for it. It is linked from library '{library.filepath}' "
        f"('{bpy.path.abspath(library.filepath, library=library.library)}'), which is missing."
    )


def require_present(obj: bpy.types.Object) -> None:
    """InvalidRigError naming the library file when the object or its data comes from a missing library."""
    for datablock, needed_by in ((obj, ""), (obj.data, f" (the data of '{obj.name}')")):
        library = missing_library(datablock) if datablock is not None else None
        if library is not None:
            raise _missing_library_error(type(datablock).__name__, datablock, library, needed_by)


def require_armatures_present(obj: bpy.types.Object, enabled_only: bool) -> None:
    """InvalidRigError naming the library file when the armature parent or an Armature modifier's object is missing.

    enabled_only : check only the modifiers enabled in the viewport (the ones that deform)
    """
    for deform in deforming_armatures(obj, include_disabled=not enabled_only):
        if deform.armature is None or missing_library(deform.armature) is None:
            continue
        if deform.modifier is None:
            raise _missing_library_error("Armature parent", obj.parent, obj.parent.library, f" of '{obj.name}'")
        label = f" (the object of Armature modifier '{deform.modifier.name}' on '{obj.name}')"
        raise _missing_library_error("Object", deform.armature, deform.armature.library, label)


def require_mesh(obj: bpy.types.Object | None) -> bpy.types.Object:
    """The object, if it is a mesh outside Edit Mode; else InvalidRigError naming it."""
    if obj is None:
        raise InvalidRigError("No active object: select a mesh that an armature deforms.")
    require_present(obj)
    if obj.type != "MESH":
        raise InvalidRigError(f"Object '{obj.name}' is of type {obj.type}, not a mesh.")
    if obj.mode == "EDIT" or obj.data.is_editmode:
        editing = [o.name for o in bpy.data.objects if o.data == obj.data and o.mode == "EDIT" and o != obj]
        if obj.mode != "EDIT" and editing:
            # A linked duplicate is the one in Edit Mode: name it, the user cannot leave a mode obj is not in.
            names = ", ".join(f"'{name}'" for name in sorted(editing))
            raise InvalidRigError(
                f"Mesh '{obj.name}' shares its mesh data with {names}, which is in Edit Mode: "
                "leave Edit Mode on it first so its edits reach the mesh data."
            )
        raise InvalidRigError(f"Mesh '{obj.name}' is in Edit Mode: leave it first so its edits reach the mesh data.")
    if obj.mode == "SCULPT" and obj.use_dynamic_topology_sculpting:
        # Like Edit Mode the geometry then lives in a BMesh; leaving Sculpt Mode writes it back over
        # the mesh (measured: capped groups reverted, vblend's attributes and baked keys replaced).
        raise InvalidRigError(
            f"Mesh '{obj.name}' is in Sculpt Mode with Dynamic Topology, which keeps its geometry outside the "
            "mesh data: turn Dyntopo off or leave Sculpt Mode first."
        )
    return obj


def require_editable(obj: bpy.types.Object) -> None:
    """Refuse linked (library) data and overridden mesh data: edits to it would be lost on save or reload."""
    require_present(obj)  # a missing library says more than "linked"
    for datablock in (obj, obj.data):
        if datablock.library is not None:
            # What to do before the path: bpy.ops keeps 200 bytes of a poll message (common.ui_message).
            raise InvalidRigError(
                f"Make '{datablock.name}' local first: it is linked from '{datablock.library.filepath}', "
                "so edits would be lost on save."
            )
    override = obj.data.override_library if obj.data is not None else None
    if override is not None:
        # An override stores changed properties only: weights, attributes and shape keys come back from the library.
        library = override.reference.library.filepath if override.reference is not None and override.reference.library else "?"
        raise InvalidRigError(
            f"Make mesh '{obj.data.name}' of '{obj.name}' local first: it is a library override of '{library}', "
            "so vblend's edits to it would be lost on reload."
        )


# Modifiers before the Armature modifier whose output it deforms vertex for vertex: they move
# vertices (or change only normals and UVs) and keep every vertex, in order (Blender's
# deform-only types). vblend takes their result from Blender's own evaluation.
_KEEPS_VERTICES = frozenset(
    {
        "CAST", "CORRECTIVE_SMOOTH", "CURVE", "DISPLACE", "HOOK", "LAPLACIANDEFORM", "LAPLACIANSMOOTH",
        "LATTICE", "MESH_CACHE", "MESH_DEFORM", "SHRINKWRAP", "SIMPLE_DEFORM", "SMOOTH", "SURFACE_DEFORM",
        "WARP", "WAVE", "UV_PROJECT", "UV_WARP", "NORMAL_EDIT", "WEIGHTED_NORMAL",
    }
)  # fmt: skip


# Geometry Nodes may do anything: its vertex count and face corners are checked on every frame.
CHECKED_EACH_FRAME = frozenset({"NODES"})


# These write the vertex weights the Armature modifier reads (vblend reads the stored groups).
_CHANGES_WEIGHTS = frozenset({"VERTEX_WEIGHT_EDIT", "VERTEX_WEIGHT_MIX", "VERTEX_WEIGHT_PROXIMITY", "DATA_TRANSFER"})


# These generate another mesh: vertices added, removed or merged.
_CHANGES_TOPOLOGY = frozenset(
    {
        "ARRAY", "BEVEL", "BOOLEAN", "BUILD", "DECIMATE", "EDGE_SPLIT", "EXPLODE", "MASK", "MIRROR", "MULTIRES",
        "OCEAN", "PARTICLE_INSTANCE", "REMESH", "SCREW", "SKIN", "SOLIDIFY", "SUBSURF", "TRIANGULATE",
        "VOLUME_TO_MESH", "WELD", "WIREFRAME",
    }
)  # fmt: skip


def topology_modifiers_after_armature(obj: bpy.types.Object) -> list[bpy.types.Modifier]:
    """The modifiers shown in the viewport after the last Armature modifier (any, turned off or not; all of the
    stack when only an armature parent deforms) whose type adds, removes or merges vertices.

    What Blender shows then has other vertices than the mesh the baked keys belong to (export.py).
    """
    stack = list(obj.modifiers)
    last = max((i for i, m in enumerate(stack) if m.type == "ARMATURE"), default=-1)
    return [m for m in stack[last + 1 :] if m.show_viewport and m.type in _CHANGES_TOPOLOGY]


def refuse_modifier_before(obj, before, armature_mod) -> None:
    """UnsupportedFeatureError naming the first modifier before ``armature_mod`` whose output vblend cannot take."""
    for m in before:
        if m.type in _KEEPS_VERTICES or m.type in CHECKED_EACH_FRAME:
            continue
        where = f"Mesh '{obj.name}': modifier '{m.name}' ({m.type}) comes before Armature modifier '{armature_mod.name}'"
        if m.type in _CHANGES_WEIGHTS:
            reason = (
                "and changes the vertex weights the Armature modifier reads, while vblend reads the stored "
                "vertex groups: apply it, or move it after the Armature modifier"
            )
        elif m.type in _CHANGES_TOPOLOGY:
            reason = (
                "and changes the topology (it adds, removes or merges vertices), so the armature deforms "
                "vertices the mesh does not have, which nothing can reproduce vertex for vertex: move it after "
                "the Armature modifier"
            )
        else:
            reason = (
                "and is not one whose output vblend takes as the armature's input (a simulation or cache, say): "
                "it takes modifiers that move vertices and keep them all (Displace, Smooth, Cast, Wave, Hook, "
                "Lattice, Mesh Deform, Surface Deform, ..., or Geometry Nodes that keeps them); move it after "
                "the Armature modifier"
            )
        raise UnsupportedFeatureError(f"{where} {reason}, or disable it in the viewport.")


# Bone (edit-bone data) settings the Armature modifier reads, beside every bbone_* one but the display sizes.
_BONE_DEFORM_SETTINGS = ("use_deform", "envelope_distance", "envelope_weight", "head_radius", "tail_radius", "use_envelope_multiply")


_BONE_DISPLAY_SETTINGS = ("bbone_x", "bbone_z")


# Modifier settings the viewport evaluation vblend compares with does not read.
_MODIFIER_UI_SETTINGS = ("show_render", "show_expanded", "show_in_editmode", "show_on_cage", "show_cage")


def require_deform_settings_not_animated(obj: bpy.types.Object, armatures: list[bpy.types.Object]) -> None:
    """UnsupportedFeatureError naming a keyed or driven setting that vblend reads once but Blender every frame.

    That is any setting of an Armature modifier (enabled or not: its visibility may be keyed on), the
    viewport visibility of any other modifier (before the armature: whether its output is the input;
    after: vblend turns those off to read the armature's result, and the animation would turn them
    back on), and a bone's deform settings. Settings Blender's own evaluation takes care of (pose,
    constraints, the other settings of the other modifiers) are fine.
    """
    paths = compat.animated_data_paths(obj)
    stack = list(obj.modifiers)
    last = max((i for i, m in enumerate(stack) if m.type == "ARMATURE"), default=-1)
    for at, m in enumerate(stack):
        prefix = f'modifiers["{bpy.utils.escape_identifier(m.name)}"].'
        for path in sorted(p for p in paths if p.startswith(prefix)):
            setting = path.removeprefix(prefix)
            if (m.type == "ARMATURE" and setting not in _MODIFIER_UI_SETTINGS) or setting == "show_viewport":
                where = "before" if at < last else "after"
                what = f"Armature modifier '{m.name}'" if m.type == "ARMATURE" else f"modifier '{m.name}' {where} the Armature modifier"
                raise UnsupportedFeatureError(
                    f"Mesh '{obj.name}': {what} has '{setting}' animated (keyed or driven): vblend reads it once, "
                    "while Blender applies each frame's value, so frames where it changes would not match. Remove "
                    "that animation to use vblend."
                )
    for armature in dict.fromkeys(armatures):
        paths = compat.animated_data_paths(armature.data)
        if "pose_position" in paths:
            raise UnsupportedFeatureError(
                f"Armature '{armature.name}' has 'pose_position' (Pose or Rest Position) animated (keyed or driven): "
                "vblend reads it once, while Blender applies each frame's value, so frames where it changes would "
                "not match. Remove that animation to use vblend."
            )
        for path in sorted(paths):
            match = re.fullmatch(r'bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)', path)
            setting = match.group(2) if match else ""
            if setting in _BONE_DEFORM_SETTINGS or (setting.startswith("bbone_") and setting not in _BONE_DISPLAY_SETTINGS):
                bone = match.group(1).replace('\\"', '"').replace("\\\\", "\\")
                raise UnsupportedFeatureError(
                    f"Armature '{armature.name}': bone '{bone}' has '{setting}' animated (keyed or driven): "
                    "vblend reads the bones' deform settings once, while Blender applies each frame's value, so "
                    "frames where it changes would not match. Remove that animation to use vblend."
                )


def require_render_as_viewport(obj: bpy.types.Object) -> None:
    """UnsupportedFeatureError naming a modifier, up to the last Armature modifier, shown in only one of viewport and render.

    For the bake's Turn Off Armature: the baked keys hold what the viewport
    shows, and the bake then turns the Armature modifiers and the modifiers
    before them off in both. A modifier before the armature shown in the
    render only would then act on the baked frames, after the armature (a
    render-only Displace moved the render 3.1% of the diagonal); one shown in
    the viewport only would be baked in, and the render would show it where
    it did not. An Armature modifier shown in one of them only is the same.
    """
    stack = list(obj.modifiers)
    last = max((i for i, m in enumerate(stack) if m.type == "ARMATURE"), default=-1)
    for m in stack[: last + 1]:
        if m.show_viewport == m.show_render:
            continue
        shown, hidden = ("render", "viewport") if m.show_render else ("viewport", "render")
        what = f"Armature modifier '{m.name}'" if m.type == "ARMATURE" else f"modifier '{m.name}' ({m.type}), before the Armature modifier,"
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}': {what} is shown in the {shown} but not in the {hidden}. The bake holds what the "
            "viewport shows, and Turn Off Armature then turns the armature and the modifiers before it off in both, "
            "so the render would no longer show what it showed before the bake. Show it in both or in neither "
            "(Show in Viewport, Show in Renders), or bake without Turn Off Armature."
        )


def no_armature_error(obj: bpy.types.Object) -> InvalidRigError:
    """No enabled Armature modifier and no armature parent: name the disabled ones and who turned them off."""
    disabled = [m for m in obj.modifiers if m.type == "ARMATURE"]
    if not disabled:
        return InvalidRigError(f"Mesh '{obj.name}' has no Armature modifier and no armature parent.")
    names = ", ".join(f"'{m.name}'" for m in disabled)
    plural = len(disabled) > 1
    text = f"Mesh '{obj.name}': Armature modifier{'s' if plural else ''} {names} {'are' if plural else 'is'} disabled in the viewport"
    keys = obj.data.shape_keys
    # The bake's Turn Off Armature switches viewport and render off and leaves vblend_<frame> keys.
    baked = keys is not None and any(is_baked_key_name(kb.name) for kb in keys.key_blocks)
    if baked and all(not m.show_render for m in disabled):
        text += " (vblend.bake_shape_keys with Turn Off Armature turns it off after baking, and the mesh has baked keys)"
    return InvalidRigError(
        text + ", so Blender does not deform the mesh with it: turn it back on (Show in Viewport) to verify, "
        "cap, split into palettes or bake it."
    )


def require_finite_positions(obj: bpy.types.Object) -> None:
    """InvalidRigError naming the mesh, the first vertex and the count when a coordinate is NaN or infinite.

    The mesh's own positions and every shape key's are checked: nothing can
    deform, compare or bound them (the diagonal and every error would be NaN).
    """
    mesh = obj.data
    sources = [("", bridge.read_positions(mesh))]
    keys = mesh.shape_keys
    for block in keys.key_blocks if keys is not None else ():
        sources.append((f" in shape key '{block.name}'", bridge.read_shape_key_positions(block)))
    for where, positions in sources:
        vertex, count = first_non_finite(positions)
        if count:
            coordinate = ", ".join(f"{c:g}" for c in positions[vertex])
            raise InvalidRigError(
                f"Mesh '{obj.name}': vertex {vertex} has a non-finite coordinate ({coordinate}){where} "
                f"({count} vertices in all): NaN or infinite positions cannot be deformed or measured; "
                "fix or delete those vertices."
            )


def require_deformable_mesh(obj: bpy.types.Object) -> None:
    """Phase 1: a mesh outside Edit Mode, with vertices, all of them finite."""
    require_mesh(obj)
    if len(obj.data.vertices) == 0:
        raise InvalidRigError(f"Mesh '{obj.name}' has no vertices.")
    require_finite_positions(obj)


def require_one_skeleton(rig: MeshRig, reason: str) -> None:
    """UnsupportedFeatureError naming the armatures when more than one deforms the mesh.

    reason : why one skeleton is needed ("a palette indexes one skeleton")
    """
    modifiers = rig.stack.modifiers
    if len(modifiers) != 1:
        labels = ", ".join(m.name for m in modifiers)
        raise UnsupportedFeatureError(
            f"Mesh '{rig.obj.name}' is deformed by {len(modifiers)} armatures ({labels}): {reason}; "
            "disable all but one in the viewport."
        )


def require_one_weighted_armature(
    rig: MeshRig, action: str, skeleton_reason: str | None = None, envelopes_as_weights: bool = False
) -> ArmatureDeform:
    """The rig's one armature deformation, if some vertex has a weight on one of its deforming bones.

    skeleton_reason : the reason named when several armatures deform the mesh
                      (default: "vblend can <action> for exactly one skeleton")
    envelopes_as_weights : accept envelopes where they act (the caller turns
                      them into weights, `envelope_weights`); else refused

    UnsupportedFeatureError for a mesh that several armatures deform
    (require_one_skeleton); InvalidRigError, naming the groups or the armature,
    for an armature without bones, or groups
    that name none of its deforming bones: there is nothing to ``action``.
    """
    require_one_skeleton(rig, skeleton_reason or f"vblend can {action} for exactly one skeleton")
    obj = rig.obj
    deform, source = rig.stack.modifiers[0], rig.sources[0]
    if len(source.armature.data.bones) == 0:
        raise InvalidRigError(
            f"Armature '{source.armature.name}' ({source.label} of '{obj.name}') has no bones: nothing to {action}."
        )
    if not deform.bone_names:
        ignored = ", ".join(f"'{g['group']}'" for g in rig.ignored_groups[:8]) or "none"
        raise InvalidRigError(
            f"Mesh '{obj.name}': no vertex group names a deforming bone of '{source.armature.name}' "
            f"(groups ignored: {ignored}{', ...' if len(rig.ignored_groups) > 8 else ''}): nothing to {action}."
        )
    by_envelopes = envelopes_as_weights and deform.envelopes is not None and deform.envelopes.by_envelope.any()
    if not (deform.influences.weights != 0).any() and not by_envelopes:
        raise InvalidRigError(
            f"Mesh '{obj.name}': no vertex has a weight in the groups of the deforming bones of "
            f"'{source.armature.name}': nothing to {action}."
        )
    if deform.envelopes is not None:
        # Hardware blends stored weights: an envelope's weight follows the vertex's position.
        by_envelope = np.flatnonzero(deform.envelopes.by_envelope)
        if by_envelope.size and not envelopes_as_weights:
            raise UnsupportedFeatureError(
                f"{source.label} of '{obj.name}' uses Bone Envelopes and vertex {int(by_envelope[0])} "
                f"({by_envelope.size} in all) is in no deforming group, so an envelope moves it: vblend can "
                f"{action} only for vertex-group weights (hardware has no envelopes); turn on Envelopes as "
                "Weights, weight those vertices or turn Bone Envelopes off."
            )
        multiply = np.flatnonzero(deform.envelopes.envelopes.multiply)
        b = int(multiply[0]) if multiply.size else -1
        if b >= 0:
            raise UnsupportedFeatureError(
                f"Bone '{deform.bone_names[b]}' of '{source.armature.name}' has Envelope Multiply on and deforms "
                f"'{obj.name}': its weights follow its envelope, and vblend can {action} only for vertex-group "
                "weights (hardware has no envelopes; weights written from it would be multiplied again); turn "
                "Envelope Multiply off."
            )
    if deform.bbones is not None:
        # One matrix per bone and weight: a B-Bone blends two of its segments per vertex instead.
        b = int(deform.bbones.bones[0])
        raise UnsupportedFeatureError(
            f"Bone '{deform.bone_names[b]}' of '{source.armature.name}' has B-Bone Segments = "
            f"{int(deform.bbones.segments[0])} and deforms '{obj.name}': vblend can {action} only for plain "
            "bones (one matrix per bone); set its segments to 1."
        )
    return deform


def require_no_temporary_names(obj: bpy.types.Object) -> None:
    """InvalidRigError naming a vertex group or attribute of the user's that has the prefix of vblend's temporary ones.

    vblend's group rewrite makes, renames and removes groups and attributes
    with that prefix: it would take the user's for its own.
    """
    taken = [("vertex group", g.name) for g in obj.vertex_groups if g.name.startswith(TEMP_PREFIX)]
    taken += [("attribute", a.name) for a in obj.data.attributes if a.name.startswith(TEMP_PREFIX)]
    if taken:
        what, name = taken[0]
        raise InvalidRigError(
            f"Mesh '{obj.name}' has a {what} named '{name}': vblend uses names starting with '{TEMP_PREFIX}' "
            "for its temporary groups and attributes while it rewrites groups; rename it first."
        )
