"""--scheduler ADDRESS (issue 32): the batch on a Dask cluster gives the lines and bytes of --jobs 1.

One cluster per module, as users run it: a ``dask scheduler`` and two
``dask worker --nthreads 1`` processes started with this venv's Python and the
checkout on PYTHONPATH (tools/local_cluster.py). The second worker runs in its
own mount namespace where the folder ``CLIENT_ONLY`` is an empty tmpfs: a
path the client sees and that worker does not, as on a cluster whose share is
missing on one machine. Every run has a timeout, so a hung cluster fails the
test instead of stalling CI.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import bpy
import pytest
from cli_lines import run_vblend, validate_cli_line
from scene_tools import subprocess_env, vblend_command

if os.environ.get("VBLEND_REQUIRE_TOOLS") == "1":  # CI (.ci/run): tools/requirements.txt installs it, never a skip
    import distributed
else:
    distributed = pytest.importorskip("distributed", reason="tools/requirements.txt pins distributed for these tests")
import local_cluster  # noqa: E402 (tools/; tests/blender/conftest.py puts it on sys.path)

RUN_SECONDS = 600  # any one command line; a cluster that hangs fails the test
CHAIN = ("limit,palette,bake,export", "--frames", "1:3")


@pytest.fixture(scope="module")
def client_only():
    folder = Path(tempfile.mkdtemp(prefix="vblend-client-only-"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(client_only, tmp_path_factory):
    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is needed to give one worker a folder the client sees and it does not")
    log = open(tmp_path_factory.mktemp("cluster") / "cluster.log", "w")  # noqa: SIM115 (closed below)
    hide = ("unshare", "-m", "sh", "-c", 'mount -t tmpfs tmpfs "$0" && exec "$@"', str(client_only))
    started = local_cluster.start(2, log=log, prefixes={1: hide})
    try:
        yield started
    finally:
        started.stop()
        log.close()


@pytest.fixture
def address(cluster):
    """The scheduler's address, once both workers are there (a killed one is restarted by its nanny)."""
    local_cluster.wait_for_workers(cluster.address, 2)
    return cluster.address


def saved_tube(vb, path: Path, name: str = "Tube", bone_count: int = 3, rings: int = 24, sides: int = 12) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=bone_count, max_influences=3,
                                           rings=rings, sides=sides)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def without_times(value):
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def vblend(cwd: Path, *argv: str, env: dict | None = None) -> tuple[int, list[dict], str]:
    return run_vblend(cwd, *argv, env=env, timeout=RUN_SECONDS)


def outputs(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_chain_on_the_cluster_gives_the_lines_refusals_and_bytes_of_one_process(vb, tmp_path, address):
    # 'a_b.blend' (object 'c') and 'a.blend' (object 'b_c') both fill out/{stem}_{object}.npz: the second file
    # in input order is refused, whichever worker asks first, as one process refuses it.
    saved_tube(vb, tmp_path / "in" / "a_b.blend", name="c")
    saved_tube(vb, tmp_path / "in" / "a.blend", name="b_c", bone_count=4)
    saved_tube(vb, tmp_path / "in" / "z.blend", name="Body", bone_count=2)
    out = tmp_path / "out"
    out.mkdir()
    files = ["in/a_b.blend", "in/a.blend", "in/z.blend"]  # relative: resolved in the client's folder on each worker
    argv = [*CHAIN, "--output", "out/{stem}_{object}.npz", *files]

    one_code, one_lines, _ = vblend(tmp_path, *argv, "--jobs", "1")
    one_bytes = outputs(out)
    shutil.rmtree(out)
    out.mkdir()
    code, lines, err = vblend(tmp_path, *argv, "--scheduler", address)

    assert (code, [line["exit_code"] for line in lines]) == (one_code, [0, 2, 0]), err[-3000:]
    assert without_times(lines) == without_times(one_lines)
    assert "would be written twice in one run (already by 'c' of 'in/a_b.blend')" in lines[1]["error"]
    assert outputs(out) == one_bytes and sorted(one_bytes) == ["a_b_c.npz", "z_Body.npz"]
    for path, verdict in zip(files, ["passed", "FAILED (exit 2)", "passed"], strict=True):
        assert f"vblend: {path}: {verdict} in " in err  # each file's progress line, as with --jobs
    assert "vblend: 3 files: 2 passed, 1 failed, in " in err


def _worker_pids(client) -> dict[str, int]:
    """Each worker's address and pid, from the scheduler: a worker running bpy code holds the GIL, so asking the
    worker itself (client.run) can get its answer only once the file is done."""

    def pids(dask_scheduler) -> dict[str, int]:  # nested, so Dask pickles it by value: the scheduler cannot import tests
        return {address: state.pid for address, state in dask_scheduler.workers.items()}

    return client.run_on_scheduler(pids)


def _kill_the_worker_writing(address: str, folder: Path, killed: list, stop: threading.Event) -> None:
    """SIGKILL the worker running the batch's one file as soon as a write's temporary folder appears in ``folder``.

    The worker is found first (the one whose processing holds the file's task, which stays there until it
    dies), so that the kill follows the folder's appearance at once: asking the scheduler only once the folder
    was seen gave the write time to end under load, and then no kill came."""
    with distributed.Client(address, timeout="10s", set_as_default=False) as client:
        running: list = []
        while not running and not stop.is_set():
            running = [w for w, keys in client.processing().items() if any(_is_file_task(k, 0) for k in keys)]
            time.sleep(0.01)
        if stop.is_set():
            return
        pid = _worker_pids(client)[running[0]]
        while not stop.is_set():
            # (.vblend-tmp-check.* is a worker's check that it can write the folder, not an output's write)
            if any(n.startswith(".vblend-tmp-") and not n.startswith(".vblend-tmp-check.") for n in os.listdir(folder)):
                os.kill(pid, signal.SIGKILL)
                killed.append(running[0])
                return
            time.sleep(0.001)


def _is_file_task(key, index: int) -> bool:
    """Whether a Dask key is the task of the batch's file ``index`` (not a start-up check's warm-up)."""
    return isinstance(key, str) and key.endswith(f"-{index}") and "warm-up" not in key


def test_a_worker_killed_during_a_write_has_its_file_run_again_and_leaves_no_partial_output(vb, tmp_path, address):
    # 40k vertices: each output's write lasts tens of milliseconds, so the killer below sees its temporary folder.
    saved_tube(vb, tmp_path / "hero.blend", name="Body", bone_count=4, rings=400, sides=100)
    out = tmp_path / "out"
    out.mkdir()
    argv = ["bake,export", "--frames", "1:12", "--output", "out/{stem}.glb", "--output", "out/{stem}.npz", "hero.blend"]
    one_code, one_lines, _ = vblend(tmp_path, *argv, "--jobs", "1")
    one_npz = (out / "hero.npz").read_bytes()
    shutil.rmtree(out)
    out.mkdir()

    killed: list = []
    stop = threading.Event()
    killer = threading.Thread(target=_kill_the_worker_writing, args=(address, out, killed, stop), daemon=True)
    killer.start()
    try:
        code, lines, err = vblend(tmp_path, *argv, "--scheduler", address)
    finally:
        stop.set()
        killer.join(timeout=30)
    assert killed, "the worker writing the file was not caught during its write"
    assert code == one_code == 0, err[-3000:]
    assert without_times(lines) == without_times(one_lines)
    assert (out / "hero.npz").read_bytes() == one_npz
    assert sorted(p.name for p in out.iterdir()) == ["hero.glb", "hero.npz"]  # no .vblend-tmp-* left


def test_an_unreachable_scheduler_is_a_clear_error(vb, tmp_path):
    saved_tube(vb, tmp_path / "a.blend")
    code, lines, err = vblend(tmp_path, "verify", "--scheduler", "tcp://127.0.0.1:9", "a.blend")
    assert code == 2 and lines == []
    assert "vblend: --scheduler tcp://127.0.0.1:9: cannot reach the Dask scheduler" in err, err[-3000:]
    assert "no file was run" in err


def test_an_input_or_output_folder_a_worker_cannot_see_is_named_with_the_worker_and_nothing_is_submitted(
    vb, tmp_path, address, client_only
):
    hidden = saved_tube(vb, client_only / "hidden.blend")
    visible = saved_tube(vb, tmp_path / "visible.blend")
    out = client_only / "out"  # the client sees it; worker vblend-1 sees an empty tmpfs there
    out.mkdir()
    code, lines, err = vblend(tmp_path, "bake,export", "--frames", "1:2", "--output", str(out / "{stem}.npz"),
                              "--scheduler", address, str(visible), str(hidden))
    assert code == 2 and lines == [], err[-3000:]
    worker = "(name vblend-1, host 127.0.0.1)"
    assert f"{worker}: cannot read the input '{hidden}': No such file or directory" in err
    assert f"{worker}: cannot write to the output folder '{out}': No such file or directory" in err
    assert "vblend-0" not in err and str(visible) not in err  # what every worker sees is not named
    assert "no file was submitted" in err
    assert list(out.iterdir()) == []


def test_without_distributed_the_scheduler_option_says_how_to_install_it(vb, tmp_path):
    blocker = tmp_path / "site"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text("import sys\nsys.modules['distributed'] = None  # import fails\n")
    env = subprocess_env()
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(blocker), env.get("PYTHONPATH")) if p)
    saved_tube(vb, tmp_path / "a.blend")
    code, lines, err = vblend(tmp_path, "verify", "--scheduler", "tcp://127.0.0.1:9", "a.blend", env=env)
    assert code == 2 and lines == []
    assert "--scheduler needs the Dask 'distributed' package" in err, err[-3000:]
    assert f"install it with: {sys.executable} -m pip install 'distributed==" in err


def test_ctrl_c_cancels_the_pending_files_and_writes_the_stopped_lines(vb, tmp_path, address):
    for index in range(6):
        saved_tube(vb, tmp_path / "in" / f"t{index}.blend", name=f"Tube{index}", bone_count=4)
    out = tmp_path / "out"
    out.mkdir()
    command = vblend_command("bake,export", "--frames", "1:40", "--output", "out/{stem}.glb", "--json", "-",
                             "--scheduler", address, "in")
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(), cwd=tmp_path)
    err = b""
    deadline = time.monotonic() + RUN_SECONDS
    try:
        while b": passed in " not in err:  # the first file finished: the next ones are running or pending
            ready, _, _ = select.select([process.stderr], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(process.stderr.fileno(), 65536) if ready else b""
            assert chunk, err.decode("utf-8", "replace")[-3000:]  # ended, or nothing within RUN_SECONDS
            err += chunk
        process.send_signal(signal.SIGINT)
        stdout, rest = process.communicate(timeout=RUN_SECONDS)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    err = (err + rest).decode("utf-8", "replace")
    assert process.returncode == 128 + signal.SIGINT, err[-3000:]
    assert "Traceback" not in err
    lines = [validate_cli_line(json.loads(row)) for row in stdout.decode("utf-8").splitlines()]
    passed = [line for line in lines if line["exit_code"] == 0]
    stopped = [line for line in lines if line["exit_code"] == 130]
    # The files not started get no line; one that finished meanwhile keeps its own (under load the file
    # running beside the first may finish before the signal arrives: then no file is under way).
    shown = [(line["file"], line["exit_code"], line["error"]) for line in lines]
    assert passed and len(passed) + len(stopped) == len(lines) < 6, (shown, err[-3000:])
    assert all(line["error"] == "interrupted by SIGINT" for line in stopped)
    assert [line["file"] for line in lines] == [f"in/t{index}.blend" for index in range(len(lines))]  # input order
    # No temporary file, and an output for each passed file only (a stopped file's write cleaned up after itself).
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{Path(line['file']).stem}.glb" for line in passed)


def test_a_file_that_kills_its_workers_past_the_retries_gets_a_failed_line_and_the_batch_goes_on(vb, tmp_path, address):
    # tools/local_cluster.py's scheduler allows 2 failures: the third worker to die running the file fails it.
    # The doomed file has 40k vertices and 80 frames, so each run of it lasts seconds, against the 10 ms polling
    # below: a 288-vertex file ran in 0.1 s, and under CI's load its third run once finished before it was seen.
    saved_tube(vb, tmp_path / "a.blend", name="Doomed", rings=400, sides=100)
    saved_tube(vb, tmp_path / "b.blend", name="Fine")
    out = tmp_path / "out"
    out.mkdir()
    command = vblend_command("bake,export", "--frames", "1:80", "--output", "out/{stem}.glb", "--json", "-",
                             "--scheduler", address, "a.blend", "b.blend")
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(), cwd=tmp_path)
    deaths = local_cluster.ALLOWED_FAILURES + 1
    killed = []
    try:
        with distributed.Client(address, timeout="10s", set_as_default=False) as client:
            deadline = time.monotonic() + RUN_SECONDS
            while process.poll() is None and len(killed) < deaths and time.monotonic() < deadline:
                for worker, keys in client.processing().items():
                    if any(_is_file_task(key, 0) for key in keys):  # a.blend's task
                        pid = _worker_pids(client).get(worker)
                        if isinstance(pid, int) and pid not in killed:
                            os.kill(pid, signal.SIGKILL)
                            killed.append(pid)
                time.sleep(0.01)
        stdout, err = process.communicate(timeout=RUN_SECONDS)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    err = err.decode("utf-8", "replace")
    assert len(killed) == deaths and process.returncode == 3, err[-3000:]
    first, second = [validate_cli_line(json.loads(row)) for row in stdout.decode("utf-8").splitlines()]
    assert first["file"] == "a.blend" and first["exit_code"] == 3
    assert first["error"] == (
        f"the file was run {deaths} times and each time its worker died (killed, or out of memory); "
        f"the scheduler's distributed.scheduler.allowed-failures is {deaths - 1}"
    )
    assert second["file"] == "b.blend" and second["exit_code"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["b.glb"]  # nothing of a.blend's, no temporary file
