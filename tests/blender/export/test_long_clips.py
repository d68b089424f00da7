"""Issue 30's Done-when on a long clip: a procedural 30,000-vertex tube baked on 800 frames, exported with
``--clip-frames 200``, and the budget limits probed at N-1, N and N+1 on small meshes.

THE ONE LONG CASE OF THE SUITE: ``long_export`` (module-scoped) runs the real CLI once,
``bake,export --frames 1:800 --clip-frames 200`` on the 30k-vertex tube through Blender's
glTF exporter (minutes with the exporter route of 2026-12-24); every assertion about it
shares that one run. Do not add another 30k/800 export anywhere: add assertions here.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend
from gltf_validator import accessor, error_messages, read_glb, validate
from report_schemas import validate_report
from scene_tools import make_active

LONG_RINGS, LONG_SIDES = 150, 200  # 30,000 vertices
LONG_FRAMES = 800
CLIP = 200
TO_GLTF = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)  # Blender Z up -> glTF Y up


def vblend(cwd: Path, *argv: str) -> tuple[int, list[dict], str]:
    return run_vblend(cwd, *argv, timeout=3000)


@pytest.fixture(scope="module")
def long_export(vb, tmp_path_factory):
    """The one 30k-vertex, 800-frame export: (folder, the export step's reports, the baked .blend, fps)."""
    folder = tmp_path_factory.mktemp("long")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(
        scene, name="Long", bone_count=4, rings=LONG_RINGS, sides=LONG_SIDES, frames=(1, LONG_FRAMES)
    )
    assert len(obj.data.vertices) == 30_000
    scene.render.fps, scene.render.fps_base = 24, 1.0
    (folder / "in").mkdir()
    (folder / "out").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "in" / "long.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)
    code, lines, stderr = vblend(
        folder, "bake,export", "--frames", f"1:{LONG_FRAMES}", "--clip-frames", str(CLIP),
        "--output", "out/{stem}_{clip}.glb", "--save-as", "out/baked.blend", "in/long.blend",
    )
    assert code == 0, stderr[-3000:]
    (line,) = lines
    export_step = line["steps"][1]
    # The measured times, for the lead (issue 30's speed target): seen with pytest -s.
    print(f"30k/800: bake {line['steps'][0]['seconds']} s, export of {LONG_FRAMES // CLIP} clips {export_step['seconds']} s")
    return SimpleNamespace(folder=folder, reports=export_step["objects"], seconds=export_step["seconds"],
                           baked=folder / "out" / "baked.blend", fps=24, stderr=stderr)


def test_long_clips_hold_every_frame_once_each_from_time_zero(long_export):
    reports = long_export.reports
    for entry in reports:
        validate_report(entry)
    assert [Path(e["output"]).name for e in reports] == [f"long_{n}.glb" for n in range(1, 5)]
    held = [frame for entry in reports for frame in entry["clip"]["frames"]]
    assert held == list(range(1, LONG_FRAMES + 1))  # together every frame, once, in order
    for number, entry in enumerate(reports, start=1):
        frames = entry["clip"]["frames"]
        assert entry["clip"]["number"] == number and len(frames) == CLIP == entry["frames"]
        assert entry["clip"]["first_frame"] == frames[0]
        document, binary = read_glb(Path(entry["output"]))
        (mesh,) = document["meshes"]
        assert mesh["extras"]["targetNames"] == [f"vblend_{frame:04d}" for frame in frames]
        (animation,) = document["animations"]
        (channel,) = animation["channels"]
        sampler = animation["samplers"][channel["sampler"]]
        times = accessor(document, binary, sampler["input"])[:, 0]
        weights = accessor(document, binary, sampler["output"]).reshape(len(times), len(frames))
        assert times[0] == 0 and times[-1] == pytest.approx((frames[-1] - frames[0]) / long_export.fps, abs=1e-4)
        rows = np.argmin(np.abs(times[None, :] - (np.array(frames) - frames[0])[:, None] / long_export.fps), axis=1)
        np.testing.assert_allclose(times[rows], (np.array(frames) - frames[0]) / long_export.fps, atol=1e-4)
        np.testing.assert_array_equal(weights[rows], np.eye(len(frames), dtype=np.float32))


def test_long_clips_pass_every_engine_limit_and_say_so(long_export):
    for entry in long_export.reports:
        budget = entry["budget"]
        (row,) = budget["primitives"]
        assert row["targets"] == CLIP == budget["morph_targets"]
        assert all(limit["passed"] for limit in budget["limits"]), budget["limits"]
        assert "warnings" not in entry
        assert row["gpu_bytes"] == row["vertices"] * CLIP * len(row["attributes"]) * 16
    assert "vblend: warning:" not in long_export.stderr


def test_long_clips_morph_targets_equal_the_baked_keys(vb, long_export):
    bpy.ops.wm.open_mainfile(filepath=str(long_export.baked))
    obj = bpy.data.objects["Long"]
    keys = dict(vb.operators.verbs.bake.baked_keys(obj))
    assert sorted(keys) == list(range(1, LONG_FRAMES + 1))
    read = vb.operators.bridge.read_shape_key_positions
    basis = read(obj.data.shape_keys.reference_key)
    for entry in long_export.reports:
        document, binary = read_glb(Path(entry["output"]))
        (primitive,) = document["meshes"][0]["primitives"]
        base = accessor(document, binary, primitive["attributes"]["POSITION"])
        source = _blender_vertex_of(basis @ TO_GLTF.T, base)
        np.testing.assert_allclose(base, (basis @ TO_GLTF.T)[source], atol=1e-6)
        for frame, target in zip(entry["clip"]["frames"], primitive["targets"], strict=True):
            delta = accessor(document, binary, target["POSITION"])
            expected = ((read(keys[frame]) - basis) @ TO_GLTF.T)[source]
            np.testing.assert_allclose(delta, expected, atol=1e-5)


def test_one_long_clip_validates(long_export):
    checked = validate(Path(long_export.reports[0]["output"]))
    assert checked["issues"]["numErrors"] == 0, error_messages(checked)


def _blender_vertex_of(blender_positions: np.ndarray, gltf_positions: np.ndarray) -> np.ndarray:
    """(G,) int64: the Blender vertex at each glTF vertex's position (the exporter may split vertices).

    blender_positions : (V, 3) float32 in glTF axes; gltf_positions : (G, 3) float32
    """
    rounded = np.round(blender_positions, 4)
    order = np.lexsort(rounded.T[::-1])
    keys = rounded[order]
    wanted = np.round(gltf_positions, 4)
    # Row-wise search in the lexicographically sorted keys, one structured view per row.
    view = np.dtype([("x", keys.dtype), ("y", keys.dtype), ("z", keys.dtype)])
    found = np.searchsorted(np.ascontiguousarray(keys).view(view).ravel(), np.ascontiguousarray(wanted).view(view).ravel())
    found = np.minimum(found, len(keys) - 1)
    assert np.array_equal(keys[found], wanted), "a glTF vertex at no Blender vertex's position"
    return order[found]


# The limits at N-1, N and N+1 ------------------------------------------------------------------------


def small_tube(vb, scene, frames: int, name: str = "Tube"):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=2, rings=3, sides=3, frames=(1, 24))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=frames, frame_step=1) == {"FINISHED"}
    return obj


def export_glb(vb, obj, path) -> dict:
    registry = vb.operators.verbs.registry
    export = registry.VERBS["export_frames"]
    _plan, report = export.run(obj, bpy.context.scene, registry.operator_values(export, filepath=str(path), format="GLB"))
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def broken(report: dict) -> list[str]:
    return [limit["name"] for limit in report["budget"]["limits"] if not limit["passed"]]


@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        (240, []),
        (241, []),
        (242, ["threejs_mobile_targets"]),
        (255, ["threejs_mobile_targets"]),
        (256, ["threejs_mobile_targets"]),
        (257, ["threejs_mobile_targets", "gles3_array_layers"]),
    ],
)
def test_target_limits_fire_exactly_past_their_maximum(vb, empty_scene, tmp_path, frames, expected):
    report = export_glb(vb, small_tube(vb, empty_scene, frames), tmp_path / "tube.glb")
    assert report["budget"]["morph_targets"] == frames
    assert broken(report) == expected
    assert [w.split(":", 1)[0] for w in report.get("warnings", [])] == expected


@pytest.mark.parametrize(("weighted", "passed"), [(3, True), (4, True), (5, False)])
def test_gltf_morphed_attributes_fire_exactly_past_eight_weighted_at_once(vb, empty_scene, tmp_path, weighted, passed):
    """Each target morphs POSITION and NORMAL (2 attributes), so 3, 4, 5 targets weighted at once are 6, 8 (the
    limit) and 10 morphed attributes: the user's own shape keys held at 1.0 on every frame beside one baked frame."""
    obj = small_tube(vb, empty_scene, 4)
    # Baked frames are weighted one at a time with STEP sampling (two between LINEAR keys, Blender 4.2).
    fallback = vb.operators.compat.gltf_export_options(export_sampling_interpolation_fallback="STEP")
    baked_at_once = 1 if fallback else 2
    for i in range(weighted - baked_at_once):
        block = obj.shape_key_add(name=f"Held{i}", from_mix=False)
        block.data[0].co = (block.data[0].co[0] + 0.1, block.data[0].co[1], block.data[0].co[2])
        block.value = 1.0
    report = export_glb(vb, obj, tmp_path / "tube.glb")
    (row,) = report["budget"]["primitives"]
    assert row["active_targets"] == weighted and row["active_morphed_attributes"] == 2 * weighted
    gltf = next(limit for limit in report["budget"]["limits"] if limit["name"] == "gltf_morphed_attributes")
    assert (gltf["value"], gltf["passed"]) == (2 * weighted, passed)
    assert [w.split(":", 1)[0] for w in report.get("warnings", [])] == ([] if passed else ["gltf_morphed_attributes"])
