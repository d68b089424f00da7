"""Where the command line's output goes: JSON lines (whole, locked, never over a foreign file), human lines, signals.

Everything here keeps the file-safety behaviour of the command line: each
JSON line is appended in one write under an exclusive lock and cut back on a
failure, a ``--json`` target that is an input or not vblend JSON lines is a
usage error, an output failure (full disk, closed pipe) is said once and makes
the run exit 2, and SIGINT/SIGTERM/SIGHUP stop the batch after the write under
way has removed its temporary file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import signal
import stat
import sys
import threading
from collections.abc import Iterator

from .. import files
from ..verbs import registry as verbs

__all__ = [
    "write_stderr_line",
    "UsageError",
    "Exit",
    "Interrupted",
    "interruptible",
    "JsonLines",
    "say",
    "sanitize",
    "is_vblend_json_lines",
    "human_output",
    "said_recorded",
    "quiet",
    "output_failed",
    "OUTPUT_ERRORS",
    "same_file",
    "raise_if_interrupted",
]


class UsageError(Exception):
    """A usage error: said on stderr with the usage line, exit 2, before any file loads."""


class Exit(Exception):
    """argparse finished (--help, --version): exit with ``status``."""

    def __init__(self, status: int):
        super().__init__(status)
        self.status = status


class Interrupted(BaseException):
    """SIGINT (Ctrl-C), SIGTERM or SIGHUP: stop the batch; every write on the way cleans up after itself."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


SIGNALS_RECEIVED: list[int] = []


# Signals after which the run ends at once, clean-up or not: a user pressing Ctrl-C again and again.
FORCE_EXIT_SIGNALS = 3


def _on_signal(signum, _frame) -> None:
    first = not SIGNALS_RECEIVED
    SIGNALS_RECEIVED.append(signum)
    if first:  # later ones must not break the clean-up the first one started
        raise Interrupted(signum)
    if len(SIGNALS_RECEIVED) >= FORCE_EXIT_SIGNALS:
        # A long roll-back (thousands of staged shape keys) must not hold a user who insists. Inputs
        # are only ever replaced by an atomic rename, so none is half-written; a temporary file may stay.
        write_stderr_line(
            f"vblend: {signal.Signals(signum).name} again: exiting now without finishing the clean-up "
            "(a .vblend-tmp-* file may be left beside an output; every input is as it was or fully written)"
        )
        os._exit(128 + signum)


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into Interrupted for the run, so temporary files are removed.

    Without this a SIGTERM (a pipeline's timeout) killed the process in the
    middle of a write and left the ``.vblend-tmp-*`` file beside the target.
    """
    SIGNALS_RECEIVED.clear()
    previous = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        number = getattr(signal, name, None)
        if number is not None:
            with contextlib.suppress(ValueError, OSError):  # not the main thread: leave signals alone
                previous[number] = signal.signal(number, _on_signal)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)


def raise_if_interrupted() -> None:
    """An operator turns an exception in its execute into a RuntimeError: re-raise a signal that arrived there."""
    if SIGNALS_RECEIVED:
        raise Interrupted(SIGNALS_RECEIVED[0])


def _same_file(a: str, b: str) -> bool:
    """True when the two paths name one file (hard links and symlinks included)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


same_file = _same_file



_HUMAN = [sys.stdout]
# Output failures of this run (a closed pipe, a full disk): each said once on stderr, and the run exits 2.
OUTPUT_ERRORS: list[str] = []


def output_failed(message: str) -> None:
    if message not in OUTPUT_ERRORS:
        OUTPUT_ERRORS.append(message)
        with contextlib.suppress(OSError, ValueError):
            print(f"vblend: {message}", file=sys.stderr, flush=True)


def _silence_stdout() -> None:
    """After EPIPE: point stdout at /dev/null, so that later prints and the exit's flush do not fail again."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


@contextlib.contextmanager
def human_output(to_stderr: bool) -> Iterator[None]:
    """Where `say` writes for the run: stderr (``--json -``), else stdout as it was when the run started.

    The run sends fd 1 to stderr while files load and verbs run (Blender's
    ``Info:`` lines, the glTF exporter's log), so vblend's own lines go to a
    copy of the original stdout; a stdout that is no file descriptor (a
    capture) is used as it is.
    """
    if to_stderr:
        _HUMAN[0] = sys.stderr
        try:
            yield
        finally:
            _HUMAN[0] = sys.stdout
        return
    stream = sys.stdout
    try:
        stream = open(os.dup(sys.stdout.fileno()), "w", buffering=1, errors="replace")  # noqa: SIM115
    except (AttributeError, OSError, ValueError):
        pass
    _HUMAN[0] = stream
    try:
        yield
    finally:
        _HUMAN[0] = sys.stdout
        if stream is not sys.stdout:
            with contextlib.suppress(OSError, ValueError):
                stream.close()


def quiet():
    """Everything printed to stdout (Python and C code) goes to stderr for the duration."""
    return _stdout_as_stderr()


# Whole lines on stderr: --jobs' relays of the workers' logs and our own lines take turns.
_LINE_LOCK = threading.Lock()


def write_stderr_line(text: str) -> None:
    """Write one whole line to stderr, never inside another's."""
    with _LINE_LOCK:
        try:
            sys.stderr.write(text if text.endswith("\n") else text + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass  # a closed stderr must not stop the batch


# What `say` wrote while a --scheduler task ran a file (operators/cli/cluster.py): (error, text) in order,
# for the client to say again where the user reads them (a worker's own stderr is its log).
_SAID: list[list[tuple[bool, str]]] = []


@contextlib.contextmanager
def said_recorded() -> Iterator[list[tuple[bool, str]]]:
    """Record every line `say` writes for the duration (it is written as well); the list of (error, text)."""
    record: list[tuple[bool, str]] = []
    _SAID.append(record)
    try:
        yield record
    finally:
        _SAID.remove(record)


def say(text: str, error: bool = False) -> None:
    for record in _SAID:
        record.append((error, text))
    stream = sys.stderr if error else _HUMAN[0]
    try:
        with _LINE_LOCK:
            print(text, file=stream, flush=True)
    except (OSError, ValueError) as failure:
        if stream is sys.stderr:
            return  # nowhere left to say anything
        output_failed(f"cannot write to stdout: {getattr(failure, 'strerror', None) or failure}; the remaining files still run")
        if isinstance(failure, BrokenPipeError):
            _silence_stdout()


@contextlib.contextmanager
def _stdout_as_stderr() -> Iterator[None]:
    """Send everything printed to stdout (Python and C code alike) to stderr, so stdout stays JSON only."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        fd = None
    saved = os.dup(fd) if fd is not None else None
    if saved is not None:
        sys.stderr.flush()
        os.dup2(sys.stderr.fileno(), fd)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


def _json_verbs() -> set[str]:
    """The verbs a vblend JSON line may name: the registry's verbs and commands (the demo)."""
    return {*verbs.cli_verbs(), *verbs.COMMANDS}


def is_vblend_json_lines(handle_fd: int) -> bool:
    """True when the open regular file is empty or every non-blank line is a vblend JSON line.

    A vblend line is a JSON object whose ``verb`` is one of vblend's verbs (or a chain of them) and
    that has an ``exit_code``: what this command line writes, and nothing a
    user would keep in a .blend, an image or a hand-written JSON file.
    """
    size = os.fstat(handle_fd).st_size
    offset = 0
    pending = b""
    while offset < size:
        # Up to the size read first: bytes appended since are not checked half-read.
        chunk = os.pread(handle_fd, min(1 << 20, size - offset), offset)
        if not chunk:
            break
        offset += len(chunk)
        pending += chunk
        *lines, pending = pending.split(b"\n")
        if not all(_is_vblend_line(text) for text in lines):
            return False
    return _is_vblend_line(pending)


def _is_vblend_json_lines_locked(fd: int) -> bool:
    """``is_vblend_json_lines`` under a shared lock: another run appends under an exclusive one,
    so a line it is writing is never read half-written (that read as "not vblend JSON lines")."""
    locked = _lock(fd, shared=True)
    try:
        return is_vblend_json_lines(fd)
    finally:
        if locked:
            _unlock(fd)


def _is_vblend_line(text: bytes) -> bool:
    if not text.strip():
        return True
    try:
        value = json.loads(text)
    except ValueError:  # UnicodeDecodeError included
        return False
    if not isinstance(value, dict) or "exit_code" not in value:
        return False
    verb = value.get("verb")
    # A chain ("limit,palette,bake") is a vblend line too.
    known = _json_verbs()
    return isinstance(verb, str) and bool(verb) and all(part in known for part in verb.split(","))


class JsonLines:
    """Where JSON lines go: a file the user named, stdout ('-'), or nowhere.

    A named file is opened for appending, and only if it is not one of the
    inputs and is empty, new, or already vblend JSON lines (read under a
    shared lock; else a usage error, before any input loads). Each line is appended whole under an
    exclusive lock, in one write; a failed write is cut back, so concurrent
    runs sharing one file never interleave and a full disk leaves the earlier
    lines as they were.
    """

    def __init__(self, target: str | None, inputs: list[str]):
        self.target = target
        self._fd: int | None = None
        self._regular = False
        self._failed = False
        if target == "":
            # Usually an unset shell variable (--json "$OUT"): no JSON at all would pass unnoticed.
            raise UsageError("--json: the path is empty (give a file, or '-' for stdout)")
        if target and target != "-":
            self._fd = self._open(target, inputs)

    @staticmethod
    def _open(target: str, inputs: list[str]) -> int:
        if os.path.isdir(target):
            raise UsageError(f"--json: '{target}' is a folder")
        folder = os.path.dirname(os.path.abspath(target))
        if not os.path.isdir(folder):
            raise UsageError(f"--json: folder '{folder}' does not exist")
        for path in inputs:
            if path and os.path.exists(path) and _same_file(target, path):
                raise UsageError(f"--json: '{target}' is the input file '{path}'; vblend never writes over an input")
        resolved = target
        if os.path.islink(target) and not os.path.exists(target):
            # A dangling symlink: create the file it names (O_EXCL on the link itself says "File exists").
            resolved = os.path.realpath(target)
            if not os.path.isdir(os.path.dirname(resolved)):
                raise UsageError(f"--json: '{target}' links to '{resolved}', whose folder does not exist")
        if _is_fifo(resolved):
            return _open_fifo(target, resolved)
        try:
            try:
                fd = os.open(resolved, os.O_RDWR | os.O_APPEND)
            except FileNotFoundError:
                try:
                    fd = os.open(resolved, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o666)
                except FileExistsError:  # another run made it in between: append to it as well
                    fd = os.open(resolved, os.O_RDWR | os.O_APPEND)
            except OSError as error:
                if error.errno not in (errno.EACCES, errno.EISDIR, errno.ENXIO, errno.EINVAL):
                    raise
                fd = os.open(resolved, os.O_WRONLY | os.O_APPEND)  # a device or FIFO such as /dev/stdout
        except OSError as error:
            raise UsageError(f"--json: cannot write '{target}': {error.strerror}") from None
        try:
            if stat.S_ISREG(os.fstat(fd).st_mode) and not _is_vblend_json_lines_locked(fd):
                raise UsageError(
                    f"--json: '{target}' exists and is not a vblend JSON-lines file; refusing to write over it "
                    "(give a new path, an empty file or an earlier --json output)"
                )
        except BaseException:
            os.close(fd)
            raise
        return fd

    @property
    def to_stdout(self) -> bool:
        return self.target == "-"

    def write(self, line: dict) -> None:
        """Write one line; an output failure is said once on stderr (and makes the run exit 2), never raised."""
        if self._failed:
            return
        data = (json.dumps(line, allow_nan=False, default=files.json_default) + "\n").encode("utf-8")
        try:
            if self.to_stdout:
                sys.stdout.flush()
                _write_whole(sys.stdout.fileno(), data)
            elif self._fd is not None:
                self._append(data)
        except OSError as error:
            where = "stdout" if self.to_stdout else f"'{self.target}'"
            output_failed(f"--json: cannot write to {where}: {error.strerror or error}; the remaining files still run")
            self._failed = True
            if isinstance(error, BrokenPipeError) and self.to_stdout:  # a FIFO's reader leaving is no reason to silence stdout
                _silence_stdout()

    def _append(self, data: bytes) -> None:
        fd = self._fd
        regular = stat.S_ISREG(os.fstat(fd).st_mode)
        if not regular:
            files.write_all(fd, data)
            return
        locked = _lock(fd)
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                data = b"\n" + data  # an earlier line without its newline: keep lines apart
            try:
                files.write_all(fd, data)
            except OSError:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, size)  # no partial line left behind
                raise
        finally:
            if locked:
                _unlock(fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _is_fifo(path: str) -> bool:
    try:
        return stat.S_ISFIFO(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def _open_fifo(target: str, resolved: str) -> int:
    """A FIFO (or /dev/stdout on a pipe) write-only, so a reader that leaves gives EPIPE.

    Opened read-write, vblend was a reader itself: it never got EPIPE and, once
    the pipe's buffer was full, blocked forever. O_NONBLOCK makes an open with
    no reader fail (ENXIO) instead of waiting for one; the writes then block as usual.
    """
    try:
        fd = os.open(resolved, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK)
    except OSError as error:
        if error.errno == errno.ENXIO:
            raise UsageError(
                f"--json: '{target}' is a FIFO (named pipe) that no process is reading; start its reader first"
            ) from None
        raise UsageError(f"--json: cannot write '{target}': {error.strerror}") from None
    os.set_blocking(fd, True)
    return fd


def _write_whole(fd: int, data: bytes) -> None:
    """``files.write_all``; on a regular file (stdout redirected to one) a failed write is cut back: no partial line."""
    try:
        regular = stat.S_ISREG(os.fstat(fd).st_mode)
        start = os.lseek(fd, 0, os.SEEK_CUR) if regular else -1
    except OSError:
        regular, start = False, -1
    try:
        files.write_all(fd, data)
    except OSError:
        if regular:
            with contextlib.suppress(OSError):
                if os.fstat(fd).st_size > start >= 0:
                    os.ftruncate(fd, start)
                    os.lseek(fd, start, os.SEEK_SET)
        raise


def _lock(fd: int, *, shared: bool = False) -> bool:
    try:
        import fcntl
    except ImportError:  # Windows: O_APPEND alone
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
    except OSError:
        return False
    return True


def _unlock(fd: int) -> None:
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)


# A lone surrogate: how Python holds a byte of a file name that is not UTF-8 ('bad\xff.blend' is 'bad\udcff.blend').
_SURROGATE = re.compile("[\ud800-\udfff]")


def sanitize(value):
    """Strict JSON (RFC 8259) has no inf or NaN: they become null. A lone surrogate (a byte of a name that is not
    UTF-8) becomes U+FFFD, as Blender shows such names: JSON's '\\udcff' is no character, and strict readers refuse it."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, str):
        return _SURROGATE.sub("\ufffd", value)
    if isinstance(value, dict):
        return {sanitize(k): sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [sanitize(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return sanitize(value.tolist())
    return value


