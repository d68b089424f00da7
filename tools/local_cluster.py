"""A local Dask cluster for ``vblend --scheduler``: one scheduler and N workers, as plain processes.

    tools/dev cluster [--blender X] N      # prints the address, runs until Ctrl-C

Each process is the one a user starts by hand (docs/cluster.md) with this
venv's Python (the bpy module) and the checkout on PYTHONPATH:

    python -m distributed.cli.dask_scheduler --host 127.0.0.1 --port 0 --scheduler-file F --no-dashboard
    PYTHONPATH=CHECKOUT python -m distributed.cli.dask_worker ADDRESS --nthreads 1 --name vblend-I --no-dashboard

``dask scheduler`` and ``dask worker`` are the same commands. The tests start
one with ``start`` (tests/blender/cli/test_cli_cluster.py).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
# Worker deaths a file may cause before it fails with KilledWorker (the scheduler's setting; Dask's default is 3).
ALLOWED_FAILURES = 2


@dataclass
class LocalCluster:
    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)
    folder: str = ""

    def stop(self) -> None:
        """End every process this cluster started (by its own pid), workers first; waits for each."""
        for process in [*self.workers, self.scheduler]:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in [*self.workers, self.scheduler]:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=20)
        if self.folder:
            shutil.rmtree(self.folder, ignore_errors=True)  # the scheduler file


def _end_with_parent() -> None:
    """In the child before exec: SIGTERM when the process that started it dies (a killed test run leaves no
    cluster behind). Linux only; elsewhere ``stop`` alone ends them."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def worker_env(python_path: str = str(REPO_ROOT)) -> dict:
    """A worker's environment: the checkout importable, its own private Blender profile (tools/extension.py)."""
    env = dict(os.environ)
    env.pop("BLENDER_USER_RESOURCES", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (python_path, env.get("PYTHONPATH", "")) if p)
    return env


def worker_command(address: str, name: str) -> list[str]:
    return [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--name", name,
            "--no-dashboard"]


def start_worker(address: str, name: str, prefix: tuple[str, ...] = (), log=None) -> subprocess.Popen:
    """One ``dask worker``; ``prefix`` goes before the command (a test's ``unshare``)."""
    return subprocess.Popen([*prefix, *worker_command(address, name)], env=worker_env(), stdout=log, stderr=log,
                            stdin=subprocess.DEVNULL, preexec_fn=_end_with_parent)


def wait_for_workers(address: str, count: int, timeout: float = 120) -> None:
    """Until the scheduler has ``count`` workers; TimeoutError past ``timeout`` seconds."""
    from distributed import Client

    with Client(address, timeout="10s", set_as_default=False) as client:
        client.wait_for_workers(count, timeout=timeout)


def start(count: int, log=None, prefixes: dict[int, tuple[str, ...]] | None = None) -> LocalCluster:
    """A scheduler on a free local port and ``count`` workers, each registered before this returns."""
    folder = tempfile.mkdtemp(prefix="vblend-cluster-")
    scheduler_file = Path(folder) / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=str(ALLOWED_FAILURES))
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
         "--scheduler-file", str(scheduler_file), "--no-dashboard"],
        env=env, stdout=log, stderr=log, stdin=subprocess.DEVNULL, preexec_fn=_end_with_parent,
    )
    cluster = LocalCluster("", scheduler, folder=folder)
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text().strip():
            if scheduler.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the Dask scheduler did not start (exit {scheduler.poll()})")
            time.sleep(0.1)
        cluster.address = json.loads(scheduler_file.read_text())["address"]
        for index in range(count):
            prefix = (prefixes or {}).get(index, ())
            cluster.workers.append(start_worker(cluster.address, f"vblend-{index}", prefix, log))
        wait_for_workers(cluster.address, count)
    except BaseException:
        cluster.stop()
        raise
    return cluster


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not argv[0].isdigit() or int(argv[0]) < 1:
        print("usage: tools/dev cluster [--blender X] N   (N workers)", file=sys.stderr)
        return 2
    count = int(argv[0])
    cluster = start(count)
    print(f"Dask scheduler at {cluster.address} with {count} worker{'s' if count != 1 else ''}; Ctrl-C stops them.")
    print(f"  tools/dev vblend limit,palette,bake,export --output 'out/{{stem}}.npz' --scheduler {cluster.address} assets/",
          flush=True)
    try:
        while all(p.poll() is None for p in [cluster.scheduler, *cluster.workers]):
            time.sleep(1)
        print("a cluster process ended; stopping the others", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        cluster.stop()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
