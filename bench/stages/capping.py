"""Influence capping: `capping.cap_influences` OPTIMAL and DROP_LOWEST at 500k
vertices (100k in --quick), 6 influences per vertex capped to 4.

The rig is the kernel stage's tube (64 chain bones) with 6 coherent weights
per vertex (`scenes.coherent_weights` with k=6), so every vertex is over the
cap. The pose set is 24 random chain poses (`capping.sample_bone_rotations`
about the bone heads, children following parents, up to 0.35 rad per bone).

Two rows:

- OPTIMAL against DROP_LOWEST, both given the positions and the pose set, so
  both compute the report's error statistics (`capping_error`) inside the
  call; the time of that error pass alone is in the notes. Errors (max and
  RMS displacement of the capped blend against the 6-weight blend over the
  pose set) come from each call's report. Check: OPTIMAL's max error is at
  most DROP_LOWEST's (the module promises it per vertex on the pose set).
- DROP_LOWEST without poses against the plain numpy baseline it has to beat
  or match (sort descending, keep 4, renormalize: what Blender's glTF
  exporter and Assimp's LimitBoneWeights do), errors from `capping_error`.
  This is vblend against the cheapest possible competitor, so a ratio above
  1 is the price of its validation, bit-exact keeping of valid vertices and
  the report.
"""

from __future__ import annotations

import importlib
import time

import harness
import numpy as np
import scenes
from harness import Check, Row, interleaved, size_label, stage, traced_peak_bytes

from stages.kernel import shared_tube, tube_nominal

BONES = 64
INFLUENCES_IN = 6
CAP = 4
POSES = 24
MAX_ANGLE = 0.35
TARGET_OPTIMAL_S = 4.0


def numpy_drop_lowest(bone_indices: np.ndarray, weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The baseline: keep each vertex's k largest weights and renormalize (float32)."""
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    idx = np.take_along_axis(bone_indices, order, axis=1)
    w = np.take_along_axis(weights, order, axis=1)
    total = w.sum(axis=1, keepdims=True)
    return idx, np.divide(w, total, out=np.zeros_like(w), where=total > 0)


def _error_text(stats) -> str:
    return f"max {stats.max_error:.2e} ({stats.max_error_relative:.1e} of diag), RMS {stats.rms_error:.2e}"


@stage("capping", order=50, title="Influence capping 6 -> 4: OPTIMAL and DROP_LOWEST")
def run(ctx) -> list[Row]:
    capping = importlib.import_module(f"{ctx.vb.__name__}.vblend_addon.capping")
    metrics = importlib.import_module(f"{ctx.vb.__name__}.vblend_addon.metrics")
    Influences = ctx.engine["influences"].Influences
    vertex_count = 100_000 if ctx.quick else 500_000
    tube = shared_tube(ctx, vertex_count, BONES, "coherent")
    positions = tube.positions
    v = tube.vertex_count
    idx6, w6 = scenes.coherent_weights(positions[:, 2], BONES, k=INFLUENCES_IN)
    full = Influences(idx6, w6)
    heads = tube.rest[:, :3, 3]
    parents = np.arange(BONES) - 1  # a chain: bone i's parent is bone i - 1
    poses = capping.sample_bone_rotations(heads, POSES, MAX_ANGLE, ctx.seed + 4, parents)
    diagonal = metrics.bounding_diagonal(positions)
    label = f"{size_label(tube_nominal(v))} · {INFLUENCES_IN} -> {CAP} · {POSES} poses"
    ctx.log(f"  capping: {label}")

    # Row 1: OPTIMAL vs DROP_LOWEST, both with the pose set (both compute the error report).
    out = {}

    def optimal():
        out["optimal"] = capping.cap_influences(full, CAP, "OPTIMAL", positions, poses)

    def drop_lowest_posed():
        out["drop_lowest_posed"] = capping.cap_influences(full, CAP, "DROP_LOWEST", positions, poses)

    slow_repeats = 2
    timing = interleaved({"optimal": optimal, "drop_lowest": drop_lowest_posed}, repeats=slow_repeats, warmup=0)
    opt_err = out["optimal"].report.error
    dl_err = out["drop_lowest_posed"].report.error
    start = time.perf_counter()
    capping.capping_error(positions, full, out["drop_lowest_posed"], poses, diagonal)
    error_pass_s = time.perf_counter() - start
    optimal_peak = traced_peak_bytes(optimal)
    opt_s, dl_posed_s = timing["optimal"].median, timing["drop_lowest"].median
    rows = [
        Row(
            stage="capping",
            case=f"OPTIMAL · {label}",
            vblend_s=opt_s,
            competitor="cap_influences DROP_LOWEST (same report)",
            competitor_s=dl_posed_s,
            checks=[Check("max err / DROP_LOWEST's", opt_err.max_error / dl_err.max_error, 1.0)]
            # Issue 17: at most 4 s at 500k (the full run's size).
            + ([] if ctx.quick else [Check("OPTIMAL s", opt_s, TARGET_OPTIMAL_S)]),
            peak_bytes_per_vertex={"vblend": optimal_peak / v, "competitor": None},
            notes=(
                f"OPTIMAL {_error_text(opt_err)}; DROP_LOWEST {_error_text(dl_err)}; "
                f"RMS ratio {opt_err.rms_error / dl_err.rms_error:.2f}; both include the error pass "
                f"({harness.format_seconds(error_pass_s)}); {slow_repeats} repeats"
            ),
            details={
                "vertex_count": v,
                "influences_in": INFLUENCES_IN,
                "cap": CAP,
                "poses": POSES,
                "optimal": timing["optimal"].summary(),
                "drop_lowest_with_report": timing["drop_lowest"].summary(),
                "error_pass_s": error_pass_s,
                "optimal_error": {"max": opt_err.max_error, "rms": opt_err.rms_error, "mean": opt_err.mean_error},
                "drop_lowest_error": {"max": dl_err.max_error, "rms": dl_err.rms_error, "mean": dl_err.mean_error},
                "diagonal": diagonal,
                "optimal_traced_peak_bytes": optimal_peak,
            },
        )
    ]
    out.clear()

    # Row 2: DROP_LOWEST alone against the numpy baseline.
    def drop_lowest():
        out["drop_lowest"] = capping.cap_influences(full, CAP, "DROP_LOWEST")

    def baseline():
        out["numpy"] = numpy_drop_lowest(idx6, w6, CAP)

    fast_repeats = 5 if ctx.quick else 7
    timing = interleaved({"drop_lowest": drop_lowest, "numpy": baseline}, repeats=fast_repeats, warmup=1)
    ours = out["drop_lowest"].influences
    base_idx, base_w = out["numpy"]
    ours_err = capping.capping_error(positions, full, ours, poses, diagonal)
    base_err = capping.capping_error(positions, full, Influences(base_idx, base_w), poses, diagonal)
    # Same bones with the same weights, whatever the slot order.
    key = np.argsort(base_idx, axis=1)
    ours_key = np.argsort(ours.bone_indices, axis=1)
    same_bones = np.array_equal(
        np.take_along_axis(base_idx, key, axis=1), np.take_along_axis(ours.bone_indices, ours_key, axis=1)
    )
    weight_diff = float(
        np.abs(np.take_along_axis(base_w, key, axis=1) - np.take_along_axis(ours.weights, ours_key, axis=1)).max()
    )
    peak = traced_peak_bytes(drop_lowest)
    baseline_peak = traced_peak_bytes(baseline)
    dl_s, base_s = timing["drop_lowest"].median, timing["numpy"].median
    rows.append(
        Row(
            stage="capping",
            case=f"DROP_LOWEST · {label}",
            vblend_s=dl_s,
            competitor="numpy sort + keep 4 + renormalize",
            competitor_s=base_s,
            peak_bytes_per_vertex={"vblend": peak / v, "competitor": baseline_peak / v},
            notes=(
                f"vblend {_error_text(ours_err)}; numpy {_error_text(base_err)}; "
                f"{'same bones' if same_bones else 'DIFFERENT bones'}, weights within {weight_diff:.1e}; "
                f"numpy baseline peak {baseline_peak / v:.0f} B/vertex; {fast_repeats} repeats"
            ),
            details={
                "vertex_count": v,
                "drop_lowest": timing["drop_lowest"].summary(),
                "numpy_baseline": timing["numpy"].summary(),
                "drop_lowest_error": {"max": ours_err.max_error, "rms": ours_err.rms_error},
                "numpy_error": {"max": base_err.max_error, "rms": base_err.rms_error},
                "same_bones": same_bones,
                "max_weight_difference": weight_diff,
                "traced_peak_bytes": peak,
                "numpy_traced_peak_bytes": baseline_peak,
            },
        )
    )
    out.clear()
    for row in rows:
        ctx.log(
            f"    {row.case}: vblend {harness.format_seconds(row.vblend_s)}, {row.competitor} "
            f"{harness.format_seconds(row.competitor_s)}, ratio {row.ratio:.2f}x; {row.notes}"
        )
    return rows
