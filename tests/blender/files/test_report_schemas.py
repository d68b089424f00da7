"""Every report names its schema and vblend's version, and validates against docs/schemas (tests/report_schemas.py)."""

import json
import sys
import tomllib
from pathlib import Path

import bpy
import pytest

REPO_ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO_ROOT / "tests"))
from report_schemas import SCHEMA_DIR, validate_report  # noqa: E402

TUBE_RIG = {"bone_count": 4, "max_influences": 3, "frames": (1, 6)}


def manifest_version() -> str:
    return tomllib.loads((REPO_ROOT / "blender_manifest.toml").read_text())["version"]


def test_every_report_name_has_its_schema_file(vb):
    for name, major in vb.vblend_addon.reports.REPORT_SCHEMAS.items():
        schema = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
        assert schema["properties"]["schema"]["const"] == f"vblend.{name}/{major}"
    assert vb.vblend_addon.reports.vblend_version() == manifest_version()


def test_operator_reports_carry_their_schema_and_validate(vb, tube, tmp_path):
    obj, _arm = tube
    ops = bpy.ops.vblend
    assert ops.verify(report_path=str(tmp_path / "verify.json")) == {"FINISHED"}
    assert ops.limit_influences(max_influences=2, compare_methods=True, quantize="UNORM8", report_path=str(tmp_path / "limit.json")) == {"FINISHED"}
    assert ops.build_palette(profile="D3D8_NONINDEXED_2", fit_faces=True, show_colors=True, report_path=str(tmp_path / "palette.json")) == {"FINISHED"}
    assert ops.restore_influences(report_path=str(tmp_path / "restore.json")) == {"FINISHED"}
    for name in ("verify", "limit", "palette", "restore"):
        report = json.loads((tmp_path / f"{name}.json").read_text())
        assert list(report)[:2] == ["schema", "vblend_version"]
        assert report["schema"] == f"vblend.{name}/1" and report["vblend_version"] == manifest_version()
        validate_report(report)
    limit = json.loads((tmp_path / "limit.json").read_text())
    assert set(limit["comparison"]) == {"OPTIMAL", "DROP_LOWEST"} and limit["quantization_error"] is not None


def test_a_report_that_breaks_its_schema_is_caught(vb, tube, tmp_path):
    """The schemas hold what the operator writes tightly enough that a changed field fails."""
    assert bpy.ops.vblend.limit_influences(max_influences=2, report_path=str(tmp_path / "limit.json")) == {"FINISHED"}
    report = json.loads((tmp_path / "limit.json").read_text())
    for change in ({"weights_dropped_max": 1.5}, {"max_influences": 5}, {"method": "BEST"}, {"error": {"max_error": 0.0}}):
        with pytest.raises(AssertionError):
            validate_report({**report, **change})


def test_cli_entries_of_every_verb_validate(vb, tube, tmp_path):
    """verify, limit, palette, bake and export entries of the CLI's JSON lines, each with its schema."""
    blend = tmp_path / "tube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    cli = vb.operators.cli
    runs = [
        ["verify"],
        ["limit", "--max-influences", "2", "--tolerance", "0.5", "--save"],
        ["palette", "--profile", "D3D8_NONINDEXED_2", "--fit-faces", "--save"],
        ["bake", "--frames", "1:4", "--save"],
        ["export", "--output", str(tmp_path / "{stem}_{object}.npz"), "--format", "NPZ"],
        ["export", "--output", str(tmp_path / "{stem}_{object}.glb")],
    ]
    for i, argv in enumerate(runs):
        lines = tmp_path / f"run{i}.jsonl"
        verb, *options = argv
        assert cli.main([verb, "--json", str(lines), *options, str(blend)]) == 0, lines.read_text()
        (line,) = [json.loads(text) for text in lines.read_text().splitlines()]
        (entry,) = line["objects"]
        assert entry["schema"] == f"vblend.{verb}/1", entry
        validate_report(entry)
