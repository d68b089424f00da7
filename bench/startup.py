"""tools/vblend.py's start-up time against its targets (issue 15), in fresh processes.

    .venv-5.0/bin/python bench/startup.py             # 5 repeats of each
    .venv-5.0/bin/python bench/startup.py --repeats 9

Measures, with a cache folder of its own (VBLEND_CACHE_DIR, tools/extension.py):
the first run after a change of sources (builds the zip and installs it into
the cache), then, warm, ``--version``, ``--help`` and ``verify`` of a small
.blend (a 288-vertex tube, 24 frames). Prints the median and the fastest of
each with its target, met or missed. Wall-clock times move with the machine's
load: this is a measurement, not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
VBLEND = REPO / "tools" / "vblend.py"
TARGETS = {"--version": 1.0, "--help": 1.0, "verify small.blend": 2.0}


def _timed(argv: list[str], env: dict) -> float:
    started = time.perf_counter()
    result = subprocess.run([sys.executable, str(VBLEND), *argv], env=env, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"tools/vblend.py {' '.join(argv)} exited {result.returncode}:\n{result.stderr}")
    return elapsed


def _small_blend(folder: Path, env: dict) -> Path:
    path = folder / "small.blend"
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import extension, bpy\n"
        "vb = extension.install(linked=True)\n"
        "bpy.ops.wm.read_homefile(use_empty=True)\n"
        "vb.operators.verbs.demo.build_tube_rig(bpy.context.scene)\n"
        "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])\n"
        "extension.exit_without_teardown(0)\n"
    )
    subprocess.run([sys.executable, "-c", code, str(REPO / "tools"), str(path)], env=env, check=True, capture_output=True)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="warm runs of each command")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="vblend-bench-startup-") as folder:
        env = {k: v for k, v in os.environ.items() if k not in ("BLENDER_USER_RESOURCES", "VBLEND_LINKED")}
        env["VBLEND_CACHE_DIR"] = str(Path(folder) / "cache")
        blend = _small_blend(Path(folder), env)
        commands = {"--version": ["--version"], "--help": ["--help"], "verify small.blend": ["verify", str(blend)]}
        cold = _timed(commands["verify small.blend"], env)  # the first run after a change: build and install
        _timed(commands["--help"], env)  # the first --help: links the checkout, keeps its text
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {args.repeats} warm runs each\n")
        print("| command | median s | fastest s | target s | |")
        print("|---|---:|---:|---:|---|")
        print(f"| verify small.blend, first run after a change (builds the zip, installs it) | {cold:.2f} | | | |")
        missed = 0
        for name, command in commands.items():
            times = [_timed(command, env) for _ in range(args.repeats)]
            median = statistics.median(times)
            met = median < TARGETS[name]
            missed += not met
            print(f"| {name} | {median:.2f} | {min(times):.2f} | < {TARGETS[name]:g} | {'met' if met else 'MISSED'} |")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
