"""Built-in demo rigs: made from code, no files, no network.

`build_tube_rig` makes the D3D tutorial's case (a tube bent by two matrices)
or a longer chain of bones, with smooth weights spread over neighbouring
bones and a keyframed bend, so every vblend operator has something real to
work on.
"""

from __future__ import annotations

import math
import os

import bpy
import numpy as np

from . import bridge

__all__ = ["build_tube_rig", "tube_arrays", "chain_weights", "add_chain_armature"]


def tube_arrays(rings: int, sides: int, length: float, radius: float):
    """A capless tube along +Z.

    returns positions (rings*sides, 3) float32, face_sizes (F,) int32, corner_verts (4F,) int32
    """
    z = np.linspace(0.0, length, rings, dtype=np.float64)
    angle = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring_z, ring_angle = np.meshgrid(z, angle, indexing="ij")
    positions = np.stack(
        [radius * np.cos(ring_angle), radius * np.sin(ring_angle), ring_z], axis=-1
    ).reshape(-1, 3)
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(sides), indexing="ij")
    a = r * sides + s
    b = r * sides + (s + 1) % sides
    corners = np.stack([a, b, b + sides, a + sides], axis=-1).reshape(-1)
    face_sizes = np.full(corners.size // 4, 4, np.int32)
    return positions.astype(np.float32), face_sizes, corners.astype(np.int32)


def chain_weights(z: np.ndarray, bone_count: int, length: float, max_influences: int, falloff: float):
    """(V, B) float32 smooth weights of each vertex to the bones of a chain along Z.

    z : (V,) float, each vertex's height. Weights fall off with the distance to
    each bone's segment; each vertex keeps its ``max_influences`` largest,
    and they sum to 1. Only a window of neighbouring bones is evaluated, so
    the temporaries stay (V, window) even for hundreds of bones.
    """
    bone_length = length / bone_count
    window = min(bone_count, max_influences + 2)
    home = np.clip(np.floor(z / bone_length).astype(np.int64), 0, bone_count - 1)
    first = np.clip(home - window // 2, 0, bone_count - window)
    bones = first[:, None] + np.arange(window)[None, :]
    starts = bones * bone_length
    # Distance from each vertex height to each candidate bone's [start, end] segment.
    below = np.clip(starts - z[:, None], 0, None)
    above = np.clip(z[:, None] - (starts + bone_length), 0, None)
    weights = np.exp(-((((below + above) / bone_length) / falloff) ** 2))
    if max_influences < window:
        cut = np.sort(weights, axis=1)[:, -max_influences][:, None]
        weights = np.where(weights >= cut, weights, 0.0)
    weights /= weights.sum(axis=1, keepdims=True)
    dense = np.zeros((len(z), bone_count), np.float32)
    np.put_along_axis(dense, bones, weights.astype(np.float32), axis=1)
    return dense


def add_chain_armature(name: str, scene, bone_count: int, length: float) -> bpy.types.Object:
    """An armature whose bones form a chain along +Z."""
    data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, data)
    scene.collection.objects.link(arm)
    bone_length = length / bone_count
    view_layer = bpy.context.view_layer
    previous_active = view_layer.objects.active
    view_layer.objects.active = arm
    try:
        bpy.ops.object.mode_set(mode="EDIT")
        parent = None
        for i in range(bone_count):
            bone = data.edit_bones.new(f"Bone.{i:03d}")
            bone.head = (0.0, 0.0, i * bone_length)
            bone.tail = (0.0, 0.0, (i + 1) * bone_length)
            if parent is not None:
                bone.parent = parent
                bone.use_connect = True
            parent = bone
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous_active
    return arm


def _keyframe_bend(arm: bpy.types.Object, frame_start: int, frame_end: int, bend: float) -> None:
    """Bend every bone about X and twist it about Z, keyed at three frames."""
    middle = (frame_start + frame_end) // 2
    for i, pose_bone in enumerate(arm.pose.bones):
        pose_bone.rotation_mode = "XYZ"
        phase = 1.0 + 0.25 * i
        for frame, amount in ((frame_start, 0.0), (middle, 1.0), (frame_end, -0.6)):
            pose_bone.rotation_euler = (bend * amount * phase, 0.0, 0.3 * amount)
            pose_bone.keyframe_insert("rotation_euler", frame=frame)


def build_tube_rig(
    scene,
    name: str = "Tube",
    bone_count: int = 2,
    max_influences: int = 2,
    rings: int = 24,
    sides: int = 12,
    length: float = 4.0,
    frames: tuple[int, int] = (1, 24),
    falloff: float = 0.35,
) -> tuple[bpy.types.Object, bpy.types.Object]:
    """A tube mesh skinned to a keyframed bone chain; returns (mesh object, armature object)."""
    positions, face_sizes, corners = tube_arrays(rings, sides, length, 0.3)
    mesh = bridge.new_mesh(name, positions, face_sizes, corners)
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    arm = add_chain_armature(f"{name}Rig", scene, bone_count, length)
    weights = chain_weights(positions[:, 2].astype(np.float64), bone_count, length, max_influences, falloff)
    bridge.write_vertex_groups(obj, weights, [b.name for b in arm.data.bones])
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm
    obj.parent = arm
    _keyframe_bend(arm, frames[0], frames[1], 0.6)
    scene.frame_start, scene.frame_end = frames
    return obj, arm


# --- The demo pipeline (vblend demo) ---------------------------------------------------------------

# The demo rigs: the D3D tutorial's tube bent by two matrices (2 influences),
# and a 6-bone chain whose wide falloff gives vertices 5 influences, so that
# capping to 4 and fitting faces to 4 matrices have real work to do.
DEMO_RIGS = (("Tube2", 2, 2, 0.35), ("Tube6", 6, 5, 1.0))
DEMO_PROFILE = "D3D8_NONINDEXED_4"
# Each step: (label, verb idname, the values it runs with, its summary); the export's path is filled in per rig.
_EXPORT_FORMATS = ("GLB", "NPZ")


def demo_export_names() -> list[str]:
    """The files the demo writes into its folder."""
    return [f"{bpy.path.clean_name(name)}.{fmt.lower()}" for name, *_rig in DEMO_RIGS for fmt in _EXPORT_FORMATS]


def _demo_steps(obj, scene, folder: str, say) -> list[dict]:
    """The pipeline on one demo mesh through the verbs' plan/apply; each step's report with ``step`` and ``passed``."""
    from . import verbs

    steps = []

    def run(label: str, idname: str, summary, **given) -> dict:
        verb = verbs.VERBS[idname]
        values = verbs.operator_values(verb, **given)
        plan = verb.plan(obj, scene, values)
        report = verb.apply(plan)
        passed = verb.passed(report, values)["passed"] if verb.passed else True
        say(f"  {label}: {summary(plan, report)}")
        steps.append({"step": label, **report, "passed": passed})
        return report

    def verified(plan, _report) -> str:
        return plan.report.summary()

    run("verify", "verify", verified)
    run(
        "limit",
        "limit_influences",
        lambda _p, r: f"{r['vertices_over_cap']} vertices over 4, max error "
        f"{(r['error'] or {}).get('max_error_relative', 0.0):.2e} of the diagonal",
        max_influences=4,
        method="OPTIMAL",
    )
    run("verify after limit", "verify", verified)
    run(
        "palette",
        "build_palette",
        lambda _p, r: f"{r['subset_count']} draw calls of at most {r['palette_size']} matrices, "
        f"{r['duplicated_vertices']} vertices duplicated, {r['fitting']['fitted_faces']} faces fitted "
        f"(max error {r['fitting']['max_error_relative']:.2e} of the diagonal)",
        profile=DEMO_PROFILE,
        fit_faces=True,
    )
    run("bake", "bake_shape_keys", lambda _p, r: f"{r['baked_frames']} frames baked into shape keys")
    for fmt in _EXPORT_FORMATS:
        path = os.path.join(folder, f"{bpy.path.clean_name(obj.name)}.{fmt.lower()}")
        run(
            f"export {fmt}",
            "export_frames",
            lambda _p, r: f"{r['output']} ({r['bytes']} bytes)",
            filepath=path,
            format=fmt,
            overwrite=False,
        )
    return steps


def demo_lines(folder: str, say) -> list[dict]:
    """One entry per demo rig after running every step on it: (name, [mesh name, steps], error or None).

    say : ``say(text, error=False)`` prints a human line. A VBlendError of
    a step ends that rig; the error is returned for its line.
    """
    from ..vblend_addon.errors import VBlendError
    from .rig import deformed_meshes

    results = []
    for name, bones, influences, falloff in DEMO_RIGS:
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        build_tube_rig(scene, name=name, bone_count=bones, max_influences=influences, falloff=falloff)
        objects, error = [], None
        try:
            for obj in deformed_meshes(scene):
                say(f"'{obj.name}': {bones} bones, up to {influences} influences per vertex")
                objects.append((obj.name, _demo_steps(obj, scene, folder, say)))
        except VBlendError as failure:
            say(f"vblend: {failure}", error=True)
            error = str(failure)
        results.append((name, objects, error))
    return results
