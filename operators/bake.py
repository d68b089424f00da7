"""`vblend.bake_shape_keys`: each frame's deformed positions as a shape key, with playback keyframes.

What a baked key stores (the choice, and why)
    Key ``vblend_<frame:04d>`` holds the mesh-local positions Blender's stack
    (shape keys, then the Armature modifiers) produces at that frame: its
    absolute coordinates *are* the frame. It is relative to the reference key
    (``Basis``), so its delta is ``frame - Basis``, which is also the glTF
    morph target the exporter writes. With the Armature modifier off and the
    user's own keys at 0 (or muted), playback reproduces every baked frame
    exactly. User keys that are still active at a frame add their delta a
    second time on top (the bake already contains it, because the armature
    deformed the shape-key mix); baking "compensated" keys instead would make
    the key's coordinates differ from the frame and break the exported frames,
    so vblend keeps the keys absolute and the report says how many user keys
    are active.

Playback keyframes
    Each key's ``value`` is keyed on the Key datablock's action: 0 one step
    before its frame, 1 on it, 0 one step after, CONSTANT interpolation, so
    between baked frames (step > 1) the last baked frame holds, and outside
    the baked range the mesh shows Basis.

Re-baking
    Keys named ``vblend_<digits>`` and the F-Curves and drivers of those keys
    are replaced; nothing else is touched. While the frames are evaluated the
    earlier baked keys are muted (restored afterwards), so a re-bake sees the
    same armature input as the first bake. The mesh's Armature modifiers are
    also paused in the viewport meanwhile (vblend's kernel does their work),
    and put back.

Transaction
    All frames are evaluated before anything is written. The write stages the
    new keys under temporary names, writes their coordinates and keyframes,
    and only then removes the earlier bake and renames the staged keys
    (renaming a key updates its F-Curve paths). A failure while staging undoes
    what was staged, so shape keys, animation and attributes are left exactly
    as before.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty
from bpy_extras import anim_utils

from ..vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from . import bridge
from .common import guarded, restored_frame
from .rig import MeshRig, read_rig, require_editable, require_mesh
from .verify import resolve_frames

__all__ = [
    "BAKED_PREFIX",
    "BakeResult",
    "baked_key_name",
    "baked_frame",
    "baked_keys",
    "evaluate_frames",
    "write_bake",
    "bake_shape_keys",
    "VBLEND_OT_bake_shape_keys",
]

BAKED_PREFIX = "vblend_"
_BAKED_NAME = re.compile(r"^vblend_(-?\d+)$")
_STAGING_PREFIX = ".vblend_staging_"

Progress = Callable[[int], None]


def baked_key_name(frame: int) -> str:
    """``vblend_0001`` for frame 1: the frame zero-padded to 4 digits."""
    return f"{BAKED_PREFIX}{frame:04d}"


def baked_frame(name: str) -> int | None:
    """The frame a baked key's name encodes, or None for any other key."""
    match = _BAKED_NAME.match(name)
    if match is None:
        return None
    frame = int(match.group(1))
    # Only the exact spelling vblend writes (vblend_0001, vblend_-001, vblend_12345).
    return frame if baked_key_name(frame) == name else None


def baked_keys(obj: bpy.types.Object) -> list[tuple[int, bpy.types.ShapeKey]]:
    """(frame, key block) of every baked key on the mesh, by ascending frame."""
    key = obj.data.shape_keys if obj.type == "MESH" else None
    if key is None:
        return []
    found = [(baked_frame(kb.name), kb) for kb in key.key_blocks]
    return sorted(((f, kb) for f, kb in found if f is not None), key=lambda item: item[0])


@dataclass(frozen=True)
class BakeResult:
    """What one bake did. frames : the baked frames, ascending."""

    object_name: str
    frames: tuple[int, ...]
    vertex_count: int
    replaced_keys: int
    added_basis: bool
    active_user_keys: int
    disabled_modifiers: tuple[str, ...]
    evaluate_seconds: float
    write_seconds: float

    def summary(self) -> str:
        text = (
            f"Baked {len(self.frames)} frames ({self.frames[0]}-{self.frames[-1]}) of '{self.object_name}' "
            f"({self.vertex_count} vertices) into shape keys in {self.evaluate_seconds + self.write_seconds:.2f} s "
            f"(evaluate {self.evaluate_seconds:.2f} s, write {self.write_seconds:.2f} s)"
        )
        if self.replaced_keys:
            text += f"; replaced {self.replaced_keys} earlier baked keys"
        if self.added_basis:
            text += "; added Basis"
        if self.disabled_modifiers:
            text += f"; turned off {', '.join(self.disabled_modifiers)}"
        if self.active_user_keys:
            text += (
                f"; {self.active_user_keys} of your shape keys are non-zero during the bake: they are part of "
                "the baked frames, so set them to 0 for playback of the bake alone"
            )
        return text + "."


# 1. Checks -----------------------------------------------------------------------------------------


def _check_bakeable(obj: bpy.types.Object) -> None:
    require_mesh(obj)
    require_editable(obj)
    key = obj.data.shape_keys
    if key is not None and key.library is not None:
        raise InvalidRigError(f"The shape keys of '{obj.name}' are linked from a library: make them local first.")
    if key is not None and not key.use_relative:
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}' uses absolute shape keys (Relative is off): baked keys are relative to Basis; "
            "turn Relative on to bake."
        )
    if key is not None and key.animation_data is not None and key.animation_data.use_tweak_mode:
        raise InvalidRigError(f"The shape keys of '{obj.name}' are in NLA tweak mode: leave it before baking.")


def _active_user_keys(obj: bpy.types.Object) -> int:
    """How many non-baked, non-reference keys have a non-zero value now."""
    key = obj.data.shape_keys
    if key is None:
        return 0
    reference = key.reference_key
    return sum(
        1 for kb in key.key_blocks if kb != reference and baked_frame(kb.name) is None and not kb.mute and kb.value != 0
    )


# 2. Evaluate ---------------------------------------------------------------------------------------


@contextmanager
def _baked_keys_muted(obj: bpy.types.Object) -> Iterator[None]:
    """Mute earlier baked keys while frames are evaluated; put every mute flag back afterwards."""
    previous = [(kb, kb.mute) for _frame, kb in baked_keys(obj)]
    try:
        for kb, _mute in previous:
            kb.mute = True
        yield
    finally:
        for kb, mute in previous:
            kb.mute = mute


@contextmanager
def _armature_modifiers_paused(obj: bpy.types.Object) -> Iterator[None]:
    """Turn the mesh's enabled Armature modifiers off in the viewport while frames are evaluated.

    The rig has already read them; with them off, each frame change evaluates
    only the armature (about 1 ms instead of 80 ms at 500k vertices), since
    vblend's kernel computes the deformation. The flags are put back afterwards.
    """
    paused = [mod for mod in obj.modifiers if mod.type == "ARMATURE" and mod.show_viewport]
    try:
        for mod in paused:
            mod.show_viewport = False
        yield
    finally:
        for mod in paused:
            mod.show_viewport = True


def _frame_evaluator(rig: MeshRig) -> Callable[[bpy.types.Depsgraph], np.ndarray]:
    """What computes one frame's (V, 3) float32 positions.

    HOOK (capped blend stream): once ``vblend.limit_influences`` stores the
    capped stream on the mesh, return an evaluator that blends with it here
    (the bake then shows what the hardware will draw); everything downstream
    takes (V, 3) float32 positions and does not change.
    """
    return rig.evaluate


def evaluate_frames(
    obj: bpy.types.Object, scene: bpy.types.Scene, frames: list[int], progress: Progress | None = None
) -> tuple[np.ndarray, int]:
    """Each frame's deformed positions; the scene (frame, mute flags) is left as it was.

    returns positions (N, V, 3) float32 in mesh-local space, and the number of
    the user's shape keys that were non-zero on some frame.
    """
    vertex_count = len(obj.data.vertices)
    positions = np.empty((len(frames), vertex_count, 3), np.float32)
    active_keys = 0
    with restored_frame(scene), _baked_keys_muted(obj), read_rig(obj, scene) as rig, _armature_modifiers_paused(obj):
        evaluate = _frame_evaluator(rig)
        for i, frame in enumerate(frames):
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            positions[i] = evaluate(depsgraph)
            active_keys = max(active_keys, _active_user_keys(obj))
            if progress is not None:
                progress(i)
    if not np.isfinite(positions).all():
        frame = frames[int(np.flatnonzero(~np.isfinite(positions).all(axis=(1, 2)))[0])]
        raise InvalidRigError(f"Mesh '{obj.name}': the deformation at frame {frame} is not finite; nothing was baked.")
    return positions, active_keys


# 3. Write ------------------------------------------------------------------------------------------


def _value_path(name: str) -> str:
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"].value'


def _key_paths(name: str) -> str:
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"]'


class _Staging:
    """Everything the write has created so far, to undo it if a later step fails."""

    def __init__(self, obj: bpy.types.Object):
        self.obj = obj
        self.active_index = obj.active_shape_key_index
        self.added_basis = False
        self.key_names: list[str] = []
        self.fcurves: list[bpy.types.FCurve] = []
        self.channelbag = None
        self.created_channelbag = False
        self.created_layer = None
        self.created_slot = None
        self.created_action = None
        self.created_animation_data = False
        self.modifier_flags: list[tuple[bpy.types.Modifier, bool, bool]] = []

    def rollback(self) -> None:
        obj = self.obj
        key = obj.data.shape_keys
        for mod, viewport, render in self.modifier_flags:
            mod.show_viewport, mod.show_render = viewport, render
        if self.channelbag is not None:
            for fcurve in self.fcurves:
                self.channelbag.fcurves.remove(fcurve)
        if key is not None and key.animation_data is not None:
            anim = key.animation_data
            action = anim.action
            if self.created_channelbag and action is not None:
                for layer in action.layers:
                    for strip in layer.strips:
                        if self.channelbag in list(strip.channelbags):
                            strip.channelbags.remove(self.channelbag)
            if self.created_layer is not None and action is not None:
                action.layers.remove(self.created_layer)
            if self.created_slot is not None and action is not None:
                anim.action_slot = None
                action.slots.remove(self.created_slot)
            if self.created_action is not None:
                anim.action = None
                bpy.data.actions.remove(self.created_action)
            if self.created_animation_data:
                key.animation_data_clear()
        if key is not None:
            for name in reversed(self.key_names):
                obj.shape_key_remove(key.key_blocks[name])
            if self.added_basis:
                obj.shape_key_clear()
        obj.active_shape_key_index = self.active_index


def _ensure_channelbag(key: bpy.types.Key, staging: _Staging):
    """The F-Curve container of the Key's assigned action slot, created (and logged) where missing."""
    anim = key.animation_data
    if anim is None:
        anim = key.animation_data_create()
        staging.created_animation_data = True
    if anim.action is None:
        action = bpy.data.actions.new(f"{key.name}Action")
        staging.created_action = action
        anim.action = action
    action = anim.action
    slot = anim.action_slot
    if slot is None:
        slot = action.slots.new(id_type="KEY", name=key.name)
        staging.created_slot = slot
        anim.action_slot = slot
    layers_before = len(action.layers)
    channelbag = anim_utils.action_get_channelbag_for_slot(action, slot)
    if channelbag is None:
        channelbag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
        staging.created_channelbag = True
        if len(action.layers) > layers_before:
            staging.created_layer = action.layers[-1]
    staging.channelbag = channelbag
    return channelbag


def _playback_keyframes(frame: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(3,) float32 frames and values: 0 a step before, 1 on the frame, 0 a step after."""
    return (
        np.array([frame - step, frame, frame + step], np.float32),
        np.array([0.0, 1.0, 0.0], np.float32),
    )


def _earlier_bake_curves(key: bpy.types.Key, names: list[str]) -> tuple[list, list]:
    """(F-Curves in the assigned slot, driver F-Curves) that animate the named keys."""
    prefixes = tuple(_key_paths(name) + "." for name in names)
    anim = key.animation_data
    if anim is None or not prefixes:
        return [], []
    curves = []
    if anim.action is not None and anim.action_slot is not None:
        channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
        if channelbag is not None:
            curves = [fc for fc in channelbag.fcurves if fc.data_path.startswith(prefixes)]
    drivers = [fc for fc in anim.drivers if fc.data_path.startswith(prefixes)]
    return curves, drivers


def write_bake(
    obj: bpy.types.Object,
    frames: list[int],
    positions: np.ndarray,
    step: int,
    disable_modifier: bool,
    progress: Progress | None = None,
) -> tuple[int, bool, tuple[str, ...]]:
    """Write the evaluated frames as keys; all or nothing.

    positions : (N, V, 3) float32, one row per frame in ``frames``
    returns   : (earlier baked keys replaced, Basis added, modifiers turned off)
    """
    if positions.shape != (len(frames), len(obj.data.vertices), 3):
        raise ValueError(f"positions must be ({len(frames)}, {len(obj.data.vertices)}, 3), got {positions.shape}.")
    staging = _Staging(obj)
    active_name = obj.active_shape_key.name if obj.active_shape_key is not None else None
    earlier = [kb.name for _frame, kb in baked_keys(obj)]
    try:
        # Stage: Basis, the new keys under temporary names, their keyframes.
        if obj.data.shape_keys is None:
            obj.shape_key_add(name="Basis", from_mix=False)
            staging.added_basis = True
        key = obj.data.shape_keys
        reference = key.reference_key
        staged = []
        for i, frame in enumerate(frames):
            block = obj.shape_key_add(name=f"{_STAGING_PREFIX}{frame}", from_mix=False)
            staging.key_names.append(block.name)
            block.relative_key = reference
            block.value = 0.0
            bridge.write_shape_key_positions(block, positions[i])
            staged.append((block, baked_key_name(frame)))
            if progress is not None:
                progress(i)
        channelbag = _ensure_channelbag(key, staging)
        for (block, _name), frame in zip(staged, frames, strict=True):
            fcurve = channelbag.fcurves.new(_value_path(block.name))
            staging.fcurves.append(fcurve)
            bridge.write_keyframes(fcurve, *_playback_keyframes(frame, step), interpolation="CONSTANT")
        disabled = []
        if disable_modifier:
            for mod in obj.modifiers:
                if mod.type == "ARMATURE" and (mod.show_viewport or mod.show_render):
                    staging.modifier_flags.append((mod, mod.show_viewport, mod.show_render))
                    mod.show_viewport = mod.show_render = False
                    disabled.append(f"modifier '{mod.name}'")
    except BaseException:
        staging.rollback()
        raise

    # Commit: drop the earlier bake, give the staged keys their names.
    curves, drivers = _earlier_bake_curves(key, earlier)
    for fcurve in curves:
        channelbag.fcurves.remove(fcurve)
    for fcurve in drivers:
        key.animation_data.drivers.remove(fcurve)
    for name in earlier:
        obj.shape_key_remove(key.key_blocks[name])
    for block, name in staged:
        block.name = name
    index = key.key_blocks.find(active_name) if active_name is not None else -1
    obj.active_shape_key_index = max(index, 0)
    return len(earlier), staging.added_basis, tuple(disabled)


# 4. The whole bake ---------------------------------------------------------------------------------


def bake_shape_keys(
    obj: bpy.types.Object,
    scene: bpy.types.Scene,
    frames: list[int],
    step: int = 1,
    disable_modifier: bool = False,
    window_manager: bpy.types.WindowManager | None = None,
) -> BakeResult:
    """Evaluate every frame, then write the keys; see the module docstring."""
    _check_bakeable(obj)
    if not frames:
        raise InvalidRigError("No frames to bake.")
    total = 2 * len(frames)
    if window_manager is not None:
        window_manager.progress_begin(0, total)
    try:

        def progress_from(offset: int) -> Progress:
            def update(i: int) -> None:
                if window_manager is not None:
                    window_manager.progress_update(offset + i + 1)

            return update

        started = time.perf_counter()
        positions, active_keys = evaluate_frames(obj, scene, frames, progress_from(0))
        evaluated = time.perf_counter()
        replaced, added_basis, disabled = write_bake(
            obj, frames, positions, step, disable_modifier, progress_from(len(frames))
        )
        written = time.perf_counter()
    finally:
        if window_manager is not None:
            window_manager.progress_end()
    if disable_modifier and obj.parent is not None and obj.parent.type == "ARMATURE" and obj.parent_type == "ARMATURE":
        disabled = (*disabled, "(the armature parent still deforms: unparent or change its parent type)")
    return BakeResult(
        object_name=obj.name,
        frames=tuple(frames),
        vertex_count=positions.shape[1],
        replaced_keys=replaced,
        added_basis=added_basis,
        active_user_keys=active_keys,
        disabled_modifiers=disabled,
        evaluate_seconds=evaluated - started,
        write_seconds=written - evaluated,
    )


class VBLEND_OT_bake_shape_keys(bpy.types.Operator):
    """Bake each frame's armature deformation into a shape key, keyed for playback"""

    bl_idname = "vblend.bake_shape_keys"
    bl_label = "Bake Shape Keys"
    bl_options = {"REGISTER", "UNDO"}

    use_action_range: BoolProperty(
        name="Action Range", default=False, description="Bake the frames of the armature's active action"
    )
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)
    frame_step: IntProperty(name="Step", default=1, min=1)
    disable_modifier: BoolProperty(
        name="Turn Off Armature",
        default=False,
        description="Turn the Armature modifiers off in viewport and render after baking (never deletes them)",
    )

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "MESH":
            cls.poll_message_set("Select a mesh that an armature deforms")
            return False
        return True

    def execute(self, context):
        def work():
            obj = context.active_object
            frames = resolve_frames(
                obj, context.scene, self.use_action_range, self.frame_start, self.frame_end, self.frame_step
            )
            result = bake_shape_keys(
                obj, context.scene, frames, self.frame_step, self.disable_modifier, context.window_manager
            )
            self.report({"WARNING"} if result.active_user_keys else {"INFO"}, result.summary())
            return {"FINISHED"}

        return guarded(self, work)


classes = (VBLEND_OT_bake_shape_keys,)
