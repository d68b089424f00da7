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

What the frames came from
    The commit stores on the Key a `BakeRecord`: the armatures that deformed
    the frames, a fingerprint of each one's weights and the faces (the one
    Limit and Build Palette store), a SHA-256 of the Basis, and what moved the
    vertices before the armature (modifiers before it, the user's active
    keys); when that moved input was the same on every frame it is kept as
    the hidden attribute ``.vblend_baked_rest``. The NPZ export refuses frames
    the mesh no longer matches (a Limit after the bake) and takes its rest
    and its armatures from the record.

Transaction and cancel
    The bake is a sequence of steps (`BakeJob`): frames are evaluated a chunk
    at a time (`chunk_frames`: at most 512 MB of positions), then each chunk
    is staged as new keys under temporary names at value 0 (so they change no
    later frame). After the last frame the keyframes are written, then the
    commit removes the earlier bake and renames the staged keys (renaming a
    key updates its F-Curve paths). An error or a cancel at any step before
    the commit undoes what was staged and puts frame, mute flags and
    modifiers back, so shape keys, animation, attributes and modifiers are
    left exactly as before.

    From the UI the operator runs modal: a timer event takes steps for about
    50 ms, updates ``window_manager.progress_*``, and Esc cancels (other
    input waits, so the scene cannot change under the bake). Headless (no
    window: no events, no timers) and on redo, execute() runs the same steps
    synchronously.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Generator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import bpy
import numpy as np

from ...vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from ...vblend_addon.parallel import Background, blas_threads
from ...vblend_addon.provenance import fingerprint_from_rows
from ...vblend_addon.skinning import FRAME_BLOCK
from .. import bridge, compat, vertex_groups
from ..common import require_memory, require_no_time_remapping, restored_frame, uses_action_range
from ..jobs import Heartbeat, StepJob
from ..names import (
    BAKED_ARMATURES_PROPERTY,
    BAKED_BASIS_PROPERTY,
    BAKED_BONES_PROPERTY,
    BAKED_KEYS_PROPERTY,
    BAKED_MOVED_BY_PROPERTY,
    BAKED_REST_ATTRIBUTE,
    BAKED_VERTICES_PROPERTY,
    BAKED_WEIGHTS_PROPERTY,
    REFERENCE_KEY,
    STAGING_PREFIX,
    baked_frame,
    baked_key_name,
)
from ..scene.baked import baked_keys
from ..scene.baked import baked_record as _baked_record
from ..scene.baked import foreign_baked_names as _foreign_baked_names
from ..scene.baked import key_path as _key_paths
from ..scene.discovery import armatures_in_rest_position, deforming_armatures, other_users, resolve_frames
from ..scene.polls import mesh_poll
from ..scene.reading import MeshRig, deform_group_names, mesh_space_bone_matrices, read_rig, rest_matrices
from ..scene.refusals import require_editable, require_mesh, require_render_as_viewport
from ..transaction import Transaction
from . import registry as verbs
from .options import FRAMES, Option

__all__ = [
    "BakeRecord",
    "BakeResult",
    "basis_fingerprint",
    "frame_bones_digest",
    "stored_record",
    "weights_fingerprint",
    "chunk_frames",
    "BakeJob",
    "bake_shape_keys",
    "VBLEND_OT_bake_shape_keys",
]


@dataclass(frozen=True, eq=False)
class BakeRecord:
    """What the latest bake's frames were deformed from, stored on the Key at the commit (names.BAKED_*).

    The export compares it with the mesh as it is then: frames baked before Limit Influences
    rewrote the weights (or before the Basis was edited) no longer match the stream beside them.

    armatures : the ``name_full`` of each armature that deformed the frames, in stack order, once each
    weights   : per armature, `weights_fingerprint` at the bake
    basis     : `basis_fingerprint` of the Basis at the bake
    moved_by  : what moved the vertices before the armature on some baked frame: modifiers before
                it, the user's active shape keys ("modifier 'Displace'", "shape key 'Smile'")
    rest      : (V, 3) float32, the armature's input when something moved it and it was the same
                on every baked frame (stored as `BAKED_REST_ATTRIBUTE`); None otherwise
    bones     : frame -> `frame_bones_digest` of the deform bones' matrices on that baked frame (the
                NPZ's bone_matrices), per frame so that baked keys deleted by hand leave the others
                checkable; empty in a record made before it (or edited by hand)
    """

    armatures: tuple[str, ...]
    weights: tuple[str, ...]
    basis: str
    moved_by: tuple[str, ...] = ()
    rest: np.ndarray | None = None
    bones: dict[int, tuple[int, int]] = field(default_factory=dict)


def weights_fingerprint(obj: bpy.types.Object, reader: vertex_groups.DeformInputReader, armature: bpy.types.Object) -> str:
    """The fingerprint of the groups ``armature`` deforms ``obj`` with and of its faces (vblend_addon.provenance).

    The same value Limit Influences and Build Palette store beside what they write, for the same weights.
    """
    names = deform_group_names(obj, armature)
    return fingerprint_from_rows(
        reader.group_weight_blocks(names), names, len(obj.data.vertices), bridge.read_face_corners(obj.data)
    )


def basis_fingerprint(positions: np.ndarray) -> str:
    """positions : (V, 3) float32, the Basis; SHA-256 of its bits."""
    return hashlib.sha256(np.ascontiguousarray(positions, np.float32).tobytes()).hexdigest()


def frame_bones_digest(matrices: np.ndarray) -> tuple[int, int]:
    """matrices : (B, 4, 4), one frame's deform bone matrices in the mesh's space.

    The first 8 bytes of the SHA-256 of them as float32 (the NPZ's type), as two int32: what a
    custom property's int array holds (8 bytes a frame: 160 KB at 20000 frames).
    """
    digest = hashlib.sha256(np.ascontiguousarray(matrices, np.float32).tobytes()).digest()
    low, high = np.frombuffer(digest[:8], "<i4")
    return int(low), int(high)


def _frame_bones(obj: bpy.types.Object, armatures: list[bpy.types.Object]) -> Callable[[bpy.types.Depsgraph], np.ndarray]:
    """The bones one frame's NPZ export reads: each armature's deform bones in the mesh's space, (B, 4, 4) float64."""
    rigs = []
    for armature in armatures:
        names = [b.name for b in armature.data.bones if b.use_deform]
        rigs.append((armature, names, rest_matrices(armature, names)[1]))

    def read(depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        out = [mesh_space_bone_matrices(obj, armature, names, depsgraph, inverse) for armature, names, inverse in rigs]
        return np.concatenate(out) if out else np.zeros((0, 4, 4))

    return read


def stored_record(obj: bpy.types.Object) -> BakeRecord | None:
    """The latest bake's record (without ``rest``, which stays an attribute); None for a bake made before records."""
    key = obj.data.shape_keys
    if key is None or BAKED_WEIGHTS_PROPERTY not in key:
        return None

    def names(prop: str) -> tuple[str, ...]:
        value = key.get(prop, [])
        items = value.to_list() if hasattr(value, "to_list") else value
        return tuple(str(item) for item in items) if isinstance(items, (list, tuple)) else ()

    record = BakeRecord(
        names(BAKED_ARMATURES_PROPERTY), names(BAKED_WEIGHTS_PROPERTY), str(key.get(BAKED_BASIS_PROPERTY, "")),
        names(BAKED_MOVED_BY_PROPERTY), bones=_stored_bones(key),
    )
    if not record.armatures or len(record.armatures) != len(record.weights):
        raise InvalidRigError(
            f"The shape keys of '{obj.name}' have custom properties '{BAKED_ARMATURES_PROPERTY}' and "
            f"'{BAKED_WEIGHTS_PROPERTY}' that do not name one fingerprint per armature (edited by hand): they "
            "record what the baked frames were deformed from; bake again to write them anew."
        )
    return record


def _stored_bones(key: bpy.types.Key) -> dict[int, tuple[int, int]]:
    """The record's frame -> `frame_bones_digest`: two ints per key the bake wrote, in its order; {} when absent or edited."""
    value = key.get(BAKED_BONES_PROPERTY)
    ints = value.to_list() if hasattr(value, "to_list") else value
    keys = _baked_record(key)
    frames = [baked_frame(name) for name in keys] if keys is not None else []
    if not isinstance(ints, list) or len(ints) != 2 * len(frames) or None in frames or not all(isinstance(i, int) for i in ints):
        return {}
    return {frame: (ints[2 * i], ints[2 * i + 1]) for i, frame in enumerate(frames)}


class _InputWatch:
    """Whether the armature's input was the same on every baked frame; the first frame's is kept."""

    def __init__(self) -> None:
        self.first: np.ndarray | None = None
        self.varies = False
        self._seen: np.ndarray | None = None  # the first frame's array: the stored positions come back as it

    def see(self, positions: np.ndarray) -> None:
        """positions : (V, 3) float32, one frame's input"""
        if self.first is None:
            self.first, self._seen = np.array(positions, np.float32), positions
        elif not self.varies and positions is not self._seen and not np.array_equal(positions, self.first):
            self.varies = True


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
    # Linked duplicates: the other objects using the mesh, which now have the baked keys too.
    shared_with: tuple[str, ...] = ()
    # Armatures in Rest Position: every baked frame is the rest shape.
    resting_armatures: tuple[str, ...] = ()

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
        if self.shared_with:
            names = ", ".join(f"'{name}'" for name in self.shared_with)
            text += f"; the mesh is shared: {names} have the baked keys too (their own modifiers stay on)"
        if self.resting_armatures:
            names = ", ".join(f"'{name}'" for name in self.resting_armatures)
            text += f"; armature {names} is in Rest Position: every baked frame is the rest shape"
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
    if key is not None and baked_frame(key.reference_key.name) is not None:
        # A re-bake replaces vblend_<frame> keys: this one is the mesh's rest shape.
        raise InvalidRigError(
            f"The reference shape key of '{obj.name}' is named '{key.reference_key.name}', the name vblend gives "
            "the key it bakes for that frame: rename it (Basis) before baking."
        )
    if key is not None and BAKED_KEYS_PROPERTY in key and _baked_record(key) is None:
        raise InvalidRigError(
            f"The shape keys of '{obj.name}' have a custom property '{BAKED_KEYS_PROPERTY}' that is not a list of key "
            "names: it records which keys the last bake wrote, so that a bake replaces only those. Undo its edit, "
            "or delete it (keys whose value is keyed then count as baked)."
        )
    foreign = sorted(_foreign_baked_names(key)) if key is not None else []
    if foreign:
        raise InvalidRigError(
            f"Shape key '{foreign[0]}' of '{obj.name}' has the name vblend gives a baked frame, but is not one of the "
            f"keys vblend's last bake wrote ({len(foreign)} such key{'s' if len(foreign) > 1 else ''}): a bake replaces "
            "only its own keys, so rename or delete it before baking."
        )
    if key is not None and not key.use_relative:
        raise UnsupportedFeatureError(
            f"Mesh '{obj.name}' uses absolute shape keys (Relative is off): baked keys are relative to Basis; "
            "turn Relative on to bake."
        )
    if key is not None and obj.show_only_shape_key:
        # Pinned, Blender shows the active key alone at full strength whatever the values: the frames
        # would bake that key in (or leave the user's keys out) while the report counts none active.
        active = obj.active_shape_key.name if obj.active_shape_key is not None else key.reference_key.name
        raise InvalidRigError(
            f"Mesh '{obj.name}' has Shape Key Lock on (pin in the Shape Keys panel): Blender then shows only "
            f"'{active}' at full strength, and the baked frames would hold that instead of the shape-key mix; "
            "turn the pin off to bake."
        )
    sharing = _other_players_of_the_action(obj)
    if sharing:
        names = ", ".join(f"'{name}'" for name in sharing)
        raise InvalidRigError(
            f"The shape keys of '{obj.name}' play action '{key.animation_data.action.name}' together with the "
            f"shape keys of {names}: the bake writes its playback curves into that action, so they would animate "
            f"those keys too (and a bake of theirs would leave duplicate curves); give the shape keys of "
            f"'{obj.name}' an action of their own first."
        )
    if key is not None and key.animation_data is not None and key.animation_data.use_tweak_mode:
        raise InvalidRigError(f"The shape keys of '{obj.name}' are in NLA tweak mode: leave it before baking.")


def _other_players_of_the_action(obj: bpy.types.Object) -> list[str]:
    """Objects of other meshes whose shape keys play the same action (and slot) as ``obj``'s, sorted."""
    own_key = obj.data.shape_keys
    anim = own_key.animation_data if own_key is not None else None
    if anim is None or anim.action is None:
        return []
    slot = compat.assigned_slot(anim)
    sharing = set()
    for mesh in bpy.data.meshes:
        key = mesh.shape_keys
        other = key.animation_data if key is not None and key != own_key else None
        if other is not None and other.action == anim.action and compat.assigned_slot(other) == slot:
            sharing.add(mesh.name_full)
    return sorted(o.name for o in bpy.data.objects if o.type == "MESH" and o.data.name_full in sharing)


def _user_keys(obj: bpy.types.Object) -> list[bpy.types.ShapeKey]:
    """The user's own keys: neither the reference key nor a baked key."""
    key = obj.data.shape_keys
    if key is None:
        return []
    reference = key.reference_key
    return [kb for kb in key.key_blocks if kb != reference and baked_frame(kb.name) is None]


def _count_active(user_keys: list[bpy.types.ShapeKey]) -> int:
    """How many of these keys have a non-zero value and are not muted now."""
    return sum(1 for kb in user_keys if not kb.mute and kb.value != 0)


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
    paused = [d.modifier for d in deforming_armatures(obj) if d.modifier is not None]
    try:
        for mod in paused:
            mod.show_viewport = False
        yield
    finally:
        for mod in paused:
            mod.show_viewport = True


def _require_finite(obj: bpy.types.Object, frames: list[int], positions: np.ndarray) -> None:
    """positions : (N, V, 3) float32 for ``frames``; InvalidRigError naming the first frame that is not finite."""
    # A finite sum (one float32 pass, no (N, V, 3) bool array) means every value is finite;
    # a sum that overflows only sends finite positions to the exact check below.
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(positions.sum()):
            return
    finite = np.isfinite(positions).reshape(len(frames), -1).all(axis=1)
    if not finite.all():
        frame = frames[int(np.flatnonzero(~finite)[0])]
        raise InvalidRigError(f"Mesh '{obj.name}': the deformation at frame {frame} is not finite; nothing was baked.")


# Evaluated frames held in memory before they are staged as keys (bytes): 89
# frames at 500k vertices, 22 at 2M, so a 2M-vertex, 100-frame bake holds
# 0.5 GB of positions instead of 2.4 GB on top of the keys themselves. Larger
# chunks cost less time: once the mesh has shape keys (the first chunk adds
# Basis), Blender re-evaluates it on every frame change (measured 1.5 -> 8.9
# ms a frame at 500k vertices), which all frames of the first chunk avoid.
_CHUNK_BYTES = 512 * 2**20


def chunk_frames(vertex_count: int, frame_count: int, requested: int | None = None) -> int:
    """How many evaluated frames are held before they are written: ``requested``, else by `_CHUNK_BYTES`."""
    if requested is None:
        requested = _CHUNK_BYTES // max(1, 12 * vertex_count)
    return max(1, min(int(requested), frame_count))


# 3. Write ------------------------------------------------------------------------------------------


def _value_path(name: str) -> str:
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"].value'


class _Staging(Transaction):
    """The bake's transaction: each key, F-Curve and modifier flag the write creates is logged, to undo it if a later step fails."""

    def __init__(self, obj: bpy.types.Object):
        super().__init__(obj)
        self.added_basis = False
        self.animation = compat.CreatedAnimation()  # the action, slot, ... and F-Curves the bake added
        self.fcurves_owner = None  # the channelbag (4.4+) or action (4.2, 4.3) the F-Curves went into
        self.staged_keys = 0  # keys staged, and of them removed again by a roll-back (its progress)
        self.unstaged_keys = 0
        active_index = obj.active_shape_key_index
        self.undo_with(lambda: setattr(obj, "active_shape_key_index", active_index))


def _ensure_fcurves_owner(key: bpy.types.Key, staging: _Staging):
    """What holds the Key's played F-Curves (channelbag or action, `compat`), created (and logged) where missing."""
    staging.fcurves_owner = owner = compat.ensure_fcurves_owner(key, "KEY", staging.animation)
    staging.undo_with(lambda: compat.remove_created_animation(key, owner, staging.animation))
    return owner


def _playback_keyframes(frame: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(3,) float32 frames and values: 0 a step before, 1 on the frame, 0 a step after."""
    return (
        np.array([frame - step, frame, frame + step], np.float32),
        np.array([0.0, 1.0, 0.0], np.float32),
    )


def _earlier_bake_curves(key: bpy.types.Key, names: list[str]) -> tuple[list, list]:
    """(F-Curves the Key plays: its slot's or, before 4.4, its action's; driver F-Curves) that animate the named keys."""
    prefixes = tuple(_key_paths(name) + "." for name in names)
    anim = key.animation_data
    if anim is None or not prefixes:
        return [], []
    owner = compat.assigned_fcurves_owner(anim)
    curves = [] if owner is None else [fc for fc in owner.fcurves if fc.data_path.startswith(prefixes)]
    drivers = [fc for fc in anim.drivers if fc.data_path.startswith(prefixes)]
    return curves, drivers


def _stage_key(
    obj: bpy.types.Object, staging: _Staging, frame: int, positions: np.ndarray, heartbeat: Heartbeat
) -> bpy.types.ShapeKey:
    """Add one new key under a temporary name (Basis first if missing), logged for rollback.

    positions : (V, 3) float32, the frame's deformed positions
    heartbeat : beaten by the roll-back as it removes the key (thousands of keys take a while)
    """
    if obj.data.shape_keys is None:
        obj.shape_key_add(name=REFERENCE_KEY, from_mix=False)
        staging.added_basis = True
        staging.undo_with(obj.shape_key_clear)
    reference = obj.data.shape_keys.reference_key
    block = obj.shape_key_add(name=f"{STAGING_PREFIX}{frame}", from_mix=False)

    def remove_staged() -> None:
        # By reference, not by name (a lookup per key: a Ctrl-C's rollback of 4000 keys took 0.45 s
        # against 0.16); and not at all when the bake added the Basis, whose undo clears every key at once.
        if not staging.added_basis:
            obj.shape_key_remove(block)
            staging.unstaged_keys += 1
            heartbeat.beat("rolling back: staged keys removed", staging.unstaged_keys, staging.staged_keys)

    staging.undo_with(remove_staged)
    staging.staged_keys += 1
    block.relative_key = reference
    block.value = 0.0  # shape_key_add makes keys at 1.0; at 0 it changes no later frame's input
    bridge.write_shape_key_positions(block, positions)
    return block


def _flags_setter(mod: bpy.types.Modifier, viewport: bool, render: bool) -> Callable[[], None]:
    def put_back() -> None:
        mod.show_viewport, mod.show_render = viewport, render

    return put_back


def _disable_armature_modifiers(obj: bpy.types.Object, staging: _Staging, before: tuple[str, ...] = ()) -> list[str]:
    """before : the modifiers before the first Armature modifier; the baked keys hold their effect too."""
    disabled = []
    armatures = [d.modifier for d in deforming_armatures(obj, include_disabled=True) if d.modifier is not None]
    for mod in [obj.modifiers[name] for name in before] + armatures:
        if mod.show_viewport or mod.show_render:
            staging.undo_with(_flags_setter(mod, mod.show_viewport, mod.show_render))
            mod.show_viewport = mod.show_render = False
            disabled.append(f"modifier '{mod.name}'")
    return disabled


def _frame_inputs(rig: MeshRig, rest: np.ndarray | None):
    """(read, deform): what one frame needs from Blender, and the kernel that turns frames of it into (V, 3) float32.

    rest : (V, 3) float32, the mesh's positions when it had no shape keys at
           the start of the bake: the armature's input is then the same on
           every frame, read once (the staged keys, all at value 0, do not
           change it); None to read the shape-key mix at each frame. Modifiers
           before the armature make the input change per frame: rest is unused.

    ``read(depsgraph)`` reads one frame's inputs from Blender;
    ``deform(block, buffer)`` blends a block of frames read one after another.

    HOOK (capped blend stream): once ``vblend.limit_influences`` stores the
    capped stream on the mesh, return a deform that blends with it here (the
    bake then shows what the hardware will draw); everything downstream takes
    (V, 3) float32 positions and does not change.
    """
    stack = rig.stack
    if not rig.input_is_stored_positions:  # modifiers before the armature: per frame
        rest = None

    def read(depsgraph: bpy.types.Depsgraph):
        positions = rest if rest is not None else rig.input_positions(depsgraph)
        return positions, rig.poses(depsgraph)

    def deform(block: list, buffer: np.ndarray) -> None:
        """block : [(row, (positions, poses))] for consecutive rows; writes buffer[row] of each, (V, 3) float32."""
        first = block[0][0]
        # Frames that share one input array (the stored positions) blend together.
        positions = [inputs[0] for _, inputs in block]
        stack.evaluate_frames(positions, [inputs[1] for _, inputs in block], out=buffer[first : first + len(block)])

    return read, deform


def _evaluate_chunk(
    scene: bpy.types.Scene,
    frame_inputs,
    buffer: np.ndarray,
    batch: list[int],
    user_keys,
    counters: dict,
    background: Background,
) -> Iterator[None]:
    """Evaluate ``batch`` into ``buffer[:len(batch)]``, yielding after each frame.

    frame_inputs : `_frame_inputs`' (read, deform)
    buffer       : (chunk, V, 3) float32
    counters     : 'evaluate' seconds, 'active_keys' (the most user keys active on a frame) and
                   'active_names' (a set: the user keys active on some frame), updated; 'input'
                   (an `_InputWatch`) is shown each frame's armature input
    background   : runs each block's blend while the next frames are set (the
                   caller holds ``blas_threads(1)`` around it)

    Frames are read one by one and blended `FRAME_BLOCK` at a time (one
    matrix product for a block: `LinearBlendPlan.deform_frames`), each block
    on the background thread while Blender sets the next frames; the chunk's
    last block is waited for before returning, so ``buffer`` is complete.
    """
    read, deform = frame_inputs
    depsgraph = bpy.context.evaluated_depsgraph_get()  # frame_set evaluates this same depsgraph
    block = []
    for j, frame in enumerate(batch):
        started = time.perf_counter()
        scene.frame_set(frame)
        block.append((j, read(depsgraph)))
        counters["input"].see(block[-1][1][0])
        counters["bones"][frame] = frame_bones_digest(counters["frame_bones"](depsgraph))
        counters["active_keys"] = max(counters["active_keys"], _count_active(user_keys))
        counters["active_names"].update(kb.name for kb in user_keys if not kb.mute and kb.value != 0)
        if len(block) == FRAME_BLOCK or j == len(batch) - 1:
            background.run(deform, block, buffer)  # waits for the block before: blocks write disjoint rows
            block = []
        if j == len(batch) - 1:
            background.wait()
        counters["evaluate"] += time.perf_counter() - started
        yield


def _write_playback(
    obj: bpy.types.Object, staging: _Staging, staged: list[tuple[bpy.types.ShapeKey, int]], step: int, heartbeat: Heartbeat
):
    """Each staged key's value F-Curve (0, 1, 0 around its frame); returns the F-Curves' owner."""
    key = obj.data.shape_keys
    fcurves_owner = _ensure_fcurves_owner(key, staging)
    for done, (block, frame) in enumerate(staged):
        heartbeat.beat("playback keyframes written", done, len(staged))
        fcurve = fcurves_owner.fcurves.new(_value_path(block.name))
        staging.animation.fcurves.append(fcurve)
        bridge.write_keyframes(fcurve, *_playback_keyframes(frame, step), interpolation="CONSTANT")
    return fcurves_owner


def _commit(
    obj: bpy.types.Object,
    fcurves_owner,
    earlier: list[str],
    staged,
    active_name: str | None,
    record: BakeRecord,
    heartbeat: Heartbeat,
) -> None:
    """Drop the earlier bake (keys, F-Curves, drivers), give the staged keys their names, store the record; cannot be undone.

    It does not yield (a cancel must not stop it half way), so it beats the heartbeat: each removal
    and rename costs time in proportion to the keys there are (20000 keys: about 30 s of renames).
    """
    key = obj.data.shape_keys
    curves, drivers = _earlier_bake_curves(key, earlier)
    for done, fcurve in enumerate(curves):
        heartbeat.beat("committing: earlier F-Curves removed", done, len(curves))
        fcurves_owner.fcurves.remove(fcurve)
    for fcurve in drivers:
        key.animation_data.drivers.remove(fcurve)
    for done, name in enumerate(earlier):
        heartbeat.beat("committing: earlier baked keys removed", done, len(earlier))
        obj.shape_key_remove(key.key_blocks[name])
    for done, (block, frame) in enumerate(staged):
        heartbeat.beat("committing: baked keys renamed", done, len(staged))
        block.name = baked_key_name(frame)
    key[BAKED_KEYS_PROPERTY] = [baked_key_name(frame) for _block, frame in staged]
    key[BAKED_ARMATURES_PROPERTY] = list(record.armatures)
    key[BAKED_WEIGHTS_PROPERTY] = list(record.weights)
    key[BAKED_BASIS_PROPERTY] = record.basis
    key[BAKED_MOVED_BY_PROPERTY] = list(record.moved_by)
    key[BAKED_BONES_PROPERTY] = [i for _block, frame in staged for i in record.bones[frame]]
    key[BAKED_VERTICES_PROPERTY] = len(obj.data.vertices)
    if record.rest is not None:
        bridge.write_attribute(obj.data, BAKED_REST_ATTRIBUTE, "POINT", "FLOAT_VECTOR", record.rest)
    else:
        bridge.remove_attribute(obj.data, BAKED_REST_ATTRIBUTE)
    index = key.key_blocks.find(active_name) if active_name is not None else -1
    obj.active_shape_key_index = max(index, 0)


def _bake_steps(
    obj: bpy.types.Object,
    scene: bpy.types.Scene,
    frames: list[int],
    step: int,
    disable_modifier: bool,
    chunk: int,
    heartbeat: Heartbeat,
) -> Generator[None, None, BakeResult]:
    """The bake as a generator: yields after each frame evaluated and each key staged (2N yields).

    Phases: frames are evaluated ``chunk`` at a time into a (chunk, V, 3)
    float32 buffer (`_evaluate_chunk`: `FRAME_BLOCK` frames per kernel call),
    then staged as keys under temporary names (value 0, so they change no
    later frame). After the last frame: keyframes (`_write_playback`), the
    optional modifier switch-off, then `_commit` (earlier bake removed, staged
    keys renamed), which cannot be interrupted. Closing the generator
    (`BakeJob.cancel`) or any error before the commit undoes every staged
    change and puts the frame, mute flags and modifiers back: the data is as
    before the bake. Returns the BakeResult (as StopIteration.value).
    """
    mesh = obj.data
    vertex_count = len(mesh.vertices)
    staging = _Staging(obj)
    active_name = obj.active_shape_key.name if obj.active_shape_key is not None else None
    earlier = [kb.name for _frame, kb in baked_keys(obj)]
    user_keys = _user_keys(obj)
    watch = _InputWatch()
    counters = {"evaluate": 0.0, "write": 0.0, "active_keys": 0, "active_names": set(), "input": watch, "bones": {}}
    staged: list[tuple[bpy.types.ShapeKey, int]] = []
    resting = tuple(armatures_in_rest_position(obj))  # before disable_modifier turns the modifiers off
    try:
        started = time.perf_counter()
        # Without shape keys the armature's input is the stored positions on every frame.
        rest = bridge.read_positions(mesh) if mesh.shape_keys is None else None
        with (
            restored_frame(scene) as restore_frame,
            _baked_keys_muted(obj),
            read_rig(obj, scene) as rig,
            _armature_modifiers_paused(obj),
            # BLAS on one thread for the whole loop: its idle workers would spin on the cores
            # frame_set evaluates on, and the background blend must not change its count meanwhile.
            blas_threads(1),
            Background() as background,
        ):
            buffer = np.empty((chunk, vertex_count, 3), np.float32)
            frame_inputs = _frame_inputs(rig, rest)
            armatures = list(dict.fromkeys(rig.armatures))
            weights = tuple(weights_fingerprint(obj, rig.reader, armature) for armature in armatures)
            counters["frame_bones"] = _frame_bones(obj, armatures)  # the NPZ's bones: a pose changed later is seen
            basis = rest if rest is not None else bridge.read_shape_key_positions(mesh.shape_keys.reference_key)
            counters["evaluate"] += time.perf_counter() - started
            for first in range(0, len(frames), chunk):
                batch = frames[first : first + chunk]
                yield from _evaluate_chunk(scene, frame_inputs, buffer, batch, user_keys, counters, background)
                if first + chunk >= len(frames):
                    # Back to the user's frame before this chunk's keys exist: with one
                    # chunk the frame change then evaluates none of them (0.3-0.6 s at
                    # 500k vertices and 50 keys); Blender evaluates them on the next redraw.
                    restore_frame()
                _require_finite(obj, batch, buffer[: len(batch)])
                for j, frame in enumerate(batch):
                    started = time.perf_counter()
                    staged.append((_stage_key(obj, staging, frame, buffer[j], heartbeat), frame))
                    counters["write"] += time.perf_counter() - started
                    yield
            del buffer
        started = time.perf_counter()
        fcurves_owner = _write_playback(obj, staging, staged, step, heartbeat)
        before = rig.modifiers_before.names if rig.modifiers_before is not None else ()
        disabled = _disable_armature_modifiers(obj, staging, before) if disable_modifier else []
        moved_by = tuple(f"modifier '{name}'" for name in before) + tuple(
            f"shape key '{kb.name}'" for kb in user_keys if kb.name in counters["active_names"]
        )
        record = BakeRecord(
            armatures=tuple(armature.name_full for armature in armatures),
            weights=weights,
            basis=basis_fingerprint(basis),
            moved_by=moved_by,
            rest=watch.first if moved_by and not watch.varies else None,
            bones=counters["bones"],
        )
    except BaseException:  # including GeneratorExit: a cancel
        staging.rollback()
        raise

    _commit(obj, fcurves_owner, earlier, staged, active_name, record, heartbeat)
    counters["write"] += time.perf_counter() - started

    if disable_modifier and any(d.modifier is None for d in deforming_armatures(obj)):
        disabled.append("(the armature parent still deforms: unparent or change its parent type)")
    return BakeResult(
        object_name=obj.name,
        frames=tuple(frames),
        vertex_count=vertex_count,
        replaced_keys=len(earlier),
        added_basis=staging.added_basis,
        active_user_keys=counters["active_keys"],
        disabled_modifiers=tuple(disabled),
        evaluate_seconds=counters["evaluate"],
        write_seconds=counters["write"],
        shared_with=tuple(other_users(obj)),
        resting_armatures=resting,
    )


# 4. The whole bake ---------------------------------------------------------------------------------


class BakeJob(StepJob):
    """One bake in small steps (a StepJob), so that a modal operator can run it between UI events and cancel it.

    The checks run here, so a bad request fails before anything starts. Each
    `step` evaluates one frame or stages one key (the first also reads the
    rig); `cancel` rolls everything back. The operator's modal() and its
    synchronous execute() both go through this class.

    total : 2 steps per frame (evaluate, write); done : steps taken so far
    """

    def __init__(
        self,
        obj: bpy.types.Object,
        scene: bpy.types.Scene,
        frames: list[int],
        step: int = 1,
        disable_modifier: bool = False,
        chunk: int | None = None,
        result_of=None,
    ):
        _check_bakeable(obj)
        if disable_modifier:  # the render after the bake must show what it showed before
            require_render_as_viewport(obj)
        require_no_time_remapping(scene, "Bake Shape Keys")
        if not frames:
            raise InvalidRigError("No frames to bake.")
        vertex_count = len(obj.data.vertices)
        # Each baked frame becomes a shape key of (V, 3) float32 in Blender's memory.
        require_memory(
            "Bake Shape Keys", f"{len(frames)} frames of {vertex_count} vertices as shape keys", len(frames) * vertex_count * 12
        )
        self.obj = obj
        self.frames = list(frames)
        heartbeat = Heartbeat(f"Bake Shape Keys '{obj.name}'")
        chunk = chunk_frames(vertex_count, len(self.frames), chunk)
        steps = _bake_steps(obj, scene, self.frames, step, disable_modifier, chunk, heartbeat)
        super().__init__(steps, 2 * len(self.frames), result_of, label=heartbeat.label, heartbeat=heartbeat)


def bake_shape_keys(
    obj: bpy.types.Object,
    scene: bpy.types.Scene,
    frames: list[int],
    step: int = 1,
    disable_modifier: bool = False,
    window_manager: bpy.types.WindowManager | None = None,
    chunk: int | None = None,
) -> BakeResult:
    """Evaluate every frame and write the keys, synchronously; see the module docstring.

    chunk : frames evaluated before they are written (None: by memory, `chunk_frames`)
    """
    job = BakeJob(obj, scene, frames, step, disable_modifier, chunk)
    if window_manager is None:
        return job.run()
    window_manager.progress_begin(0, job.total)
    try:
        return job.run(window_manager.progress_update)
    finally:
        window_manager.progress_end()


@dataclass(frozen=True)
class BakePlan:
    """A bake that has run: its result, and ``shape_keys_before`` (counted before it started) for the report."""

    obj: bpy.types.Object
    result: BakeResult
    shape_keys_before: int
    settings: dict = field(default_factory=dict)  # the report's echo of the options


def _shape_key_count(obj: bpy.types.Object) -> int:
    keys = obj.data.shape_keys
    return len(keys.key_blocks) if keys is not None else 0


def plan_bake(obj: bpy.types.Object, scene: bpy.types.Scene, values) -> BakeJob:
    """The bake as its StepJob (the verb's entry point; values: use_action_range, frame_start/end/step,
    disable_modifier). The checks run here, before anything changes.

    Unlike the other verbs' plans, the bake's steps write: they stage the keys in a transaction and
    commit them at the last step (the module docstring), so that the long evaluation has progress and
    Esc, and a cancel or an error puts everything back. Its result is the BakePlan; `apply_bake` reports.
    """
    frames = resolve_frames(
        obj, scene, uses_action_range(values), values.frame_start, values.frame_end, values.frame_step, "Bake Shape Keys"
    )
    settings = verbs.settings_echo("bake_shape_keys", values)
    job = BakeJob(
        obj, scene, frames, values.frame_step, values.disable_modifier,
        result_of=lambda result: BakePlan(obj, result, before, settings),
    )
    # Counted after the job's checks (a mesh whose data is missing is refused by them); read when the job ends.
    before = _shape_key_count(obj)
    return job


def apply_bake(plan: BakePlan) -> dict:
    """The bake's report dict (the keys were committed by its job)."""
    obj, result = plan.obj, plan.result
    return {
        "shape_keys_before": plan.shape_keys_before,
        "shape_keys_after": _shape_key_count(obj),
        "baked_frames": len(baked_keys(obj)),
        "frames": list(result.frames),
        "replaced_keys": result.replaced_keys,
        "active_user_keys": result.active_user_keys,
        "disabled_modifiers": list(result.disabled_modifiers),
        "shared_with": list(result.shared_with),  # linked duplicates have the keys too
        "resting_armatures": list(result.resting_armatures),
        "settings": plan.settings,
    }


class VBLEND_OT_bake_shape_keys(verbs.VerbJobOperator, bpy.types.Operator):
    """Bake each frame's armature deformation into a shape key, keyed for playback (Esc cancels)"""

    bl_idname = "vblend.bake_shape_keys"
    bl_label = "Bake Shape Keys"
    bl_options = {"REGISTER", "UNDO"}
    job_status = "Baking shape keys"
    job_cancelled = "Bake cancelled: shape keys, animation and modifiers are as they were."
    # Its properties come from the verb's options (below; `verbs.add_option_properties`).

    poll = mesh_poll()

    def reported(self, context, plan: BakePlan, _report: dict) -> set[str]:
        result = plan.result
        warn = result.active_user_keys or result.shared_with or result.resting_armatures
        self.report({"WARNING"} if warn else {"INFO"}, result.summary())
        return {"FINISHED"}


verbs.declare(
    verbs.Verb(
        "bake_shape_keys",
        "Bake Shape Keys",
        "SHAPEKEY_DATA",
        settings=dict(verbs.FRAME_SETTINGS),
        menus={"panel": 50, "shape_key": 10},
        cli="bake",
        help="bake the armature deformation into shape keys (vblend.bake_shape_keys)",
        options=(
            FRAMES.variant(cli_help="frames to bake (default: the armature's action; else the scene's)"),
            Option(
                "disable_modifier",
                "bool",
                "Turn Off Armature",
                "Turn the Armature modifiers off in viewport and render after baking (never deletes them)",
                default=False,
                cli_help="turn the Armature modifiers off after baking (never deletes them)",
            ),
        ),
        plan=plan_bake,
        apply=apply_bake,
        summary=lambda plan, report: plan.result.summary(),
        changes_file=True,
    )
)

classes = (VBLEND_OT_bake_shape_keys,)
