"""Seeded stress run: a large mesh with many bones through limit, palette, bake and verify.

    .venv-5.0/bin/python bench/stress.py [--vertices 2000000] [--bones 256] [--frames 10]

Not a test: it prints, per stage, the wall time, the process's resident memory
after the stage and the peak so far (from /proc and getrusage), and writes
bench/stress.json. The mesh is the demo tube (operators/verbs/demo.py) scaled up,
with 6 influences per vertex so that capping has work to do.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
import extension  # noqa: E402  (before bpy: private user resources)


def resident_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, default=2_000_000)
    parser.add_argument("--bones", type=int, default=256)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--json", default=str(HERE / "stress.json"))
    args = parser.parse_args()

    vb = extension.install(linked=True)
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    sides = 64
    rings = max(2, args.vertices // sides)
    stages = []

    def stage(name, work):
        start = time.perf_counter()
        result = work()
        stages.append(
            {
                "stage": name,
                "seconds": round(time.perf_counter() - start, 2),
                "rss_mib": round(resident_mib(), 1),
                "peak_mib": round(peak_mib(), 1),
                "result": result,
            }
        )
        print(f"{name:<16} {stages[-1]['seconds']:>8.2f} s  rss {stages[-1]['rss_mib']:>8.1f} MiB  "
              f"peak {stages[-1]['peak_mib']:>8.1f} MiB  {result or ''}", flush=True)
        return result

    base = {"rss_mib": round(resident_mib(), 1), "peak_mib": round(peak_mib(), 1)}
    built = {}

    def build():
        built["obj"], _arm = vb.operators.verbs.demo.build_tube_rig(
            scene, name="Stress", bone_count=args.bones, max_influences=6, rings=rings, sides=sides,
            length=40.0, frames=(1, args.frames), falloff=0.6,
        )
        return f"{len(built['obj'].data.vertices)} vertices"

    stage("build", build)
    obj = built["obj"]
    bpy.context.view_layer.objects.active = obj
    report_dir = Path(args.json).parent
    stage("limit OPTIMAL", lambda: sorted(bpy.ops.vblend.limit_influences(
        max_influences=4, method="OPTIMAL", report_path=str(report_dir / "stress_limit.json"))))
    stage("palette 58", lambda: sorted(bpy.ops.vblend.build_palette(profile="D3D_INDEXED_58")))
    stage("bake", lambda: sorted(bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=args.frames)))
    verify_path = report_dir / "stress_verify.json"

    def verify():
        # Baked keys at value 0 outside their frame, 1 on it: mute them so the
        # modifier's input is the plain mesh again, as before the bake.
        for block in obj.data.shape_keys.key_blocks[1:]:
            block.mute = True
        bpy.ops.vblend.verify(use_action_range=False, frame_start=1, frame_end=args.frames, report_path=str(verify_path))
        report = json.loads(verify_path.read_text())
        return {"passed": report["passed"], "max_error_relative": report["max_error_relative"]}

    stage("verify", verify)
    summary = {
        "vertices": len(obj.data.vertices),
        "bones": args.bones,
        "frames": args.frames,
        "baseline": base,
        "stages": stages,
        "peak_extra_bytes_per_vertex": round((peak_mib() - base["rss_mib"]) * 2**20 / len(obj.data.vertices), 1),
    }
    Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "stages"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
