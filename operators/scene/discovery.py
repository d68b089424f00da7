"""What the scene says deforms what, and when: which armatures deform a mesh (stack order), the deformed
meshes of a scene, the frames to evaluate (an action's range or a given one, within Blender's frame limits),
the other users of a mesh and the drivers Blender could not run.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from ...vblend_addon.errors import InvalidRigError, VBlendError

__all__ = [
    "deformed_meshes",
    "deforming_armatures",
    "driver_label",
    "drivers_not_run",
    "resolve_frames",
    "DeformingArmature",
    "action_frame_range",
    "action_frames",
    "armatures_in_rest_position",
    "frame_range",
    "other_users",
]


def action_frame_range(obj: bpy.types.Object) -> tuple[int, int] | None:
    """The (start, end) frames of the object's active action, or None."""
    anim = obj.animation_data if obj is not None else None
    if anim is None or anim.action is None:
        return None
    start, end = anim.action.frame_range
    return int(round(start)), int(round(end))


# Blender's frame limits (DNA_scene_types.h: MINAFRAME, MAXFRAME; the scene's
# frame_current range): scene.frame_set clamps beyond them, so a frame past
# MAXFRAME would evaluate as a silent copy of MAXFRAME.
MINAFRAME = -1048574
MAXFRAME = 1048574


def frame_range(start: int, end: int, step: int, operator: str = "vblend", source: str = "frame range") -> list[int]:
    """The frames from start to end inclusive; VBlendError for an empty or backwards range, InvalidRigError past Blender's limits.

    operator : the operator's name for the message; source : where the range
    came from ('frame range', "the action range of 'Rig'", ...). The limits
    are checked before the list exists.
    """
    if step < 1:
        raise VBlendError(f"Frame step must be at least 1, got {step}.")
    if end < start:
        raise VBlendError(f"Frame range is backwards: start {start} is after end {end}.")
    if start < MINAFRAME:
        raise InvalidRigError(
            f"{operator}: {source} ({start}..{end}) starts at frame {start}, before Blender's first frame {MINAFRAME}; "
            "Blender clamps frames there, so those frames would all be copies of that one."
        )
    if end > MAXFRAME:
        raise InvalidRigError(
            f"{operator}: {source} ({start}..{end}) ends at frame {end}, past Blender's last frame {MAXFRAME}; "
            "Blender clamps frames there, so those frames would all be copies of that one."
        )
    return list(range(start, end + 1, step))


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


def drivers_not_run() -> list[dict]:
    """The Python drivers of the open file whose last evaluation failed, each as a dict for the CLI's line.

    returns : [{"owner": "Object 'Rig'", "data_path": 'pose.bones["Bone.001"].rotation_euler',
               "index": 0, "expression": "bend(var)"}] in bpy.data order

    A scripted expression that Blender's own simple-expression evaluator
    cannot take runs in Python; with scripts off (auto-run disabled, as the
    command line opens files) Blender runs only a restricted set, and a name
    the file's own script registers in ``bpy.app.driver_namespace`` (a Rigify
    rig's) is refused: the driven value keeps its last value and Blender
    marks the driver invalid (``is_valid``; it clears the mark when the
    driver runs again). Only "Error in PyDriver" on stderr said so.
    """
    bpy.context.evaluated_depsgraph_get()  # evaluated, so each driver's is_valid is this file's
    found = []
    for collection in _ANIMATABLE_DATA:
        for datablock in getattr(bpy.data, collection, ()):
            animation = getattr(datablock, "animation_data", None)
            if animation is None:
                continue
            for fcurve in animation.drivers:
                driver = fcurve.driver
                if driver.type == "SCRIPTED" and not driver.is_simple_expression and not driver.is_valid:
                    found.append(
                        {
                            "owner": f"{datablock.bl_rna.name} '{datablock.name_full}'",
                            "data_path": fcurve.data_path,
                            "index": fcurve.array_index,
                            "expression": driver.expression,
                        }
                    )
    return found


# The bpy.data collections whose datablocks can hold drivers that change what a deformed mesh shows.
_ANIMATABLE_DATA = (
    "objects", "armatures", "meshes", "shape_keys", "lattices", "curves", "node_groups", "textures",
    "scenes", "materials", "cameras", "lights", "worlds", "collections",
)  # fmt: skip


def driver_label(driver: dict) -> str:
    """One driver of `drivers_not_run` as people read it: owner, data path with its index, expression."""
    return f"{driver['owner']} {driver['data_path']}[{driver['index']}] = '{driver['expression']}'"
