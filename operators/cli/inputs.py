"""Input files for the command line: what a FILE argument may be, how it loads, and saving the result.

FILE may be .blend (opened with Python auto-execution off and without its UI),
.glb/.gltf or .fbx (imported with Blender's bundled importers into an empty
file), or a folder or glob (its supported files, sorted).
"""

from __future__ import annotations

import glob
import json
import os
import re
import struct

import bpy

from ...vblend_addon.blend_file import BlendFileLayoutError, read_blend_header
from ...vblend_addon.errors import InvalidRigError, OutputPathError, UnsupportedFeatureError
from .. import files
from ..common import stderr_kept_on_success, traceback_error_line
from ..scene.discovery import deformed_meshes, driver_label
from ..scene.refusals import require_present

__all__ = [
    "INPUT_SUFFIXES",
    "load_input",
    "require_uris_inside",
    "require_drivers_ran",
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


def load_input(path: str, allow_outside_uris: bool = False, enable_autoexec: bool = False) -> None:
    """Make ``path`` the current file: open a .blend (no scripts, no UI) or import a glTF/FBX into an empty file.

    allow_outside_uris : import a glTF whose images or buffers name files outside its folder (`require_uris_inside`)
    enable_autoexec    : open a .blend with its scripts on (registered text blocks, Python drivers), as ``blender -y``
    """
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
    if suffix in (".gltf", ".glb") and not allow_outside_uris:
        require_uris_inside(path)  # before the importer opens anything
    try:
        if suffix == ".blend":
            bpy.ops.wm.open_mainfile(filepath=absolute, load_ui=False, use_scripts=enable_autoexec)
        else:
            bpy.ops.wm.read_homefile(use_empty=True)
            with stderr_kept_on_success():
                if suffix == ".fbx":
                    bpy.ops.import_scene.fbx(filepath=absolute)
                else:
                    bpy.ops.import_scene.gltf(filepath=absolute)
    except RuntimeError as error:
        raise InvalidRigError(f"Cannot read '{path}': {operator_message(error)}") from None


# A URI scheme (RFC 3986): "file:", "http:", and a Windows drive letter ("C:") reads as one too.
_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*:")


def gltf_json(path: str) -> dict | None:
    """The JSON of a .gltf, or of a .glb's first (JSON) chunk; None when it does not parse (the importer then says why)."""
    try:
        with open(path, "rb") as handle:
            content = handle.read()
    except OSError:
        return None
    if content[:4] == b"glTF":
        if len(content) < 20:
            return None
        length, kind = struct.unpack_from("<I4s", content, 12)
        if kind != b"JSON":
            return None
        content = content[20 : 20 + length]
    try:
        # json.loads of bytes takes UTF-8 with or without a BOM (and UTF-16/32): at least what the importer takes.
        found = json.loads(content)
    except (ValueError, RecursionError):
        return None
    return found if isinstance(found, dict) else None


_PERCENT_ESCAPE = re.compile(rb"%([0-9A-Fa-f]{2})")


def _percent_decoded(uri: str) -> str:
    """``uri`` with its %XX escapes decoded once as UTF-8 (bad bytes become U+FFFD), as urllib.parse.unquote does.

    Written here because the extension imports no urllib module at all (tests/blender/across/test_bad_input.py
    checks that it imports no network module).
    """
    raw = _PERCENT_ESCAPE.sub(lambda match: bytes([int(match.group(1), 16)]), uri.encode("utf-8", "surrogatepass"))
    return raw.decode("utf-8", "replace")


def _outside_reason(uri: str, folder: str) -> str | None:
    """Why the importer would read ``uri`` (an image's or buffer's) from outside ``folder``; None if it stays inside.

    The importer (io_scene_gltf2 io/com/path.py ``uri_to_path``) turns backslashes into '/', percent-decodes once,
    normalizes and joins with the file's folder: an absolute path, or '..' beyond the folder, leaves it. The raw
    and the decoded text are both checked, and a symlink inside the folder that points out of it leaves it too.
    """
    if uri.startswith("data:"):
        return None
    decoded = _percent_decoded(uri)
    for text in (uri, decoded):
        if "\\" in text:
            return "it has a backslash (a Windows folder separator)"
        if "\x00" in text:
            return "it has a NUL character"
        if _SCHEME.match(text):
            return f"it starts with a scheme or drive letter ('{_SCHEME.match(text).group(0)}'), not a relative path"
        if text.startswith("/"):
            return "it is an absolute path"
    inside = os.path.realpath(folder)
    target = os.path.realpath(os.path.join(inside, os.path.normpath(decoded)))
    if os.path.commonpath([inside, target]) != inside:
        return f"it resolves to '{target}', outside the file's folder '{inside}'"
    return None


def require_uris_inside(path: str) -> None:
    """InvalidRigError naming the first image or buffer URI of a glTF that leaves its folder.

    An untrusted .gltf could name a private file (an absolute path, '..', 'file:'), and the importer would read
    its bytes into the scene, where --save-as packs them into the output. data: URIs are fine.
    """
    document = gltf_json(path)
    if document is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    for kind in ("images", "buffers"):
        entries = document.get(kind)
        for index, entry in enumerate(entries if isinstance(entries, list) else []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if not isinstance(uri, str):
                continue
            reason = _outside_reason(uri, folder)
            if reason is not None:
                raise InvalidRigError(
                    f"Input '{path}': {kind[:-1]} {index} has URI '{uri}', which leaves the file's folder ({reason}); "
                    "an untrusted glTF could read a private file into the output this way, so nothing was imported. "
                    "Move the file into the glTF's folder, or pass --allow-outside-uris if you trust this file."
                )


def require_drivers_ran(drivers: list[dict], path: str | None, enable_autoexec: bool) -> str | None:
    """InvalidRigError naming the Python drivers that could not run because scripts were off; else a warning or None.

    drivers : `discovery.drivers_not_run` of the file just loaded (``path``; None: the file Blender opened)

    Verify would pass such a rig (Blender and vblend both see the stuck pose),
    but the pose is not the one the artist made, so every verb refuses it.
    vblend cannot tell which poses a driver reaches (through constraints,
    other objects), so any such driver of the file counts. With the file's
    scripts on (--enable-autoexec, or ``blender -y`` for the open file) a
    driver whose Python still fails is Blender's own result: named, not refused.
    """
    if not drivers:
        return None
    names = "; ".join(driver_label(d) for d in drivers[:5]) + (f"; and {len(drivers) - 5} more" if len(drivers) > 5 else "")
    count = f"{len(drivers)} Python driver{'s' if len(drivers) > 1 else ''}"
    where = f"'{path}'" if path is not None else "the open file"
    scripts_on = enable_autoexec if path is not None else not bpy.app.autoexec_fail
    if scripts_on:
        return f"{where}: {count} failed in Blender's own evaluation (Error in PyDriver), so the poses they drive keep their last value: {names}"
    how = (
        "pass --enable-autoexec to run the file's scripts, if you trust it (they run with your permissions)"
        if path is not None
        else "start Blender with -y (--enable-autoexec) to run the file's scripts, if you trust it"
    )
    raise InvalidRigError(
        f"{where}: {count} could not run, because the file's scripts are off (auto-run disabled): {names}. "
        f"What they drive keeps its last value, so the pose is not the one the artist made; nothing was run on "
        f"this file: {how}."
    )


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
    try:
        return read_blend_header(data).version
    except BlendFileLayoutError:
        return None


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
    """Switch every object of a file saved in Edit, Pose, Sculpt or a paint mode to Object Mode; their names.

    A shell user cannot leave a mode; the file on disk changes only with --save.
    ``mode_set`` leaves the view layer's active object whatever a context
    override names (bpy 5.0.1 left an armature in Pose Mode under
    ``temp_override(active_object=...)``), so each object is made active in
    turn; one call leaves every object sharing its mode (Edit Mode of several
    meshes, Pose Mode of several armatures). The active object, the selection
    and Disable in Viewports are put back afterwards.

    Pose Mode is left as it is on an object that this view layer does not hold
    (an excluded collection, another scene) or that cannot be edited (linked
    data): it changes nothing vblend reads, Blender deforms with the pose in
    either mode. Blender itself keeps no other mode on such objects when it
    opens a file.
    """
    view_layer = bpy.context.view_layer
    busy = [o for o in bpy.data.objects if o.mode != "OBJECT"]
    if not busy:
        return []
    active = view_layer.objects.active
    selected = {o.as_pointer(): o.select_get() for o in view_layer.objects}
    switched = []
    try:
        for obj in busy:
            if obj.mode == "OBJECT":  # left with an earlier one (several meshes in Edit Mode)
                switched.append(obj.name)
            else:
                if _leave_mode(obj, view_layer):
                    switched.append(obj.name)
    finally:
        view_layer.objects.active = active
        for obj in view_layer.objects:
            if obj.select_get() != selected.get(obj.as_pointer(), False):
                obj.select_set(selected.get(obj.as_pointer(), False))
    return switched


def _leave_mode(obj: bpy.types.Object, view_layer: bpy.types.ViewLayer) -> bool:
    """Switch ``obj`` (and the objects sharing its mode) to Object Mode; False for a Pose Mode it keeps.

    InvalidRigError naming the object and its mode when that mode cannot be left here.
    """
    mode = obj.mode
    if obj.as_pointer() not in {o.as_pointer() for o in view_layer.objects}:
        if mode == "POSE":
            return False
        raise InvalidRigError(
            f"Object '{obj.name}' is in {_MODE_NAMES.get(mode, mode)} outside view layer '{view_layer.name}' "
            "(an excluded collection or another scene), where vblend cannot leave it: open the file in Blender "
            "and switch it to Object Mode."
        )
    # mode_set refuses an object disabled in viewports ("Cannot edit hidden object"); linked ones stay as they are.
    reveal = obj.hide_viewport and obj.library is None
    try:
        if reveal:
            obj.hide_viewport = False
        view_layer.objects.active = obj
        if not bpy.ops.object.mode_set.poll():
            if mode == "POSE":  # linked data: Pose Mode is all it can be in
                return False
            raise InvalidRigError(
                f"Object '{obj.name}' is in {_MODE_NAMES.get(mode, mode)} and Blender cannot switch it to Object Mode "
                "(linked or non-editable data): open the file in Blender and switch it."
            )
        bpy.ops.object.mode_set(mode="OBJECT")
    finally:
        if reveal:
            obj.hide_viewport = True
    if obj.mode != "OBJECT":
        raise InvalidRigError(f"Cannot switch '{obj.name}' from {_MODE_NAMES.get(mode, mode)} to Object Mode.")
    return True


# Object.mode as Blender's mode menu names it.
_MODE_NAMES = {
    "EDIT": "Edit Mode",
    "POSE": "Pose Mode",
    "SCULPT": "Sculpt Mode",
    "VERTEX_PAINT": "Vertex Paint",
    "WEIGHT_PAINT": "Weight Paint",
    "TEXTURE_PAINT": "Texture Paint",
    "PARTICLE_EDIT": "Particle Edit",
}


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
            raise OutputPathError(operator_message(error) + _room_left(os.path.dirname(temp))) from None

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


def _room_left(folder: str) -> str:
    """What may have cut a save short, as facts: little space left in ``folder``, a file-size limit.

    Blender's own message for a full disk or EFBIG names another error ("No such file or directory", measured
    with bpy 5.0.1), so the facts are added to it; nothing when neither applies.
    """
    facts = []
    try:
        status = os.statvfs(folder)
        free = status.f_bavail * status.f_frsize
        if free < 64 * 2**20:
            facts.append(f"its file system has {free / 2**20:.2f} MB free")
    except (OSError, AttributeError):  # (Windows has no statvfs)
        pass
    try:
        import resource

        largest = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if largest != resource.RLIM_INFINITY:
            facts.append(f"this process may write files of at most {largest} bytes (ulimit -f)")
    except (ImportError, OSError, ValueError):
        pass
    return f" ({'; '.join(facts)})" if facts else ""


def backup_versions() -> int:
    return int(getattr(bpy.context.preferences.filepaths, "save_version", 0))
