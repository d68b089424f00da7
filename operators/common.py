"""What every vblend operator shares: error reporting, frame ranges, JSON reports."""

from __future__ import annotations

import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress

import bpy
import numpy as np

from ..vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError, VBlendError
from ..vblend_addon.reports import stamped_report
from . import files

__all__ = ["viewport_disabled", "uses_action_range", "heat_colors", "show_color_attribute", "guarded", "report", "ui_message", "short_path", "MESSAGE_BYTES", "PATH_BYTES", "NAME_BYTES", "require_memory", "restored_frame", "require_free_attribute_names", "write_json_report", "command_line_run", "in_command_line_run"]


def uses_action_range(operator) -> bool:
    """Whether an operator with a frames option (`options.FRAMES`: ``use_action_range``, ``frame_*``) takes the action's range.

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
        report(operator, {"ERROR"}, str(error))
        return {"CANCELLED"}


# --- Messages in Blender's UI ---------------------------------------------------------------------
# bpy.ops keeps 200 bytes of a poll message ("Operator bpy.ops.%.200s.poll() %.200s" in
# bpy_operator.cc, 4.2 to 5.0), cutting mid-character too, and the status bar shows a report on
# one line: a long path would push out what to do. The command line's messages keep their paths.

MESSAGE_BYTES = 199  # what a poll message may take (UTF-8)
PATH_BYTES = 60  # what a path shortened to fit a message keeps at least (UTF-8)
_ELLIPSIS = "..."
NAME_BYTES = 40  # what a name shortened to fit a poll message keeps at least (UTF-8)
_ELLIPSIS_BYTES = 3
# A quoted name or path in a message (vblend quotes every one it gives): the quote opens after a
# space or '(' and closes before a space or punctuation, so "Outliner's" opens none.
_QUOTED = re.compile(r"(?<![^\s(])'([^'\n]+)'(?=[\s:;,.)]|$)")


def _utf8_len(text: str) -> int:
    return len(text.encode("utf-8"))


def _start_within(text: str, budget: int) -> str:
    """The longest start of ``text`` of at most ``budget`` UTF-8 bytes, cut between characters."""
    return text.encode("utf-8")[: max(budget, 0)].decode("utf-8", errors="ignore")


def _end_within(text: str, budget: int) -> str:
    """The longest end of ``text`` of at most ``budget`` UTF-8 bytes, cut between characters."""
    encoded = text.encode("utf-8")
    return encoded[len(encoded) - max(min(budget, len(encoded)), 0) :].decode("utf-8", errors="ignore")


def _middle_cut(text: str, budget: int) -> str:
    """``text`` in at most ``budget`` UTF-8 bytes: its start, '...', its end (a file name keeps its extension)."""
    if _utf8_len(text) <= budget:
        return text
    room = budget - _ELLIPSIS_BYTES
    end = _end_within(text, room // 2)
    return _start_within(text, room - _utf8_len(end)) + _ELLIPSIS + end


def short_path(path: str, budget: int = PATH_BYTES) -> str:
    """``path`` in at most ``budget`` UTF-8 bytes: its first folders, '...' and its file name.

    '/studio/projects/.../rig_v012.blend'; as it is when it fits. Cut between
    characters, measured in bytes (a non-ASCII name takes 2 to 4 bytes a
    character). A file name too long by itself keeps its start and its end.
    """
    if _utf8_len(path) <= budget:
        return path
    cut = max(path.rfind("/"), path.rfind("\\"))
    if cut < 0:
        return _middle_cut(path, budget)
    head, separator, name = path[:cut], path[cut], path[cut + 1 :]
    tail = f"{_ELLIPSIS}{separator}"
    room = budget - _utf8_len(tail) - _utf8_len(name)
    if room < 0:  # the name alone does not fit: keep the path's root and the name's ends
        root = head[: head.find(separator) + 1] if separator in head else ""
        return root + tail + _middle_cut(name, budget - _utf8_len(root + tail))
    start = _start_within(head, room)  # never all of head: the path would fit
    return start[: start.rfind(separator) + 1] + tail + name  # whole folders, ending in the separator


def _is_path(quoted: str) -> bool:
    return "/" in quoted or "\\" in quoted


def _shorten_longest(text: str, paths: bool, floor: int) -> str | None:
    """``text`` with its longest quoted path (or name) over ``floor`` bytes shortened as far as it needs; None if none."""
    found = [m for m in _QUOTED.finditer(text) if _is_path(m.group(1)) == paths and _utf8_len(m.group(1)) > floor]
    if not found:
        return None
    longest = max(found, key=lambda m: _utf8_len(m.group(1)))
    quoted = longest.group(1)
    budget = max(floor, _utf8_len(quoted) - (_utf8_len(text) - MESSAGE_BYTES))
    shorter = short_path(quoted, budget) if paths else _middle_cut(quoted, budget)
    if _utf8_len(shorter) >= _utf8_len(quoted):
        return None
    return text[: longest.start(1)] + shorter + text[longest.end(1) :]


def ui_message(text: str, cut: bool = False) -> str:
    """``text`` as Blender's UI shows it: in MESSAGE_BYTES, its longest paths shortened first (`short_path`).

    A text that fits is as it is. Paths are shortened, longest first, only
    as far as needed and to no less than PATH_BYTES. cut : a poll message
    still too long has its longest names shortened in the middle too (to no
    less than NAME_BYTES), and is at last cut at MESSAGE_BYTES between
    characters, ending '...'. Messages put what to do before the names and
    paths, so what is cut is detail.
    """
    for paths, floor in ((True, PATH_BYTES), (False, NAME_BYTES)) if cut else ((True, PATH_BYTES),):
        while _utf8_len(text) > MESSAGE_BYTES:
            shorter = _shorten_longest(text, paths, floor)
            if shorter is None:
                break
            text = shorter
    if cut and _utf8_len(text) > MESSAGE_BYTES:
        text = _start_within(text, MESSAGE_BYTES - _ELLIPSIS_BYTES) + _ELLIPSIS
    return text


def report(operator: bpy.types.Operator, level: set[str], message: str) -> None:
    """``operator.report`` with a long message's paths shortened (`ui_message`): the status bar shows one line.

    Not cut: the Info editor shows a report whole.
    """
    operator.report(level, ui_message(message))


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


# A command-line run has no panel: what only serves one (the live weight counts) stays off meanwhile.
_command_line_runs = 0


@contextmanager
def command_line_run() -> Iterator[None]:
    """The CLI's run of a command (cli.main): `in_command_line_run` is true inside."""
    global _command_line_runs
    _command_line_runs += 1
    try:
        yield
    finally:
        _command_line_runs -= 1


def in_command_line_run() -> bool:
    return _command_line_runs > 0
