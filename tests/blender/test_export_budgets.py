"""Issue 30: every morph-GLB export reports its budget (targets, bytes, GPU memory) and the engine limits it breaks.

The counts are checked against the GLB written (its JSON chunk: each primitive's
targets and POSITION count; the file's size); the warnings fire exactly past each
limit of vblend_addon/budgets.py; --max-targets refuses with nothing written, the
same with one process and with --jobs 2.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest
from cli_lines import validate_cli_line
from gltf_validator import read_glb
from report_schemas import validate_report
from scene_tools import make_active, refusal_of, subprocess_env, vblend_command


def small_tube(vb, scene, frames: int, name: str = "Tube"):
    """A 4 x 4 tube baked on frames 1..frames: one morph target per frame, quick to bake and export."""
    obj, _arm = vb.operators.demo.build_tube_rig(scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 24))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=frames, frame_step=1) == {"FINISHED"}
    return obj


def export_glb(vb, obj, path, **options) -> dict:
    """The export through the verb's plan/apply (what the operator and the CLI run); its report, schema-checked."""
    values = SimpleNamespace(filepath=str(path), format="GLB", overwrite=False, **options)
    export = vb.operators.export
    report = export.apply_export(export.plan_export(obj, bpy.context.scene, values))
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def broken(report: dict) -> list[str]:
    return [limit["name"] for limit in report["budget"]["limits"] if not limit["passed"]]


# With POSITION and NORMAL per target (the exporter's export_morph_normal), glTF's 8 morphed attributes are 4 targets.
@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        (4, []),
        (5, ["gltf_morphed_attributes"]),
        (241, ["gltf_morphed_attributes"]),
        (242, ["gltf_morphed_attributes", "threejs_mobile_targets"]),
        (256, ["gltf_morphed_attributes", "threejs_mobile_targets"]),
        (257, ["gltf_morphed_attributes", "threejs_mobile_targets", "gles3_array_layers"]),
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

    assert broken(report) == expected
    assert [warning.split(":", 1)[0] for warning in report.get("warnings", [])] == expected
    if not expected:
        assert "warnings" not in report


def test_the_operator_warns_and_max_targets_refuses_with_nothing_written(vb, empty_scene, tmp_path):
    obj = small_tube(vb, empty_scene, 12)
    path = tmp_path / "tube.glb"
    make_active(obj)
    assert bpy.ops.vblend.export_frames(filepath=str(path), max_targets=12) == {"FINISHED"}  # at the maximum: written
    path.unlink()
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.vblend.export_frames(filepath=str(path), max_targets=11)
    message = refusal_of(refused.value)
    assert "12 morph targets, more than --max-targets 11" in message and "'Tube'" in message
    assert list(tmp_path.iterdir()) == []


def saved_tube(vb, path: Path, name: str) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 24))
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)


def vblend(cwd: Path, *argv: str) -> tuple[int, list[dict], str]:
    result = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, env=subprocess_env(), cwd=cwd, timeout=900, check=False
    )
    stderr = result.stderr.decode("utf-8", "replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [validate_cli_line(json.loads(row)) for row in result.stdout.decode().splitlines() if row.strip()]
    return result.returncode, lines, stderr


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_cli_warns_on_stderr_and_max_targets_refuses(vb, tmp_path, jobs):
    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    saved_tube(vb, tmp_path / "in" / "b.blend", "B")
    (tmp_path / "out").mkdir()

    code, lines, stderr = vblend(tmp_path, "bake,export", "--frames", "1:6", "--output", "out/{stem}.glb", "--jobs", jobs, "in")
    assert code == 0, stderr[-3000:]
    for line, name in zip(lines, "AB", strict=True):
        (entry,) = line["steps"][1]["objects"]
        validate_report(entry)
        assert entry["warnings"][0].startswith("gltf_morphed_attributes: 12 morphed attributes on one primitive, over 8")
        assert f"vblend: warning: '{name}': gltf_morphed_attributes: 12 morphed attributes" in stderr
        assert entry["budget"]["morph_targets"] == 6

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
