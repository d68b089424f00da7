"""The GLB export of long clips (issue 30): vblend's route against Blender's exporter writing every morph target,
and gltfpack (meshoptimizer, npm, dev-only: tools/package.json) for size and worst error on the same file.

A tube of about 34k vertices (bench/scenes.py's shape, operators/verbs/demo.py's rig) is baked on 838 frames
(200 in --quick), like issue 30's 34,159-vertex, 838-frame character, and saved. Each route then runs in
its own process (bench/morph_glb_route.py), so its time is the export alone and its peak memory
(ru_maxrss of that process) its own: vblend's Export Frames (GLB), once with FLOAT targets and once with
``--quantize-morphs SHORT``, and Blender's glTF exporter with the options vblend used before (every baked
key a morph target). gltfpack runs on Blender's file with its defaults (quantized) and with ``-cc``
(meshopt compression). Worst error: the largest distance between a vertex of a frame (base + its target)
in the file and the baked key, over all frames, as a fraction of the mesh's bounding diagonal; a file's
vertices are matched to the exporter's by their base position (gltfpack reorders them). One repeat each:
Blender's route alone takes minutes at 838 frames.
"""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from harness import Check, Row, stage

_HERE = Path(__file__).resolve().parents[1]
_ROOT = _HERE.parent
_GLTFPACK = _ROOT / "tools" / "node_modules" / "gltfpack" / "cli.js"
VERTICES = 34_159


def _route(*argv: str) -> dict:
    result = subprocess.run(
        [sys.executable, str(_HERE / "morph_glb_route.py"), *argv], capture_output=True, text=True, check=False,
        cwd=str(_HERE),
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("MORPH_GLB_ROUTE ")]
    if result.returncode != 0 or not lines:
        raise RuntimeError(f"morph_glb_route.py {' '.join(argv)} failed: {result.stderr[-2000:]}")
    return json.loads(lines[-1].split(" ", 1)[1])


def _gltfpack(source: Path, target: Path, *flags: str) -> dict | None:
    node = shutil.which("node")
    if node is None or not _GLTFPACK.is_file():
        return None
    start = time.perf_counter()
    result = subprocess.run([node, str(_GLTFPACK), "-i", str(source), "-o", str(target), *flags],
                            capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"gltfpack failed: {result.stderr[-2000:]}")
    return {"seconds": seconds, "bytes": target.stat().st_size}


def _world(document: dict, node_index: int) -> np.ndarray:
    """(4, 4) world matrix of a node (column vectors), from its TRS or matrix and its parents'."""
    parents = {c: i for i, n in enumerate(document["nodes"]) for c in n.get("children", [])}
    out = np.eye(4)
    while node_index is not None:
        node = document["nodes"][node_index]
        if "matrix" in node:
            local = np.array(node["matrix"], np.float64).reshape(4, 4).T
        else:
            x, y, z, w = node.get("rotation", [0, 0, 0, 1])
            rotation = np.array([
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ])
            local = np.eye(4)
            local[:3, :3] = rotation * np.array(node.get("scale", [1, 1, 1]))
            local[:3, 3] = node.get("translation", [0, 0, 0])
        out = local @ out
        node_index = parents.get(node_index)
    return out


def _frames(vb, path: Path):
    """(base (G, 3), [target deltas (G, 3)] by target name, scales), in world space, float64, of a morph GLB."""
    gltf_skin = importlib.import_module(f"{vb.__name__}.vblend_addon.gltf_skin")
    with open(path, "rb") as handle:
        glb = gltf_skin.read_glb(handle.read(), str(path))
    document = glb.document
    node = next(i for i, n in enumerate(document["nodes"]) if "mesh" in n)
    world = _world(document, node)
    mesh = document["meshes"][document["nodes"][node]["mesh"]]
    (primitive,) = mesh["primitives"]
    base = gltf_skin.accessor_floats(glb, primitive["attributes"]["POSITION"]) @ world[:3, :3].T + world[:3, 3]
    names = mesh["extras"]["targetNames"]
    scales = mesh["extras"].get("vblend_target_scales", [1.0] * len(names))
    for name, target, scale in zip(names, primitive["targets"], scales, strict=True):
        yield base, name, gltf_skin.accessor_floats(glb, target["POSITION"]) @ world[:3, :3].T * scale


def _nearest(points: np.ndarray, reference: np.ndarray, chunk: int = 512) -> np.ndarray:
    """(N,) the row of ``reference`` nearest each of ``points`` (chunked brute force: no scipy here)."""
    out = np.empty(len(points), np.int64)
    ref_sq = np.einsum("ij,ij->i", reference, reference)
    for start in range(0, len(points), chunk):
        block = points[start : start + chunk]
        distance = ref_sq[None, :] - 2 * block @ reference.T
        out[start : start + chunk] = np.argmin(distance, axis=1)
    return out


def worst_error(vb, path: Path, reference: Path) -> float:
    """The largest |base + delta - (base + delta of the reference)| over every frame and vertex, over the
    reference's bounding diagonal (the reference: Blender's exporter's file, every target the baked key)."""
    expected = {name: (base, delta) for base, name, delta in _frames(vb, reference)}
    worst, match, diagonal = 0.0, None, None
    for base, name, delta in _frames(vb, path):
        ref_base, ref_delta = expected[name]
        if match is None:
            match = _nearest(base, ref_base)
            diagonal = float(np.linalg.norm(ref_base.max(axis=0) - ref_base.min(axis=0)))
        error = np.abs((base + delta) - (ref_base + ref_delta)[match]).max()
        worst = max(worst, float(error))
    return worst / diagonal


@stage("morph_glb", order=75, title="GLB export of 838 baked frames: vblend vs Blender's exporter, sizes vs gltfpack")
def run(ctx) -> list[Row]:
    frames = 200 if ctx.quick else 838
    folder = Path(tempfile.mkdtemp(prefix="vblend_bench_morph_glb_"))
    try:
        blend = folder / "tube.blend"
        built = _route("build", str(blend), str(frames), str(VERTICES))
        ctx.log(f"  morph_glb: {built['vertices']} vertices, {frames} baked frames")
        fast = _route("vblend", str(blend), str(folder / "vblend.glb"))
        short = _route("vblend", str(blend), str(folder / "vblend_short.glb"), "SHORT")
        old = _route("blender", str(blend), str(folder / "blender.glb"))
        ctx.log(f"    vblend {fast['seconds']:.1f} s ({fast['cpu_seconds']:.1f} s CPU), Blender's exporter "
                f"{old['seconds']:.1f} s ({old['cpu_seconds']:.1f} s CPU)")
        packed = _gltfpack(folder / "blender.glb", folder / "gltfpack.glb")
        compressed = _gltfpack(folder / "blender.glb", folder / "gltfpack_cc.glb", "-cc")
        errors = {
            "vblend": worst_error(ctx.vb, folder / "vblend.glb", folder / "blender.glb"),
            "vblend_short": worst_error(ctx.vb, folder / "vblend_short.glb", folder / "blender.glb"),
        }
        if packed is not None:
            errors["gltfpack"] = worst_error(ctx.vb, folder / "gltfpack.glb", folder / "blender.glb")
        sizes = {"vblend": fast["bytes"], "vblend_short": short["bytes"], "blender": old["bytes"]}
        if packed is not None:
            sizes |= {"gltfpack": packed["bytes"], "gltfpack_cc": compressed["bytes"]}
        mb = {k: v / 1e6 for k, v in sizes.items()}
        notes = (
            f"vblend {fast['seconds']:.1f} s ({fast['cpu_seconds']:.1f} s CPU), peak {fast['maxrss_bytes'] / 1e9:.2f} GB "
            f"({fast['maxrss_bytes'] / fast['bytes']:.2f}x its {mb['vblend']:.0f} MB file); Blender's exporter "
            f"{old['seconds']:.1f} s ({old['cpu_seconds']:.1f} s CPU), peak {old['maxrss_bytes'] / 1e9:.2f} GB; SHORT {short['seconds']:.1f} s, "
            f"{mb['vblend_short']:.0f} MB, worst {errors['vblend_short']:.2e} of the diagonal "
            f"({len(short['morphs']['float_targets'])} targets kept FLOAT)"
        )
        if packed is not None:
            notes += (
                f"; gltfpack {packed['seconds']:.1f} s, {mb['gltfpack']:.0f} MB, worst {errors['gltfpack']:.2e}; "
                f"gltfpack -cc {mb['gltfpack_cc']:.0f} MB"
            )
        else:
            notes += "; gltfpack not installed (npm install in tools/)"
        return [
            Row(
                "morph_glb",
                f"{built['vertices'] // 1000}k vertices · {frames} frames",
                fast["seconds"],
                "Blender glTF export (every key a morph target)",
                old["seconds"],
                # Issue 30's targets, for its 838 frames: 10x Blender's exporter, peak memory at most twice the file
                # (at 200 frames Blender's own baseline, about 0.4 GB, outweighs the file).
                checks=[
                    Check("ratio", fast["seconds"] / old["seconds"], 0.1),
                    Check("CPU ratio", fast["cpu_seconds"] / old["cpu_seconds"], 0.1),
                    *([] if ctx.quick else [Check("peak / file", fast["maxrss_bytes"] / fast["bytes"], 2.0)]),
                    Check("float error", errors["vblend"], 1e-7),
                    Check("SHORT error", errors["vblend_short"], 1e-5),
                ],
                notes=notes,
                details={"frames": frames, "vertices": built["vertices"], "vblend": fast, "vblend_short": short,
                         "blender": old, "gltfpack": packed, "gltfpack_cc": compressed, "errors": errors,
                         "bytes": sizes},
            )
        ]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
