"""--scheduler ADDRESS: the files of a batch as tasks on a Dask cluster (the ``distributed`` package).

Each input file is one task. A worker is a plain ``dask worker ADDRESS
--nthreads 1`` started with vblend's Python (the bpy module) and the checkout
on ``PYTHONPATH`` (docs/cluster.md); the task (``cluster_task.py``, shipped
by value) installs vblend there once, as ``tools/vblend.py`` does, and runs
the file in the worker process: bpy is imported once per worker, and each file
starts from a fresh file exactly as in a ``--jobs`` worker (``process_file``
opens the .blend, or an empty file for an import).

The client is the one coordinator, as the ``--jobs`` parent is
(operators/cli/jobs.py), and speaks the same claims through two kinds of Dask
queues, held by the scheduler:

    task -> client   ``vblend-<run>-messages``  {"begun": INDEX, "attempt": A, "worker": ADDRESS}
                                                {"claim": KEY, "path": PATH, "by": BY, "index": INDEX, "attempt": A}
    client -> task   ``vblend-<run>-<A>``       {"taken_by": BY | null} | {"stop": SIGNUM}

Before anything is submitted the client checks every worker it sees (the paths, vblend's version); a worker
not seen then (one that joined later, a nanny's restart at a new address) is checked by each file that lands
on it (``cluster_task.run_file``), and one that fails stops the batch with the same error. Dask's worker
restrictions would not do: a task bound to workers that all died waits in ``no-worker`` for ever.

A claim of the i-th file is answered once every earlier file has its line, so
a path two files fill is refused in the very file, and with the very message,
that one process refuses. Lines are written in input order as files finish;
each file's progress line goes to stderr as it finishes.

Faults. A worker that dies mid-file (SIGKILL, out of memory) makes the
scheduler run the task again elsewhere, up to its
``distributed.scheduler.allowed-failures`` (3 by default), and then fail it
with KilledWorker: that file gets a failed line naming the reason, and the
batch goes on. Before a new attempt of a file is answered, what the dead
attempt left is removed: each output it claimed that did not exist before
(complete files included: the rerun writes them anew, and without
``--overwrite`` would refuse them), and every ``.vblend-tmp-*`` folder made
for such a path since its claim. Ctrl-C (SIGINT, SIGTERM, SIGHUP) cancels the
tasks not started, stops the running ones (their writes clean up after
themselves, as on a signal), writes the finished lines and a stopped line for
each file under way, as ``--jobs`` does. A scheduler that cannot be reached
(``CONNECT_SECONDS``) or goes away is ``ClusterError``: exit 2, naming the
files that finished. A client killed without a word (SIGKILL, its machine
gone) sets no stop: a task waiting for its answer stops once the client's
heartbeat (a Dask variable it bumps about once a second) has not moved for
``CLIENT_SILENT_SECONDS``, so no worker waits for ever.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import os
import shutil
import signal
import threading
import time
import types
import uuid

from .. import files
from ..common import command_line_run
from . import cluster_task
from .grammar import parse, vblend_version
from .output import SIGNALS_RECEIVED, Interrupted, UsageError, human_output, said_recorded, sanitize, say
from .runner import Run, process_file, stopped_line, worker_failed_line

__all__ = ["PINS", "require_distributed", "require_usable", "ClusterError", "run_batch", "run_on_worker", "worker_version"]

# The versions tools/requirements.txt pins (and the tests run); any recent pair of one release works.
PINS = ("distributed==2026.11.0", "dask==2026.11.0")
# How long the client waits for the scheduler, at the start and after losing it.
CONNECT_SECONDS = 5
# How long the first file waits for every worker to import bpy and vblend before anything is submitted.
WARM_UP_SECONDS = 600
# How long a stopped batch waits for its running files to clean up after themselves.
STOP_SECONDS = 60
# How often the client looks for messages and finished files.
POLL_SECONDS = 0.1
# A task waiting for a claim's answer stops when the client's heartbeat has not moved for this long.
CLIENT_SILENT_SECONDS = 120


class ClusterError(Exception):
    """The cluster cannot run the batch (no scheduler, a worker that cannot see a path): exit 2."""


def require_distributed() -> None:
    """UsageError saying how to install ``distributed`` when it is missing (it is optional: the zip has no copy)."""
    try:
        importlib.import_module("distributed")
    except ImportError:
        raise UsageError(
            "--scheduler needs the Dask 'distributed' package in vblend's Python, which does not have it; "
            f"install it with: {_python()} -m pip install '{PINS[0]}' '{PINS[1]}' "
            "(docs/cluster.md)"
        ) from None


def require_usable(request) -> None:
    """UsageError for a --scheduler the batch cannot use, before any file loads or the --json file opens."""
    args = request.args
    if not args.scheduler.strip():
        raise UsageError(f"vblend {request.name}: --scheduler: the address is empty (give tcp://HOST:PORT)")
    if args.jobs > 1:
        raise UsageError(
            f"vblend {request.name}: --jobs and --scheduler: give one (--jobs runs the files in local processes, "
            "--scheduler on the cluster's workers)"
        )
    if not args.files:
        raise UsageError(f"vblend {request.name}: --scheduler runs FILEs on the cluster: give at least one")
    require_distributed()


def _python() -> str:
    import sys

    return sys.executable or "python"


# --- On a worker ---------------------------------------------------------------------------------


def worker_version() -> str:
    return vblend_version()


class _Stopped(Interrupted):
    """The client stopped the batch (Ctrl-C on its side): raised in the task's thread."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signum)


def _raise_in(thread_id: int, exception: type) -> None:
    """Raise ``exception`` in another thread at its next Python instruction, as a signal does in the main thread."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), ctypes.py_object(exception))


def run_on_worker(payload: dict) -> dict:
    """One file in this worker: {"line": LINE, "attempt": A}, or {"stopped": True, ...} when the client stopped it.

    payload : argv (the user's command line), index, path, protected, cwd (the client's), run, linked, version
    """
    from distributed import Event, Queue, Variable, get_worker

    run_id, index = payload["run"], payload["index"]
    if payload["version"] != vblend_version():
        raise RuntimeError(f"this worker has vblend {vblend_version()}, the client {payload['version']}")
    attempt = uuid.uuid4().hex
    worker = get_worker().address
    messages = Queue(f"vblend-{run_id}-messages")
    answers = Queue(f"vblend-{run_id}-{attempt}")
    stop = Event(f"vblend-{run_id}-stop")
    messages.put({"begun": index, "attempt": attempt, "worker": worker})
    if stop.is_set():
        # Stopped before it began: the client, which sets the stop and then reads the "begun" messages, waits only
        # for the files it knows began (it cancels the rest, and Dask's cancel does not stop a task that started).
        return {"stopped": True, "attempt": attempt, "worker": worker}

    run = Run(parse(payload["argv"]))
    run.protected = [path for path in payload["protected"] if path]
    task_thread = threading.get_ident()
    done = threading.Event()
    # Held while the watcher raises in the task and while the task says it is done: the exception never
    # lands after run_on_worker returned (in Dask's own code), only inside the try that catches it.
    raising = threading.Lock()

    alive = Variable(f"vblend-{run_id}-alive")

    def reserve(key: str, by: str) -> str | None:
        messages.put({"claim": key, "path": run.claiming, "by": by, "index": index, "attempt": attempt})
        beat, since = None, time.monotonic()
        while True:
            try:
                answer = answers.get(timeout=1)
            except TimeoutError:
                if stop.is_set():
                    raise _Stopped() from None
                # A client that died without a word (killed, its machine gone) answers nothing: stop then.
                with contextlib.suppress(Exception):
                    now = alive.get(timeout=1)
                    if now != beat:
                        beat, since = now, time.monotonic()
                if time.monotonic() - since > CLIENT_SILENT_SECONDS:
                    raise _Stopped() from None
                continue
            if "stop" in answer:
                raise _Stopped(answer["stop"])
            return answer["taken_by"]

    def watch() -> None:
        """The client's stop, as a signal would arrive: said to raise_if_interrupted, raised in the task."""
        while not done.is_set():
            with contextlib.suppress(Exception):
                if stop.wait(timeout=1):
                    SIGNALS_RECEIVED.append(signal.SIGINT)
                    with raising:
                        if not done.is_set():
                            _raise_in(task_thread, _Stopped)
                    return

    run.reserve = reserve
    SIGNALS_RECEIVED.clear()
    watcher = threading.Thread(target=watch, name="vblend-cluster-stop", daemon=True)
    previous = os.getcwd()
    try:
        os.chdir(payload["cwd"])  # relative inputs and outputs mean what they mean on the client
        watcher.start()
        try:
            with human_output(to_stderr=True), command_line_run(), said_recorded() as said:
                line = process_file(run, payload["path"])
        finally:
            with raising:
                done.set()
        result = {"line": sanitize(line), "attempt": attempt, "worker": worker, "said": said}
    except Interrupted:
        result = {"stopped": True, "attempt": attempt, "worker": worker}
    finally:
        done.set()
        os.chdir(previous)
        SIGNALS_RECEIVED.clear()
        with contextlib.suppress(Exception):
            answers.close()
    return result


# --- On the client -------------------------------------------------------------------------------


def _shipped(function):
    """A copy of a ``cluster_task`` function that plain pickle cannot name, so distributed falls back to
    cloudpickle, which ships it by value (the module is registered so). Named by reference, the worker (and the
    scheduler, which unpickles the task graph) would have to import ``bl_ext...``, which only exists where
    Blender enabled the extension."""
    copy = types.FunctionType(
        function.__code__, function.__globals__, function.__name__, function.__defaults__, function.__closure__
    )
    copy.__qualname__, copy.__module__ = function.__qualname__, function.__module__
    return copy


def _worker_name(address: str, info: dict) -> str:
    name = info.get("name")
    host = info.get("host")
    shown = f"worker {address}"
    if name not in (None, "", address):
        shown += f" (name {name}"
        shown += f", host {host})" if host else ")"
    elif host:
        shown += f" (host {host})"
    return shown


def output_folders(run: Run, paths: list[str]) -> list[str]:
    """The folders the batch writes that are known now: each --output's and --save-as's (with {stem} filled
    in per input), and each input's own folder for --save. A folder that holds {object} or is relative to the
    .blend ('//') is known only when the file runs."""
    from .runner import input_stem

    folders: list[str] = []
    templates = [*(getattr(run.args, "output", None) or []), *([run.args.save_as] if run.args.save_as else [])]
    for template in templates:
        if template.startswith("//"):
            continue
        folder = os.path.dirname(template) or "."
        if "{object}" in folder:
            continue
        for path in paths if "{stem}" in folder else paths[:1]:
            folders.append(folder.replace("{stem}", input_stem(path)))
    if getattr(run.args, "save", False):
        folders += [os.path.dirname(path) or "." for path in paths]
    return list(dict.fromkeys(folders))


class _Claimed:
    """A path a file's attempt was given: what to remove if that attempt dies."""

    def __init__(self, index: int, attempt: str, path: str):
        self.index, self.attempt = index, attempt
        self.path = os.path.realpath(path)  # (a write resolves a symlinked target: its temporary folder is there)
        self.existed = os.path.lexists(self.path)
        self.prefix = files.temp_prefix(self.path)
        self.temporary_before = set(self._temporary())

    def _temporary(self) -> list[str]:
        folder = os.path.dirname(self.path)
        try:
            return [os.path.join(folder, n) for n in os.listdir(folder) if n.startswith(self.prefix)]
        except OSError:
            return []

    def remove_leftovers(self, output_too: bool) -> None:
        """The temporary folders a killed writer left; with ``output_too`` the output itself if it made it."""
        for leftover in set(self._temporary()) - self.temporary_before:
            shutil.rmtree(leftover, ignore_errors=True)
        if output_too and not self.existed and os.path.lexists(self.path):
            with contextlib.suppress(OSError):
                os.remove(self.path)


def run_batch(run: Run, argv: list[str], paths: list[str], on_line, on_finish) -> int:
    """The batch on the cluster at ``run.args.scheduler``: on_line(line) in input order, on_finish(path, line,
    seconds) as files finish; EXIT_PASSED, or 2 after saying why the cluster could not run it (ClusterError).
    Interrupted is re-raised after the lines of the finished files and the stopped lines are written."""
    try:
        _Batch(run, argv, paths, on_line, on_finish).run()
    except ClusterError as error:
        say(f"vblend: --scheduler {run.args.scheduler}: {error}", error=True)
        return 2
    return 0


class _Batch:
    def __init__(self, run: Run, argv: list[str], paths: list[str], on_line, on_finish):
        self.run_state, self.argv, self.paths = run, argv, paths
        self.on_line, self.on_finish = on_line, on_finish
        self.address = run.args.scheduler
        self.id = uuid.uuid4().hex[:12]
        self.finished: dict[int, dict] = {}
        self.next_index = 0
        self.begun: dict[int, str] = {}  # index -> its latest attempt
        self.written: dict[str, str] = {}  # claim key -> who claimed it (the --jobs 1 run's ``outputs``)
        self.owner: dict[str, int] = {}  # claim key -> the file that claimed it
        self.claims: list[dict] = []  # claims waiting for every earlier file's line
        self.claimed: list[_Claimed] = []
        self.refused: list[tuple[int, dict]] = []  # (index, result) of files a worker could not run
        self.client = None

    # The lines of the files that finished, in input order (those held back for an earlier file too).
    def _finished_names(self) -> list[str]:
        return [self.paths[i] for i in sorted(self.finished)] + [self.paths[i] for i in range(self.next_index)]

    def run(self) -> None:
        distributed = importlib.import_module("distributed")
        import cloudpickle

        cloudpickle.register_pickle_by_value(cluster_task)
        with _quiet_dask_logs():
            try:
                self.client = distributed.Client(self.address, timeout=f"{CONNECT_SECONDS}s", set_as_default=False)
            except Exception as error:  # (OSError, TimeoutError, ValueError for a malformed address)
                raise ClusterError(
                    f"cannot reach the Dask scheduler ({type(error).__name__}: {error}); no file was run"
                ) from None
            try:
                self._check_workers(distributed)
                self._submit_and_follow(distributed)
            finally:
                with contextlib.suppress(Exception):
                    self.client.close(timeout=CONNECT_SECONDS)

    def _check_workers(self, distributed) -> None:
        """ClusterError naming the worker and the path when a worker cannot read an input or write an output
        folder, or cannot import vblend (its version otherwise): nothing is submitted then."""
        client = self.client
        workers = client.scheduler_info(n_workers=-1)["workers"]
        if not workers:
            raise ClusterError("the scheduler has no worker; start some (docs/cluster.md); no file was run")
        readable = [p for p in self.paths if os.path.isfile(p) and os.access(p, os.R_OK)]
        folders = [f for f in output_folders(self.run_state, self.paths) if os.path.isdir(f)]
        found = client.run(_shipped(cluster_task.check_paths), os.getcwd(), readable, folders, on_error="return")
        problems = []
        for address, result in sorted(found.items()):
            name = _worker_name(address, workers.get(address, {}))
            if isinstance(result, BaseException):
                if address not in self._worker_addresses():
                    continue  # it left meanwhile (killed, say): a worker that replaces it checks each file itself
                problems.append(f"{name}: cannot check the paths: {result}")
            else:
                problems += [f"{name}: {problem}" for problem in result]
        if problems:
            raise ClusterError(
                "every worker must see the inputs and output folders at the same paths as this computer:\n  "
                + "\n  ".join(problems) + "\nno file was submitted"
            )
        linked = os.environ.get("VBLEND_LINKED") == "1"
        warm = {
            address: client.submit(
                _shipped(cluster_task.warm_up), linked, workers=[address], allow_other_workers=False, pure=False,
                key=f"vblend-{self.id}-warm-up-{n}",
            )
            for n, address in enumerate(sorted(workers))
        }
        version = vblend_version()
        deadline = time.monotonic() + WARM_UP_SECONDS
        while warm:
            for address, future in list(warm.items()):
                name = _worker_name(address, workers.get(address, {}))
                if future.done():
                    del warm[address]
                    try:
                        theirs = future.result()
                    except Exception as error:
                        raise ClusterError(f"{name} cannot run vblend: {error}; no file was submitted") from None
                    if theirs != version:
                        raise ClusterError(
                            f"{name} runs vblend {theirs}, this computer {version}: give every worker the same "
                            "checkout; no file was submitted"
                        )
                elif address not in self._worker_addresses():
                    # It left (killed, say): its warm-up, bound to its address, would wait for ever. A nanny's
                    # restart of it has another address; like any worker not seen here, it checks each file.
                    future.cancel()
                    del warm[address]
            if warm and time.monotonic() > deadline:
                names = ", ".join(_worker_name(a, workers.get(a, {})) for a in sorted(warm))
                raise ClusterError(f"{names}: vblend did not start in {WARM_UP_SECONDS} s; no file was submitted")
            time.sleep(POLL_SECONDS if warm else 0)

    def _worker_addresses(self) -> set[str]:
        return set(self.client.scheduler_info(n_workers=-1)["workers"])

    def _payload(self, index: int, path: str) -> dict:
        # What the worker the file lands on checks first, as the start checked the workers it saw: the input
        # (if this computer reads it: a missing one gets its line), the file's output folders known now.
        check_input = os.path.isfile(path) and os.access(path, os.R_OK)
        folders = [f for f in output_folders(self.run_state, [path]) if os.path.isdir(f)]
        return {
            "check_input": check_input, "folders": folders,
            "argv": self.argv, "index": index, "path": path, "cwd": os.getcwd(), "run": self.id,
            "protected": [p for p in self.run_state.protected if p],
            "linked": os.environ.get("VBLEND_LINKED") == "1", "version": vblend_version(),
        }

    def _submit_and_follow(self, distributed) -> None:
        client = self.client
        self.messages = distributed.Queue(f"vblend-{self.id}-messages", client=client)
        self.stop = distributed.Event(f"vblend-{self.id}-stop", client=client)
        self.alive = distributed.Variable(f"vblend-{self.id}-alive", client=client)
        self.beats = 0
        self.task = _shipped(cluster_task.run_file)
        self.futures = []
        self.handled: set[int] = set()
        try:
            while self.next_index < len(self.paths):
                self._step(distributed)
        except ClusterError:
            for index in sorted(self.finished):  # the files that finished keep their lines, in input order
                self.on_line(self.finished[index])
            raise
        except BaseException as error:
            self._stop(distributed, error)
            raise
        finally:
            for claimed in self.claimed:
                claimed.remove_leftovers(output_too=False)
            with contextlib.suppress(Exception):
                # A task still waiting for an answer (an attempt the scheduler gave up on while its worker
                # lived on) stops instead of waiting for ever.
                self.stop.set()
            with contextlib.suppress(Exception):
                self.messages.close()
            with contextlib.suppress(Exception):
                self.alive.delete()

    def _submit(self) -> None:
        """Files in input order, no more at once than the cluster has threads: so every earlier file a claim
        waits for is running or finished, never queued behind the waiting file on its busy worker."""
        threads = sum(w.get("nthreads", 1) for w in self.client.scheduler_info(n_workers=-1)["workers"].values())
        in_flight = len(self.futures) - len(self.handled)
        count = len(self.paths)
        while in_flight < max(1, threads) and len(self.futures) < count:
            index = len(self.futures)
            self.futures.append(self.client.submit(
                self.task, self._payload(index, self.paths[index]), key=f"vblend-{self.id}-{index}",
                priority=count - index, pure=False,
            ))
            in_flight += 1

    def _step(self, distributed) -> None:
        """One round: the tasks' messages, the files that finished, the lines now in order, the claims now answerable."""
        try:
            self.beats += 1
            if self.beats % 10 == 1:  # about once a second: the waiting tasks know the client is there
                self.alive.set(self.beats)
            self._submit()
            for message in self.messages.get(batch=True):
                self._take(message)
            for index, future in enumerate(self.futures):
                if index not in self.handled and future.done():
                    self._finish(index, future, distributed)
            if self.refused:
                self._refuse(distributed)
            while self.next_index in self.finished:
                # Written and forgotten as one step: a Ctrl-C in between gave a finished file a stopped line.
                with files.signals_held():
                    self.on_line(self.finished.pop(self.next_index))
                    self.next_index += 1
            self._answer()
        except OSError as error:  # (distributed's CommClosedError and TimeoutError are OSErrors)
            self._lost(error)
        if self.client.status != "running":
            self._lost(None)
        time.sleep(POLL_SECONDS)

    def _lost(self, error) -> None:
        why = f" ({error})" if error is not None else ""
        names = self._finished_names()
        raise ClusterError(
            f"lost the Dask scheduler{why}; "
            + (f"the files that finished: {', '.join(repr(n) for n in names)}" if names else "no file had finished")
            + f"; not finished: {', '.join(repr(p) for i, p in enumerate(self.paths) if p not in names)}"
        )

    def _take(self, message: dict) -> None:
        index = message.get("index", message.get("begun"))
        if "begun" in message:
            earlier = self.begun.get(index)
            self.begun[index] = message["attempt"]
            if earlier is not None:  # its worker died: the dead attempt's outputs go before the new one claims
                self._forget(index, earlier)
        elif "claim" in message:
            self.claims.append(message)

    def _forget(self, index: int, attempt: str | None) -> None:
        """What the dead attempt of a file claimed and left (attempt None: every attempt of it)."""
        for claimed in [c for c in self.claimed if c.index == index and attempt in (None, c.attempt)]:
            claimed.remove_leftovers(output_too=True)
            self.claimed.remove(claimed)
        for key in [k for k, owner in self.owner.items() if owner == index]:
            del self.owner[key], self.written[key]

    def _answer(self) -> None:
        """The claims of the first file without a line: every earlier file's paths are known."""
        for claim in [c for c in self.claims if c["index"] <= self.next_index]:
            self.claims.remove(claim)
            index = claim["index"]
            if claim["attempt"] != self.begun.get(index) or index in self.finished:
                continue  # a dead attempt's
            key = claim["claim"]
            taken_by = self.written.get(key)
            if taken_by is None:
                self.written[key], self.owner[key] = claim["by"], index
                if claim.get("path"):
                    self.claimed.append(_Claimed(index, claim["attempt"], claim["path"]))
            self._queue(claim["attempt"]).put({"taken_by": taken_by})

    def _queue(self, attempt: str):
        from distributed import Queue

        return Queue(f"vblend-{self.id}-{attempt}", client=self.client)

    def _finish(self, index: int, future, distributed) -> None:
        self.handled.add(index)
        path = self.paths[index]
        if future.status == "finished":
            result = future.result()
            if "refused" in result:  # the worker it landed on cannot run it: the batch stops, as at the start
                self.refused.append((index, result))
                return
            if "line" not in result:  # stopped: only the client stops a file, and then it writes the line
                return
            line = result["line"]
            for error, text in result.get("said", []):  # vblend's own messages of the file, as --jobs shows them
                say(text, error=error)
        elif future.status == "cancelled":
            self._lost(None)
        else:
            error = future.exception()
            if isinstance(error, distributed.KilledWorker):
                reason = (
                    f"the file was run {error.allowed_failures + 1} times and each time its worker died "
                    "(killed, or out of memory); the scheduler's distributed.scheduler.allowed-failures is "
                    f"{error.allowed_failures}"
                )
            else:
                reason = f"the task failed on the cluster: {type(error).__name__}: {error}"
            self._forget(index, None)
            line = worker_failed_line(self.run_state, path, reason)
        self.finished[index] = line
        self.on_finish(path, line, line.get("seconds", 0.0))

    def _refuse(self, distributed) -> None:
        """ClusterError naming the worker a file landed on that cannot run it (it was not there at the start
        check, or lost the share since), after the other files under way stopped and cleaned up after
        themselves; the files that finished meanwhile keep their lines."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        problems = []
        for index, result in self.refused:
            name = _worker_name(result["worker"], workers.get(result["worker"], {}))
            problems += [f"{name} (given '{self.paths[index]}'): {problem}" for problem in result["refused"]]
        self._halt(distributed, signal.SIGINT)
        names = self._finished_names()
        raise ClusterError(
            "every worker must see the inputs and output folders at the same paths as this computer, and run "
            "its vblend:\n  " + "\n  ".join(dict.fromkeys(problems)) + "\nthe batch was stopped; "
            + (f"the files that finished: {', '.join(repr(n) for n in names)}" if names else "no file had finished")
            + f"; not finished: {', '.join(repr(p) for p in self.paths if p not in names)}"
        )

    def _halt(self, distributed, signum: int) -> None:
        """No task starts, the running ones stop (their writes remove their temporary files) and are waited
        for; the lines of those that finished meanwhile join ``finished``."""
        with contextlib.suppress(Exception):
            self.stop.set()
        pending = [f for i, f in enumerate(self.futures) if i not in self.handled]
        with contextlib.suppress(Exception):  # the files under way said so: they get stopped lines
            for message in self.messages.get(batch=True):
                self._take(message)
        with contextlib.suppress(Exception):
            self.client.cancel([f for i, f in enumerate(self.futures) if i not in self.begun and i not in self.handled])
        for claim in self.claims:
            with contextlib.suppress(Exception):
                self._queue(claim["attempt"]).put({"stop": signum})
        self.claims.clear()
        deadline = time.monotonic() + STOP_SECONDS
        for future in pending:  # a running file removes its temporary files as it stops
            with contextlib.suppress(Exception):
                distributed.wait(future, timeout=max(0.1, deadline - time.monotonic()))
        for index, future in enumerate(self.futures):
            if index not in self.handled and index in self.begun:
                with contextlib.suppress(Exception):
                    if future.status == "finished" and "line" in future.result(timeout=1):
                        self.finished[index] = future.result()["line"]

    def _stop(self, distributed, error: BaseException) -> None:
        """Stopped (a signal): no task starts, the running ones stop; the finished lines and the stopped ones."""
        self._halt(distributed, getattr(error, "signum", signal.SIGINT))
        for index in range(self.next_index, len(self.paths)):
            if index in self.finished:
                line = self.finished[index]
            elif index in self.begun and isinstance(error, Interrupted):
                line = stopped_line(self.run_state, signal.Signals(error.signum).name, 128 + error.signum, self.paths[index])
            else:
                continue
            self.on_line(line)


@contextlib.contextmanager
def _quiet_dask_logs():
    """distributed logs a failed connection's retries, a lost scheduler and the like on stderr, with tracebacks;
    the batch's one clear error says it instead."""
    import logging

    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)
