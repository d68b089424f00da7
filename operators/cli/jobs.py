"""--jobs N: the files of a batch in N worker processes.

Each worker is the same command line in worker mode (``--worker --json -``):
it reads one input path per line on stdin and answers with that file's JSON
line on stdout, so every file runs in a fresh scene exactly as with
``--jobs 1``. The parent writes the lines in input order (the same lines as
``--jobs 1``, times aside) and reports each file on stderr as it finishes.
A worker's stderr (Blender's and the importers' logs) comes through the
parent line by line: Blender writes a log line in several pieces, and a
progress line written meanwhile would land inside it.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import threading
import time

from .output import write_stderr_line

__all__ = ["worker_argv", "run_in_workers"]


def worker_argv(argv: list[str], file_arguments: list[str]) -> list[str]:
    """``argv`` without its FILEs, --jobs and --json, plus ``--worker --json -``."""
    rest = list(argv[1:])
    files = list(file_arguments)
    if "--" in rest:
        # What follows "--" is FILEs only, the last of file_arguments.
        after = len(rest) - rest.index("--") - 1
        rest, files = rest[: rest.index("--")], files[: len(files) - after]
    kept: list[str] = []
    skip = False
    for token in rest:
        if skip:
            skip = False
            continue
        if token in ("--jobs", "--json"):
            skip = True
            continue
        if token.startswith(("--jobs=", "--json=")):
            continue
        if token in files:
            files.remove(token)
            continue
        kept.append(token)
    return [argv[0], *kept, "--worker", "--json", "-"]


def _relay_lines(stream) -> None:
    """Copy a worker's stderr to ours, one whole line at a time, until it closes."""
    for line in iter(stream.readline, ""):
        write_stderr_line(line)
    stream.close()


def _worker_loop(command: list[str], env: dict, tasks: queue.Queue, results: queue.Queue) -> None:
    """Feed paths to one worker process until the tasks run out; each answer goes to ``results``."""
    try:
        process = subprocess.Popen(
            command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            text=True,
            errors="replace",
            bufsize=1,
        )
    except OSError as error:
        results.put(("dead", None, f"cannot start a worker ({error.strerror or error})"))
        return
    relay = threading.Thread(target=_relay_lines, args=(process.stderr,), name="vblend-worker-stderr", daemon=True)
    relay.start()
    results.put(("started", process, None))
    try:
        while True:
            try:
                index, path = tasks.get_nowait()
            except queue.Empty:
                break
            results.put(("begun", index, None))
            started = time.perf_counter()
            try:
                process.stdin.write(path + "\n")
                process.stdin.flush()
                answer = process.stdout.readline()
            except OSError:
                answer = ""
            if not answer:
                results.put((index, None, f"the worker process ended (exit {process.poll()}) while running '{path}'"))
                break
            results.put((index, answer, time.perf_counter() - started))
    finally:
        if process.stdin:
            try:
                process.stdin.close()
            except OSError:
                pass
        process.wait()
        relay.join()  # the pipe closes with the process: every line it wrote is out
        results.put(("done", process, None))


def run_in_workers(
    command: list[str], env_changes: dict, paths: list[str], jobs: int, failed_line, on_line, on_finish, stopped_line
) -> None:
    """Run ``paths`` in ``jobs`` workers; ``on_line(index, line dict)`` in input order as lines complete.

    on_finish(path, line, seconds) : as each file finishes, in the order they do.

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
    threads = [threading.Thread(target=_worker_loop, args=(command, env, tasks, results), daemon=True) for _ in range(count)]
    for thread in threads:
        thread.start()
    processes = []
    finished: dict[int, tuple[dict, float]] = {}
    begun: set[int] = set()
    next_index = 0
    running = count
    stopping = False  # once interrupted, a worker that dies was ended by the parent: its file gets a stopped line

    def take(index, payload, extra) -> None:
        """One report of a worker thread: a process started, a file begun or answered, a worker gone."""
        nonlocal running
        if index == "started":
            processes.append(payload)
            return
        if index == "begun":
            begun.add(payload)
            return
        if index in ("done", "dead"):
            running -= 1
            if index == "dead" and not running:
                while True:  # no worker could start: every file left gets a line saying so
                    try:
                        left, path = tasks.get_nowait()
                    except queue.Empty:
                        break
                    finished[left] = (failed_line(path, extra), 0.0)
            return
        if payload is None:
            if stopping:
                return
            finished[index] = (failed_line(paths[index], extra), 0.0)
        else:
            try:
                finished[index] = (json.loads(payload), extra)
            except ValueError:
                finished[index] = (failed_line(paths[index], f"the worker wrote no JSON line: {payload[:200]!r}"), extra)
        on_finish(paths[index], finished[index][0], finished[index][1])

    try:
        while running:
            take(*results.get())
            while next_index in finished:
                line, _seconds = finished.pop(next_index)
                on_line(next_index, line)
                next_index += 1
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
