"""Baking frames into shape keys: `vblend.bake_shape_keys` against Blender's own route.

    .venv-5.0/bin/python bench/bake_vs_apply.py                       # 500k vertices, 50 frames
    .venv-5.0/bin/python bench/bake_vs_apply.py --vertices 100000 --frames 20
    .venv-5.0/bin/python bench/bake_vs_apply.py --profile             # where vblend's time goes
    .venv-5.0/bin/python bench/bake_vs_apply.py --vblend-only --vertices 2000000 --frames 100   # peak RSS

Both sides run in this process on the same scene, a tube skinned to a chain
of 64 bones (4 coherent weights per vertex), its armature keyed with a
random pose on every frame:

- apply loop, Blender's route: for each frame, ``scene.frame_set(frame)``,
  ``active_shape_key_index = 0`` (the operator deforms the active key), then
  ``object.modifier_apply_as_shapekey(modifier='Armature', keep_modifier=True)``;
- vblend: ``operators.verbs.bake.bake_shape_keys`` over the same frames (reads the
  weights, evaluates every frame, writes Basis plus one key per frame with
  playback keyframes).

Every shape key is removed before each run, so both start from the same mesh.
The order is vblend, apply loop, vblend; vblend's time is the faster of its
two runs. Before timing, the two results are compared key by key (largest
coordinate difference). Prints the machine, then a Markdown row with both
times and the ratio; peak RSS is the process high-water mark
(``resource.getrusage``) after the vblend runs, so run ``--vblend-only`` for
vblend's own peak.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import resource
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(BENCH))

import extension  # noqa: E402  (must come before bpy: private user resources)

BONES = 64


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vertices", type=int, default=500_000)
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--bones", type=int, default=BONES)
    parser.add_argument("--profile", action="store_true", help="profile one vblend bake (cProfile, top 25)")
    parser.add_argument("--vblend-only", action="store_true", help="skip the apply loop (for peak memory)")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def _peak_rss_bytes() -> int:
    # ru_maxrss is in kilobytes on Linux.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def clear_keys(bpy, obj) -> None:
    """Remove every shape key of ``obj`` and the action that keyed them."""
    if obj.data.shape_keys is not None:
        key = obj.data.shape_keys
        action = key.animation_data.action if key.animation_data is not None else None
        obj.shape_key_clear()
        if action is not None:
            bpy.data.actions.remove(action)


def apply_loop(bpy, obj, frames: list[int]) -> float:
    """Blender's route; returns seconds. Leaves one key per frame (Basis first)."""
    scene = bpy.context.scene
    started = time.perf_counter()
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
        for frame in frames:
            scene.frame_set(frame)
            obj.active_shape_key_index = 0
            bpy.ops.object.modifier_apply_as_shapekey(modifier="Armature", keep_modifier=True)
    return time.perf_counter() - started


def vblend_bake(vb, bpy, obj, frames: list[int]):
    """vblend's route; returns (seconds, BakeResult)."""
    started = time.perf_counter()
    result = vb.operators.verbs.bake.bake_shape_keys(obj, bpy.context.scene, frames)
    return time.perf_counter() - started, result


def baked_keys(vb, obj, skip_basis: bool):
    """(V, 3) float32 positions of each shape key, Basis first unless skipped."""
    bridge = vb.operators.bridge
    blocks = list(obj.data.shape_keys.key_blocks)[1 if skip_basis else 0 :]
    return [bridge.read_shape_key_positions(b) for b in blocks]


def main(argv=None) -> int:
    args = _parse(argv)
    vb = extension.install(linked=True)
    import bpy
    import numpy as np
    import scenes

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    frames = list(range(1, args.frames + 1))
    t0 = time.perf_counter()
    tube = scenes.build_skinned_tube(vb, scene, args.vertices, args.bones, "coherent", seed=args.seed)
    rng = np.random.default_rng(args.seed)
    scenes.keyframe_poses(tube.armature, scenes.random_pose_quaternions(len(frames), args.bones, rng), frames)
    obj = tube.obj
    bpy.context.view_layer.objects.active = obj
    scene.frame_set(frames[0])
    setup = time.perf_counter() - t0
    vertices = len(obj.data.vertices)
    print(
        f"- {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"bpy {bpy.app.version_string}, numpy {np.__version__}; load {os.getloadavg()[0]:.2f}"
    )
    print(f"- scene: {vertices} vertices, {args.bones} bones, {len(frames)} frames (setup {setup:.1f} s)")
    rss_start = _peak_rss_bytes()

    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        seconds, result = vblend_bake(vb, bpy, obj, frames)
        profiler.disable()
        print(f"- vblend bake {seconds:.2f} s: {result.summary()}")
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(25)
        return 0

    vblend_times = []
    seconds, result = vblend_bake(vb, bpy, obj, frames)
    vblend_times.append(seconds)
    print(f"- vblend run 1: {seconds:.2f} s ({result.summary()})", flush=True)
    rss_vblend = _peak_rss_bytes()
    if args.vblend_only:
        print(f"- peak RSS {rss_vblend / 2**30:.2f} GiB (after setup {rss_start / 2**30:.2f} GiB)")
        print("")
        print("| vertices | frames | vblend | peak RSS |")
        print("|---:|---:|---:|---:|")
        print(f"| {vertices} | {len(frames)} | {seconds:.2f} s | {rss_vblend / 2**30:.2f} GiB |")
        return 0
    ours = baked_keys(vb, obj, skip_basis=True)
    clear_keys(bpy, obj)

    apply_seconds = apply_loop(bpy, obj, frames)
    print(f"- apply loop: {apply_seconds:.2f} s ({apply_seconds / len(frames) * 1e3:.0f} ms a frame)", flush=True)
    theirs = baked_keys(vb, obj, skip_basis=True)
    error = max(float(np.abs(a - b).max()) for a, b in zip(ours, theirs, strict=True))
    diagonal = float(np.linalg.norm(tube.positions.max(axis=0) - tube.positions.min(axis=0)))
    del ours, theirs
    clear_keys(bpy, obj)

    seconds, result = vblend_bake(vb, bpy, obj, frames)
    vblend_times.append(seconds)
    print(f"- vblend run 2: {seconds:.2f} s", flush=True)
    best = min(vblend_times)
    print(f"- largest difference between the two bakes: {error:.3g} ({error / diagonal:.3g} of the diagonal)")
    print(f"- peak RSS {_peak_rss_bytes() / 2**30:.2f} GiB (after setup {rss_start / 2**30:.2f} GiB)")
    print("")
    print("| vertices | frames | vblend bake | apply loop | apply / vblend | vblend per frame | apply per frame |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    print(
        f"| {vertices} | {len(frames)} | {best:.2f} s | {apply_seconds:.2f} s | {apply_seconds / best:.1f}x "
        f"| {best / len(frames) * 1e3:.1f} ms | {apply_seconds / len(frames) * 1e3:.0f} ms |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
