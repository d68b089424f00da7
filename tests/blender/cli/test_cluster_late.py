"""--scheduler: workers the start-up check did not see, and what the batch says when the cluster refuses it.

The start checks every worker it sees (docs/cluster.md); a worker that joins later, or a nanny's restart of a
checked one (a new address), is checked by each file that lands on it, before the file runs. The scenes are
made without timing: the first worker is frozen (SIGSTOP) while it runs the first file, so the file the
client submits once the late worker registered can only go to that worker (the scheduler gives a task to the
least busy worker), and it is let go once the scheduler shows that file on the late worker.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_lines import validate_cli_line
from scene_tools import subprocess_env, vblend_command
from test_cli_cluster import RUN_SECONDS, outputs, saved_tube, vblend, without_times

if os.environ.get("VBLEND_REQUIRE_TOOLS") == "1":  # CI (.ci/run): tools/requirements.txt installs it, never a skip
    import distributed
else:
    distributed = pytest.importorskip("distributed", reason="tools/requirements.txt pins distributed for these tests")
import local_cluster  # noqa: E402 (tools/; tests/blender/conftest.py puts it on sys.path)

SUMMARY = re.compile(r"^vblend: \d+ files?: ", re.MULTILINE)
LATE = "vblend-late"


@pytest.fixture
def cluster(tmp_path_factory):
    """A scheduler and one worker (vblend-0) of this test's own: the test adds its late worker to it."""
    log = open(tmp_path_factory.mktemp("cluster") / "cluster.log", "w")  # noqa: SIM115 (closed below)
    started = local_cluster.start(1, log=log)
    started.log = log
    try:
        yield started
    finally:
        started.stop()
        log.close()


def _hiding(folder: Path) -> tuple[str, ...]:
    """A worker's command prefix: its own mount namespace where ``folder`` is an empty tmpfs (test_cli_cluster.py)."""
    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is needed to give one worker a folder the client sees and it does not")
    return ("unshare", "-m", "sh", "-c", 'mount -t tmpfs tmpfs "$0" && exec "$@"', str(folder))


def _where(client) -> tuple[dict, dict]:
    """From the scheduler: each worker's name -> pid, and each task key -> the names of the workers running or holding it."""

    def scheduler_view(dask_scheduler) -> tuple[dict, dict]:  # nested: pickled by value (the scheduler cannot import tests)
        pids = {str(ws.name): ws.pid for ws in dask_scheduler.workers.values()}
        tasks = {}
        for key, ts in dask_scheduler.tasks.items():
            holders = [ts.processing_on] if ts.processing_on is not None else list(ts.who_has or ())
            tasks[str(key)] = [str(ws.name) for ws in holders]
        return pids, tasks

    return client.run_on_scheduler(scheduler_view)


def _file_task(tasks: dict, index: int) -> list[str]:
    """The names of the workers running or holding the batch's file ``index`` (not a start-up warm-up)."""
    return next((names for key, names in tasks.items() if key.endswith(f"-{index}") and "warm-up" not in key), [])


def _run_with_a_late_worker(cluster, cwd: Path, argv: list[str], prefix: tuple[str, ...] = ()):
    """The batch, with worker vblend-late started once vblend-0 runs the first file; (exit code, lines, stderr).

    vblend-0 is frozen from then until the scheduler shows the second file on vblend-late."""
    command = vblend_command(*argv, "--json", "-", "--scheduler", cluster.address)
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(), cwd=cwd)
    frozen = None
    deadline = time.monotonic() + RUN_SECONDS
    try:
        with distributed.Client(cluster.address, timeout="10s", set_as_default=False) as client:
            pids, tasks = _where(client)
            while _file_task(tasks, 0) != ["vblend-0"]:
                assert process.poll() is None and time.monotonic() < deadline, "the first file never ran on vblend-0"
                time.sleep(0.01)
                pids, tasks = _where(client)
            frozen = pids["vblend-0"]
            os.kill(frozen, signal.SIGSTOP)  # its file cannot finish: the next file waits for a worker with room
            cluster.workers.append(local_cluster.start_worker(cluster.address, LATE, prefix, cluster.log))
            while _file_task(tasks, 1) != [LATE]:
                assert process.poll() is None and time.monotonic() < deadline, ("the second file never reached", tasks)
                time.sleep(0.01)
                pids, tasks = _where(client)
    finally:
        if frozen is not None:
            os.kill(frozen, signal.SIGCONT)
    try:
        stdout, err = process.communicate(timeout=RUN_SECONDS)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    lines = [validate_cli_line(json.loads(row)) for row in stdout.decode("utf-8").splitlines()]
    return process.returncode, lines, err.decode("utf-8", "replace")


def _tubes(vb, folder: Path, count: int) -> list[str]:
    for index in range(count):
        saved_tube(vb, folder / f"t{index}.blend", name=f"Tube{index}", bone_count=3 + index % 2)
    return [str(folder / f"t{index}.blend") for index in range(count)]


def test_a_worker_that_joins_during_the_batch_runs_files_with_the_lines_and_bytes_of_one_process(vb, tmp_path, cluster):
    files = _tubes(vb, tmp_path / "in", 4)
    out = tmp_path / "out"
    out.mkdir()
    argv = ["bake,export", "--frames", "1:10", "--output", "out/{stem}.npz", *files]
    one_code, one_lines, _ = vblend(tmp_path, *argv, "--jobs", "1")
    one_bytes = outputs(out)
    shutil.rmtree(out)
    out.mkdir()

    code, lines, err = _run_with_a_late_worker(cluster, tmp_path, argv)

    assert code == one_code == 0, err[-3000:]
    assert without_times(lines) == without_times(one_lines)
    assert outputs(out) == one_bytes and len(one_bytes) == 4
    assert "vblend: 4 files: 4 passed, 0 failed, in " in err


def test_a_worker_that_joins_during_the_batch_and_cannot_see_an_input_stops_it_with_a_clear_error(vb, tmp_path, cluster):
    share = tmp_path / "share"  # the client and vblend-0 see it; vblend-late sees an empty tmpfs there
    files = _tubes(vb, share, 4)
    out = tmp_path / "out"
    out.mkdir()

    code, lines, err = _run_with_a_late_worker(
        cluster, tmp_path, ["bake,export", "--frames", "1:10", "--output", "out/{stem}.npz", *files], _hiding(share)
    )

    assert code == 2, err[-3000:]
    assert "Traceback" not in err
    assert f"(name {LATE}, host 127.0.0.1) (given '{files[1]}'): cannot read the input '{files[1]}': No such file" in err
    assert "the batch was stopped; " in err and repr(files[1]) in err.split("; not finished: ")[1].splitlines()[0]
    assert not SUMMARY.search(err), err[-3000:]  # not "0 files: 0 passed, 0 failed": the error says what ran
    # vblend-0's file, let go once the batch stopped, was stopped (or had just finished): no other file ran.
    assert [line["file"] for line in lines] in ([], [files[0]]) and all(line["passed"] for line in lines)
    assert sorted(p.name for p in out.iterdir()) == [f"{Path(line['file']).stem}.npz" for line in lines]  # no temporary file


def test_a_worker_killed_during_the_start_up_check_does_not_hang_the_batch(vb, tmp_path, cluster):
    """Its warm-up task is bound to its address: once it is gone the batch goes on with the others (its nanny's
    restart, at a new address, checks each file that reaches it)."""
    cluster.workers.append(local_cluster.start_worker(cluster.address, "vblend-1", (), cluster.log))
    local_cluster.wait_for_workers(cluster.address, 2)
    files = _tubes(vb, tmp_path / "in", 3)
    command = vblend_command("verify", "--json", "-", "--scheduler", cluster.address, *files)
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(), cwd=tmp_path)
    killed = False
    deadline = time.monotonic() + RUN_SECONDS
    try:
        with distributed.Client(cluster.address, timeout="10s", set_as_default=False) as client:
            while not killed:  # a fresh worker's warm-up imports bpy: seconds
                assert process.poll() is None and time.monotonic() < deadline, "no warm-up was seen on vblend-1"
                pids, tasks = _where(client)
                if any("warm-up" in key and names == ["vblend-1"] for key, names in tasks.items()):
                    os.kill(pids["vblend-1"], signal.SIGKILL)
                    killed = True
                time.sleep(0.01)
        # Before, the batch waited WARM_UP_SECONDS (600 s) for the dead worker's warm-up.
        stdout, err = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    err = err.decode("utf-8", "replace")
    lines = [validate_cli_line(json.loads(row)) for row in stdout.decode("utf-8").splitlines()]
    assert process.returncode == 0, err[-3000:]
    assert [(line["file"], line["passed"]) for line in lines] == [(f, True) for f in files]


def test_a_cluster_that_refuses_the_batch_prints_no_summary_as_a_batch_refused_with_jobs(vb, tmp_path):
    tube = saved_tube(vb, tmp_path / "a.blend")
    code, lines, err = vblend(tmp_path, "verify", "--scheduler", "tcp://127.0.0.1:9", str(tube))
    assert (code, lines) == (2, []) and "cannot reach the Dask scheduler" in err and "no file was run" in err
    assert not SUMMARY.search(err), err[-3000:]  # it said "vblend: 0 files: 0 passed, 0 failed"
    code, lines, err = vblend(tmp_path, "verify", "--jobs", "2", str(tube), str(tube))  # a batch-level refusal
    assert (code, lines) == (2, []) and "No file was run." in err
    assert not SUMMARY.search(err), err[-3000:]
