"""Every file vblend writes goes through here: atomic, never a partial file, never over a file not asked for.

A write goes to a temporary file in the target's own folder (so the final
rename stays on one file system), is flushed and fsync'ed, and only then takes
the target's name:

- ``overwrite=True``: ``os.replace`` -- readers see the old file or the new
  one, never half of one;
- ``overwrite=False``: ``os.link(tmp, target)``, which fails when the name
  exists, so of two writers racing for one new path exactly one wins and the
  other gets OutputPathError "already exists".

Whatever fails (a full disk, EFBIG under a file-size limit, a check of the
finished file, an exception in the producer) removes the temporary file and
leaves the previous target untouched. A symlinked target is resolved first,
so the file it points to is replaced and the link stays.

No bulk Blender data here; bpy is used only for ``//`` (blend-relative) paths.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import BinaryIO

import bpy

from ..vblend_addon.errors import OutputPathError

__all__ = [
    "absolute_path",
    "resolve_path",
    "atomic_writer",
    "write_bytes",
    "write_text",
    "write_json",
    "write_via",
    "TEMP_PREFIX",
]

# Temporary files start with this, so a reader (and a test) can tell them apart.
TEMP_PREFIX = ".vblend-tmp-"


def absolute_path(path: str) -> str:
    """The absolute path of ``path``; ``//`` is the open .blend's folder.

    OutputPathError for ``//`` when the open file was never saved: Blender
    would silently make it relative to the working folder.
    """
    if path.startswith("//") and not bpy.data.filepath:
        raise OutputPathError(
            f"'{path}' is relative to the .blend's folder ('//'), but the open file has never been saved: "
            "give an absolute path or save the file first."
        )
    return os.path.abspath(bpy.path.abspath(path))


def resolve_path(path: str) -> str:
    """``absolute_path(path)`` with symlinks resolved."""
    return os.path.realpath(absolute_path(path))


def _reason(error: OSError) -> str:
    return error.strerror or str(error)


def _require_regular_or_new(target: str) -> None:
    """A FIFO, socket or device at the target would be replaced by a plain file (a reader of the FIFO hangs)."""
    try:
        mode = os.stat(target).st_mode
    except OSError:
        return
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
        raise OutputPathError(f"Cannot write '{target}': it is {kind}; vblend writes only regular files.")


def _new_temp(target: str, suffix: str) -> tuple[int, str]:
    _require_regular_or_new(target)
    folder = os.path.dirname(target)
    try:
        return tempfile.mkstemp(dir=folder, prefix=TEMP_PREFIX + os.path.basename(target)[:40] + ".", suffix=suffix)
    except OSError as error:
        raise OutputPathError(
            f"Cannot write '{target}': {_reason(error)} (every write goes to a new temporary file in "
            f"'{folder}' first, and that folder does not allow one)."
        ) from error


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def write_all(fd: int, data: bytes) -> None:
    """Write every byte to ``fd`` (os.write may take fewer); OSError on a failure."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.EIO, "short write")
        view = view[written:]


def _file_mode(target: str) -> int:
    """The mode a plain ``open(target, 'w')`` would give: the existing file's, else 0o666 less the umask."""
    try:
        return os.stat(target).st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()


def _umask() -> int:
    """The process's umask, read without setting it where the system allows (Linux 4.7+):
    os.umask(0) changes it for every thread for a moment, and a file another thread creates
    then would be world-writable."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _fsync_folder(folder: str) -> None:
    """Make the rename itself durable; some file systems cannot open a folder, which is fine."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _commit(temp: str, target: str, overwrite: bool) -> None:
    """Give the finished temporary file the target's name (see the module docstring); removes ``temp``."""
    try:
        os.chmod(temp, _file_mode(target))
        if overwrite:
            os.replace(temp, target)
        else:
            _link_exclusive(temp, target)
    except FileExistsError as error:
        raise OutputPathError(f"'{target}' already exists: turn on Overwrite (--overwrite on the command line) to replace it.") from error
    except OSError as error:
        raise OutputPathError(f"Cannot write '{target}': {_reason(error)}.") from error
    finally:
        _remove(temp)
    _fsync_folder(os.path.dirname(target))


def _link_exclusive(temp: str, target: str) -> None:
    try:
        os.link(temp, target)
    except OSError as error:
        if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
            raise
        # No hard links here (FAT, some network shares): claim the name exclusively, then fill it.
        os.close(os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.replace(temp, target)


def _rotate_backups(target: str, versions: int) -> None:
    """``target`` -> ``target1`` (``target1`` -> ``target2`` ...), leaving ``target`` itself in place."""
    for i in range(versions - 1, 0, -1):
        if os.path.exists(f"{target}{i}"):
            os.replace(f"{target}{i}", f"{target}{i + 1}")
    fd, copy = _new_temp(target + "1", "")
    os.close(fd)
    try:
        os.unlink(copy)
        try:
            os.link(target, copy)
        except OSError:
            shutil.copy2(target, copy)
        os.replace(copy, target + "1")
    finally:
        _remove(copy)


@contextmanager
def _removed_on_failure(temp: str, target: str) -> Iterator[None]:
    """Whatever fails inside (Ctrl-C included) removes ``temp``; an OSError becomes OutputPathError naming ``target``."""
    try:
        yield
    except OSError as error:
        _remove(temp)
        raise OutputPathError(f"Cannot write '{target}': {_reason(error)}.") from error
    except BaseException:
        _remove(temp)
        raise


@contextmanager
def atomic_writer(path: str, *, overwrite: bool = True, suffix: str = "") -> Iterator[BinaryIO]:
    """An open binary handle on a temporary file that becomes ``path`` when the block ends without error.

    OutputPathError when the target cannot be written or (``overwrite=False``)
    already exists; any failure inside the block removes the temporary file.
    """
    target = resolve_path(path)
    fd, temp = _new_temp(target, suffix)
    with _removed_on_failure(temp, target):
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
    _commit(temp, target, overwrite)


def write_bytes(path: str, data: bytes, *, overwrite: bool = True) -> str:
    """Write ``data`` atomically; returns the absolute target path."""
    with atomic_writer(path, overwrite=overwrite) as handle:
        handle.write(data)
    return resolve_path(path)


def write_text(path: str, text: str, *, overwrite: bool = True) -> str:
    """Write ``text`` as UTF-8 atomically; returns the absolute target path."""
    return write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_json(path: str, payload, *, overwrite: bool = True, indent: int | None = 2) -> str:
    """Write ``payload`` as strict JSON (no NaN/Infinity: ValueError before anything is written).

    numpy arrays and scalars are written as lists and numbers.
    """
    text = json.dumps(payload, indent=indent, allow_nan=False, default=json_default) + "\n"
    return write_text(path, text, overwrite=overwrite)


def json_default(value):
    """``json.dumps(default=...)`` for numpy arrays and scalars."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def write_via(
    path: str,
    produce: Callable[[str], None],
    *,
    suffix: str = "",
    overwrite: bool = True,
    check: Callable[[str], None] | None = None,
    backup: int = 0,
) -> str:
    """Let ``produce(temp_path)`` write a file (Blender's exporters, save_as_mainfile), then commit it.

    ``temp_path`` is in the target's folder and ends in ``suffix`` (exporters
    that add their own suffix then add none). ``check(temp_path)`` may raise to
    refuse the finished file. ``backup`` > 0 keeps that many numbered earlier
    versions (``name1`` newest), as Blender's save does with .blend1, .blend2.
    Returns the absolute target path.
    """
    target = resolve_path(path)
    fd, temp = _new_temp(target, suffix)
    os.close(fd)
    # The name is ours (random); free it, or Blender's save backs the empty file up as <temp>1.
    os.unlink(temp)
    with _removed_on_failure(temp, target):
        produce(temp)
        if not os.path.isfile(temp) or os.path.getsize(temp) == 0:
            raise OutputPathError(f"Nothing was written for '{target}'.")
        with open(temp, "rb+") as handle:
            os.fsync(handle.fileno())
        if check is not None:
            check(temp)
        if backup > 0 and overwrite and os.path.isfile(target):
            _rotate_backups(target, backup)
    _commit(temp, target, overwrite)
    return target
