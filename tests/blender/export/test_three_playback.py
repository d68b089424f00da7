"""Issue 30: "The files will be played by a client nobody here wrote": three.js plays vblend's morph GLBs.

three.js (npm ``three``, pinned in tools/package.json) loads each GLB with its GLTFLoader, plays the
weights clip with its AnimationMixer and evaluates every vertex on the CPU (``Mesh.getVertexPosition``:
morph influences, relative targets, KHR_mesh_quantization's normalized SHORT deltas):
tests/blender/three_player.mjs. At the time of each baked frame, exactly (frame / fps in a whole action's
file, as Blender's exporter times it; (frame - first) / fps in a ``--clip-frames`` file), every vertex
three.js shows is the frame's baked shape key (Y-up, plus any user key at its value) at that vertex: within 1e-5 of the diagonal for
FLOAT targets, within the report's decode error plus float rounding for ``--quantize-morphs SHORT``.
On the demo tube (a user shape key beside the baked ones) and the shared rigs (../shared/rigs), and on
``--clip-frames`` files, each playing its own first frame at time 0.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend
from gltf_validator import accessor, read_glb
from test_export_fast_glb import _RIGS, _saved_tube, demo_tube, export, meshes_for, triangle_corners, y_up
from three_player import play

_FLOAT_TOLERANCE = 1e-5  # of the bounding diagonal: float32 rounding and the animation's sampling


def fps() -> float:
    render = bpy.context.scene.render
    return render.fps / render.fps_base


def frame_times(frames: list[int], first: int, rate: float) -> np.ndarray:
    """(F,) float64 seconds at which each frame plays, exactly: (frame - first) / rate, ``first`` the frame at 0."""
    return (np.array(frames, np.float64) - first) / rate


def blender_shape(vb, obj, frame: int) -> np.ndarray:
    """(V, 3) float64, Z-up: what Blender plays at a baked frame: its key, plus each exported user key at its value
    (relative keys add; the bake warns that a non-zero user key is in the baked frames too)."""
    read = vb.operators.bridge.read_shape_key_positions
    keys = dict(vb.operators.scene.baked.baked_keys(obj))
    shape = read(keys[frame]).astype(np.float64)
    baked = {block.name for block in keys.values()}
    for block in vb.operators.verbs.export_morphs.exported_blocks(obj):
        if block.name not in baked and block.value:
            shape += block.value * (read(block) - read(block.relative_key))
    return shape


def worst_error(vb, obj, path: Path, frames: list[int], first: int) -> tuple[float, float, float]:
    """(worst distance of three.js's vertex from Blender's shape over ``frames``, the mesh's bounding diagonal, the
    float slack: a few float32 steps of the largest coordinate, plus, for LINEAR weights (Blender 4.2), the next
    frame's share at a key a float32 time step before the frame's time: that fraction of a frame's move)."""
    times = frame_times(frames, first, fps())
    played = play(path, times)
    document, binary = read_glb(path)
    corners = triangle_corners(obj, document, binary)
    assert played.morph_targets == len(document["meshes"][0]["primitives"][0]["targets"])
    assert len(played.primitives) == len(corners)
    worst = extent = 0.0
    for row, frame in enumerate(frames):
        shape = blender_shape(vb, obj, frame)
        extent = max(extent, float(np.abs(shape).max()))
        for primitive, (at, vertices) in zip(played.primitives, corners, strict=True):
            worst = max(worst, float(np.abs(primitive.positions[row][at] - y_up(shape[vertices])).max()))
    base = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    slack = 4 * float(np.spacing(np.float32(extent)))
    sampler = document["animations"][0]["samplers"][0]
    if sampler.get("interpolation", "LINEAR") == "LINEAR":
        keys = accessor(document, binary, sampler["input"])[:, 0].astype(np.float64)
        early = max(float((times - keys[np.abs(keys[None, :] - times[:, None]).argmin(axis=1)]).max()), 0.0)
        slack += 2 * extent * fps() * early  # the next frame's share: at most a move of 2 x extent
    return worst, vb.vblend_addon.metrics.bounding_diagonal(base), slack


def allowed(quantize: str, morphs: dict, diagonal: float, slack: float) -> float:
    """FLOAT targets: 1e-5 of the diagonal; SHORT: the report's worst decode error plus the float slack."""
    return _FLOAT_TOLERANCE * diagonal if quantize == "NONE" else morphs.get("max_error", 0.0) + slack


def some_frames(vb, obj) -> tuple[list[int], int]:
    """(the first, a middle and the last baked frame, the frame at time 0: 0, Blender's exporter keeps frame / fps)."""
    baked = [frame for frame, _block in vb.operators.scene.baked.baked_keys(obj)]
    return sorted({baked[0], baked[len(baked) // 2], baked[-1]}), 0


@pytest.mark.parametrize("which", ["demo", *_RIGS])
def test_three_js_plays_the_float_glb_as_the_baked_keys(vb, empty_scene, tmp_path, request, which):
    for n, obj in enumerate(meshes_for(vb, empty_scene, request, which)):
        path = tmp_path / f"float{n}.glb"
        export(vb, obj, path)
        frames, first = some_frames(vb, obj)
        worst, diagonal, slack = worst_error(vb, obj, path, frames, first)
        assert worst <= allowed("NONE", {}, diagonal, slack), (obj.name, worst, diagonal)


@pytest.mark.parametrize("which", ["demo", *_RIGS])
def test_three_js_plays_the_quantized_glb_within_its_decode_error(vb, empty_scene, tmp_path, request, which):
    for n, obj in enumerate(meshes_for(vb, empty_scene, request, which)):
        path = tmp_path / f"short{n}.glb"
        morphs = export(vb, obj, path, quantize_morphs="SHORT")["morphs"]
        document, _binary = read_glb(path)
        assert "KHR_mesh_quantization" in document.get("extensionsRequired", []) or morphs["float_targets"]
        frames, first = some_frames(vb, obj)
        worst, diagonal, slack = worst_error(vb, obj, path, frames, first)
        assert worst <= allowed("SHORT", morphs, diagonal, slack), (obj.name, worst, slack, morphs)


@pytest.mark.parametrize("quantize", ["NONE", "SHORT"])
def test_three_js_plays_each_clip_file_from_its_own_first_frame(vb, tmp_path, quantize):
    """``--clip-frames 4`` on 10 baked frames: three files; three.js plays each one's own frames from time 0."""
    _saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    (tmp_path / "out").mkdir()
    code, lines, stderr = run_vblend(
        tmp_path, "bake,export", "--frames", "1:10", "--clip-frames", "4", "--quantize-morphs", quantize,
        "--output", "out/{stem}_{clip}.glb", "--save-as", "out/baked.blend", "in/a.blend",
    )
    assert code == 0, stderr[-3000:]
    (line,) = lines
    clips = line["steps"][1]["objects"]
    assert [entry["clip"]["frames"] for entry in clips] == [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10]]
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out" / "baked.blend"))
    obj = bpy.data.objects["A"]
    for entry in clips:
        frames = entry["clip"]["frames"]
        assert entry["clip"]["first_frame"] == frames[0]
        played = play(entry["output"], [0.0])
        assert played.duration == pytest.approx((frames[-1] - frames[0]) / fps(), abs=1e-6)
        worst, diagonal, slack = worst_error(vb, obj, Path(entry["output"]), frames, frames[0])
        bound = allowed(quantize, entry["morphs"], diagonal, slack)
        assert worst <= bound, (entry["output"], worst, bound)


def test_each_frame_plays_at_its_own_time_not_a_hair_after(vb, empty_scene, tmp_path):
    """three.js seeking to a frame's own time, frame / fps in double (``mixer.setTime``, a fixed-step loop), shows
    that frame. Blender's exporter rounds frame / fps to the nearest float32, above it for 1/24, 2/24, 4/24 ...:
    a STEP key there starts a hair after the frame's time, and three.js showed the frame before (0.13 to 0.6
    off on this tube). vblend writes each key time as the float32 just below its frame's time."""
    (obj,) = demo_tube(vb, empty_scene)
    baked = [frame for frame, _block in vb.operators.scene.baked.baked_keys(obj)]
    path = tmp_path / "exact.glb"
    export(vb, obj, path)
    worst, diagonal, _slack = worst_error(vb, obj, path, baked, 0)
    assert worst <= _FLOAT_TOLERANCE * diagonal, (worst, diagonal)
    document, binary = read_glb(path)
    sampler = document["animations"][0]["samplers"][0]
    times = accessor(document, binary, sampler["input"])[:, 0]
    exact = np.round(times.astype(np.float64) * fps()) / fps()
    assert times[0] == 0
    assert np.all(times[1:] < exact[1:]) and np.all(np.nextafter(times[1:], np.float32(np.inf)) >= exact[1:])


def perturbed(path: Path, out: Path, target: int, vertex: int, by: float) -> None:
    """A copy of the GLB with one vertex of one morph target (POSITION, first primitive) moved: +``by`` in x,
    in the accessor's own units (a FLOAT's value, a normalized SHORT's integer steps)."""
    document, _binary = read_glb(path)
    data = bytearray(path.read_bytes())
    json_length = int.from_bytes(data[12:16], "little")
    binary_start = 12 + 8 + json_length + 8
    acc = document["accessors"][document["meshes"][0]["primitives"][0]["targets"][target]["POSITION"]]
    view = document["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(np.float32 if acc["componentType"] == 5126 else np.int16)
    stride = view.get("byteStride", 3 * dtype.itemsize)
    at = binary_start + view.get("byteOffset", 0) + acc.get("byteOffset", 0) + vertex * stride
    value = np.frombuffer(bytes(data[at : at + dtype.itemsize]), dtype)[0]
    data[at : at + dtype.itemsize] = np.array([value + by], dtype).tobytes()
    out.write_bytes(bytes(data))


@pytest.mark.parametrize(("quantize", "by"), [("NONE", 1e-3), ("SHORT", 40)])
def test_a_target_moved_a_little_is_seen(vb, empty_scene, tmp_path, quantize, by):
    """The check can fail: one vertex of the middle frame's target moved 1e-3 (FLOAT) or 40 steps (SHORT)."""
    (obj,) = demo_tube(vb, empty_scene)
    path = tmp_path / "good.glb"
    morphs = export(vb, obj, path, quantize_morphs=quantize)["morphs"]
    frames, first = some_frames(vb, obj)
    names = read_glb(path)[0]["meshes"][0]["extras"]["targetNames"]
    perturbed(path, tmp_path / "bad.glb", names.index(f"vblend_{frames[1]:04d}"), vertex=5, by=by)
    good, diagonal, slack = worst_error(vb, obj, path, frames, first)
    bad, _diagonal, _slack = worst_error(vb, obj, tmp_path / "bad.glb", frames, first)
    bound = allowed(quantize, morphs, diagonal, slack)
    assert good <= bound < bad, (good, bound, bad)
