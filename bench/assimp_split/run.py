"""Compare vblend's palette partition with Assimp's SplitByBoneCount.

usage: python bench/assimp_split/run.py [--limits 58,26,12] [--build DIR] [FILE ...]

Compiles split_by_bones.cpp (g++, libassimp-dev) into a build directory
outside the repository, then for each file and limit runs it under a timeout
(Assimp loops forever when one face needs more bones than the limit,
assimp#3037) and partitions the very meshes Assimp loaded (its baseline,
dumped by the program) with `partition_palette`. Without FILE arguments it
uses the rigs in ../shared/rigs plus two procedural rigs written as glTF: a
grid over a lattice of 64 bones, and a limb of 11k vertices on a chain of 93
bones (the shape of the issue's 11k-vertex, 93-bone measurement).

Vertices added = vertices after the split minus vertices before, summed over
meshes; vblend's is `PalettePartition.duplicated_vertices`. Assimp's are given
twice: its SplitByBoneCount step alone (`split_step_added`, the step copies
every face corner of a split mesh, which is what the issue measured: 11k
vertices into 56k), and its ReadFile with JoinIdenticalVertices, which runs
after the split and re-welds each submesh (`joined_added`: border copies only).
"""

from __future__ import annotations

import argparse
import base64
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(HERE))

from procedural import grid_rig, limb_rig  # noqa: E402

from vblend_addon.errors import PaletteFitError  # noqa: E402
from vblend_addon.influences import influences_from_dense  # noqa: E402
from vblend_addon.palette import partition_palette  # noqa: E402

RIGS = REPO.parent / "shared" / "rigs"
# The procedural limb: 465 rings of 24 = 11,160 vertices, 93 chain bones.
LIMB_RINGS, LIMB_SIDES, LIMB_BONES = 465, 24, 93
TIMEOUT_SECONDS = 20


def build(build_dir: Path) -> Path:
    exe = build_dir / "split_by_bones"
    src = HERE / "split_by_bones.cpp"
    if not exe.exists() or exe.stat().st_mtime < src.stat().st_mtime:
        build_dir.mkdir(parents=True, exist_ok=True)
        subprocess.run(["g++", "-O2", "-std=c++17", "-Wall", "-o", str(exe), str(src), "-lassimp"], check=True)
    return exe


def write_grid_gltf(path: Path, quads: int, bone_grid: int) -> None:
    """The procedural grid rig as a self-contained glTF (one skinned mesh)."""
    positions, _, corner_verts, influences, bones = grid_rig(quads, bone_grid)
    write_skinned_gltf(path, positions, corner_verts, influences, bones)


def write_limb_gltf(path: Path, rings: int, sides: int, bone_count: int) -> None:
    """The procedural limb rig (`procedural.limb_rig`) as a self-contained glTF."""
    positions, _, corner_verts, influences, bones = limb_rig(rings, sides, bone_count)
    write_skinned_gltf(path, positions, corner_verts, influences, bones)


def write_skinned_gltf(path: Path, positions, corner_verts, influences, bones: int) -> None:
    """One skinned triangle mesh as a self-contained glTF.

    positions    : (V, 3) float32
    corner_verts : (3T,) int32, the triangles' vertices
    influences   : (V, 4) `Influences`
    bones        : B, joints at the origin with identity inverse bind matrices
    """
    joints = np.maximum(influences.bone_indices, 0).astype(np.uint16)
    # Assimp's glTF reader needs inverse bind matrices (identity: bones at the origin).
    bind = np.tile(np.eye(4, dtype=np.float32), (bones, 1, 1))
    blobs = [
        positions.tobytes(),
        corner_verts.astype(np.uint32).tobytes(),
        joints.tobytes(),
        influences.weights.tobytes(),
        bind.tobytes(),
    ]
    offsets = np.cumsum([0] + [len(b) for b in blobs])
    views = [
        {"buffer": 0, "byteOffset": int(o), "byteLength": len(b)} for o, b in zip(offsets[:-1], blobs, strict=True)
    ]
    v = positions.shape[0]
    accessors = [
        {
            "bufferView": 0,
            "componentType": 5126,
            "count": v,
            "type": "VEC3",
            "min": positions.min(0).tolist(),
            "max": positions.max(0).tolist(),
        },
        {"bufferView": 1, "componentType": 5125, "count": int(corner_verts.size), "type": "SCALAR"},
        {"bufferView": 2, "componentType": 5123, "count": v, "type": "VEC4"},
        {"bufferView": 3, "componentType": 5126, "count": v, "type": "VEC4"},
        {"bufferView": 4, "componentType": 5126, "count": bones, "type": "MAT4"},
    ]
    nodes = [{"mesh": 0, "skin": 0}] + [{"name": f"bone{b}"} for b in range(bones)]
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": list(range(bones + 1))}],
        "nodes": nodes,
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 2, "WEIGHTS_0": 3}, "indices": 1}]}],
        "skins": [{"joints": list(range(1, bones + 1)), "inverseBindMatrices": 4}],
        "buffers": [
            {
                "byteLength": int(offsets[-1]),
                "uri": "data:application/octet-stream;base64," + base64.b64encode(b"".join(blobs)).decode(),
            }
        ],
        "bufferViews": views,
        "accessors": accessors,
    }
    path.write_text(json.dumps(doc))


def run_assimp(exe: Path, path: Path, limit: int, dump: Path, timeout: float = TIMEOUT_SECONDS) -> dict | None:
    """Assimp's split of one file (the program's JSON), or None when it timed out (assimp#3037)."""
    try:
        done = subprocess.run(
            [str(exe), str(path), str(limit), "--dump", str(dump)],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return None
    if done.returncode != 0:
        raise RuntimeError(f"split_by_bones failed ({done.returncode}) on {path}: {done.stderr}")
    result = json.loads(done.stdout)
    result["joined_added"] = result["vertices_after"] - result["vertices_before"]
    result["split_step_added"] = result["split_step_vertices_after"] - result["vertices_before"]
    return result


def load_dump(dump: Path) -> list[dict]:
    """The meshes of a dump as vblend's inputs, one dict per mesh.

    Each has bone_count and, for a skinned mesh, face_starts (F + 1,) int64,
    corner_verts (C,) int32 and influences (`Influences` from the dense weights).
    """
    meshes = []
    for mesh in json.loads(dump.read_text())["meshes"]:
        if mesh["bone_count"] == 0:
            meshes.append({"bone_count": 0})
            continue
        dense = np.zeros((mesh["vertex_count"], mesh["bone_count"]), np.float32)
        if mesh["weights"]:
            triples = np.array(mesh["weights"], np.float64)
            dense[triples[:, 0].astype(int), triples[:, 1].astype(int)] = triples[:, 2]
        meshes.append(
            {
                "bone_count": mesh["bone_count"],
                "influences": influences_from_dense(dense),
                "face_starts": np.concatenate(([0], np.cumsum(mesh["face_sizes"]))).astype(np.int64),
                "corner_verts": np.array(mesh["corner_verts"], np.int32),
            }
        )
    return meshes


def partition_meshes(meshes: list[dict], limit: int) -> dict:
    """Partition each mesh on its own, as Assimp splits each mesh; seconds count partition_palette only."""
    subsets = added = 0
    seconds = 0.0
    failure = None
    for mesh in meshes:
        if mesh["bone_count"] == 0:
            subsets += 1  # an unskinned mesh is one draw call for both
            continue
        start = time.perf_counter()
        try:
            part = partition_palette(
                mesh["face_starts"], mesh["corner_verts"], mesh["influences"], limit, bone_count=mesh["bone_count"]
            )
        except PaletteFitError as exc:
            failure = str(exc)
            continue
        seconds += time.perf_counter() - start
        subsets += part.subset_count
        added += part.duplicated_vertices
    return {"subsets": subsets, "added": added, "seconds": seconds, "error": failure}


def run_vblend(dump: Path, limit: int) -> dict:
    """Partition each mesh of the dump on its own, as Assimp splits each mesh."""
    return partition_meshes(load_dump(dump), limit)


def default_files(build_dir: Path) -> list[Path]:
    """The rigs in ../shared/rigs (those that exist) plus the procedural grid and limb rigs written as glTF."""
    files = sorted(p for p in RIGS.glob("*/*") if p.suffix.lower() in {".glb", ".gltf", ".fbx"})
    grid = build_dir / "grid_100x100_64bones.gltf"
    build_dir.mkdir(parents=True, exist_ok=True)
    write_grid_gltf(grid, 100, 8)
    files.append(grid)
    # The case: 11k vertices, 93 bones (compared at limit 26 there).
    limb = build_dir / "limb_11k_93bones.gltf"
    write_limb_gltf(limb, LIMB_RINGS, LIMB_SIDES, LIMB_BONES)
    files.append(limb)
    return files


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path)
    parser.add_argument("--limits", default="58,26,12")
    parser.add_argument("--build", type=Path, default=Path(tempfile.gettempdir()) / "vblend_assimp_build")
    args = parser.parse_args()
    exe = build(args.build)
    files = args.files or default_files(args.build)
    limits = [int(x) for x in args.limits.split(",")]
    header = (
        f"{'file':32} {'limit':>5} | {'assimp subsets':>14} {'added: step':>11} {'joined':>7} {'verts':>6} "
        f"| {'vblend subsets':>14} {'added':>7} | {'added / step':>12} {'/ joined':>8}"
    )
    print(header)
    print("-" * len(header))
    for path in files:
        for limit in limits:
            dump = args.build / f"{path.stem}.{limit}.json"
            a = run_assimp(exe, path, limit, dump)
            if a is None:
                print(f"{path.name:32} {limit:5d} | {'timeout (assimp#3037)':>44} |")
                continue
            ours = run_vblend(dump, limit)
            if ours["error"]:
                print(f"{path.name:32} {limit:5d} | {a['submeshes']:14d} ... | vblend: {ours['error']}")
                continue
            print(
                f"{path.name:32} {limit:5d} | {a['submeshes']:14d} {a['split_step_added']:11d} {a['joined_added']:7d} "
                f"{a['vertices_before']:6d} | {ours['subsets']:14d} {ours['added']:7d} "
                f"| {added_ratio(ours['added'], a['split_step_added']):>12} "
                f"{added_ratio(ours['added'], a['joined_added']):>8}"
            )


def added_ratio(ours: int, theirs: int) -> str:
    """vblend's added vertices over Assimp's, '0/0' when neither adds any."""
    if theirs == 0:
        return "0/0" if ours == 0 else "inf"
    return f"{ours / theirs:.3f}"

if __name__ == "__main__":
    main()
