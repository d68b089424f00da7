"""Input files for the command line: what a FILE argument may be, how it loads, and saving the result.

FILE may be .blend (opened with Python auto-execution off and without its UI),
.glb/.gltf or .fbx (imported with Blender's bundled importers into an empty
file), or a folder or glob (its supported files, sorted).
"""

from __future__ import annotations

import glob
import os
import re

import bpy

from ...vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError
from .. import files
from ..common import stderr_kept_on_success, traceback_error_line
from ..rig import deformed_meshes, require_present

__all__ = [
    "INPUT_SUFFIXES",
    "load_input",
    "expand_inputs",
    "targets",
    "blend_file_version",
    "require_save_version",
    "require_save_folder",
    "leave_edit_mode",
    "save_blend",
    "operator_message",
]

INPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".fbx")


def expand_inputs(arguments: list[str]) -> list[str]:
    """The files the FILE arguments name: a folder gives its supported files, a glob its matches, sorted.

    A file is kept as given (a missing or unsupported one is refused when it
    loads, with its own JSON line); a folder or glob that matches nothing
    supported is kept as given too, so it gets a line saying so.
    """
    expanded: list[str] = []
    for argument in arguments:
        if os.path.isdir(argument):
            found = sorted(
                os.path.join(argument, name)
                for name in os.listdir(argument)
                if name.lower().endswith(INPUT_SUFFIXES) and os.path.isfile(os.path.join(argument, name))
            )
        elif glob.has_magic(argument) and not os.path.exists(argument):
            found = sorted(path for path in glob.glob(argument) if path.lower().endswith(INPUT_SUFFIXES) and os.path.isfile(path))
        else:
            expanded.append(argument)
            continue
        expanded.extend(found or [argument])
    return expanded


def load_input(path: str) -> None:
    """Make ``path`` the current file: open a .blend (no scripts, no UI) or import a glTF/FBX into an empty file."""
    suffix = os.path.splitext(path)[1].lower()
    if os.path.isdir(path):
        raise InvalidRigError(f"Input '{path}' is a folder with no {', '.join(INPUT_SUFFIXES)} file in it.")
    if suffix not in INPUT_SUFFIXES:
        raise UnsupportedFeatureError(f"Input '{path}': unsupported file type '{suffix}'; vblend reads {', '.join(INPUT_SUFFIXES)}.")
    if not os.path.isfile(path):
        if os.path.exists(path):  # a FIFO, socket or device: Blender reads files
            raise InvalidRigError(f"Input '{path}' is not a regular file.")
        raise InvalidRigError(f"Input '{path}' does not exist.")
    if os.path.getsize(path) == 0:
        # Blender's own messages for it mislead ("ASCII FBX files are not supported").
        raise InvalidRigError(f"Input '{path}' is empty (0 bytes).")
    absolute = os.path.abspath(path)
    try:
        if suffix == ".blend":
            bpy.ops.wm.open_mainfile(filepath=absolute, load_ui=False, use_scripts=False)
        else:
            bpy.ops.wm.read_homefile(use_empty=True)
            with stderr_kept_on_success():
                if suffix == ".fbx":
                    bpy.ops.import_scene.fbx(filepath=absolute)
                else:
                    bpy.ops.import_scene.gltf(filepath=absolute)
    except RuntimeError as error:
        raise InvalidRigError(f"Cannot read '{path}': {operator_message(error)}") from None


def targets(scene, names: list[str] | None) -> list:
    if names:
        targets = []
        for name in dict.fromkeys(names):  # --object A --object A: A once (twice would limit or bake it twice)
            obj = scene.objects.get(name)
            if obj is None:
                raise InvalidRigError(f"No object named '{name}' in scene '{scene.name}'.")
            require_present(obj)
            targets.append(obj)
        return targets
    targets = deformed_meshes(scene)
    if not targets:
        # A linked mesh whose library file is gone is only an Empty placeholder: say so.
        for obj in scene.objects:
            require_present(obj)
        raise InvalidRigError(f"Scene '{scene.name}' has no mesh deformed by an armature.")
    return targets


def operator_message(error: RuntimeError) -> str:
    """A Blender operator's error as one line: without Blender's 'Error: ' prefix and, when an
    operator written in Python failed (an importer's own bug), its exception's line, not the traceback."""
    text = str(error).strip()
    for prefix in ("Error: ", "Warning: "):
        if text.startswith(prefix):
            text = text[len(prefix) :]
    return traceback_error_line(text)


def blend_file_version(path: str) -> int | None:
    """The Blender version in a .blend's header (500 for 5.0), read through gzip or zstd; None if unreadable.

    bpy.data.version does not say it (measured: a header of 9.0 read as 5.0).
    """
    import gzip

    try:
        with open(path, "rb") as handle:
            head = handle.read(4)
            handle.seek(0)
            if head[:2] == b"\x1f\x8b":
                data = gzip.GzipFile(fileobj=handle).read(32)
            elif head == b"\x28\xb5\x2f\xfd":
                try:
                    import zstandard
                except ImportError:
                    return None
                data = zstandard.ZstdDecompressor().stream_reader(handle).read(32)
            else:
                data = handle.read(32)
    except (OSError, EOFError, ValueError):
        return None
    # "BLENDER-v279" (pointer size, endianness, 3 digits) or "BLENDER17-01v0500" (as _blendfile_header reads them).
    match = re.match(rb"BLENDER(?:[-_][vV]([0-9]{3})|[0-9]{2}-[0-9]{2}[vV]([0-9]{4}))", data)
    return int(match.group(1) or match.group(2)) if match else None


def require_save_version(path: str, upgrade: bool = False) -> None:
    """--save writes the file in this version's format: refused for a file from a newer Blender (what this one
    cannot read is lost) and, unless ``upgrade`` (--upgrade-file), from an older one (it may no longer read it)."""
    version = blend_file_version(path)
    this = bpy.app.version[0] * 100 + bpy.app.version[1]
    this_text = f"{bpy.app.version[0]}.{bpy.app.version[1]}"
    if version is not None and version > this:
        raise InvalidRigError(
            f"--save: '{path}' was written by Blender {version // 100}.{version % 100}, newer than this Blender "
            f"{this_text}; saving it here would drop what this version cannot read. "
            "Nothing was changed: run without --save, or with that Blender."
        )
    if version is not None and version < this and not upgrade:
        raise InvalidRigError(
            f"--save: '{path}' was written by Blender {version // 100}.{version % 100}, older than this Blender "
            f"{this_text}; saving it here would rewrite it in Blender {this_text}'s format, which Blender "
            f"{version // 100}.{version % 100} may not read. Nothing was changed: run without --save, with "
            f"--save-as (a new file), or with --upgrade-file to rewrite it in {this_text}'s format."
        )


def require_save_folder(path: str) -> None:
    """--save of ``path``: refused before anything runs when its folder lets no file be renamed or removed."""
    try:
        files.require_replaceable(files.resolve_path(path))
    except OutputPathError as error:
        reason = str(error).removeprefix(f"Cannot write '{files.resolve_path(path)}': ").removesuffix("; nothing was written.")
        raise OutputPathError(f"Cannot save '{path}': {reason}; nothing was changed.") from None


def leave_edit_mode() -> list[str]:
    """Switch every object of a file saved in Edit (or another) mode to Object Mode; their names.

    A shell user cannot leave Edit Mode; the file on disk changes only with --save.
    """
    view_layer = bpy.context.view_layer
    busy = [o for o in bpy.data.objects if o.mode != "OBJECT"]
    if not busy:
        return []
    for _attempt in range(len(busy)):  # one call per mode in use (Edit of several meshes, Pose, ...)
        visible = [o for o in busy if o.mode != "OBJECT" and o.name in view_layer.objects]
        if not visible:
            break
        with bpy.context.temp_override(
            active_object=visible[0], object=visible[0], selected_objects=visible, selected_editable_objects=visible
        ):
            bpy.ops.object.mode_set(mode="OBJECT")
    still = [o.name for o in busy if o.mode != "OBJECT"]
    if still:
        raise InvalidRigError(f"Cannot switch {', '.join(repr(n) for n in still)} to Object Mode.")
    return [o.name for o in busy]


def check_saved_blend(path: str, expected_objects: set[str]) -> None:
    """OutputPathError unless ``path`` is a complete .blend that Blender reads back with the scene's objects.

    A truncated .blend lacks its DNA block (written last), so reading it fails.
    """
    try:
        with bpy.data.libraries.load(path) as (data_from, _data_to):
            found = set(data_from.objects)
    except (OSError, RuntimeError) as error:
        reason = str(error).strip().removeprefix("Error: ").strip()
        raise OutputPathError(f"the saved file does not read back ({reason})") from None
    missing = sorted(expected_objects - found)
    if missing:
        raise OutputPathError(f"the saved file lacks object(s) {', '.join(missing[:5])}")


def save_blend(path: str, overwrite: bool = True, backup: bool = True, remap_relative: bool = False) -> None:
    """Save the open file to ``path`` atomically: a copy written aside (operators/files.py), read back, then renamed.

    ``copy=True`` leaves bpy.data.filepath as it was; compression follows the
    file's own setting, as save_mainfile does. With ``backup`` Blender's
    numbered backup (.blend1) is made as save_mainfile would (--save); without
    ``overwrite`` an existing file is refused and of two racing writers one
    wins (--save-as). ``remap_relative`` (--save-as) rebases the ``//`` paths
    on the new file's folder, as Blender's Save As does; otherwise they stay as
    written, as Ctrl-S keeps them.
    """
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise OutputPathError(f"Cannot save '{path}': the file is read-only; nothing was changed.")
    expected = {o.name for o in bpy.data.objects if o.library is None}

    def produce(temp: str) -> None:
        try:
            # Blender rebases // paths on the folder of the name it writes to: with remap_relative that name is
            # in the target's own folder (files.write_via's in_target_folder); without it the paths stay as
            # written (the temporary file is in a private folder, and the opened path may be a symlink).
            bpy.ops.wm.save_as_mainfile(filepath=temp, copy=True, check_existing=False, relative_remap=remap_relative)
        except RuntimeError as error:
            raise OutputPathError(operator_message(error)) from None

    def check(temp: str) -> None:
        check_saved_blend(temp, expected)

    try:
        files.write_via(
            path,
            produce,
            suffix=".blend",
            check=check,
            overwrite=overwrite,
            backup=backup_versions() if backup else 0,
            in_target_folder=remap_relative,
        )
    except OutputPathError as error:
        reason = str(error).removeprefix(f"Cannot write '{files.resolve_path(path)}': ").rstrip(".")
        raise OutputPathError(f"Cannot save '{path}': {reason}; the file on disk is unchanged.") from None


def backup_versions() -> int:
    return int(getattr(bpy.context.preferences.filepaths, "save_version", 0))
