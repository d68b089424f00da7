"""Bake frames into shape keys: `operators.verbs.bake.bake_shape_keys` against
Blender's ``modifier_apply_as_shapekey(keep_modifier=True)`` frame by frame.

Both routes come from `bake_vs_apply.py` (`vblend_bake`, `apply_loop`,
`clear_keys`, `baked_keys`), run here on the kernel stage's tube (64 bones,
coherent weights), keyed with a random pose on every frame: 500k vertices and
50 frames, 100k and 10 frames in --quick. Every shape key is removed before
each run (not timed), so both start from the same mesh; the runs are
interleaved after one untimed warm-up of each (vblend's first bake in a
process is about 1 s slower: 2.7 s against 1.4-1.9 s measured here), median
of three. After timing, the last two results are compared key by key.

Peak extra memory: vblend's from tracemalloc over one more bake, the apply
loop's from the resident high-water mark during its last timed run.
"""

from __future__ import annotations

import time

import bake_vs_apply
import bpy
import harness
import numpy as np
import scenes
from harness import Check, Row, interleaved, rss_peak_bytes, size_label, stage, traced_peak_bytes

from stages.kernel import shared_tube, tube_nominal

TARGET_RATIO = 0.1  # vblend at most 0.1x the apply loop's time (at least 10x faster)
BONES = 64


@stage("bake", order=40, title="Bake frames into shape keys vs modifier_apply_as_shapekey loop")
def run(ctx) -> list[Row]:
    vertex_count, frame_count = (100_000, 10) if ctx.quick else (500_000, 50)
    repeats = 3
    scene = bpy.context.scene
    tube = shared_tube(ctx, vertex_count, BONES, "coherent")
    tube.modifier.use_deform_preserve_volume = False
    obj = tube.obj
    frames = list(range(1, frame_count + 1))
    poses = scenes.random_pose_quaternions(frame_count, BONES, np.random.default_rng(ctx.seed + 3))
    start = time.perf_counter()
    scenes.keyframe_poses(tube.armature, poses, frames)
    keying_s = time.perf_counter() - start
    bpy.context.view_layer.objects.active = obj
    ctx.log(
        f"  bake: {frame_count} frames at {size_label(tube_nominal(tube.vertex_count))} vertices, "
        f"{BONES} bones, {repeats} repeats each (keyed in {keying_s:.1f} s)"
    )

    last_keys = {}
    apply_rss = []
    results = []

    def vblend() -> dict:
        bake_vs_apply.clear_keys(bpy, obj)
        seconds, result = bake_vs_apply.vblend_bake(ctx.vb, bpy, obj, frames)
        results.append(result)
        last_keys["vblend"] = bake_vs_apply.baked_keys(ctx.vb, obj, skip_basis=True)
        return {"bake": seconds}

    def apply() -> dict:
        bake_vs_apply.clear_keys(bpy, obj)
        seconds = []
        apply_rss.append(rss_peak_bytes(lambda: seconds.append(bake_vs_apply.apply_loop(bpy, obj, frames))))
        last_keys["apply"] = bake_vs_apply.baked_keys(ctx.vb, obj, skip_basis=True)
        return {"bake": seconds[0]}

    try:
        timing = interleaved({"vblend": vblend, "apply": apply}, repeats=repeats, warmup=1)
        ours, theirs = last_keys.pop("vblend"), last_keys.pop("apply")
        if len(ours) != len(theirs):
            raise RuntimeError(f"vblend baked {len(ours)} keys, the apply loop {len(theirs)}")
        error = max(float(np.abs(a - b).max()) for a, b in zip(ours, theirs, strict=True))
        del ours, theirs
        bake_vs_apply.clear_keys(bpy, obj)
        peak = traced_peak_bytes(lambda: bake_vs_apply.vblend_bake(ctx.vb, bpy, obj, frames))
    finally:
        last_keys.clear()
        bake_vs_apply.clear_keys(bpy, obj)
        tube.armature.animation_data_clear()
        scene.frame_set(0)

    vblend_s = timing["vblend"].part("bake")
    apply_s = timing["apply"].part("bake")
    result = results[-1]
    v = tube.vertex_count
    rss = apply_rss[-1] if apply_rss else None
    row = Row(
        stage="bake",
        case=f"{frame_count} frames · {size_label(tube_nominal(v))} · {BONES} bones",
        vblend_s=vblend_s,
        competitor="modifier_apply_as_shapekey loop",
        competitor_s=apply_s,
        checks=[Check("ratio", vblend_s / apply_s, TARGET_RATIO)],
        peak_bytes_per_vertex={"vblend": peak / v, "competitor": None if rss is None else rss / v},
        notes=(
            f"apply loop / vblend = {apply_s / vblend_s:.1f}x; per frame {harness.format_seconds(vblend_s / frame_count)}"
            f" vs {harness.format_seconds(apply_s / frame_count)}; vblend evaluate {result.evaluate_seconds:.2f} s, "
            f"write {result.write_seconds:.2f} s; max key diff {error:.1e}; "
            f"apply loop peak RSS {'n/a' if rss is None else f'{rss / v:.0f}'} B/vertex; {repeats} repeats"
        ),
        details={
            "vertex_count": v,
            "bone_count": BONES,
            "frames": frame_count,
            "repeats": repeats,
            "vblend": timing["vblend"].summary(),
            "apply_loop": timing["apply"].summary(),
            "vblend_evaluate_s": result.evaluate_seconds,
            "vblend_write_s": result.write_seconds,
            "max_key_difference": error,
            "vblend_traced_peak_bytes": peak,
            "apply_loop_rss_peak_bytes": rss,
            "keying_s": keying_s,
        },
    )
    ctx.log(
        f"    vblend {vblend_s:.2f} s, apply loop {apply_s:.2f} s, ratio {row.ratio:.3f}x; {row.notes}"
    )
    return [row]
