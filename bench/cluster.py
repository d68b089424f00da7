"""One batch of 20 assets with --jobs 1, --jobs 2 and --scheduler on a local 2-worker cluster (issue 32).

    .venv-5.0/bin/python bench/cluster.py [--json PATH]

The assets: the four real rigs of ../shared/rigs (read in place) and 16 demo
tube rigs saved as .blend files (the demo's two rig sizes, alternating, each a
file of its own: a file named twice is refused). The chain is
``limit,palette,bake,export --frames 1:24 --output out/{stem}_{object}.npz``.
Each run is the command line a user types (tools/vblend.py, a fresh process).
``--scheduler`` runs on one worker, then on two (the second added to the same
cluster, tools/local_cluster.py), each warmed with a file first, so the
cluster's own start-up is not counted (it is reported apart). Reported per run: wall time, files per minute, the
files' own time (the lines' ``seconds``, summed) and the wall time per file
beyond it: per-file overhead = (wall x workers - sum of file seconds) / files.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
RIGS = ROOT.parent / "shared" / "rigs"
CHAIN = ["limit,palette,bake,export", "--frames", "1:24", "--output", "out/{stem}_{object}.npz"]
TUBES = 16


def _env() -> dict:
    env = dict(os.environ)
    env.pop("BLENDER_USER_RESOURCES", None)
    env.setdefault("VBLEND_LINKED", "1")  # the working tree, as bench/run.py measures it
    return env


def make_assets(folder: Path) -> list[str]:
    """The 16 tube rigs as .blend files (built in a child process), then the real rigs' paths."""
    script = f"""
import sys
sys.path.insert(0, {str(ROOT / 'tools')!r})
import extension, bpy
vblend = extension.install(linked=True)
for i in range({TUBES}):
    name, bones, influences, _radius = vblend.operators.verbs.demo.DEMO_RIGS[i % 2]
    bpy.ops.wm.read_homefile(use_empty=True)
    vblend.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=bones, max_influences=influences)
    bpy.ops.wm.save_as_mainfile(filepath={str(folder)!r} + f"/tube{{i:02d}}.blend")
"""
    subprocess.run([sys.executable, "-c", script], check=True, env=_env(), capture_output=True, timeout=600)
    real = sorted(str(p) for p in RIGS.glob("*/*") if p.suffix.lower() in (".glb", ".gltf", ".fbx"))
    return sorted(str(p) for p in folder.glob("tube*.blend")) + real


def run(work: Path, files: list[str], *extra: str) -> dict:
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    command = [sys.executable, str(ROOT / "tools" / "vblend.py"), *CHAIN, "--json", "-", *extra, *files]
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, env=_env(), cwd=work, timeout=1800, check=False)
    wall = time.perf_counter() - started
    lines = [json.loads(row) for row in result.stdout.decode().splitlines() if row.strip()]
    assert len(lines) == len(files), result.stderr.decode()[-3000:]
    return {"wall_seconds": round(wall, 2), "exit_code": result.returncode,
            "file_seconds": round(sum(line["seconds"] for line in lines), 2),
            "files_per_minute": round(60 * len(files) / wall, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", help="write the numbers here")
    args = parser.parse_args()
    import local_cluster

    work = Path(tempfile.mkdtemp(prefix="vblend-bench-cluster-"))
    try:
        (work / "in").mkdir()
        files = make_assets(work / "in")
        results = {"files": len(files), "chain": " ".join(CHAIN)}
        for name, extra, workers in (("jobs 1", ["--jobs", "1"], 1), ("jobs 2", ["--jobs", "2"], 2)):
            results[name] = run(work, files, *extra)
            results[name]["workers"] = workers
        started = time.perf_counter()
        cluster = local_cluster.start(1, log=subprocess.DEVNULL)
        try:
            results["cluster start seconds (scheduler and 1 worker)"] = round(time.perf_counter() - started, 2)
            # One worker against one process: what the cluster adds per file, with no second Blender competing.
            run(work, files[:1], "--scheduler", cluster.address)  # the worker imports bpy and vblend once
            results["scheduler (1 worker)"] = run(work, files, "--scheduler", cluster.address)
            results["scheduler (1 worker)"]["workers"] = 1
            cluster.workers.append(local_cluster.start_worker(cluster.address, "vblend-1", log=subprocess.DEVNULL))
            local_cluster.wait_for_workers(cluster.address, 2)
            run(work, files[:2], "--scheduler", cluster.address)
            results["scheduler (2 workers)"] = run(work, files, "--scheduler", cluster.address)
            results["scheduler (2 workers)"]["workers"] = 2
        finally:
            cluster.stop()
        for name in ("jobs 1", "jobs 2", "scheduler (1 worker)", "scheduler (2 workers)"):
            row = results[name]
            row["overhead_per_file_seconds"] = round(
                (row["wall_seconds"] * row["workers"] - row["file_seconds"]) / len(files), 2
            )
        text = json.dumps(results, indent=2)
        print(text)
        if args.json:
            Path(args.json).write_text(text + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
