"""Every file vblend writes goes through here: atomic, never a partial file, never over a file not asked for.

A write goes to a temporary file in a private folder (mkdtemp, mode 700) made
in the target's own folder (so the final rename stays on one file system), is
flushed and fsync'ed, checked with lstat to be a plain file this user wrote,
and only then takes the target's name:

- ``overwrite=True``: ``os.replace`` -- readers see the old file or the new
  one, never half of one;
- ``overwrite=False``: ``os.link(tmp, target)``, which fails when the name
  exists, so of two writers racing for one new path exactly one wins and the
  other gets OutputPathError "already exists".

Nobody else can put a link in the private folder, so a shared output folder
(a group-writable team share) cannot redirect a write to a file outside it;
no temporary name is ever freed and used again. Whatever fails (a full disk,
EFBIG under a file-size limit, a check of the finished file, an exception in
the producer, Ctrl-C) removes the private folder and leaves the previous
target untouched. A folder that lets files be created but not renamed or
removed (append-only, chattr +a) is refused before anything is written. A
symlinked target is resolved first, so the file it points to is replaced and
the link stays. The target's folder is held open from the start, and the
final rename goes through that descriptor: a link put at the folder's name
meanwhile redirects nothing. A backup (``name1``) takes its name only after
the new file has, with Ctrl-C held for those few renames, so a write that
fails leaves every backup as it was.

No bulk Blender data here; bpy is used only for ``//`` (blend-relative) paths.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import shutil
import signal
import stat
import struct
import sys
import tempfile
import threading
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
    "write_set",
    "TEMP_PREFIX",
    "signals_held",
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


def temp_prefix(target: str) -> str:
    return TEMP_PREFIX + os.path.basename(target)[:40] + "."


# The name a file has in its private folder while it is produced ("<name>@" is Blender's during a save).
_STAGED = TEMP_PREFIX + "new"

_APPEND_ONLY = 0x20  # FS_APPEND_FL (linux/fs.h), chattr +a


def _folder_flags(folder: str) -> int:
    """The folder's inode flags (chattr, FS_IOC_GETFLAGS); 0 where the system cannot say."""
    if not sys.platform.startswith("linux"):
        return 0
    import array
    import fcntl

    request = (2 << 30) | (struct.calcsize("l") << 16) | (ord("f") << 8) | 1  # _IOR('f', 1, long)
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return 0
    try:
        flags = array.array("i", [0])  # the kernel writes an int
        fcntl.ioctl(fd, request, flags)
        return flags[0]
    except OSError:
        return 0
    finally:
        os.close(fd)


def require_replaceable(target: str) -> None:
    """OutputPathError when the target's folder is append-only (chattr +a), before anything is written there.

    Such a folder lets files be created but never renamed or removed: the
    temporary file every write starts with could neither become the target nor
    be cleaned up.
    """
    folder = os.path.dirname(target)
    if _folder_flags(folder) & _APPEND_ONLY:
        raise OutputPathError(
            f"Cannot write '{target}': its folder '{folder}' is append-only (chattr +a), so no file there can be "
            "renamed or removed, and every write goes to a temporary file in that folder first, then is renamed "
            "into place; nothing was written."
        )


class _Private:
    """A folder only this user may enter (mkdtemp: mode 700), made in the target's folder, where a file is produced.

    Nobody else can put a link in it. On Linux it is reached through its
    descriptor (``/proc/self/fd/N``), so renaming it away and putting another
    folder in its place changes nothing; elsewhere that is checked instead.
    Whatever it holds is checked with lstat before it takes the target's name.
    """

    def __init__(self, target: str):
        self.target = target
        folder = os.path.dirname(target)
        try:
            self.path = tempfile.mkdtemp(dir=folder, prefix=temp_prefix(target))
        except OSError as error:
            raise OutputPathError(
                f"Cannot write '{target}': {_reason(error)} (every write goes to a new temporary file in "
                f"'{folder}' first, and that folder does not allow one)."
            ) from error
        made = os.lstat(self.path)
        self.identity = (made.st_dev, made.st_ino)
        # The owner this file system gives what this process creates (a share may map every file to one user).
        self.owner = made.st_uid
        self.fd: int | None = None
        # The target's folder held open: the file takes its name there even if that folder is renamed away and a
        # link (to an input's folder) put at its name meanwhile.
        self.folder_fd: int | None = None
        self.base = self.path
        self._open_folder(folder)
        try:
            self.fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0))
        except OSError:  # Windows opens no folder
            return
        by_descriptor = f"/proc/self/fd/{self.fd}"
        if os.path.isdir(by_descriptor) and _identity(os.stat(by_descriptor)) == self.identity:
            self.base = by_descriptor

    def _open_folder(self, folder: str) -> None:
        """``self.folder_fd``: the target's folder, if it opens (not on Windows, nor a folder one may not read)
        and is the one the private folder was made in."""
        for mode in (os.O_RDONLY, getattr(os, "O_PATH", None)):  # O_PATH: a folder one may enter but not list
            try:
                folder_fd = os.open(folder, mode | getattr(os, "O_DIRECTORY", 0)) if mode is not None else None
                break
            except OSError:
                folder_fd = None
        if folder_fd is None:
            return
        try:
            same = _identity(os.lstat(os.path.basename(self.path), dir_fd=folder_fd)) == self.identity
        except (OSError, NotImplementedError):
            same = False
        if same:
            self.folder_fd = folder_fd
        else:
            os.close(folder_fd)

    def in_folder(self, name: str) -> dict:
        """``name`` (a name in the target's folder, or ``self.target``'s) as os functions' path and dir_fd arguments."""
        if self.folder_fd is None:
            return {"path": os.path.join(os.path.dirname(self.target), os.path.basename(name))}
        return {"path": os.path.basename(name), "dir_fd": self.folder_fd}

    def file(self, name: str) -> str:
        """The path of ``name`` in the folder (the one a producer is given)."""
        return os.path.join(self.base, name)

    def finished(self, name: str) -> None:
        """OutputPathError unless ``name`` is a plain file this user wrote (no link, no second name); fsync'ed, its mode set."""
        if self.base == self.path and _identity(os.lstat(self.path)) != self.identity:
            raise OutputPathError(f"Cannot write '{self.target}': its temporary folder was replaced while writing; nothing was written.")
        path = self.file(name)
        try:
            found = os.lstat(path)
        except FileNotFoundError:
            raise OutputPathError(f"Nothing was written for '{self.target}'.") from None
        if not _own_plain_file(found, self.owner):
            raise OutputPathError(
                f"Cannot write '{self.target}': its temporary file is not a plain file vblend wrote (a link, or "
                "another user's); nothing was written."
            )
        if found.st_size == 0:
            raise OutputPathError(f"Nothing was written for '{self.target}'.")
        fd = os.open(path, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0))
        try:
            if _identity(os.fstat(fd)) != _identity(found):
                raise OutputPathError(f"Cannot write '{self.target}': its temporary file changed while it was checked.")
            if hasattr(os, "fchmod"):
                os.fchmod(fd, _file_mode(self.target))
            else:
                os.chmod(path, _file_mode(self.target))
            os.fsync(fd)
        finally:
            os.close(fd)

    def _move(self, source: str, source_dir_fd: int | None, name: str, *, link: bool = False) -> None:
        """os.replace (or, with ``link``, os.link) of ``source`` to ``name`` in the target's folder (through its descriptor)."""
        into = self.in_folder(name)
        dir_fds = {"src_dir_fd": source_dir_fd, "dst_dir_fd": into.get("dir_fd")}
        if link:
            os.link(source, into["path"], **dir_fds)
        else:
            os.replace(source, into["path"], **dir_fds)

    def commit(self, name: str, overwrite: bool) -> None:
        """Give the finished file the target's name (see the module docstring)."""
        path = self.file(name)
        try:
            if overwrite:
                self._move(path, None, self.target)
            else:
                _link_exclusive(self, path)
        except FileExistsError as error:
            raise OutputPathError(
                f"'{self.target}' already exists: turn on Overwrite (--overwrite on the command line) to replace it."
            ) from error
        except OSError as error:
            raise OutputPathError(f"Cannot write '{self.target}': {_reason(error)}.") from error
        if self.folder_fd is not None:
            with contextlib.suppress(OSError):
                os.fsync(self.folder_fd)
        else:
            _fsync_folder(os.path.dirname(self.target))

    def remove(self) -> list[str]:
        """Remove the folder and what it holds; the paths that could not be removed."""
        left = []
        try:
            names = os.listdir(self.base)
        except OSError:
            names = []
        for name in names:
            try:
                os.unlink(self.file(name))
            except FileNotFoundError:
                pass
            except OSError:
                left.append(os.path.join(self.path, name))
        where = self.path
        if self.fd is not None:
            if self.base != self.path:
                with contextlib.suppress(OSError):
                    where = os.readlink(self.base)  # where it is now, if someone renamed it
            os.close(self.fd)
            self.fd = None
        if self.folder_fd is not None:
            os.close(self.folder_fd)
            self.folder_fd = None
        try:
            if _identity(os.lstat(where)) == self.identity:
                os.rmdir(where)
        except FileNotFoundError:
            pass
        except OSError:
            left.append(where)
        return left


def _identity(status: os.stat_result) -> tuple[int, int]:
    return status.st_dev, status.st_ino


def _own_plain_file(status: os.stat_result, owner: int) -> bool:
    """A regular file (not a link, a FIFO ...) of ``owner`` (the private folder's) with one name (not a hard
    link to someone's file)."""
    return stat.S_ISREG(status.st_mode) and status.st_nlink == 1 and status.st_uid == owner


@contextmanager
def _staged(target: str) -> Iterator[_Private]:
    """A private folder for one write, removed however the block ends (Ctrl-C included); an OSError becomes
    OutputPathError naming ``target``, and a failure says what could not be removed."""
    private = _Private(target)
    try:
        yield private
    except OSError as error:
        raise OutputPathError(f"Cannot write '{target}': {_reason(error)}.{_remains(private.remove())}") from error
    except OutputPathError as error:
        left = private.remove()
        if left:
            raise OutputPathError(f"{error}{_remains(left)}") from error
        raise
    except BaseException:
        private.remove()
        raise
    private.remove()


def _remains(left: list[str]) -> str:
    if not left:
        return ""
    return f" A temporary file remains, which its folder would not let vblend remove: {', '.join(repr(p) for p in left)}."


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


def _link_exclusive(private: _Private, temp: str) -> None:
    try:
        private._move(temp, None, private.target, link=True)
    except OSError as error:
        if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
            raise
        # No hard links here (FAT, some network shares): claim the name exclusively, then fill it.
        into = private.in_folder(private.target)
        os.close(os.open(into["path"], os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600, dir_fd=into.get("dir_fd")))
        private._move(temp, None, private.target)


_BACKUP = _STAGED + ".backup"


def _keep_previous(private: _Private) -> None:
    """The target as it is now, linked (else copied) into the private folder: what becomes ``target1``.

    Made there, where nobody can put a link first; it takes its name only once the new file has (_rotate_backups).
    """
    copy = private.file(_BACKUP)
    current = private.in_folder(private.target)
    try:
        os.link(current["path"], copy, src_dir_fd=current.get("dir_fd"))
    except OSError:
        shutil.copy2(private.target, copy)


def _rotate_backups(private: _Private, versions: int) -> None:
    """``target1`` -> ``target2`` ..., then the previous target (`_keep_previous`) -> ``target1``.

    Run only after the new file has the target's name: a write that fails leaves every backup as it was.
    """
    base = os.path.basename(private.target)
    for i in range(versions - 1, 0, -1):
        older = private.in_folder(f"{base}{i}")
        if _exists_at(older):
            private._move(older["path"], older.get("dir_fd"), f"{base}{i + 1}")
    private._move(private.file(_BACKUP), None, f"{base}1")


def _exists_at(where: dict) -> bool:
    try:
        os.lstat(where["path"], dir_fd=where.get("dir_fd"))
    except FileNotFoundError:
        return False
    return True


@contextmanager
def atomic_writer(path: str, *, overwrite: bool = True, suffix: str = "") -> Iterator[BinaryIO]:
    """An open binary handle on a temporary file that becomes ``path`` when the block ends without error.

    OutputPathError when the target cannot be written or (``overwrite=False``)
    already exists; any failure inside the block removes the temporary file.
    """
    target = resolve_path(path)
    _require_regular_or_new(target)
    require_replaceable(target)
    with _staged(target) as private:
        name = _STAGED + suffix
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
        with os.fdopen(os.open(private.file(name), flags, 0o600), "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        private.finished(name)
        private.commit(name, overwrite)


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
    in_target_folder: bool = False,
) -> str:
    """Let ``produce(temp_path)`` write a file (Blender's exporters, save_as_mainfile), then commit it.

    ``temp_path`` is in a private folder made in the target's folder (nobody
    else can put a link where the producer writes) and ends in ``suffix``
    (exporters that add their own suffix then add none). With
    ``in_target_folder`` it is a new random name in the target's folder itself,
    created by nobody before the producer (for a .blend saved with Blender's
    relative remap, which rebases ``//`` paths on the folder of the name it is
    given); the file is moved into the private folder as soon as it is written.
    ``check(temp_path)`` may raise to refuse the finished file. ``backup`` > 0
    keeps that many numbered earlier versions (``name1`` newest), as Blender's
    save does with .blend1, .blend2. Returns the absolute target path.
    """
    target = resolve_path(path)
    _require_regular_or_new(target)
    require_replaceable(target)
    with _staged(target) as private:
        name = _STAGED + suffix
        if in_target_folder:
            # The folder as the user named it (through a symlinked folder): Blender rebases // paths on it, and
            # reopens them from it. A target that is itself a link elsewhere: its real folder.
            given = os.path.dirname(absolute_path(path))
            folder = given if os.path.realpath(given) == os.path.dirname(target) else os.path.dirname(target)
            _produce_beside(private, produce, name, suffix, folder)
        else:
            produce(private.file(name))
        private.finished(name)
        if check is not None:
            check(private.file(name))
        keep = backup > 0 and overwrite and os.path.isfile(target)
        if keep:
            _keep_previous(private)
        with signals_held() if keep else contextlib.nullcontext():
            private.commit(name, overwrite)
            if keep:
                _rotate_backups(private, backup)
    return target


@contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP wait until the block ends, then arrive: the new file taking the target's name
    and the previous one becoming ``target1`` are one step (else Ctrl-C between them removed the previous one
    with the private folder)."""
    held = [getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)]
    if threading.current_thread() is threading.main_thread():
        # Python-level handlers that only note the signal: a thread mask (pthread_sigmask) holds nothing once
        # Blender has native worker threads (TBB, after a mesh's normals are computed, say), which then take a
        # process-directed signal, and Python runs its handler in this thread at once.
        arrived: list[int] = []
        previous = {signum: signal.signal(signum, lambda signum, _frame: arrived.append(signum)) for signum in held}
        try:
            yield
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            for signum in dict.fromkeys(arrived):
                signal.raise_signal(signum)  # now, to its own handler
        return
    if not hasattr(signal, "pthread_sigmask"):  # Windows
        yield
        return
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(held))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)


def _produce_beside(private: _Private, produce: Callable[[str], None], name: str, suffix: str, folder: str) -> None:
    """``produce`` at a random name in the target's ``folder`` that nobody could know before it wrote there, then
    that file moved into the private folder as ``name`` (only a plain file this user wrote is moved)."""
    beside = os.path.join(folder, temp_prefix(private.target) + secrets.token_hex(16) + suffix)
    try:
        produce(beside)
        try:
            found = os.lstat(beside)
        except FileNotFoundError:
            return  # finished() says nothing was written
        if not _own_plain_file(found, private.owner):
            raise OutputPathError(
                f"Cannot write '{private.target}': its temporary file is not a plain file vblend wrote (a link, or "
                "another user's); nothing was written."
            )
        os.rename(beside, private.file(name))
    finally:
        for leftover in (beside, beside + "@"):  # "@": Blender's save writes that name first
            with contextlib.suppress(OSError):
                os.unlink(leftover)


def write_set(
    items: list[tuple[str, Callable[[str], None], str, Callable[[str], None] | None]], *, overwrite: bool = True
) -> list[str]:
    """Write several files as one: each ``(path, produce, suffix, check)`` as in `write_via`; all of them or none.

    Every file is produced and checked in its private folder before the first takes its name; a
    failure while they take their names (one of the set already exists, a full disk) puts back
    those already renamed: the previous file (kept as a link while the set commits) or nothing.
    Returns the absolute target paths.
    """
    targets = [resolve_path(path) for path, *_rest in items]
    if len(set(targets)) != len(targets):
        raise OutputPathError(f"Cannot write {targets}: two files of one set have one name.")
    for target in targets:
        _require_regular_or_new(target)
        require_replaceable(target)
    with contextlib.ExitStack() as stack:
        staged = []
        for target, (_path, produce, suffix, check) in zip(targets, items, strict=True):
            private = stack.enter_context(_staged(target))
            name = _STAGED + suffix
            produce(private.file(name))
            private.finished(name)
            if check is not None:
                check(private.file(name))
            staged.append((private, name))
        committed: list[tuple[_Private, bool]] = []
        with signals_held():
            try:
                for private, name in staged:
                    kept = overwrite and os.path.isfile(private.target)
                    if kept:
                        _keep_previous(private)
                    private.commit(name, overwrite)
                    committed.append((private, kept))
            except BaseException:
                for private, kept in reversed(committed):
                    into = private.in_folder(private.target)
                    with contextlib.suppress(OSError):
                        if kept:
                            private._move(private.file(_BACKUP), None, private.target)
                        else:
                            os.unlink(into["path"], dir_fd=into.get("dir_fd"))
                raise
    return targets
