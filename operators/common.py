"""What every vblend operator shares: error reporting, frame ranges, JSON reports."""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress

import bpy
import numpy as np
from bpy.props import IntProperty

from ..vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError, VBlendError
from ..vblend_addon.reports import stamped_report
from . import files

__all__ = ["viewport_disabled", "FrameRangeProperties", "uses_action_range", "heat_colors", "show_color_attribute", "guarded", "frame_range", "MINAFRAME", "MAXFRAME", "require_memory", "restored_frame", "require_free_attribute_names", "action_frame_range", "write_json_report"]


class FrameRangeProperties:
    """The explicit frame range shared by the operators (and the settings) that step through frames."""

    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)
    frame_step: IntProperty(name="Step", default=1, min=1)


def uses_action_range(operator) -> bool:
    """Whether an operator with FrameRangeProperties and ``use_action_range`` takes the action's range.

    Action Range set (a panel button, the redo panel, a script): as set. Not
    set: a script that gives frame_start or frame_end gets that range, else
    the action's range applies (the property's default).
    """
    props = getattr(operator, "properties", None)
    if props is None:  # the command line's values: --frames sets use_action_range itself
        return operator.use_action_range
    if props.is_property_set("use_action_range"):
        return operator.use_action_range
    if props.is_property_set("frame_start") or props.is_property_set("frame_end"):
        return False
    return operator.use_action_range


def guarded(operator: bpy.types.Operator, work) -> set[str]:
    """Run ``work()``; a VBlendError becomes an ERROR report and {'CANCELLED'}.

    Only vblend's own errors are caught: anything else is a bug and propagates.
    """
    try:
        return work()
    except VBlendError as error:
        operator.report({"ERROR"}, str(error))
        return {"CANCELLED"}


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


def require_no_time_remapping(scene: bpy.types.Scene, operator: str) -> None:
    """UnsupportedFeatureError naming the scene's Time Stretching when it is on.

    Blender then evaluates frame f's animation at ``f * old / new``, the baked keys' own value
    F-Curves included: a key baked at frame f would play back at another frame than its pose's.
    """
    old, new = scene.render.frame_map_old, scene.render.frame_map_new
    if old != new:
        raise UnsupportedFeatureError(
            f"Scene '{scene.name}' uses Time Stretching (Output Properties > Frame Range: Old {old}, New {new}): "
            f"Blender evaluates frame f's animation at f x {old} / {new}, the baked keys' own values included, so "
            f"the keys would play back at other frames than their poses'; {operator} needs Old and New equal."
        )


def require_memory(operator: str, what: str, nbytes: int) -> None:
    """InvalidRigError naming ``what`` when it needs more bytes than this machine's physical memory.

    Checked before allocating, so that a huge frame range is refused instead
    of running the machine out of memory. Where the total is unknown
    (sysconf missing), nothing is refused.
    """
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return
    if total > 0 and nbytes > total:
        raise InvalidRigError(
            f"{operator}: {what} would need {nbytes / 2**30:.1f} GiB, more than this machine's "
            f"{total / 2**30:.1f} GiB of memory: give a shorter frame range or a larger step."
        )


@contextmanager
def viewport_disabled(obj: bpy.types.Object, modifier_names) -> Iterator[None]:
    """Turn these modifiers off in the viewport for the duration, then back on, whatever happens."""
    turned_off = []
    try:
        for name in modifier_names:
            mod = obj.modifiers[name]
            if mod.show_viewport:
                mod.show_viewport = False
                turned_off.append(mod)
        yield
    finally:
        for mod in turned_off:
            mod.show_viewport = True


def require_free_attribute_names(obj: bpy.types.Object, names: Iterable[str], operator: str) -> None:
    """InvalidRigError when a vertex group has the name of an attribute ``operator`` is about to write.

    A mesh cannot hold an attribute and a vertex group of one name: Blender
    refuses to create the attribute.
    """
    for name in names:
        if obj.vertex_groups.get(name) is not None:
            raise InvalidRigError(
                f"Mesh '{obj.name}' has a vertex group named '{name}', the name of an attribute {operator} "
                "writes, and Blender cannot hold both: rename the group."
            )


def traceback_error_line(text: str) -> str:
    """A Python traceback in a Blender operator's error as its exception's own line; other text as it is.

    An operator written in Python that fails (an importer's or exporter's own bug, a full disk)
    reports "Python: Traceback ...", indented frames, "IndexError: ...", "Location: .../ops.py:109".
    """
    if "Traceback (most recent call last)" not in text:
        return text
    said = [
        line.strip()
        for line in text.splitlines()
        if line.strip() and not line[:1].isspace() and not line.startswith(("Location:", "Python: Traceback", "Traceback"))
    ]
    return said[-1] if said else text


@contextmanager
def stderr_kept_on_success() -> Iterator[None]:
    """Hold back what a Blender importer or exporter prints on stderr; pass it on only if it succeeds.

    Blender's FBX importer prints its own traceback for a corrupt file, and the glTF exporter
    its traceback on a full disk or an interrupt, before failing; the reason is in the error
    vblend reports, so the traceback is dropped.
    """
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    try:
        held_file = tempfile.TemporaryFile()
    except OSError:  # a full temp folder: let it print as it would
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with held_file as held:
        os.dup2(held.fileno(), fd)
        succeeded = False
        try:
            yield
            succeeded = True
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            if succeeded:
                held.seek(0)
                with suppress(OSError):
                    files.write_all(fd, held.read())


@contextmanager
def restored_frame(scene: bpy.types.Scene) -> Iterator[Callable[[], None]]:
    """Put the scene's current frame (and subframe) back afterwards, whatever happens.

    Yields a function that puts it back early: the bake calls it before it
    adds its keys, when the frame change is cheap (Blender then evaluates the
    mesh with the new keys on the next redraw, as after its own apply loop).
    The exit then changes nothing, unless the frame moved again.
    """
    frame, subframe = scene.frame_current, scene.frame_subframe
    restored = False

    def restore() -> None:
        nonlocal restored
        scene.frame_set(frame, subframe=subframe)
        restored = True

    try:
        yield restore
    finally:
        if not restored or (scene.frame_current, scene.frame_subframe) != (frame, subframe):
            scene.frame_set(frame, subframe=subframe)


def write_json_report(path: str, payload: dict, name: str) -> str:
    """Write report ``name`` (stamped with its schema: vblend_addon/reports.py) to the path the user named, atomically; returns the absolute path.

    The path must end in .json (so a typo cannot replace the .blend or an
    export); an earlier report there is replaced whole or not at all
    (operators/files.py).
    """
    document = stamped_report(name, payload)
    target = files.resolve_path(path)
    if not target.lower().endswith(".json"):
        raise OutputPathError(f"Report path '{target}' does not end in .json: vblend writes reports only to .json files.")
    directory = os.path.dirname(target)
    if not os.path.isdir(directory):
        raise OutputPathError(f"Report folder '{directory}' does not exist.")
    if os.path.isdir(target):
        raise OutputPathError(f"Report path '{target}' is a folder, not a file.")
    if os.path.exists(target) and not os.access(target, os.W_OK):
        raise OutputPathError(f"Cannot write report '{target}': the file is read-only.")
    return files.write_json(target, document)


def heat_colors(amount: np.ndarray) -> np.ndarray:
    """(V,) float, 0 = no error, 1 = worst -> (V, 4) float32 linear RGBA, blue to green to red."""
    t = np.clip(np.nan_to_num(np.asarray(amount, np.float64), nan=1.0), 0.0, 1.0).astype(np.float32)
    return np.stack([t, 1.0 - np.abs(2.0 * t - 1.0), 1.0 - t, np.ones_like(t)], axis=1).astype(np.float32)


def show_color_attribute(context) -> None:
    """Make the 3D Views of the current screen show the active color attribute (no-op headless)."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type != "VIEW_3D":
            continue
        for space in area.spaces:
            if space.type == "VIEW_3D":
                space.shading.color_type = "VERTEX"  # shown as "Attribute" in the UI
