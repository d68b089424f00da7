"""Benchmark scenes built from numpy arrays: a tube skinned to a chain of bones.

Letters as in vblend: V vertices, B bones, K influences per vertex, P poses.

Meshes are made with the installed add-on's bridge (`new_mesh`,
`write_vertex_groups`); there is no per-vertex Python anywhere. Vertex groups
are written while the object is not yet linked into the scene: Blender then
has no evaluated copy sharing the mesh's deform-vertex layer, so each group's
conversion does not copy every vertex's weights again (measured 5.1 s -> 0.9 s
at 500k vertices / 64 groups, 152 s -> 11 s at 2M / 256).

Influences are kept in ascending bone order, which is the order each vertex
joins its groups when they are written group by group; that is Blender's
dvert order, which Preserve Volume's sign flip depends on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import bpy
import numpy as np

__all__ = [
    "TUBE_LENGTH",
    "tube_shape",
    "coherent_weights",
    "incoherent_weights",
    "random_pose_quaternions",
    "SkinnedTube",
    "build_skinned_tube",
    "keyframe_poses",
]

TUBE_LENGTH = 10.0
TUBE_RADIUS = 0.5
INFLUENCES = 4


def tube_shape(vertex_count: int) -> tuple[int, int]:
    """(rings, sides) with rings * sides close to vertex_count, rings about twice sides."""
    sides = max(8, int(round(math.sqrt(vertex_count / 2.0))))
    rings = max(2, int(round(vertex_count / sides)))
    return rings, sides


def coherent_weights(z: np.ndarray, bone_count: int, length: float = TUBE_LENGTH, k: int = INFLUENCES):
    """Each vertex weighted to the k chain bones nearest its height (neighbouring bones).

    z       : (V,) float, vertex heights in [0, length]
    returns : bone indices (V, k) int32 ascending, weights (V, k) float32 summing to 1
    """
    k = min(k, bone_count)
    bone_length = length / bone_count
    t = np.asarray(z, np.float64) / bone_length - 0.5  # in bone-centre units
    first = np.clip(np.floor(t).astype(np.int64) - (k // 2 - 1), 0, bone_count - k)
    idx = first[:, None] + np.arange(k)[None, :]
    distance = np.abs(idx + 0.0 - t[:, None])
    w = np.exp(-((distance / 1.25) ** 2))
    w /= w.sum(axis=1, keepdims=True)
    return idx.astype(np.int32), w.astype(np.float32)


def incoherent_weights(vertex_count: int, bone_count: int, rng: np.random.Generator, k: int = INFLUENCES):
    """Each vertex weighted to k distinct random bones, random weights.

    returns : bone indices (V, k) int32 ascending, weights (V, k) float32 summing to 1
    """
    k = min(k, bone_count)
    idx = rng.integers(0, bone_count, (vertex_count, k))
    while True:
        s = np.sort(idx, axis=1)
        dup = np.flatnonzero((np.diff(s, axis=1) == 0).any(axis=1))
        if dup.size == 0:
            break
        idx[dup] = rng.integers(0, bone_count, (dup.size, k))
    idx = np.sort(idx, axis=1)
    w = rng.random((vertex_count, k)) + 0.05
    w /= w.sum(axis=1, keepdims=True)
    return idx.astype(np.int32), w.astype(np.float32)


def random_pose_quaternions(pose_count: int, bone_count: int, rng: np.random.Generator, max_angle: float = 0.35):
    """(P, B, 4) float32 unit quaternions (w, x, y, z): random axis, angle up to max_angle radians."""
    axis = rng.normal(size=(pose_count, bone_count, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * rng.uniform(0.2, 1.0, (pose_count, bone_count, 1)) * max_angle
    q = np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)
    return q.astype(np.float32)


@dataclass(eq=False)
class SkinnedTube:
    """A benchmark rig: mesh object with one Armature modifier, its armature, and a twin.

    positions    : (V, 3) float32, the mesh's rest positions (mesh local = armature space)
    bone_indices : (V, K) int32, ascending per vertex (Blender's dvert order)
    weights      : (V, K) float32
    rest         : (B, 4, 4) float64, ``bone.matrix_local``
    twin         : a copy of the armature (object and data) that deforms
                   nothing, so posing and evaluating it costs only the pose
    """

    obj: bpy.types.Object
    armature: bpy.types.Object
    twin: bpy.types.Object
    positions: np.ndarray
    bone_indices: np.ndarray
    weights: np.ndarray
    rest: np.ndarray
    weighting: str
    setup_seconds: dict = field(default_factory=dict)

    @property
    def vertex_count(self) -> int:
        return self.positions.shape[0]

    @property
    def bone_count(self) -> int:
        return self.rest.shape[0]

    @property
    def modifier(self) -> bpy.types.ArmatureModifier:
        return self.obj.modifiers["Armature"]

    @property
    def alive(self) -> bool:
        """Whether its objects still exist: a stage that loads a file (skinned) frees every datablock."""
        try:
            self.obj.name  # noqa: B018 (the access is the check)
        except ReferenceError:
            return False
        return True

    def remove(self) -> None:
        """Delete the objects and their data (frees the memory before the next size); nothing when Blender freed
        them already."""
        if not self.alive:
            return
        mesh = self.obj.data
        arm_data = (self.armature.data, self.twin.data)
        for ob in (self.obj, self.twin, self.armature):
            bpy.data.objects.remove(ob)
        bpy.data.meshes.remove(mesh)
        for data in arm_data:
            bpy.data.armatures.remove(data)


_GEOMETRY_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _tube_geometry(vb, vertex_count: int):
    if vertex_count not in _GEOMETRY_CACHE:
        _GEOMETRY_CACHE.clear()  # keep one size at a time
        rings, sides = tube_shape(vertex_count)
        _GEOMETRY_CACHE[vertex_count] = vb.operators.verbs.demo.tube_arrays(rings, sides, TUBE_LENGTH, TUBE_RADIUS)
    return _GEOMETRY_CACHE[vertex_count]


def build_skinned_tube(
    vb, scene, vertex_count: int, bone_count: int, weighting: str, seed: int = 0, name: str = "BenchTube"
) -> SkinnedTube:
    """A tube of about ``vertex_count`` vertices skinned to ``bone_count`` chain bones.

    weighting : "coherent" (the 4 bones nearest each vertex) or "incoherent"
                (4 random bones per vertex)
    """
    bridge = vb.operators.bridge
    vertex_groups = vb.operators.vertex_groups
    rng = np.random.default_rng(seed)
    timings = {}
    t0 = time.perf_counter()
    positions, face_sizes, corners = _tube_geometry(vb, vertex_count)
    mesh = bridge.new_mesh(name, positions, face_sizes, corners)
    obj = bpy.data.objects.new(name, mesh)
    timings["new_mesh"] = time.perf_counter() - t0

    v = positions.shape[0]
    if weighting == "coherent":
        idx, w = coherent_weights(positions[:, 2], bone_count)
    elif weighting == "incoherent":
        idx, w = incoherent_weights(v, bone_count, rng)
    else:
        raise ValueError(f"unknown weighting {weighting!r}")

    t0 = time.perf_counter()
    arm = vb.operators.verbs.demo.add_chain_armature(name + "Rig", scene, bone_count, TUBE_LENGTH)
    for pose_bone in arm.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    # The twin needs its own armature data: tagging shared data for the pose
    # update would re-evaluate the mesh that the original deforms.
    twin = arm.copy()
    twin.data = arm.data.copy()
    twin.name = name + "Twin"
    scene.collection.objects.link(twin)
    timings["armature"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    dense = np.zeros((v, bone_count), np.float32)
    dense[np.arange(v)[:, None], idx] = w
    # Unlinked on purpose (see the module docstring).
    vertex_groups.write_vertex_groups(obj, dense, [b.name for b in arm.data.bones])
    del dense
    timings["write_vertex_groups"] = time.perf_counter() - t0

    scene.collection.objects.link(obj)
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm
    rest = bridge.read_matrices(arm.data.bones, "matrix_local")
    bpy.context.view_layer.update()
    return SkinnedTube(obj, arm, twin, positions, idx, w, rest, weighting, timings)


def keyframe_poses(armature: bpy.types.Object, poses: np.ndarray, frames: list[int]) -> None:
    """Key each pose (P, B, 4) quaternions at the matching frame (one Python step per bone and key)."""
    for pose, frame in zip(poses, frames, strict=True):
        for pose_bone, q in zip(armature.pose.bones, pose, strict=True):
            pose_bone.rotation_quaternion = tuple(float(c) for c in q)
            pose_bone.keyframe_insert("rotation_quaternion", frame=frame)
