"""Issue 30: every morph-GLB export reports its budget (targets, bytes, GPU memory) and the engine limits it breaks.

The counts are checked against the GLB written (its JSON chunk: each primitive's
targets and POSITION count; the file's size); the warnings fire exactly past each
limit of vblend_addon/budgets.py; --max-targets refuses with nothing written, the
same with one process and with --jobs 2.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend as vblend
from gltf_validator import accessor, error_messages, read_glb, validate
from report_schemas import validate_report
from scene_tools import make_active, refusal_of


def small_tube(vb, scene, frames: int, name: str = "Tube"):
    """A 4 x 4 tube baked on frames 1..frames: one morph target per frame, quick to bake and export."""
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 24))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=frames, frame_step=1) == {"FINISHED"}
    return obj


def export_glb(vb, obj, path, **options) -> dict:
    """The export through the verb's plan/apply (what the operator and the CLI run); its report, schema-checked."""
    values = SimpleNamespace(filepath=str(path), format="GLB", overwrite=False, **options)
    _plan, report = vb.operators.verbs.registry.VERBS["export_frames"].run(obj, bpy.context.scene, values)
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def broken(report: dict) -> list[str]:
    return [limit["name"] for limit in report["budget"]["limits"] if not limit["passed"]]


# With POSITION and NORMAL per target (the exporter's export_morph_normal), glTF's 8 morphed attributes are 4 targets
# weighted at once; the baked-frame animation weights one frame at a time (two between LINEAR keys), so it passes.
@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        (4, []),
        (5, []),
        (241, []),
        (242, ["threejs_mobile_targets"]),
        (256, ["threejs_mobile_targets"]),
        (257, ["threejs_mobile_targets", "gles3_array_layers"]),
    ],
)
def test_budget_matches_the_glb_and_warns_exactly_past_each_limit(vb, empty_scene, tmp_path, frames, expected):
    obj = small_tube(vb, empty_scene, frames)
    path = tmp_path / "tube.glb"
    report = export_glb(vb, obj, path)

    document, _binary = read_glb(path)
    assert report["bytes"] == path.stat().st_size
    primitives = [(m, p, primitive) for m, mesh in enumerate(document["meshes"]) for p, primitive in enumerate(mesh["primitives"])]
    budget = report["budget"]
    assert len(budget["primitives"]) == len(primitives)
    for row, (m, p, primitive) in zip(budget["primitives"], primitives, strict=True):
        vertices = document["accessors"][primitive["attributes"]["POSITION"]]["count"]
        attributes = sorted(set().union(*primitive["targets"]))
        assert attributes == ["NORMAL", "POSITION"]  # the exporter's morph normals
        assert (row["mesh"], row["primitive"], row["vertices"], row["targets"]) == (m, p, vertices, frames)
        assert row["attributes"] == attributes
        # REFERENCE.md: 12 bytes (FLOAT VEC3) in the file, 16 in three.js's float texture, per vertex, target, attribute.
        assert row["morph_bytes"] == vertices * frames * 2 * 12
        assert row["gpu_bytes"] == vertices * frames * 2 * 16
        # The file's own accessors hold exactly those bytes.
        target_bytes = sum(
            document["accessors"][index]["count"] * 12 for target in primitive["targets"] for index in target.values()
        )
        assert target_bytes == row["morph_bytes"]
    assert budget["morph_targets"] == frames
    # The targets weighted at once, from the file's weights animation read here.
    times, weights = animation_rows(document, _binary)
    (sampler,) = document["animations"][0]["samplers"]
    weighted = weights != 0
    if sampler["interpolation"] != "STEP":
        weighted = weighted[1:] | weighted[:-1]
    (row,) = budget["primitives"]
    assert row["active_targets"] == int(weighted.sum(axis=1).max()) <= 2
    assert row["active_morphed_attributes"] == 2 * row["active_targets"]

    assert broken(report) == expected
    assert [warning.split(":", 1)[0] for warning in report.get("warnings", [])] == expected
    if not expected:
        assert "warnings" not in report


def test_the_operator_warns_and_max_targets_refuses_with_nothing_written(vb, empty_scene, tmp_path, capfd):
    obj = small_tube(vb, empty_scene, 242)
    path = tmp_path / "tube.glb"
    make_active(obj)
    capfd.readouterr()
    assert bpy.ops.vblend.export_frames(filepath=str(path), max_targets=242) == {"FINISHED"}  # at the maximum: written
    (line,) = [m for m in capfd.readouterr().out.splitlines() if m.startswith(("Info: ", "Warning: "))]
    assert line.startswith("Warning: ") and "over engine limits: threejs_mobile_targets" in line, line
    path.unlink()
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.vblend.export_frames(filepath=str(path), max_targets=241)
    message = refusal_of(refused.value)
    assert "242 morph targets, more than --max-targets 241" in message and "'Tube'" in message
    assert list(tmp_path.iterdir()) == []


def saved_tube(vb, path: Path, name: str) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 24))
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = 24, 1.0
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_cli_warns_on_stderr_and_max_targets_refuses(vb, tmp_path, jobs):
    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    saved_tube(vb, tmp_path / "in" / "b.blend", "B")
    (tmp_path / "out").mkdir()

    code, lines, stderr = vblend(tmp_path, "bake,export", "--frames", "0:241", "--output", "out/{stem}.glb", "--jobs", jobs, "in")
    assert code == 0, stderr[-3000:]
    for line, name in zip(lines, "AB", strict=True):
        (entry,) = line["steps"][1]["objects"]
        validate_report(entry)
        assert entry["warnings"][0].startswith("threejs_mobile_targets: 242 targets on one primitive, over 241")
        assert f"vblend: warning: '{name}': threejs_mobile_targets: 242 targets on one primitive" in stderr
        assert entry["budget"]["morph_targets"] == 242

    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:6", "--output", "out/{stem}_max.glb", "--max-targets", "5", "--jobs", jobs, "in"
    )
    assert code == 2
    for line, name in zip(lines, "AB", strict=True):
        step = line["steps"][1]
        assert step["exit_code"] == 2
        assert f"Mesh '{name}': the GLB would hold 6 morph targets, more than --max-targets 5" in step["error"]
        assert step["error"] in stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.glb", "b.glb"]  # no *_max.glb


def animation_rows(document, binary) -> tuple[list[float], list[list[float]]]:
    """The weights animation of a GLB: (times, weights per time)."""
    (animation,) = document["animations"]
    (channel,) = animation["channels"]
    sampler = animation["samplers"][channel["sampler"]]
    times = accessor(document, binary, sampler["input"])[:, 0]
    return times, accessor(document, binary, sampler["output"]).reshape(len(times), -1)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_clip_frames_writes_files_that_hold_every_frame_each_from_time_zero(vb, tmp_path, jobs):
    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    saved_tube(vb, tmp_path / "in" / "b.blend", "B")
    out = tmp_path / "out"
    out.mkdir()
    code, _lines, stderr = vblend(tmp_path, "bake,export", "--frames", "1:10", "--output", "out/{stem}.glb", "in")
    assert code == 0, stderr[-3000:]  # the whole clip in one file: the reference
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:10", "--clip-frames", "4", "--output", "out/{stem}_{clip}.glb",
        "--jobs", jobs, "in",
    )
    assert code == 0, stderr[-3000:]
    fps = 24  # saved_tube's scene
    for line, stem in zip(lines, "ab", strict=True):
        clips = line["steps"][1]["objects"]
        for entry in clips:
            validate_report(entry)
        assert [Path(e["output"]).name for e in clips] == [f"{stem}_1.glb", f"{stem}_2.glb", f"{stem}_3.glb"]
        assert [e["clip"]["frames"] for e in clips] == [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10]]
        assert [e["clip"]["number"] for e in clips] == [1, 2, 3]
        full_document, full_binary = read_glb(out / f"{stem}.glb")
        (full,) = full_document["meshes"]
        full_targets = dict(zip(full["extras"]["targetNames"], full["primitives"][0]["targets"], strict=True))
        for entry in clips:
            frames = entry["clip"]["frames"]
            assert entry["frames"] == len(frames) and entry["clip"]["first_frame"] == frames[0]
            assert entry["budget"]["morph_targets"] == len(frames)
            checked = validate(Path(entry["output"]))
            assert checked["issues"]["numErrors"] == 0, error_messages(checked)
            document, binary = read_glb(Path(entry["output"]))
            (mesh,) = document["meshes"]
            names = mesh["extras"]["targetNames"]
            assert names == [f"vblend_{frame:04d}" for frame in frames]
            # Each target is the whole export's target of that frame (itself tested against the baked key).
            for name, target in zip(names, mesh["primitives"][0]["targets"], strict=True):
                np.testing.assert_array_equal(
                    accessor(document, binary, target["POSITION"]), accessor(full_document, full_binary, full_targets[name]["POSITION"])
                )
            # Its animation starts at time 0 and plays its frames there, one target each.
            times, weights = animation_rows(document, binary)
            assert times[0] == 0
            for i, frame in enumerate(frames):
                row = int(np.argmin(np.abs(times - (frame - frames[0]) / fps)))
                assert abs(times[row] - (frame - frames[0]) / fps) < 1e-4
                np.testing.assert_array_equal(weights[row], np.eye(len(frames), dtype=np.float32)[i])
            assert times[-1] == pytest.approx((frames[-1] - frames[0]) / fps, abs=1e-4)

    # Several files and no {clip} to number them: refused, nothing written (the same under --jobs 2).
    before = sorted(p.name for p in out.iterdir())
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:10", "--clip-frames", "4", "--output", "out/{stem}_x.glb", "--jobs", jobs, "in"
    )
    assert code == 2
    for line, name in zip(lines, "AB", strict=True):
        error = line["steps"][1]["error"]
        assert f"--clip-frames 4 splits the baked frames of mesh '{name}' into 3 files" in error and "{clip}" in error
    assert sorted(p.name for p in out.iterdir()) == before


def test_a_clip_export_puts_the_scene_range_and_the_keys_mutes_back(vb, empty_scene, tmp_path):
    obj = small_tube(vb, empty_scene, 10)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 24
    blocks = obj.data.shape_keys.key_blocks
    blocks["vblend_0009"].mute = False
    report = export_glb(vb, obj, tmp_path / "clip.glb", clip=(5, 8), clip_number=2)
    assert report["clip"] == {"number": 2, "frames": [5, 6, 7, 8], "first_frame": 5}
    assert report["frames"] == 4 and report["budget"]["morph_targets"] == 4
    assert (scene.frame_start, scene.frame_end) == (1, 24)
    assert not any(block.mute for block in blocks)
    document, _binary = read_glb(tmp_path / "clip.glb")
    assert document["meshes"][0]["extras"]["targetNames"] == ["vblend_0005", "vblend_0006", "vblend_0007", "vblend_0008"]


def test_a_clip_from_frame_0_plays_from_time_0_too(vb, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=2, rings=4, sides=4, frames=(0, 24))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=0, frame_end=5, frame_step=1) == {"FINISHED"}
    for clip, frames in (((0, 2), [0, 1, 2]), ((3, 5), [3, 4, 5])):
        path = tmp_path / f"clip{clip[0]}.glb"
        report = export_glb(vb, obj, path, clip=clip, clip_number=1)
        assert report["clip"]["frames"] == frames
        document, binary = read_glb(path)
        times, weights = animation_rows(document, binary)
        fps = empty_scene.render.fps / empty_scene.render.fps_base
        assert times[0] == 0 and times[-1] == pytest.approx(2 / fps, abs=1e-4)
        for i in range(3):
            row = int(np.argmin(np.abs(times - i / fps)))
            np.testing.assert_array_equal(weights[row], np.eye(3, dtype=np.float32)[i])
