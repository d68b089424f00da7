"""Vertex chunks on every core: a thread pool that exists only for one call.

numpy releases the GIL inside its array loops (ufuncs, ``take``, BLAS
products), so threads running disjoint vertex chunks use the other cores the
way Blender's Armature modifier does (a parallel range over the vertices).

Results never depend on the thread count: chunk bounds are fixed by the
kernel (not by how many workers there are), every chunk computes the same
operations on the same values, and each writes only its own rows.

``VBLEND_THREADS`` (a whole number >= 1) overrides the worker count, which is
otherwise ``os.cpu_count()``. No thread outlives the call that started it.

Long engine work can be stopped from outside (the UI's Esc): inside
`stoppable(event)`, `run_chunks` checks the event before each chunk and
raises `Stopped`, so the caller can join its worker within a chunk's time
instead of leaving it to run on.
"""

from __future__ import annotations

import contextvars
import gc
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

__all__ = [
    "THREADS_VARIABLE",
    "OVERLAP_VARIABLE",
    "thread_count",
    "overlap_enabled",
    "run_chunks",
    "Overlap",
    "Stopped",
    "stoppable",
    "stop_point",
]

THREADS_VARIABLE = "VBLEND_THREADS"
# Overlapping numpy with Blender's frame_set is opt-in: with it on, the CLI chain crashed
# (SIGSEGV) while a worker ran numpy (tests/blender/test_cli_chains.py, 2026-12-17). Cause
# (PYTHONMALLOC=debug and gdb: "Python memory allocator called without holding the GIL" in
# BPY_context_member_get <- CTX_data_ensure_evaluated_depsgraph <- evaluated_depsgraph_get):
# evaluated_depsgraph_get() releases the GIL, then inside temp_override (the CLI's) reads
# the override dict; Blender takes the GIL only if PyC_IsInterpreterActive() is false, and
# that asks whether *any* thread holds it (CPython 3.11), so while the worker holds the GIL
# Blender allocates Python objects without it. The frame loops take their depsgraph before
# the loop, so the caller's `read` must not call evaluated_depsgraph_get() (or any bpy call
# that releases the GIL and reads the context) while a worker runs.
OVERLAP_VARIABLE = "VBLEND_OVERLAP_FRAMES"


def thread_count() -> int:
    """Workers to use: ``VBLEND_THREADS`` when set to a whole number >= 1, else the core count."""
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value >= 1:
            return value
        # A bad value must not crash an operator: fall back to one thread, the safe choice.
        return 1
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


def overlap_enabled() -> bool:
    """Whether `Overlap` may use a worker: ``VBLEND_OVERLAP_FRAMES=1`` and more than one thread."""
    return os.environ.get(OVERLAP_VARIABLE, "").strip() == "1" and thread_count() > 1


def run_chunks(work: Callable[[int, int, int], None], count: int, chunk: int, max_threads: int | None = None) -> None:
    """Call ``work(index, start, end)`` for each chunk of ``range(count)``, on up to `thread_count` threads.

    work        : writes the results of items start..end-1 only; exceptions propagate
    count       : number of items (vertices)
    chunk       : items per chunk (> 0), fixed by the caller so results do not
                  depend on the worker count
    max_threads : a cap below `thread_count` for work measured not to gain from threads
    """
    bounds = [(i, s, min(s + chunk, count)) for i, s in enumerate(range(0, count, chunk))]
    workers = min(thread_count(), len(bounds), max_threads or len(bounds))
    stop = _STOP.get()  # read here: the pool's threads do not see this thread's context

    def run(index: int, start: int, end: int) -> None:
        if stop is not None and stop.is_set():
            raise Stopped()
        work(index, start, end)

    if workers <= 1:
        for index, start, end in bounds:
            run(index, start, end)
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="vblend-kernel") as pool:
        futures = [pool.submit(run, index, start, end) for index, start, end in bounds]
        for future in futures:
            future.result()


class Overlap:
    """A two-stage pipeline: ``finish(item)`` of item i on a worker while the caller reads item i + 1.

    For frame loops: reading a frame is Blender's part (``frame_set``, which
    releases the GIL while the depsgraph evaluates, then the reads), finishing
    it is numpy's (the kernel, the comparison), which may not touch Blender.
    Each `step` starts at most one thread and joins it before returning, so
    no thread outlives a step; items are finished one at a time, in order.
    Without `overlap_enabled` (the default) everything runs inline, in the same
    order. An exception in ``finish`` is raised by the `step` (or `flush`)
    that joined it. Python's cyclic garbage collector is off while the two
    run together (and back on after), so the worker never frees objects that
    wrap Blender data while Blender's code runs on the caller's thread.
    """

    def __init__(self, finish: Callable[[object], None]):
        self._finish = finish
        self._pending: list = []  # at most one item read but not finished
        self._threaded = overlap_enabled()

    def _run(self, item, failure: list) -> None:
        try:
            self._finish(item)
        except BaseException as error:  # handed to the caller's thread
            failure.append(error)

    def step(self, read: Callable[[], object]) -> None:
        """Finish the pending item (on a worker) while ``read()`` runs here; its result is pending next."""
        failure: list = []
        worker = None
        collecting = gc.isenabled()
        if self._pending:
            item = self._pending.pop()
            if self._threaded:
                # No cyclic collection while both run: it could free Blender's Python objects on the
                # worker while Blender's own code runs here with the GIL released.
                gc.disable()
                worker = threading.Thread(target=self._run, args=(item, failure), name="vblend-overlap")
                worker.start()
            else:
                self._run(item, failure)
        try:
            if not failure:
                self._pending.append(read())
        finally:
            if worker is not None:
                worker.join()
                if collecting:
                    gc.enable()
        if failure:
            self._pending.clear()
            raise failure[0]

    def flush(self) -> None:
        """Finish the pending item here."""
        if self._pending:
            failure: list = []
            self._run(self._pending.pop(), failure)
            if failure:
                raise failure[0]
