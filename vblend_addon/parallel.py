"""Vertex chunks on every core: threads that exist only for one call.

numpy releases the GIL inside its array loops (ufuncs, ``take``, BLAS
products), so threads running disjoint vertex chunks use the other cores the
way Blender's Armature modifier does (a parallel range over the vertices).

Results never depend on the thread count: chunk bounds are fixed by the
kernel (not by how many workers there are), every chunk computes the same
operations on the same values, and each writes only its own rows.

``VBLEND_THREADS`` (a whole number >= 1) overrides the worker count, which is
otherwise ``os.cpu_count()``. No thread outlives the call (`run_chunks`) or the
``with`` block (`Background`) that started it.
Threads gain only where a chunk's numpy calls are long: each call takes the
GIL between its loops, so at 10k vertices two threads ran slower than one
(2026-12-18), and the kernels keep small meshes in one chunk.

`Scratch` keeps a kernel's chunk buffers from one call to the next, one set
per worker (see there for why). `Background` runs a frame loop's kernel work
while Blender evaluates the next frames.

Long engine work can be stopped from outside (the UI's Esc): inside
`stoppable(event)`, `run_chunks` checks the event before each chunk and
raises `Stopped`, so the caller can join its worker within a chunk's time
instead of leaving it to run on.
"""

from __future__ import annotations

import contextvars
import ctypes
import functools
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

__all__ = [
    "THREADS_VARIABLE",
    "thread_count",
    "thread_setting_problem",
    "run_chunks",
    "Stopped",
    "stoppable",
    "stop_point",
    "blas_threads",
    "worker_index",
    "Scratch",
    "Background",
]

THREADS_VARIABLE = "VBLEND_THREADS"


def thread_count() -> int:
    """Workers to use: ``VBLEND_THREADS`` when set to a whole number >= 1, else the core count."""
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if text:
        value = _threads_value(text)
        # A bad value must not crash an operator mid-frame: one thread, the safe choice. The command
        # line refuses it up front (`thread_setting_problem`).
        return value if value is not None else 1
    return _cores()


def thread_setting_problem() -> str | None:
    """What is wrong with ``VBLEND_THREADS`` as set, naming it; None when it is unset or a whole number >= 1."""
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if not text or _threads_value(text) is not None:
        return None
    return f"{THREADS_VARIABLE}={text!r} is not a whole number of threads (1 or more); unset it to use every core"


def _threads_value(text: str) -> int | None:
    """``text`` as a thread count: ASCII digits only ("٣" and "1_0" are not counts), at least 1; else None."""
    if not (text.isascii() and text.isdigit()):
        return None
    value = int(text)
    return value if value >= 1 else None


@functools.lru_cache(maxsize=1)
def _cores() -> int:
    """``os.cpu_count()``, read once: each call reads /sys (25 us here, twice a kernel frame)."""
    return max(1, os.cpu_count() or 1)


class Stopped(Exception):
    """Raised by `stop_point` once the event given to `stoppable` is set: the work was asked to stop."""


# The event of the innermost `stoppable` on this thread (a context variable: each worker thread has its own).
_STOP: contextvars.ContextVar[threading.Event | None] = contextvars.ContextVar("vblend_stop", default=None)


@contextmanager
def stoppable(event: threading.Event) -> Iterator[None]:
    """Within this block, `stop_point` (and so each chunk of `run_chunks`) raises `Stopped` once ``event`` is set."""
    token = _STOP.set(event)
    try:
        yield
    finally:
        _STOP.reset(token)


def stop_point() -> None:
    """Raise `Stopped` if the work running here was asked to stop; free otherwise."""
    event = _STOP.get()
    if event is not None and event.is_set():
        raise Stopped()


def run_chunks(work: Callable[[int, int, int], None], count: int, chunk: int, max_threads: int | None = None) -> None:
    """Call ``work(index, start, end)`` for each chunk of ``range(count)``, on up to `thread_count` threads.

    work        : writes the results of items start..end-1 only; exceptions propagate
    count       : number of items (vertices)
    chunk       : items per chunk (> 0), fixed by the caller so results do not
                  depend on the worker count
    max_threads : a cap below `thread_count` for work measured not to gain from threads

    The calling thread takes chunks too (as worker 0, see `worker_index`), and
    helper threads started for this call (workers 1..) take the others in
    order; all are joined before it returns. Starting and joining one plain
    thread costs about 0.13 ms here against 0.22 ms for a two-worker
    ThreadPoolExecutor (2026-12-18), which matters for 10k-vertex meshes.
    """
    bounds = [(i, s, min(s + chunk, count)) for i, s in enumerate(range(0, count, chunk))]
    workers = min(thread_count(), len(bounds), max_threads or len(bounds))
    if getattr(_WORKER, "index", None) is not None:
        workers = 1  # nested in a worker: run here, keeping this thread's worker index (the cores are busy)
    stop = _STOP.get()  # read here: the helper threads do not see this thread's context

    def run(index: int, start: int, end: int) -> None:
        if stop is not None and stop.is_set():
            raise Stopped()
        work(index, start, end)

    if workers <= 1:
        for index, start, end in bounds:
            run(index, start, end)
        return
    lock = threading.Lock()
    pending = iter(bounds)
    failures: list[BaseException] = []

    def drain(worker: int) -> None:
        _WORKER.index = worker
        while True:
            with lock:
                item = None if failures else next(pending, None)
            if item is None:
                return
            try:
                run(*item)
            except BaseException as error:  # handed to the calling thread, which raises it
                with lock:
                    failures.append(error)
                return

    helpers: list[threading.Thread] = []
    caller = getattr(_WORKER, "index", None)
    try:
        for worker in range(1, workers):
            helper = threading.Thread(target=drain, args=(worker,), name=f"vblend-kernel-{worker}", daemon=True)
            try:
                helper.start()
            except RuntimeError:  # the system gives no more threads: the running workers take the chunks
                break
            helpers.append(helper)
        drain(0)
    finally:
        if caller is None:
            _WORKER.__dict__.pop("index", None)
        else:
            _WORKER.index = caller
        with lock:
            if not failures:
                pending = iter(())  # the caller was interrupted: no helper starts another chunk
        for helper in helpers:
            helper.join()
    if failures:
        raise failures[0]


class Background:
    """One job at a time on a thread of its own, while the calling thread goes on with Blender.

    For frame loops: Blender's frame evaluation (``scene.frame_set``) releases
    the GIL and does not keep both cores busy, so the kernel for the frames
    read so far can run meanwhile. Measured at 500k vertices (bpy 5.0.1, this
    2-core VM, 2026-12-23): 167 ms of numpy work on a second thread during 40
    ``frame_set`` calls of 30.6 ms each slowed them to 33.0 ms, and both were
    done in 1.32 s against 1.49 s one after the other.

    ``run(job, *args)`` first waits for the job before (so jobs never overlap
    each other and may share buffers), then starts this one; `wait` waits for
    it. A job's exception is raised by the next `run` or `wait`, or on leaving
    the ``with`` block, which always waits: no thread outlives the block. When
    the block itself raises, the running job is still waited for; an error of
    the job's own (an ``Exception``) then replaces an ordinary error of the
    block, since the job's work came first in frame order (as on one thread),
    while a cancel closing a generator, an interrupt or an exit keeps its own.
    With one thread (`thread_count` 1, e.g. ``VBLEND_THREADS=1``) jobs run in
    the caller, at once. A `stoppable` event in force where a job is started is
    in force in it too. A job must not call `run` or `wait` itself (refused).

    Use it where the caller holds ``blas_threads(1)`` for the whole loop: two
    threads changing OpenBLAS's thread count at once would race.
    """

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._failure: BaseException | None = None

    def __enter__(self) -> Background:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.wait()
            return
        self._join()
        failure, self._failure = self._failure, None
        # The job started before the block's error: an ordinary error of its own came first (the
        # frame it failed on is earlier), so it is the one raised, as on one thread. A cancel, an
        # interrupt or an exit keeps its own exception.
        if isinstance(failure, Exception) and issubclass(kind, Exception):
            raise failure

    def run(self, job: Callable[..., None], *args) -> None:
        """Wait for the job before (raising its error), then start ``job(*args)``; not from inside a job."""
        self._refuse_own_thread("run")
        self.wait()
        stop = _STOP.get()
        if thread_count() <= 1:
            job(*args)
            return

        def target() -> None:
            try:
                if stop is None:
                    job(*args)
                else:
                    with stoppable(stop):
                        job(*args)
            except BaseException as failure:  # handed to the calling thread, which raises it
                self._failure = failure

        thread = threading.Thread(target=target, name="vblend-background", daemon=True)
        self._thread = thread  # before it starts: the job must see its own thread here (`run` refuses)
        try:
            thread.start()
        except RuntimeError:  # the system gives no more threads: run it here
            self._thread = None
            job(*args)

    def wait(self) -> None:
        """Wait for the running job, if any; raise its exception. Not from inside a job."""
        self._refuse_own_thread("wait")
        self._join()
        failure, self._failure = self._failure, None
        if failure is not None:
            raise failure

    def _join(self) -> None:
        # Forgotten only once joined: an interrupt (Ctrl+C) during join() leaves it for __exit__.
        thread = self._thread
        if thread is not None:
            thread.join()
            self._thread = None

    def _refuse_own_thread(self, what: str) -> None:
        if self._thread is not None and threading.current_thread() is self._thread:
            raise RuntimeError(f"Background.{what} was called from its own job: it would wait for itself.")


# Which of run_chunks' workers this thread is (see `worker_index`).
_WORKER = threading.local()


def worker_index() -> int:
    """The worker of `run_chunks` running here: 0 on the calling thread (and outside run_chunks), 1.. on its helpers."""
    return getattr(_WORKER, "index", 0)


class Scratch:
    """Work arrays a kernel keeps from one call to the next, one set per `run_chunks` worker.

    Why: a chunk's buffers of a few hundred kB, allocated afresh per call, are
    page-faulted in again whenever malloc has handed the memory back to the
    system in between (glibc trims the top of its heap past a threshold that
    moves with the sizes seen). Measured at 10k vertices, Preserve Volume
    (2026-12-18, this 2-core VM): 213 page faults a frame, about 3 us each,
    and the blend step 0.69 ms instead of 0.31 with kept buffers.

    A kernel takes its set with `borrowed` for one call; a second call on the
    same plan at the same time (another thread) gets a throwaway set instead,
    so calls never share arrays. Arrays are kept at the largest size asked
    for, which the kernels bound by their chunk size.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._arrays: dict[tuple[int, str], object] = {}

    @contextmanager
    def borrowed(self) -> Iterator[Scratch]:
        """This set for the block, or a fresh one when another call holds it.

        Sets of workers beyond the current `thread_count` are dropped first, so
        a lower ``VBLEND_THREADS`` frees the memory a higher one took.
        """
        if not self._lock.acquire(blocking=False):
            yield Scratch()
            return
        try:
            workers = thread_count()
            for key in [key for key in self._arrays if key[0] >= workers]:
                del self._arrays[key]
            yield self
        finally:
            self._lock.release()

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays kept (every worker's)."""
        return sum(kept.nbytes for kept in list(self._arrays.values()))

    def array(self, name: str, shape: tuple[int, ...], dtype):
        """An uninitialized C-contiguous array of ``shape`` and ``dtype`` for this worker, kept between calls."""
        key = (worker_index(), name)
        size = 1
        for extent in shape:
            size *= extent
        kept = self._arrays.get(key)
        if kept is None or kept.dtype != dtype or kept.size < size:
            kept = np.empty(max(size, 1), dtype)
            self._arrays[key] = kept
        return kept[:size].reshape(shape)


# numpy's OpenBLAS names its functions with a suffix (ILP64 builds) or a prefix (scipy-openblas, numpy 2).
_BLAS_NAMES = ("openblas", "scipy_openblas")
_BLAS_SUFFIXES = ("64_", "")


def _openblas_paths(maps_lines) -> list[str]:
    """The OpenBLAS libraries among /proc/self/maps lines, sorted and each once.

    A line is ``address perms offset device inode path``: the path is the
    sixth field and may hold spaces (an install folder named "My Programs").
    """
    found = set()
    for line in maps_lines:
        fields = line.rstrip("\n").split(maxsplit=5)
        if len(fields) == 6 and "openblas" in fields[5].lower() and ".so" in fields[5]:
            found.add(fields[5])
    return sorted(found)


@functools.lru_cache(maxsize=1)
def _openblas_thread_functions() -> tuple:
    """((get, set), ...) ctypes functions of each OpenBLAS loaded in this process; () where none is found."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = _openblas_paths(maps)
    except OSError:
        return ()
    found = []
    for path in paths:
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_NAMES:
            for suffix in _BLAS_SUFFIXES:
                get = getattr(library, f"{name}_get_num_threads{suffix}", None)
                put = getattr(library, f"{name}_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
                    found.append((get, put))
                    break
            else:
                continue
            break
    return tuple(found)


@contextmanager
def blas_threads(count: int) -> Iterator[None]:
    """numpy's OpenBLAS on at most ``count`` threads inside the block; its own count again after.

    For the steps between Blender's frame evaluations (verify, the bake):
    OpenBLAS's woken workers spin for a while after each call and take the
    cores Blender's own threads evaluate on. Measured at 500k vertices (bpy
    5.0.1, 2 cores): the next ``frame_set`` 5 ms slower after one
    ``np.linalg.inv`` of a 4x4, 7 ms after a (24, 20) @ (20, 16384) product;
    on one thread no worker wakes. A no-op where numpy's BLAS is not an
    OpenBLAS this process maps (found through /proc/self/maps).
    """
    saved = []
    for get, put in _openblas_thread_functions():
        before = get()
        if before > count:
            put(count)
            saved.append((put, before))
    try:
        yield
    finally:
        for put, before in saved:
            put(before)
