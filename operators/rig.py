"""Reading a mesh's armature deformation into engine arrays, with Blender's semantics.

What is read (armature_deform.cc, object_deform / modifier stack):
- an ARMATURE-type parent's implicit modifier first, then every enabled
  (show_viewport) Armature modifier in stack order;
- groups match bones by exact name; groups naming no bone, or a bone with
  Deform off, are ignored and listed;
- the modifier's vertex group (Invert applied) and Multi Modifier;
- Preserve Volume through the engine's dual-quaternion kernel.

Modifiers after the last Armature modifier are allowed and named (they do
not change the armature's result). What vblend refuses, by name, rather than
mismatching silently: other modifier types before or between the armatures, Bone Envelopes where they would act, B-Bones
with Curved mapping on a weighted bone, Edit Mode, an Armature
modifier without an object, NaN, infinite or negative weights, NaN or
infinite vertex coordinates (in the mesh or any shape key).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import bpy
import numpy as np

from ..vblend_addon.bbone import BBoneRig, bbone_pose
from ..vblend_addon.deform_stack import ArmatureDeform, DeformStack, ModifierPose
from ..vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from ..vblend_addon.influences import influences_from_group_weights
from . import bridge
from .common import action_frame_range, frame_range
from .names import is_baked_key_name

__all__ = [
    "MeshRig",
    "armature_postmat",
    "deform_group_names",
    "deformed_meshes",
    "deforming_armatures",
    "read_rig",
    "require_mesh",
    "require_editable",
    "require_present",
    "no_armature_error",
    "require_finite_positions",
    "require_one_skeleton",
    "require_one_weighted_armature",
    "resolve_frames",
]


@dataclass(frozen=True)
class DeformingArmature:
    """One armature that deforms a mesh, and what brings it: the ARMATURE parent or an Armature modifier."""

    armature: bpy.types.Object | None  # None: an Armature modifier without an object
    modifier: bpy.types.ArmatureModifier | None  # None: the armature parent's implicit modifier

    @property
    def label(self) -> str:
        if self.modifier is None:
            return f"armature parent '{self.armature.name}'"
        return f"modifier '{self.modifier.name}'"


def deforming_armatures(obj: bpy.types.Object, include_disabled: bool = False) -> list[DeformingArmature]:
    """The armatures deforming ``obj``, in stack order: the ARMATURE-type parent first, then each Armature modifier.

    include_disabled : also the Armature modifiers turned off in the viewport. The
                       bake's Turn Off Armature leaves them so, and what it baked
                       still came from them (the NPZ export, the action range, the
                       panel's facts, finding the deformed meshes); what deforms
                       now (reading the rig, Rest Position) excludes them.

    A modifier without an object is listed with ``armature`` None; the parent is
    listed by its parent type alone (a parent from a missing library is an Empty
    placeholder, and must still be found to be named).
    """
    found = []
    if obj.parent is not None and obj.parent_type == "ARMATURE":
        found.append(DeformingArmature(obj.parent, None))
    for mod in obj.modifiers:
        if mod.type == "ARMATURE" and (include_disabled or mod.show_viewport):
            found.append(DeformingArmature(mod.object, mod))
    return found


def deformed_meshes(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    """The scene's meshes that an armature deforms or deformed (Armature modifiers turned off by a bake count)."""
    return [o for o in scene.objects if o.type == "MESH" and deforming_armatures(o, include_disabled=True)]


def _action_armature(obj: bpy.types.Object) -> bpy.types.Object | None:
    """The first armature (in stack order, disabled modifiers included) whose action gives the frames."""
    return next((d.armature for d in deforming_armatures(obj, include_disabled=True) if d.armature is not None), None)


def resolve_frames(
    obj, scene, use_action_range: bool, start: int, end: int, step: int, operator: str = "Verify"
) -> list[int]:
    """The frames to evaluate: the deforming armature's action range (the scene's without one), or the given range.

    operator : named in the refusal of a range past Blender's frame limits
    """
    source = "frame range"
    if use_action_range:
        armature = _action_armature(obj)
        found = action_frame_range(armature) if armature is not None else None
        start, end = found if found else (scene.frame_start, scene.frame_end)
        source = f"the action range of '{armature.name}'" if found else "the scene's frame range"
    return frame_range(start, end, step, operator, source)


def action_frames(obj, step: int, operator: str) -> list[int] | None:
    """The deforming armature's action range, or None when it has no action."""
    armature = _action_armature(obj)
    found = action_frame_range(armature) if armature is not None else None
    return frame_range(*found, step, operator, f"the action range of '{armature.name}'") if found else None


@dataclass(frozen=True)
class _ModifierSource:
    """Where one ArmatureDeform came from in the scene."""

    label: str
    armature: bpy.types.Object
    bone_names: tuple[str, ...]


@dataclass(eq=False)
class MeshRig:
    """A mesh object's armature deformation, read once, evaluated per frame."""

    obj: bpy.types.Object
    stack: DeformStack
    sources: tuple[_ModifierSource, ...]
    reader: bridge.DeformInputReader
    group_names: tuple[str, ...]
    ignored_groups: list[dict] = field(default_factory=list)
    # Enabled modifiers after the last Armature modifier: not part of what vblend computes.
    trailing_modifiers: tuple[str, ...] = ()
    _rest_inverse: dict = field(default_factory=dict, repr=False)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> MeshRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def armatures(self) -> list[bpy.types.Object]:
        return [s.armature for s in self.sources]

    def input_positions(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32: the first modifier's input (after shape keys) at the current frame."""
        return self.reader.read_input_positions(depsgraph)

    def poses(self, depsgraph: bpy.types.Depsgraph) -> list[ModifierPose]:
        """Each modifier's deform matrices and object transform at the current frame."""
        poses = []
        for source in self.sources:
            arm_eval = source.armature.evaluated_get(depsgraph)
            postmat = armature_postmat(self.obj, source.armature, depsgraph)
            deform, rest = self._deform_matrices(source, arm_eval)
            bbones = self.stack.modifiers[len(poses)].bbones
            joints = None if bbones is None else _bbone_joints(bbones, source, arm_eval, deform, rest)
            poses.append(ModifierPose(deform, postmat, rest, joints))
        return poses

    def _deform_matrices(self, source: _ModifierSource, arm_eval: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
        """(B, 4, 4) float64 each: ``pose_bone.matrix @ inverse(bone.matrix_local)``, and ``bone.matrix_local``."""
        key = source.armature.name_full
        if key not in self._rest_inverse:
            bones = source.armature.data.bones
            rest = bridge.read_matrices(bones, "matrix_local")[[bones.find(name) for name in source.bone_names]]
            self._rest_inverse[key] = (rest, np.linalg.inv(rest) if len(rest) else rest)
        rest, rest_inverse = self._rest_inverse[key]
        if source.armature.data.pose_position == "REST":
            # An armature in Rest Position deforms nothing.
            return np.broadcast_to(np.eye(4), rest.shape).copy(), rest
        pose_bones = arm_eval.pose.bones
        pose = bridge.read_matrices(pose_bones, "matrix")
        order = [pose_bones.find(name) for name in source.bone_names]
        return pose[order] @ rest_inverse, rest

    def evaluate(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32: vblend's deformation of the mesh at the current frame."""
        return self.stack.evaluate(self.input_positions(depsgraph), self.poses(depsgraph))


def _invertible_world(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(4, 4) float64 evaluated ``matrix_world``; InvalidRigError when it has a zero scale.

    Blender inverts it anyway and the Armature modifier then gives meaningless
    coordinates (measured: 1e8 for a zero-scale mesh, a point for a zero-scale
    armature), which nothing can reproduce or check.
    """
    world = bridge.read_matrix(obj.evaluated_get(depsgraph).matrix_world)
    determinant = np.linalg.det(world[:3, :3])
    if not np.isfinite(determinant) or determinant == 0.0:
        scale = ", ".join(f"{s:g}" for s in np.linalg.norm(world[:3, :3], axis=0))
        raise InvalidRigError(
            f"Object '{obj.name}' has a zero scale at frame {depsgraph.scene.frame_current} "
            f"(world scale {scale}): its world matrix cannot be inverted, so the Armature modifier's "
            "result is meaningless; give it a non-zero scale on every axis."
        )
    return world


def armature_postmat(mesh: bpy.types.Object, armature: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(4, 4) float64 Blender's postmat, ``inverse(mesh.matrix_world) @ armature.matrix_world``, evaluated.

    InvalidRigError naming the object when either has a zero scale.
    """
    mesh_world = _invertible_world(mesh, depsgraph)
    return np.linalg.inv(mesh_world) @ _invertible_world(armature, depsgraph)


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
    return InvalidRigError(
        f"{what} '{datablock.name}'{needed_by} is linked from library '{library.filepath}' "
        f"('{bpy.path.abspath(library.filepath, library=library.library)}'), which is missing: Blender keeps "
        "only a placeholder without data. Put the library file back (or relink it with File > External Data "
        "> Find Missing Files, or Relocate in the Outliner's Blender File view) and reopen the file."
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


def other_users(obj: bpy.types.Object) -> list[str]:
    """Names of the other objects that use ``obj``'s data (linked duplicates), sorted.

    Since Blender 3.0 vertex groups, their weights and lock flags live on the
    mesh, like shape keys and attributes: whatever vblend writes on one shows
    on all of them.
    """
    return sorted(o.name for o in bpy.data.objects if o.data is not None and o.data == obj.data and o != obj)


def armatures_in_rest_position(obj) -> list[str]:
    """Names of the armatures deforming ``obj`` (enabled modifiers, or the armature parent) that are in Rest Position."""
    armatures = [d.armature for d in deforming_armatures(obj) if d.armature is not None]
    return sorted({a.name for a in armatures if a.type == "ARMATURE" and a.data.pose_position == "REST"})


def selection_report(obj: bpy.types.Object, summary: str, hidden: int = 0, what: str = "vertices") -> tuple[set[str], str]:
    """The report of a Select operator: a warning naming the linked duplicates, which share the selection,
    and saying how many of the elements found are hidden (left unselected)."""
    warnings = []
    if hidden:
        warnings.append(f"{hidden} of those {what} are hidden and not selected (Alt+H reveals them)")
    shared_with = other_users(obj)
    if shared_with:
        names = ", ".join(f"'{name}'" for name in shared_with)
        warnings.append(f"the mesh is shared: {names} get the same selection")
    if not warnings:
        return {"INFO"}, summary
    return {"WARNING"}, "; ".join([summary, *warnings])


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
            raise InvalidRigError(
                f"'{datablock.name}' is linked from library '{datablock.library.filepath}': "
                "edits would be lost on save; make it local first."
            )
    override = obj.data.override_library if obj.data is not None else None
    if override is not None:
        # An override stores changed properties only: weights, attributes and shape keys come back from the library.
        library = override.reference.library.filepath if override.reference is not None and override.reference.library else "?"
        raise InvalidRigError(
            f"Mesh '{obj.data.name}' of '{obj.name}' is a library override of '{library}': vblend's edits to it "
            "would be lost on reload; make it local first."
        )


def _armature_sources(obj: bpy.types.Object) -> tuple[list[tuple[str, bpy.types.Object, object]], list[str]]:
    """Each armature that deforms the mesh, in stack order, and the modifiers that follow the last one.

    returns : [(label, armature object, modifier or None)], [names of enabled
              non-Armature modifiers after the last Armature modifier]

    A modifier after the armatures (Subdivision Surface, say) does not change
    what they compute, so it is allowed and named; one before or between them
    changes their input, which vblend does not reproduce.
    """
    require_armatures_present(obj, enabled_only=True)
    stack = list(obj.modifiers)
    sources = []
    for deform in deforming_armatures(obj):
        mod = deform.modifier
        if mod is not None:
            before = [m for m in stack[: stack.index(mod)] if m.show_viewport and m.type != "ARMATURE"]
            if before:
                raise UnsupportedFeatureError(
                    f"Mesh '{obj.name}': modifier '{before[0].name}' ({before[0].type}) comes before Armature modifier "
                    f"'{mod.name}'; vblend reproduces Armature modifiers only, on the mesh as it is. Move it "
                    "after the Armature modifiers or disable it in the viewport."
                )
            if deform.armature is None:
                raise InvalidRigError(f"Armature modifier '{mod.name}' on '{obj.name}' has no armature object.")
        sources.append((deform.label, deform.armature, mod))
    modifiers = [mod for _label, _arm, mod in sources if mod is not None]
    trailing = [m for m in stack[stack.index(modifiers[-1]) + 1 if modifiers else 0 :] if m.show_viewport]
    if not sources:
        raise no_armature_error(obj)
    for label, armature, _mod in sources:
        if armature.mode == "EDIT" or armature.data.is_editmode:
            raise InvalidRigError(f"Armature '{armature.name}' ({label} of '{obj.name}') is in Edit Mode: leave it first.")
    return sources, [m.name for m in trailing]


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


def _check_weights(obj: bpy.types.Object, group_weights: np.ndarray, names: list[str]) -> None:
    """NaN, infinite or negative weights: InvalidRigError naming the lowest such vertex and its group.

    group_weights : (G, V) float32, row g is group ``names[g]``
    """
    # Cheap common case first: min >= 0 and max finite mean no NaN (it fails
    # both comparisons), infinity or negative anywhere; only otherwise look
    # for the culprit.
    if group_weights.size == 0 or (group_weights.min() >= 0 and np.isfinite(group_weights.max())):
        return
    for problem, bad in (("non-finite", ~np.isfinite(group_weights)), ("negative", group_weights < 0)):
        bad_vertices = bad.any(axis=0)
        if bad_vertices.any():
            vertex = int(np.argmax(bad_vertices))
            group = int(np.argmax(bad[:, vertex]))
            raise InvalidRigError(
                f"Mesh '{obj.name}': vertex {vertex} has a {problem} weight ({group_weights[group, vertex]!r}) "
                f"in group '{names[group]}' ({int(bad_vertices.sum())} vertices in all)."
            )


def _first_non_finite(positions: np.ndarray) -> tuple[int, int]:
    """(first vertex, count) of the vertices with a NaN or infinite coordinate, (-1, 0) for none.

    positions : (V, 3) float32
    """
    # A finite sum (one pass, no (V, 3) bool array) means every value is finite.
    with np.errstate(invalid="ignore"):  # inf + -inf is NaN: not finite either way
        if positions.size == 0 or np.isfinite(positions.sum(dtype=np.float64)):
            return -1, 0
    bad = ~np.isfinite(positions).all(axis=1)
    return (int(np.argmax(bad)), int(bad.sum())) if bad.any() else (-1, 0)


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
        vertex, count = _first_non_finite(positions)
        if count:
            coordinate = ", ".join(f"{c:g}" for c in positions[vertex])
            raise InvalidRigError(
                f"Mesh '{obj.name}': vertex {vertex} has a non-finite coordinate ({coordinate}){where} "
                f"({count} vertices in all): NaN or infinite positions cannot be deformed or measured; "
                "fix or delete those vertices."
            )


def _deform_group_indices(group_names: list[str], armature: bpy.types.Object) -> list[int]:
    """Indices of the groups that name a bone of ``armature`` with Deform on, in group order."""
    bones = armature.data.bones
    return [i for i, name in enumerate(group_names) if name in bones and bones[name].use_deform]


def deform_group_names(obj: bpy.types.Object, armature: bpy.types.Object) -> list[str]:
    """The mesh's groups that ``armature`` deforms with, in group order (the bone order of `read_rig`)."""
    group_names = [g.name for g in obj.vertex_groups]
    return [group_names[i] for i in _deform_group_indices(group_names, armature)]


def read_rig(obj: bpy.types.Object, scene: bpy.types.Scene) -> MeshRig:
    """Read the mesh's armature deformation. The caller closes the returned rig."""
    require_mesh(obj)
    if len(obj.data.vertices) == 0:
        raise InvalidRigError(f"Mesh '{obj.name}' has no vertices.")
    require_finite_positions(obj)
    sources, trailing_modifiers = _armature_sources(obj)
    group_names = [g.name for g in obj.vertex_groups]
    group_index = {name: i for i, name in enumerate(group_names)}

    # Which groups each source uses, and which groups nobody uses.
    plans = []
    used_groups: set[int] = set()
    for label, armature, mod in sources:
        use_groups = mod.use_vertex_groups if mod is not None else True
        deform_groups = []
        if use_groups:
            deform_groups = _deform_group_indices(group_names, armature)
        mask_group = group_index.get(mod.vertex_group) if mod is not None and mod.vertex_group else None
        used_groups.update(deform_groups)
        if mask_group is not None:
            used_groups.add(mask_group)
        plans.append((label, armature, mod, deform_groups, mask_group))

    ignored = []
    for i, name in enumerate(group_names):
        if i in used_groups:
            continue
        bone = None
        for _label, armature, _mod in sources:
            bone = armature.data.bones.get(name) or bone
        reason = f"bone '{name}' has Deform off" if bone is not None else "no bone of that name"
        ignored.append({"group": name, "reason": reason})

    needed = sorted(used_groups)
    reader = bridge.DeformInputReader(obj, scene)
    try:
        group_weights = reader.read_group_weights([group_names[i] for i in needed])
        _check_weights(obj, group_weights, [group_names[i] for i in needed])
        row = {g: r for r, g in enumerate(needed)}
        modifiers, rig_sources = [], []
        previous_was_armature = False
        for label, armature, mod, deform_groups, mask_group in plans:
            preserve_volume = bool(mod.use_deform_preserve_volume) if mod is not None else False
            # Dual quaternions add in the vertex's group-membership order, which
            # the API cannot read in bulk; group-index order is what Blender's
            # own tools and the importers produce when they add group by group.
            influences = influences_from_group_weights(
                group_weights,
                rows=[row[g] for g in deform_groups],
                order="COLUMN" if preserve_volume else "WEIGHT",
            )
            bone_names = tuple(group_names[g] for g in deform_groups)
            _refuse_unsupported(obj, label, armature, mod, influences, bone_names)
            bbones = _bbone_rig(armature, influences, bone_names)
            mask = None
            if mask_group is not None:
                mask = group_weights[row[mask_group]].copy()
                if mod.invert_vertex_group:
                    mask = (np.float32(1) - mask).astype(np.float32)
            modifiers.append(
                ArmatureDeform(
                    name=label,
                    armature_name=armature.name,
                    influences=influences,
                    bone_names=bone_names,
                    mask=mask,
                    preserve_volume=preserve_volume,
                    multi_modifier=bool(mod is not None and mod.use_multi_modifier and previous_was_armature),
                    bbones=bbones,
                )
            )
            rig_sources.append(_ModifierSource(label, armature, bone_names))
            previous_was_armature = True
    except BaseException:
        reader.close()
        raise
    return MeshRig(
        obj=obj,
        stack=DeformStack(tuple(modifiers)),
        sources=tuple(rig_sources),
        reader=reader,
        group_names=tuple(group_names),
        ignored_groups=ignored,
        trailing_modifiers=tuple(trailing_modifiers),
    )


def _bbone_rig(armature, influences, bone_names) -> BBoneRig | None:
    """The weighted B-Bones (segments > 1) among ``bone_names``, or None when there are none."""
    bones = armature.data.bones
    used = np.unique(influences.bone_indices[influences.weights != 0])
    picked = [int(b) for b in used if b >= 0 and bones[bone_names[b]].bbone_segments > 1]
    if not picked:
        return None
    rest = np.stack([bridge.read_matrix(bones[bone_names[b]].matrix_local) for b in picked])
    return BBoneRig(
        bones=np.array(picked, np.int32),
        segments=np.array([bones[bone_names[b]].bbone_segments for b in picked], np.int32),
        lengths=np.array([bones[bone_names[b]].length for b in picked], np.float32),
        # Blender inverts the float32 arm_mat in float32; float64 then rounding agrees to an ulp.
        rest_inverse=np.linalg.inv(rest.astype(np.float32).astype(np.float64)).astype(np.float32),
    )


def _bbone_joints(bbones: BBoneRig, source, arm_eval, deform: np.ndarray, rest: np.ndarray):
    """The B-Bones' joint matrices at the current frame, from Blender's own B-Bone cache."""
    pose_bones = arm_eval.pose.bones
    names = [source.bone_names[b] for b in bbones.bones]
    joint_pose = np.concatenate([bridge.read_bbone_joint_matrices(pose_bones[n], rest=False) for n in names])
    joint_rest = np.concatenate([bridge.read_bbone_joint_matrices(pose_bones[n], rest=True) for n in names])
    return bbone_pose(bbones, deform[bbones.bones], rest[bbones.bones], joint_pose, joint_rest)


def _refuse_unsupported(obj, label, armature, mod, influences, bone_names) -> None:
    """Name the settings whose effect vblend cannot reproduce, where they would act."""
    bones = armature.data.bones
    used = influences.bone_indices[(influences.weights != 0) & (influences.bone_indices >= 0)]
    weighted = np.bincount(used, minlength=len(bone_names)) > 0
    for b in np.flatnonzero(weighted):
        bone = bones[bone_names[b]]
        mapping = getattr(bone, "bbone_mapping_mode", "STRAIGHT")
        if bone.bbone_segments > 1 and mapping != "STRAIGHT":
            # Straight mapping is reproduced (vblend_addon/bbone.py); Curved
            # mapping's smoothed BSP search over rest-curve planes is not.
            raise UnsupportedFeatureError(
                f"Bone '{bone.name}' of '{armature.name}' has B-Bone Segments = {bone.bbone_segments} "
                f"with {mapping.title()} mapping and deforms '{obj.name}': vblend reproduces B-Bones with "
                "Straight mapping only; set its Vertex Mapping to Straight."
            )
    uses_envelopes = mod.use_bone_envelopes if mod is not None else True
    if not uses_envelopes:
        return
    multiply = [b.name for b in bones if b.use_deform and b.use_envelope_multiply]
    if multiply:
        raise UnsupportedFeatureError(
            f"{label} of '{obj.name}' uses Bone Envelopes and bone '{multiply[0]}' has Envelope Multiply on: "
            "vblend does not reproduce envelope deformation."
        )
    unweighted = np.flatnonzero(influences.counts() == 0)
    if unweighted.size:
        raise UnsupportedFeatureError(
            f"{label} of '{obj.name}' uses Bone Envelopes and vertex {int(unweighted[0])} "
            f"({unweighted.size} in all) has no deforming weight, so an envelope would move it: "
            "vblend does not reproduce envelope deformation; turn Bone Envelopes off or weight those vertices."
        )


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


def require_one_weighted_armature(rig: MeshRig, action: str, skeleton_reason: str | None = None) -> ArmatureDeform:
    """The rig's one armature deformation, if some vertex has a weight on one of its deforming bones.

    skeleton_reason : the reason named when several armatures deform the mesh
                      (default: "vblend can <action> for exactly one skeleton")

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
    if not (deform.influences.weights != 0).any():
        raise InvalidRigError(
            f"Mesh '{obj.name}': no vertex has a weight in the groups of the deforming bones of "
            f"'{source.armature.name}': nothing to {action}."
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
