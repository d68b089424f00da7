"""Long operations in steps: a progress bar and Esc from the UI, synchronous headless and from Python.

An operation is written as a generator that yields after each step (None,
or an `Offload` of engine work whose result it receives; the job counts the
yields) and returns its result (``StopIteration.value``). Every
change it makes to the scene while it runs (the current frame, modifiers
paused in the viewport) sits in ``with`` blocks or ``try/finally`` inside the
generator, and it writes nothing else before its last step: closing the
generator (`StepJob.cancel`) unwinds them, so a cancelled operation leaves
the file exactly as it was.

`ModalJobOperator` runs a StepJob (the bake's `BakeJob` is one):
from the UI a timer event takes steps for about 50 ms and updates
``window_manager.progress_*`` and the status bar, Esc cancels, other input
waits; headless (no window: no events, no timers), on redo and from Python,
``execute`` runs the same steps synchronously.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from contextlib import contextmanager

import bpy

from ..vblend_addon.errors import VBlendError
from ..vblend_addon.parallel import stoppable
from .common import guarded, report

__all__ = ["Offload", "Heartbeat", "beating_while", "StepJob", "run_steps", "ModalJobOperator"]

Steps = Generator["Offload | None", object, object]

# Time the modal operator spends on steps per timer event: the UI answers Esc within about this.
MODAL_SLICE_SECONDS = 0.05

# Headless (blender -b, the command line) Blender's progress bar shows nothing: a job running longer
# than this says how far it is on stderr, again each time this much more has passed.
HEADLESS_PROGRESS_SECONDS = 10.0


class Offload:
    """Yielded by a step generator: work that touches no Blender data (the engine's numpy), whose result it receives.

    In the modal path it runs on a worker thread (numpy releases the GIL), so
    the UI keeps answering, Esc included, during a long capping or partition;
    otherwise it runs in place. A cancel while it runs asks the work to stop
    (`parallel.stoppable`: the engine's chunked loops check it before each
    chunk), waits for the worker to end, then unwinds the generator: no
    thread is left running once the operator has returned.
    """

    def __init__(self, work: Callable[[], object]):
        self.work = work


class _Worker(threading.Thread):
    def __init__(self, work: Callable[[], object]):
        super().__init__(name="vblend-step", daemon=True)
        self._work = work
        self.result = None
        self.error: BaseException | None = None
        self.stop = threading.Event()  # set by a cancel: the work stops at its next chunk

    def run(self) -> None:
        try:
            with stoppable(self.stop):
                self.result = self._work()
        except BaseException as error:  # handed to the generator on the main thread
            self.error = error


class Heartbeat:
    """Headless, says how far a job is on stderr, at most once every `HEADLESS_PROGRESS_SECONDS`.

    `StepJob.run` beats after each step; a step that is long by itself and must
    not yield (the bake's commit, which cannot stop half way, its keyframes and
    its roll-back, thousands of keys each) beats inside its loop with what it is
    doing: ``beat("renaming the baked keys", 500, 20000)``. Checking the clock
    is all a beat costs when nothing is due.
    """

    def __init__(self, label: str = ""):
        self.label = label
        self.job: StepJob | None = None  # its done / total go in the line
        self._started: float | None = None  # None: not running headless through run(), beats say nothing
        self._said = 0.0
        self.out = None  # where lines go: None for sys.stderr

    def start(self) -> None:
        if bpy.app.background:
            self._started = self._said = time.monotonic()

    def stop(self) -> None:
        self._started = None

    def beat(self, phase: str = "", done: int = 0, total: int = 0) -> None:
        """A progress line if one is due; ``phase`` (with ``done`` of ``total``) says what the step is doing."""
        if self._started is None or time.monotonic() - self._said < HEADLESS_PROGRESS_SECONDS:
            return
        self._said = time.monotonic()
        what = f"{self.label}: " if self.label else ""
        steps = f"{self.job.done} of {self.job.total} steps ({100 * self.job.done // self.job.total}%), " if self.job else ""
        line = f"vblend: {what}{steps}{self._said - self._started:.0f} s"
        if phase:
            line += f"; {phase}" + (f": {done} of {total}" if total else "")
        out = self.out if self.out is not None else sys.stderr
        try:
            out.write(line + "\n")
            out.flush()
        except (OSError, ValueError):
            pass  # a closed stderr must not stop the job


@contextmanager
def beating_while(label: str, phase: str) -> Iterator[None]:
    """Headless, a progress line every `HEADLESS_PROGRESS_SECONDS` from a thread while a call that cannot beat runs.

    For Blender's own long calls, which vblend cannot step into: the glTF exporter took over
    10 minutes, silent, on 3000 baked frames (1.6 s on 300). It is Python, so the thread gets the GIL.
    The lines go to stderr as it is on entry (a copy of its descriptor): `common.stderr_kept_on_success`,
    entered inside, holds back what the exporter prints until it returns.
    """
    if not bpy.app.background:
        yield
        return
    heartbeat = Heartbeat(label)
    try:
        heartbeat.out = os.fdopen(os.dup(sys.stderr.fileno()), "w", encoding="utf-8", errors="replace")
    except (AttributeError, OSError, ValueError):
        heartbeat.out = None  # no descriptor (a replaced sys.stderr): write to it as it is
    heartbeat.start()
    finished = threading.Event()

    def beat() -> None:
        while not finished.wait(HEADLESS_PROGRESS_SECONDS):
            heartbeat.beat(phase)

    thread = threading.Thread(target=beat, name="vblend-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        finished.set()
        thread.join()
        if heartbeat.out is not None:
            heartbeat.out.close()


class StepJob:
    """One operation in steps (see the module docstring).

    total    : the steps the operation will take (the progress bar's end)
    done     : the steps taken so far
    threaded : run `Offload` work on a worker thread (the modal path sets it)
    label    : what the job is, for the headless progress line ("Verify 'Body'")
    heartbeat: the `Heartbeat` its steps beat inside long loops (made here when not given)
    """

    def __init__(
        self,
        steps: Steps,
        total: int,
        result_of: Callable[[object], object] | None = None,
        label: str = "",
        heartbeat: Heartbeat | None = None,
    ):
        self.total = max(1, int(total))
        self.label = label
        self.heartbeat = heartbeat if heartbeat is not None else Heartbeat(label)
        self.heartbeat.job = self
        self.done = 0
        self.result = None
        self.finished = False
        self.cancelled = False
        self.threaded = False
        self._steps = steps
        self._result_of = result_of
        self._worker: _Worker | None = None

    @property
    def waiting(self) -> bool:
        """True while offloaded work runs on the worker thread."""
        return self._worker is not None and self._worker.is_alive()

    def step(self) -> bool:
        """Take one step; True once the operation has returned (`result` is then set).

        While offloaded work runs (threaded), returns False at once. An error
        unwinds the generator before it propagates; the job is then over.
        """
        if self.finished:
            return True
        if self.cancelled:
            raise RuntimeError("The operation was cancelled.")
        if self._worker is not None:
            if self._worker.is_alive():
                return False
            worker, self._worker = self._worker, None
            if worker.error is not None:
                return self._resume(error=worker.error)
            return self._resume(worker.result)
        return self._resume(None)

    def _resume(self, value=None, error: BaseException | None = None) -> bool:
        try:
            yielded = self._steps.throw(error) if error is not None else self._steps.send(value)
        except StopIteration as stop:
            self.result = stop.value if self._result_of is None else self._result_of(stop.value)
            self.finished = True
            self.done = self.total
            return True
        if isinstance(yielded, Offload):
            # Its result goes to the generator on the next step, as any step's would.
            self._worker = _Worker(yielded.work)
            if self.threaded:
                self._worker.start()
            else:
                self._worker.run()  # in place, on this thread
        self.done = min(self.done + 1, self.total)
        return False

    def run_for(self, seconds: float) -> bool:
        """Take steps for about ``seconds`` (at least one); True once finished. Returns early while work is offloaded."""
        deadline = time.perf_counter() + seconds
        while not self.step():
            if self.waiting or time.perf_counter() >= deadline:
                return False
        return True

    def run(self, progress: Callable[[int], None] | None = None):
        """Step to the end; ``progress(done)`` after each step. Returns the result.

        Headless, a long run also writes a progress line to stderr every `HEADLESS_PROGRESS_SECONDS`.
        """
        self.heartbeat.start()
        try:
            while not self.step():
                if self.waiting:
                    self._worker.join()
                if progress is not None:
                    progress(self.done)
                self.heartbeat.beat()
        finally:
            self.heartbeat.stop()
        return self.result

    @classmethod
    def of_result(cls, result, label: str = "") -> StepJob:
        """A job of one step whose result is ``result``: the plan of a verb that computes nothing long."""

        def steps():
            return result
            yield  # (a generator: its one step returns the result)

        return cls(steps(), 1, label=label)

    def cancel(self) -> None:
        """Stop and unwind: the scene is as before the job. Nothing happens once it has finished."""
        if not self.finished and not self.cancelled:
            self.cancelled = True
            worker, self._worker = self._worker, None
            if worker is not None and worker.is_alive():
                worker.stop.set()
                worker.join()  # within a chunk's time: its result (or Stopped) is dropped
            self._steps.close()  # GeneratorExit at the paused step runs every `finally`


def run_steps(steps: Steps):
    """The result of a step generator run to its end, synchronously."""
    return StepJob(steps, 1).run()


class ModalJobOperator:
    """Mixin for an operator whose work is a StepJob: modal with progress from the UI, synchronous otherwise.

    The operator defines ``make_job(context) -> StepJob`` (checks run there,
    raising VBlendError before anything starts), ``finish(context, result) ->
    set[str]`` (the write phase and the report) and ``job_status`` (the status
    bar text while it runs).
    """

    job_status = "Working"
    job_cancelled = ""  # what Esc reports; empty: "<label> cancelled: nothing was changed."

    def make_job(self, context) -> StepJob:
        raise NotImplementedError

    def finish(self, context, result) -> set[str]:
        raise NotImplementedError

    def execute(self, context):
        """Synchronous: headless (no window, no timers), redo, and scripts that call the operator."""

        def work():
            job = self.make_job(context)
            wm = context.window_manager
            wm.progress_begin(0, job.total)
            try:
                result = job.run(wm.progress_update)
            finally:
                wm.progress_end()
            return self.finish(context, result)

        return guarded(self, work)

    def invoke(self, context, event):
        """From the UI: a few steps per timer event, with a progress bar; Esc cancels."""
        if bpy.app.background or context.window is None:  # no events, no timers
            return self.execute(context)
        try:
            self._job = self.make_job(context)
        except VBlendError as error:
            report(self, {"ERROR"}, str(error))
            return {"CANCELLED"}
        self._job.threaded = True  # engine work on a worker thread: the UI answers meanwhile
        wm = context.window_manager
        wm.progress_begin(0, self._job.total)
        self._timer = wm.event_timer_add(0.001, window=context.window)
        wm.modal_handler_add(self)
        if context.workspace is not None:
            context.workspace.status_text_set(f"{self.job_status}: Esc to cancel")
        return {"RUNNING_MODAL"}

    def _end_modal(self, context) -> None:
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == "ESC":
            self._end_modal(context)
            self._job.cancel()
            self.report({"INFO"}, self.job_cancelled or f"{self.bl_label} cancelled: nothing was changed.")
            return {"CANCELLED"}
        if event.type != "TIMER":
            # The scene must not change under the job: other input waits.
            return {"RUNNING_MODAL"}
        try:
            finished = self._job.run_for(MODAL_SLICE_SECONDS)
        except VBlendError as error:  # already unwound
            self._end_modal(context)
            report(self, {"ERROR"}, str(error))
            return {"CANCELLED"}
        except BaseException:
            self._end_modal(context)
            raise
        context.window_manager.progress_update(self._job.done)
        if not finished:
            return {"RUNNING_MODAL"}
        self._end_modal(context)
        return guarded(self, lambda: self.finish(context, self._job.result))

    def cancel(self, context):
        """Blender ends the modal itself (file load, window closed): unwind."""
        self._end_modal(context)
        self._job.cancel()
