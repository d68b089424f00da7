"""vblend benchmarks: every stage against its competitor, in one process, as ratios.

    .venv-5.0/bin/python bench/run.py            # full run (about 6 minutes here; must stay under 15)
    .venv-5.0/bin/python bench/run.py --quick    # short run (under 3 minutes)
    .venv-5.0/bin/python bench/run.py --only kernel,weights --json /tmp/x.json

Prints the machine and thread settings, this machine's copy bandwidth, then,
ready for bench/README.md, the date, machine, commit and load average with a
Markdown table of ratios (vblend time / competitor time, lower is better for
vblend) and every target met or missed and by how much; writes
bench/results.json. Stages live in bench/stages/.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(BENCH))

import extension  # noqa: E402  (must come before bpy: private user resources)


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats (under 3 minutes)")
    parser.add_argument("--only", default="", help="comma-separated stage names (default: all)")
    parser.add_argument("--list", action="store_true", help="list the stages and exit")
    parser.add_argument("--json", default=str(BENCH / "results.json"), help="where to write the results")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    started = time.perf_counter()
    vb = extension.install(linked=True)

    import bpy
    import harness
    import stages

    stages.load_all()
    ordered = sorted(harness.STAGES.values(), key=lambda s: s.order)
    if args.list:
        for s in ordered:
            print(f"{s.name:12s} {s.title}")
        return 0
    wanted = [name for name in args.only.split(",") if name]
    unknown = [name for name in wanted if name not in harness.STAGES]
    if unknown:
        print(f"unknown stage(s): {', '.join(unknown)}; known: {', '.join(s.name for s in ordered)}", file=sys.stderr)
        return 2
    if wanted:
        ordered = [s for s in ordered if s.name in wanted]

    bpy.ops.wm.read_homefile(use_empty=True)
    engine = {
        name: importlib.import_module(f"{vb.__name__}.vblend_addon.{name}")
        for name in ("influences", "skinning", "dual_quaternion", "deform_stack", "parallel")
    }
    problem = engine["parallel"].thread_setting_problem()
    if problem:
        print(f"bench: {problem}", file=sys.stderr)
        return 2
    bandwidth = harness.copy_bandwidth()
    header = harness.machine_header(bpy, bandwidth, harness.parallel_speedup())
    header["vblend_threads"] = engine["parallel"].thread_count()
    harness.print_header(header)
    ctx = harness.Context(
        vb=vb,
        engine=engine,
        quick=args.quick,
        bandwidth=bandwidth["traffic_bytes_per_s"],
        seed=args.seed,
        log=lambda *a: print(*a, flush=True),
    )
    print(
        f"- bandwidth bound (44 bytes per vertex at {ctx.bandwidth / 1e9:.1f} GB/s): "
        + ", ".join(
            f"{harness.size_label(v)}: {harness.format_seconds(ctx.bandwidth_bound(v))}"
            for v in (10_000, 100_000, 500_000, 2_000_000)
        )
    )
    print(f"- mode: {'quick' if args.quick else 'full'}; stages: {', '.join(s.name for s in ordered)}")
    print("", flush=True)

    rows = []
    for s in ordered:
        print(f"## {s.name}: {s.title}", flush=True)
        t0 = time.perf_counter()
        rows.extend(s.run(ctx))
        gc.collect()
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)

    elapsed = time.perf_counter() - started
    header["load_average_at_end"] = os.getloadavg()
    mode = "quick" if args.quick else "full"
    print("")
    print(harness.report_markdown(header, rows, mode, elapsed))
    print(f"\n{len(rows)} rows in {elapsed:.0f} s; results in {args.json}")
    harness.write_results(args.json, header, rows, mode, elapsed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
