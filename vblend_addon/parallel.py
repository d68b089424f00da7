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
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

__all__ = [
    "THREADS_VARIABLE",
    "thread_count",
    "run_chunks",
    "Stopped",
    "stoppable",
    "stop_point",
]

THREADS_VARIABLE = "VBLEND_THREADS"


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
