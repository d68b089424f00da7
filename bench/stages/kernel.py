"""Kernel per frame against Blender's Armature modifier.

Blender's side, one frame: set every bone's rotation (one foreach_set), tag
the armature, let the depsgraph evaluate (pose, then the modifier on the
mesh), read the evaluated positions back through
``attributes['position'].data.foreach_get('vector', buf)``.

vblend's side, one frame: the same pose is set on a twin armature that
deforms nothing (its evaluation is timed as "pose", and only reported), the
deform matrices are read from its evaluated pose (``pose.bones`` 'matrix'
times the inverse rest matrices), and the engine kernel deforms the rest
positions: ``LinearBlendPlan.deform``, and ``DualQuaternionPlan.deform``
where the engine has it, else ``skin_dual_quaternion`` (plans are built once,
outside the timing). The row's time is read matrices + kernel, as the
issue defines it; "full frame" adds the twin's pose evaluation.

Every case also checks that both sides computed the same thing (largest
coordinate difference at one pose) and measures the peak extra memory of one
frame on each side.
"""

from __future__ import annotations

import os
import time

import bpy
import harness
import numpy as np
import scenes
from harness import Check, Row, interleaved, repeats_for, rss_peak_bytes, size_label, stage, traced_peak_bytes

__all__ = ["run", "shared_tube", "KernelCase", "FULL_CASES", "QUICK_CASES"]

METHODS = ("LBS", "Preserve Volume")
TARGET_RATIO = 0.25  # at 500k vertices and 64 bones, coherent LBS
TARGET_CASE = (500_000, 64)
TARGET_PRESERVE_VOLUME = 0.5  # every size and bone count (issue #17)
TARGET_INCOHERENT = 1.0  # incoherent weights, both methods: never slower than Blender
TARGET_BOUND_FACTOR = 10.0
BYTES_PER_VERTEX = 44.0  # positions in and out (24), 4 weights (16), 4 packed indices (4)
POSE_COUNT = 6


def _cases(sizes, bones, weightings):
    return [(v, b, w) for v in sizes for b in bones for w in weightings]


FULL_CASES = _cases((10_000, 100_000, 500_000, 2_000_000), (64, 256), ("coherent", "incoherent"))
QUICK_CASES = _cases((10_000, 100_000, 500_000), (64,), ("coherent", "incoherent")) + [(500_000, 256, "coherent")]

KernelCase = tuple  # (vertex_count, bone_count, weighting)


def shared_tube(ctx, vertex_count: int, bone_count: int, weighting: str) -> scenes.SkinnedTube:
    """A skinned tube, built once and kept for later stages; building another frees the last."""
    key = ("tube", vertex_count, bone_count, weighting)
    cached = ctx.cache.get("tube")
    if cached is not None and cached[0] == key and cached[1].alive:
        return cached[1]
    if cached is not None:
        cached[1].remove()
        del ctx.cache["tube"]
    tube = scenes.build_skinned_tube(ctx.vb, bpy.context.scene, vertex_count, bone_count, weighting, seed=ctx.seed)
    ctx.cache["tube"] = (key, tube)
    return tube


class _Frames:
    """The two sides of one case as callables for `harness.interleaved`."""

    def __init__(self, ctx, tube: scenes.SkinnedTube, method: str, poses: np.ndarray):
        self.ctx = ctx
        self.tube = tube
        self.method = method
        self.poses = poses
        self.bridge = ctx.vb.operators.bridge
        self.buffer = np.empty(tube.vertex_count * 3, np.float32)
        self.rest_inverse = np.linalg.inv(tube.rest)
        self.next_blender = 0
        self.next_vblend = 0
        engine = ctx.engine
        self.influences = engine["influences"].Influences(tube.bone_indices, tube.weights)
        self.plan = None
        self.plan_seconds = 0.0
        self.skin_dual_quaternion = engine["dual_quaternion"].skin_dual_quaternion
        # A per-rig plan where the engine has one (built once, outside the timing).
        dq_plan = getattr(engine["dual_quaternion"], "DualQuaternionPlan", None)
        self.kernel_name = "LinearBlendPlan.deform" if method == "LBS" else "skin_dual_quaternion"
        start = time.perf_counter()
        if method == "LBS":
            self.plan = engine["skinning"].LinearBlendPlan(self.influences, tube.bone_count)
        elif dq_plan is not None:
            self.plan = dq_plan(self.influences, tube.bone_count)
            self.kernel_name = "DualQuaternionPlan.deform"
        self.plan_seconds = time.perf_counter() - start

    def _set_pose(self, armature, index: int) -> None:
        armature.pose.bones.foreach_set("rotation_quaternion", self.poses[index % len(self.poses)].ravel())
        # DATA is what a pose-bone edit tags (ID_RECALC_GEOMETRY); foreach_set tags nothing itself.
        armature.update_tag(refresh={"DATA"})

    def blender(self) -> dict:
        t0 = time.perf_counter()
        self._set_pose(self.tube.armature, self.next_blender)
        self.next_blender += 1
        t1 = time.perf_counter()
        depsgraph = bpy.context.evaluated_depsgraph_get()
        t2 = time.perf_counter()
        evaluated = self.tube.obj.evaluated_get(depsgraph).data
        evaluated.attributes["position"].data.foreach_get("vector", self.buffer)
        t3 = time.perf_counter()
        return {"pose": t1 - t0, "evaluate": t2 - t1, "readback": t3 - t2}

    def deform_matrices(self, depsgraph) -> np.ndarray:
        pose_bones = self.tube.twin.evaluated_get(depsgraph).pose.bones
        return self.bridge.read_matrices(pose_bones, "matrix") @ self.rest_inverse

    def kernel(self, deform_matrices: np.ndarray) -> np.ndarray:
        if self.method == "LBS":
            return self.plan.deform(self.tube.positions, deform_matrices)
        if self.plan is not None:
            return self.plan.deform(self.tube.positions, deform_matrices, self.tube.rest)
        return self.skin_dual_quaternion(
            self.tube.positions, self.influences, deform_matrices, rest_matrices=self.tube.rest
        )

    def vblend_one_thread(self) -> dict:
        """vblend's side with the kernel on one thread (VBLEND_THREADS=1), for the thread speed-up."""
        variable = self.ctx.engine["parallel"].THREADS_VARIABLE
        saved = os.environ.get(variable)
        os.environ[variable] = "1"
        try:
            return self.vblend()
        finally:
            if saved is None:
                del os.environ[variable]
            else:
                os.environ[variable] = saved

    def vblend(self) -> dict:
        t0 = time.perf_counter()
        self._set_pose(self.tube.twin, self.next_vblend)
        self.next_vblend += 1
        depsgraph = bpy.context.evaluated_depsgraph_get()
        t1 = time.perf_counter()
        matrices = self.deform_matrices(depsgraph)
        t2 = time.perf_counter()
        self.kernel(matrices)
        t3 = time.perf_counter()
        return {"pose": t1 - t0, "read_matrices": t2 - t1, "kernel": t3 - t2, "read_and_kernel": t3 - t1}

    def agreement(self) -> tuple[float, np.ndarray]:
        """Largest |coordinate difference| between the two sides at pose 0, and vblend's matrices."""
        self.next_blender = self.next_vblend = 0
        self.blender()
        self._set_pose(self.tube.twin, 0)
        matrices = self.deform_matrices(bpy.context.evaluated_depsgraph_get())
        ours = self.kernel(matrices)
        reference = self.buffer.reshape(-1, 3)
        moved = float(np.abs(reference - self.tube.positions).max())
        if moved == 0.0:
            raise RuntimeError("Blender's modifier did not move the mesh: the pose change was not evaluated.")
        return float(np.abs(ours - reference).max()), matrices


def _measure_case(ctx, tube, method: str, poses: np.ndarray) -> Row:
    v, b = tube.vertex_count, tube.bone_count
    tube.modifier.use_deform_preserve_volume = method == "Preserve Volume"
    frames = _Frames(ctx, tube, method, poses)
    # One warm-up each, timed, to choose the repeats.
    sides = {"blender": frames.blender, "vblend": frames.vblend, "vblend_1_thread": frames.vblend_one_thread}
    probe = interleaved(sides, repeats=1, warmup=1)
    slowest = max(probe["blender"].median, probe["vblend"].median)
    if ctx.quick:
        repeats = repeats_for(slowest, budget=1.5, low=3, high=9)
    else:
        repeats = repeats_for(slowest, budget=4.0, low=5, high=15)
    timing = interleaved(sides, repeats=repeats, warmup=0)
    blender, ours, one_thread = timing["blender"], timing["vblend"], timing["vblend_1_thread"]

    error, matrices = frames.agreement()
    # A plan's buffers kept between frames are live during every frame: counted with its peak.
    vblend_traced = traced_peak_bytes(lambda: frames.kernel(matrices)) + getattr(frames.plan, "scratch_bytes", 0)
    vblend_rss = rss_peak_bytes(lambda: frames.kernel(matrices))
    blender_rss = rss_peak_bytes(frames.blender)

    vblend_s = ours.part("read_and_kernel")
    blender_s = blender.median
    bound = ctx.bandwidth_bound(v, BYTES_PER_VERTEX)
    full_ratio = (ours.part("pose") + vblend_s) / blender_s
    checks = []
    ratio = vblend_s / blender_s
    if (tube_nominal(v), b) == TARGET_CASE and method == "LBS" and tube.weighting == "coherent":
        checks.append(Check("ratio", ratio, TARGET_RATIO))
    if method == "Preserve Volume":
        checks.append(Check("ratio", ratio, TARGET_PRESERVE_VOLUME))
    if tube.weighting == "incoherent":
        checks.append(Check("ratio", ratio, TARGET_INCOHERENT))
    # Below 1: the threads help (only on a quiet machine: on a loaded one they compete for the cores).
    thread_ratio = ours.part("kernel") / one_thread.part("kernel")
    threads = ctx.engine["parallel"].thread_count()
    checks.append(Check("x bound", vblend_s / bound, TARGET_BOUND_FACTOR))
    notes = (
        f"{vblend_s / bound:.0f}x bound ({harness.format_seconds(bound)}); full frame {full_ratio:.2f}x; "
        f"kernel on {threads} threads {thread_ratio:.2f}x its 1-thread time; "
        f"max diff {error:.1e}; {repeats} repeats"
    )
    return Row(
        stage="kernel",
        case=f"{size_label(tube_nominal(v))} · {b} bones · {tube.weighting} · {method}",
        vblend_s=vblend_s,
        competitor="Armature modifier",
        competitor_s=blender_s,
        checks=checks,
        peak_bytes_per_vertex={
            "vblend": vblend_traced / v,
            "competitor": None if blender_rss is None else blender_rss / v,
        },
        notes=notes,
        details={
            "vertex_count": v,
            "bone_count": b,
            "weighting": tube.weighting,
            "method": method,
            "repeats": repeats,
            "vblend": ours.summary(),
            "blender": blender.summary(),
            "vblend_1_thread": one_thread.summary(),
            "threads": threads,
            "kernel_threads_over_1_thread": thread_ratio,
            "bandwidth_bound_s": bound,
            "full_frame_ratio": full_ratio,
            "max_abs_difference": error,
            "kernel": frames.kernel_name,
            "plan_build_s": frames.plan_seconds,
            "vblend_traced_peak_bytes": vblend_traced,
            "vblend_rss_peak_bytes": vblend_rss,
            "blender_rss_peak_bytes": blender_rss,
            "setup_s": tube.setup_seconds,
        },
    )


def tube_nominal(vertex_count: int) -> int:
    """The case size a tube was built for (rings x sides only approximates it)."""
    for nominal in (10_000, 100_000, 500_000, 1_000_000, 2_000_000):
        if abs(vertex_count - nominal) <= 0.01 * nominal:
            return nominal
    return vertex_count


@stage("kernel", order=10, title="Kernel per frame vs Blender's Armature modifier")
def run(ctx) -> list[Row]:
    rows = []
    cases = QUICK_CASES if ctx.quick else FULL_CASES
    for vertex_count, bone_count, weighting in cases:
        tube = shared_tube(ctx, vertex_count, bone_count, weighting)
        ctx.log(
            f"  kernel: {size_label(vertex_count)} vertices, {bone_count} bones, {weighting} "
            f"(built in {sum(tube.setup_seconds.values()):.1f} s)"
        )
        poses = scenes.random_pose_quaternions(POSE_COUNT, bone_count, np.random.default_rng(ctx.seed + 1))
        for method in METHODS:
            row = _measure_case(ctx, tube, method, poses)
            ctx.log(
                f"    {method}: vblend {harness.format_seconds(row.vblend_s)}, Blender "
                f"{harness.format_seconds(row.competitor_s)}, ratio {row.ratio:.2f}x; {row.notes}"
            )
            rows.append(row)
        tube.modifier.use_deform_preserve_volume = False
    return rows
