"""--jobs N: the files of a batch in N worker processes.

Each worker is the same command line with ``--worker`` put right after the
verb (argv as given otherwise: in worker mode its FILEs, ``--jobs`` and
``--json`` are ignored), so every file runs in a fresh scene exactly as with
``--jobs 1``. The parent and a worker speak JSON lines (ASCII, so no path
can break the framing: a newline or a ':' in a name is escaped):

    parent -> worker (stdin)      {"protected": [PATH, ...]}   once: the inputs and the --json file
                                  {"file": PATH}               run this file
                                  {"taken_by": BY | null}      the answer to a claim
    worker -> parent (its stdout) {"claim": PATH, "by": BY}    the file is about to write PATH
                                  {"line": LINE}               the file's JSON line

The worker keeps its real stdout for these messages only (everything else
printed goes to stderr). The parent answers a claim of the i-th file only
when every earlier file has its line: the paths they wrote are then all
known, so a path written twice is refused in the very file, and with the very
message ("already by ..."), that one process refuses. The parent writes the
lines in input order (the same lines as ``--jobs 1``, times aside) and reports
each file on stderr as it finishes. A worker's stderr (Blender's and the
importers' logs) comes through the parent line by line: Blender writes a log
line in several pieces, and a progress line written meanwhile would land
inside it.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

from .. import files
from .output import Interrupted, write_stderr_line

__all__ = ["worker_argv", "run_in_workers", "WorkerChannel"]

WORKER_FLAG = "--worker"


def worker_argv(argv: list[str]) -> list[str]:
    """The worker's command line: ``argv`` as given, with ``--worker`` right after the verb.

    Nothing is taken out by matching words (a FILE named like an option's
    value, ``--object Body Body/``, stayed and was removed in turn): in worker
    mode the FILEs, ``--jobs`` and ``--json`` are parsed and ignored, and
    right after the verb ``--worker`` can be nobody's value nor a FILE.
    """
    return [argv[0], WORKER_FLAG, *argv[1:]]


def _encode(message: dict) -> str:
    """One protocol line: ASCII JSON (a path's newline, ':' or undecodable byte is escaped), newline-ended."""
    return json.dumps(message, allow_nan=False, default=files.json_default) + "\n"


class WorkerChannel:
    """The worker's end: requests from stdin, claims and lines on the real stdout (kept for them alone)."""

    def __init__(self) -> None:
        sys.stdout.flush()
        self._out = os.fdopen(os.dup(1), "w", encoding="ascii", buffering=1)
        # Whatever else is printed (Blender's C code, an importer) goes to stderr, never into the protocol.
        os.dup2(2, 1)
        self._in = sys.stdin

    def requests(self) -> Iterator[dict]:
        """Each request of the parent, until it closes stdin."""
        for text in iter(self._in.readline, ""):
            if text.strip():
                yield json.loads(text)

    def send(self, message: dict) -> None:
        self._out.write(_encode(message))
        self._out.flush()

    def reserve(self, path: str, by: str) -> str | None:
        """Ask the parent for ``path``: None when it is this file's now, else who wrote it already."""
        self.send({"claim": path, "by": by})
        text = self._in.readline()
        if not text:  # the parent closes it unanswered only when a signal stops it: this worker stops too
            raise Interrupted(signal.SIGTERM)
        return json.loads(text)["taken_by"]


def _relay_lines(stream) -> None:
    """Copy a worker's stderr to ours, one whole line at a time, until it closes."""
    for line in iter(stream.readline, ""):
        write_stderr_line(line)
    stream.close()


_STOP = object()  # the answer to a claim once the parent is stopping: the worker is ended, not answered


def _worker_loop(command: list[str], env: dict, protected: list[str], tasks: queue.Queue, results: queue.Queue) -> None:
    """Feed paths to one worker process until the tasks run out; each report goes to ``results``.

    Reports, (kind, index, payload): ("started", None, process), ("begun", index, None),
    ("claim", index, (path, by, reply queue)), ("line", index, (line, seconds)), ("failed", index, reason),
    ("dead", None, reason) for a worker that could not start, ("done", None, process).
    """
    try:
        process = subprocess.Popen(
            command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            encoding="utf-8",
            errors="replace",
            bufsize=1,
        )
    except OSError as error:
        results.put(("dead", None, f"cannot start a worker ({error.strerror or error})"))
        return
    relay = threading.Thread(target=_relay_lines, args=(process.stderr,), name="vblend-worker-stderr", daemon=True)
    relay.start()
    results.put(("started", None, process))

    def send(message: dict) -> bool:
        try:
            process.stdin.write(_encode(message))
            process.stdin.flush()
        except OSError:
            return False
        return True

    try:
        alive = send({"protected": protected})  # a worker that died at once leaves its files to the others
        while alive:
            try:
                index, path = tasks.get_nowait()
            except queue.Empty:
                break
            results.put(("begun", index, None))
            started = time.perf_counter()
            alive = _run_one(process, send, index, path, started, results)
    finally:
        if process.stdin:
            try:
                process.stdin.close()
            except OSError:
                pass
        process.wait()
        relay.join()  # the pipe closes with the process: every line it wrote is out
        results.put(("done", None, process))


def _run_one(process, send, index: int, path: str, started: float, results: queue.Queue) -> bool:
    """One file in the worker: its claims answered through the parent, then its line; False when the worker is gone."""
    if not send({"file": path}):
        answer = ""
    else:
        while True:
            try:
                answer = process.stdout.readline()
            except OSError:
                answer = ""
            try:
                message = json.loads(answer) if answer else None
            except ValueError:
                message = None
            if answer and not (isinstance(message, dict) and ("claim" in message or "line" in message)):
                # Printed before the worker kept its stdout for the protocol (Blender's banner under the binary).
                write_stderr_line(answer)
                continue
            if isinstance(message, dict) and "claim" in message:
                reply: queue.Queue = queue.Queue()
                results.put(("claim", index, (message["claim"], str(message.get("by")), reply)))
                taken_by = reply.get()
                if taken_by is _STOP:
                    return False
                if not send({"taken_by": taken_by}):
                    # It died waiting for the answer: its file needs a line, or every later file's claim waits for it.
                    process.wait()
                    results.put(("failed", index, f"the worker process ended (exit {process.returncode}) while running '{path}'"))
                    return False
                continue
            break
    if not answer:
        results.put(("failed", index, f"the worker process ended (exit {process.poll()}) while running '{path}'"))
        return False
    if isinstance(message.get("line"), dict):
        results.put(("line", index, (message["line"], time.perf_counter() - started)))
    else:
        results.put(("failed", index, f"the worker wrote no JSON line: {answer[:200]!r}"))
    return True


def run_in_workers(
    command: list[str],
    env_changes: dict,
    paths: list[str],
    jobs: int,
    failed_line,
    on_line,
    on_finish,
    stopped_line,
    protected: list[str] = (),
) -> None:
    """Run ``paths`` in ``jobs`` workers; ``on_line(index, line dict)`` in input order as lines complete.

    on_finish(path, line, seconds) : as each file finishes, in the order they do.
    protected : the paths no output may be (the inputs, the --json file), handed to each worker.

    failed_line(path, reason) -> dict : the line of a file whose worker died.
    stopped_line(path, error) -> dict | None : the line of a file a worker was running when
    ``error`` (an interruption: a signal) stopped the parent; None for none.
    Stopped, the parent still writes, in input order, the lines of the files that had finished
    (those held back for an earlier file too) and a stopped line for each file under way, then
    ends the worker processes (by their own pids) and re-raises.
    """
    env = dict(os.environ)
    for name, value in env_changes.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    tasks: queue.Queue = queue.Queue()
    for item in enumerate(paths):
        tasks.put(item)
    results: queue.Queue = queue.Queue()
    count = max(1, min(jobs, len(paths)))
    protected = list(protected)
    threads = [
        threading.Thread(target=_worker_loop, args=(command, env, protected, tasks, results), daemon=True)
        for _ in range(count)
    ]
    for thread in threads:
        thread.start()
    processes = []
    finished: dict[int, tuple[dict, float]] = {}
    begun: set[int] = set()
    written: dict[str, str] = {}  # every output path claimed so far -> who claimed it (the --jobs 1 run's ``outputs``)
    claims: list[tuple[int, str, str, queue.Queue]] = []  # claims waiting for every earlier file's line
    next_index = 0
    running = count
    stopping = False  # once interrupted, a worker that dies was ended by the parent: its file gets a stopped line

    unanswered: set[int] = set()  # files stopped waiting for a claim: whatever their worker says, they were stopped

    def answer_claims() -> None:
        """Answer the claims of the first file without a line: every earlier file's paths are known."""
        for claim in [c for c in claims if stopping or c[0] == next_index]:
            claims.remove(claim)
            index, path, by, reply = claim
            if stopping:
                unanswered.add(index)
                reply.put(_STOP)
                continue
            reply.put(written.get(path))
            written.setdefault(path, by)

    def take(kind, index, payload) -> None:
        """One report of a worker thread: a process started, a file begun, claimed or answered, a worker gone."""
        nonlocal running
        if kind == "started":
            processes.append(payload)
            return
        if kind == "begun":
            begun.add(index)
            return
        if kind == "claim":
            path, by, reply = payload
            claims.append((index, path, by, reply))
            return
        if kind in ("done", "dead"):
            running -= 1
            if kind == "dead" and not running:
                while True:  # no worker could start: every file left gets a line saying so
                    try:
                        left, path = tasks.get_nowait()
                    except queue.Empty:
                        break
                    finished[left] = (failed_line(path, payload), 0.0)
            return
        if index in unanswered:
            return
        if stopping and kind == "line" and str(payload[0].get("error") or "").startswith("interrupted by"):
            return  # the worker's stopped line names the SIGTERM the parent ended it with; the parent's names its own
        if kind == "failed":
            if stopping:
                return
            finished[index] = (failed_line(paths[index], payload), 0.0)
        else:
            finished[index] = payload
        on_finish(paths[index], finished[index][0], finished[index][1])

    try:
        while running:
            take(*results.get())
            while next_index in finished:
                line, _seconds = finished.pop(next_index)
                on_line(next_index, line)
                next_index += 1
            answer_claims()
        # Workers that died left files never handed out: run nothing, say so.
        while True:
            try:
                left, path = tasks.get_nowait()
            except queue.Empty:
                break
            finished[left] = (failed_line(path, "no worker process was left to run it"), 0.0)
        while next_index < len(paths):
            line, _seconds = finished.pop(next_index, (failed_line(paths[next_index], "the worker process ended"), 0.0))
            on_line(next_index, line)
            next_index += 1
        for thread in threads:
            thread.join()  # each said "done" or "dead" as its last act: no thread outlives the call
    except BaseException as error:
        stopping = True
        while True:  # no worker takes another file
            try:
                tasks.get_nowait()
            except queue.Empty:
                break
        for thread in threads:
            while thread.is_alive():
                # What the threads reported meanwhile (a worker that started late among it), and
                # every worker process ended: each thread then ends with its process.
                try:
                    while True:
                        take(*results.get_nowait())
                except queue.Empty:
                    pass
                answer_claims()  # a thread waiting for an answer is told to stop
                for process in processes:
                    if process.poll() is None:
                        process.terminate()
                thread.join(0.1)
        try:
            while True:  # the threads' last reports
                take(*results.get_nowait())
        except queue.Empty:
            pass
        for index in range(next_index, len(paths)):
            if index in finished:
                line = finished[index][0]
            else:
                line = stopped_line(paths[index], error) if index in begun else None
            if line is not None:
                on_line(index, line)
        raise
