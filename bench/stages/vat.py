"""The VAT export (issue 31): its time beside the bake's own, and its peak memory.

On the kernel stage's tube (64 bones, coherent weights), keyed with a random
pose on each of 100 frames: 10k, 100k and 500k vertices (10k only in
--quick). The bake runs once (`operators.verbs.bake.bake_shape_keys`, timed: the
"competitor" column is the bake's own time, so the ratio is what the export
adds to it); then the VAT export (`export.apply_export`, format VAT, 16-bit
PNGs: reading the baked keys, Blender's evaluated normals at each baked frame,
the encoding, the GLB at rest, the two textures through Blender's image API,
the JSON, all as one set), median of 3 repeats at 10k (one run above: minutes
an export at 500k here), and its peak extra memory (tracemalloc over the first
run: numpy's allocations, not Blender's image buffers). The report's decode errors are kept in the notes.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
import scenes
from harness import Row, interleaved, size_label, stage, traced_peak_bytes

from stages.kernel import shared_tube, tube_nominal

BONES = 64
FRAMES = 100


def _case(ctx, vertex_count: int, folder: Path, repeats: int) -> Row:
    tube = shared_tube(ctx, vertex_count, BONES, "coherent")
    tube.modifier.use_deform_preserve_volume = False
    obj = tube.obj
    frames = list(range(1, FRAMES + 1))
    poses = scenes.random_pose_quaternions(FRAMES, BONES, np.random.default_rng(ctx.seed + 31))
    scenes.keyframe_poses(tube.armature, poses, frames)
    bpy.context.view_layer.objects.active = obj
    registry = ctx.vb.operators.verbs.registry
    export = registry.VERBS["export_frames"]
    try:
        started = time.perf_counter()
        ctx.vb.operators.verbs.bake.bake_shape_keys(obj, bpy.context.scene, frames)
        bake_s = time.perf_counter() - started
        reports = []

        def vat() -> None:
            values = registry.operator_values(export, filepath=str(folder / "vat.glb"), format="VAT", overwrite=True)
            reports.append(export.run(obj, bpy.context.scene, values)[1])

        seconds = []

        def timed_vat() -> None:
            started = time.perf_counter()
            vat()
            seconds.append(time.perf_counter() - started)

        # One run timed and traced at once (tracemalloc sees a few hundred numpy arrays: no measurable cost),
        # then the other repeats timed alone.
        peak = traced_peak_bytes(timed_vat)
        timing = interleaved({"vat": vat}, repeats=repeats - 1, warmup=0) if repeats > 1 else None
        times = seconds + (timing["vat"].totals if timing is not None else [])
        median = float(np.median(times))
    finally:
        if obj.data.shape_keys is not None:
            key = obj.data.shape_keys
            action = key.animation_data.action if key.animation_data is not None else None
            obj.shape_key_clear()
            if action is not None:
                bpy.data.actions.remove(action)
        tube.armature.animation_data_clear()
        bpy.context.scene.frame_set(0)
    info = reports[-1]["vat"]
    total = sum(f["bytes"] for f in info["files"].values())
    v = tube.vertex_count
    return Row(
        stage="vat",
        case=f"{FRAMES} frames · {size_label(tube_nominal(v))} · {info['width']}x{info['height']}",
        vblend_s=median,
        competitor="the bake of the same frames (vblend)",
        competitor_s=bake_s,
        peak_bytes_per_vertex={"vblend": peak / v, "competitor": None},
        notes=(
            f"export {median:.2f} s beside the bake's {bake_s:.2f} s; {total / 1e6:.1f} MB in 4 files; "
            f"peak {peak / 1e6:.0f} MB ({peak / v / FRAMES:.0f} B per vertex and frame); decoded worst "
            f"{info['position_error_relative']:.2e} of the diagonal, normals {info['normal_error_degrees']:.4f} deg; "
            f"{repeats} repeats"
        ),
        details={"vertex_count": v, "frames": FRAMES, "bake_s": bake_s, "vat_samples_s": times,
                 "traced_peak_bytes": peak, "report": info},
    )


@stage("vat", order=75, title="VAT export (100 frames) beside the bake's own time, and its peak memory")
def run(ctx) -> list[Row]:
    sizes = (10_000,) if ctx.quick else (10_000, 100_000, 500_000)  # --quick: about 10 s
    folder = Path(tempfile.mkdtemp(prefix="vblend_bench_vat_"))
    rows = []
    try:
        for vertex_count in sizes:
            # Minutes an export at 500k on this 2-core machine: one run (timed and traced) beyond 10k.
            repeats = 3 if vertex_count <= 10_000 and not ctx.quick else 1
            row = _case(ctx, vertex_count, folder, repeats)
            ctx.log(f"    {row.case}: {row.notes}")
            rows.append(row)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows
