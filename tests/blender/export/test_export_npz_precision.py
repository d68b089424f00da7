"""Issue 30: the NPZ's positions as FLOAT16 or INT16 (--npz-precision, the operator's NPZ Precision).

A baked demo rig exported in each precision: load_frames decodes float32 positions within the
bound the report states of the baked keys, the stated worst error is the file's, and a refused
precision writes nothing; the CLI gives the same with one process and with --jobs 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend as vblend
from report_schemas import validate_report
from scene_tools import make_active, refusal_of


@pytest.fixture
def baked(vb, empty_scene):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    obj.location = (3.0, -2.0, 1.0)  # mesh-local positions stay the mesh's; the object's place changes nothing
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=1) == {"FINISHED"}
    return obj


def export_npz(vb, obj, path, precision: str) -> dict:

    registry = vb.operators.verbs.registry
    export = registry.VERBS["export_frames"]
    values = registry.operator_values(export, filepath=str(path), format="NPZ", npz_precision=precision)
    _plan, report = export.run(obj, bpy.context.scene, values)
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def baked_positions(vb, obj) -> np.ndarray:
    read = vb.operators.bridge.read_shape_key_positions
    return np.stack([read(block) for _frame, block in vb.operators.verbs.bake.baked_keys(obj)])


@pytest.mark.parametrize("precision", ["FLOAT32", "FLOAT16", "INT16"])
def test_each_precision_decodes_within_its_stated_bound_of_the_baked_keys(vb, baked, tmp_path, precision):
    path = tmp_path / "tube.npz"
    report = export_npz(vb, baked, path, precision)
    loaded = vb.vblend_addon.frames.load_frames(path)
    keys = baked_positions(vb, baked)
    assert loaded.precision == precision and loaded.positions.dtype == np.float32
    error = np.abs(loaded.positions.astype(np.float64) - keys)
    cost = report["npz_precision"]
    assert cost["encoding"] == precision
    assert cost["worst_error"] == float(error.max())  # the file's own error
    assert cost["worst_error"] <= cost["bound"]
    diagonal = float(np.linalg.norm(keys.max(axis=(0, 1)) - keys.min(axis=(0, 1))))
    assert cost["diagonal"] == pytest.approx(diagonal)
    assert cost["bound_relative"] == pytest.approx(cost["bound"] / diagonal)
    with np.load(path) as archive:
        stored = archive["positions"].dtype
        schema = str(archive["schema"])
    if precision == "FLOAT32":
        assert cost["worst_error"] == cost["bound"] == 0 and stored == np.float32 and schema == "vblend-frames/1"
    else:
        assert stored == {"FLOAT16": np.float16, "INT16": np.int16}[precision] and schema == "vblend-frames/2"
        assert 0 < cost["worst_error"]
        # INT16 within half a step of a 65535-step range: below 1e-5 of the diagonal on the demo rig.
        limit = 2.0**-11 * np.abs(keys).max() / diagonal if precision == "FLOAT16" else 1e-5
        assert cost["worst_error_relative"] <= limit
    # The rest of the archive is the FLOAT32 archive's.
    reference = vb.vblend_addon.frames.load_frames(path) if precision == "FLOAT32" else None
    if reference is None:
        export_npz(vb, baked, tmp_path / "exact.npz", "FLOAT32")
        reference = vb.vblend_addon.frames.load_frames(tmp_path / "exact.npz")
    np.testing.assert_array_equal(loaded.bone_matrices, reference.bone_matrices)
    np.testing.assert_array_equal(loaded.rest_positions, reference.rest_positions)
    np.testing.assert_array_equal(loaded.frames, reference.frames)


def test_the_operator_writes_int16_and_refuses_float16_past_its_range_with_nothing_written(vb, baked, tmp_path, capfd):
    path = tmp_path / "tube.npz"
    make_active(baked)
    capfd.readouterr()
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ", npz_precision="INT16") == {"FINISHED"}
    (line,) = [m for m in capfd.readouterr().out.splitlines() if m.startswith(("Info: ", "Warning: "))]
    assert "positions INT16, worst error" in line and "of the diagonal (bound" in line, line
    assert vb.vblend_addon.frames.load_frames(path).precision == "INT16"
    # A baked key 70,000 units out: float16 cannot hold it.
    block = vb.operators.verbs.bake.baked_keys(baked)[3][1]
    block.data[5].co = (70000.0, 0.0, 0.0)
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.vblend.export_frames(filepath=str(tmp_path / "half.npz"), format="NPZ", npz_precision="FLOAT16")
    message = refusal_of(refused.value)
    assert "Mesh 'Tube'" in message and "float16's largest value 65504" in message and "INT16" in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tube.npz"]
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "q.npz"), format="NPZ", npz_precision="INT16") == {"FINISHED"}
    loaded = vb.vblend_addon.frames.load_frames(tmp_path / "q.npz")
    assert abs(loaded.positions[3, 5, 0] - 70000.0) <= 70000 / 131070


def saved_tube(vb, path: Path, name: str) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 24))
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)


def _comparable(lines: list[dict]) -> list:
    """The lines without what differs between runs (times)."""
    out = []
    for line in lines:
        steps = [{k: v for k, v in step.items() if k != "seconds"} for step in line["steps"]]
        out.append({**{k: v for k, v in line.items() if k not in ("seconds", "steps")}, "steps": steps})
    return out


def test_cli_npz_precision_with_one_process_and_two_jobs(vb, tmp_path):
    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    saved_tube(vb, tmp_path / "in" / "b.blend", "B")
    results = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"out{jobs}"
        out.mkdir()
        code, lines, stderr = vblend(
            tmp_path, "bake,export", "--frames", "1:6", "--npz-precision", "INT16", "--output", f"out{jobs}/{{stem}}.npz",
            "--output", f"out{jobs}/{{stem}}.glb", "--jobs", jobs, "in",
        )
        assert code == 0, stderr[-3000:]
        for line, stem in zip(lines, "ab", strict=True):
            npz, glb = line["steps"][1]["objects"]
            validate_report(npz)
            assert npz["npz_precision"]["encoding"] == "INT16" and "npz_precision" not in glb  # GLB: not its option
            loaded = vb.vblend_addon.frames.load_frames(out / f"{stem}.npz")
            assert loaded.precision == "INT16" and loaded.frame_count == 6
            assert npz["npz_precision"]["worst_error"] <= npz["npz_precision"]["bound"]
        results[jobs] = [
            json.loads(json.dumps(line).replace(f"out{jobs}", "out")) for line in _comparable(lines)
        ]
    assert results["1"] == results["2"]
    code, _lines, stderr = vblend(tmp_path, "export", "--npz-precision", "INT8", "--output", "x.npz", "in")
    assert code == 2 and "--npz-precision" in stderr and "INT8" in stderr
