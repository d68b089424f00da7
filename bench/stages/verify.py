"""Verify throughput: `operators.verbs.verify.verify_object` over N frames against
Blender evaluating the same frames alone.

The rig is the kernel stage's 500k-vertex tube with 64 bones (coherent
weights), keyed with a random pose every 10 frames. Blender's side, per frame:
``scene.frame_set(f)`` and the evaluated positions read back through the
position attribute. vblend's side is the whole verify: reading the rig once
(weights through the bridge, the linear-blend plan) and then, per frame,
Blender's evaluation, vblend's own evaluation and the comparison. Both sides
end by returning to frame 0, as verify restores the frame.
"""

from __future__ import annotations

import time

import bpy
import numpy as np
import scenes
from harness import Check, Row, interleaved, size_label, stage, traced_peak_bytes

from stages.kernel import shared_tube, tube_nominal

TARGET_RATIO = 1.5  # issue 17: verify at most 1.5x Blender's own evaluation
VERTICES = 500_000
BONES = 64
KEY_EVERY = 10


def _animate(tube: scenes.SkinnedTube, frame_count: int, seed: int) -> list[int]:
    keys = list(range(1, frame_count + KEY_EVERY, KEY_EVERY))
    poses = scenes.random_pose_quaternions(len(keys), tube.bone_count, np.random.default_rng(seed + 2))
    scenes.keyframe_poses(tube.armature, poses, keys)
    return list(range(1, frame_count + 1))


@stage("verify", order=20, title="Verify throughput vs Blender evaluating the same frames")
def run(ctx) -> list[Row]:
    frame_count = 20 if ctx.quick else 100
    repeats = 2 if ctx.quick else 3
    scene = bpy.context.scene
    tube = shared_tube(ctx, VERTICES, BONES, "coherent")
    tube.modifier.use_deform_preserve_volume = False
    frames = _animate(tube, frame_count, ctx.seed)
    verify_object = ctx.vb.operators.verbs.verify.verify_object
    read_rig = ctx.vb.operators.scene.reading.read_rig
    buffer = np.empty(tube.vertex_count * 3, np.float32)
    reports = []

    def blender() -> None:
        for frame in frames:
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            tube.obj.evaluated_get(depsgraph).data.attributes["position"].data.foreach_get("vector", buffer)
        scene.frame_set(0)

    def vblend() -> None:
        reports.append(verify_object(tube.obj, scene, frames))

    scene.frame_set(0)
    ctx.log(
        f"  verify: {frame_count} frames at {size_label(tube_nominal(tube.vertex_count))} vertices, "
        f"{repeats} repeats each"
    )
    timing = interleaved({"blender": blender, "vblend": vblend}, repeats=repeats, warmup=0)

    start = time.perf_counter()
    with read_rig(tube.obj, scene):
        pass
    setup_s = time.perf_counter() - start
    # Two blocks of FRAME_BLOCK frames: verify holds a block of Blender's and its own results.
    peak = traced_peak_bytes(lambda: verify_object(tube.obj, scene, frames[:16]))

    tube.armature.animation_data_clear()
    scene.frame_set(0)

    verify_s = timing["vblend"].median
    blender_s = timing["blender"].median
    per_frame_ratio = (verify_s - setup_s) / blender_s
    report = reports[-1]
    worst = max(f.max_error for f in report.frames)
    row = Row(
        stage="verify",
        case=f"{frame_count} frames · {size_label(tube_nominal(tube.vertex_count))} · {BONES} bones · LBS",
        vblend_s=verify_s / frame_count,
        competitor="Blender frame_set + readback",
        competitor_s=blender_s / frame_count,
        checks=[Check("ratio", verify_s / blender_s, TARGET_RATIO)],
        peak_bytes_per_vertex={"vblend": peak / tube.vertex_count, "competitor": None},
        notes=(
            f"verify {frame_count / verify_s:.1f} fps vs Blender {frame_count / blender_s:.1f} fps; "
            f"of which reading the rig {setup_s:.2f} s; without it {per_frame_ratio:.2f}x; "
            f"{'passed' if report.passed else 'FAILED'}, max error {worst:.1e}; {repeats} repeats"
        ),
        details={
            "frames": frame_count,
            "repeats": repeats,
            "verify": timing["vblend"].summary(),
            "blender": timing["blender"].summary(),
            "read_rig_s": setup_s,
            "ratio_without_read_rig": per_frame_ratio,
            "passed": report.passed,
            "max_error": worst,
            "traced_peak_bytes_3_frames": peak,
        },
    )
    ctx.log(f"    verify {verify_s:.2f} s, Blender {blender_s:.2f} s, ratio {row.ratio:.2f}x; {row.notes}")
    return [row]
