"""The command line end to end: each verb on the real rigs, exit codes, JSON lines, usage errors.

Most tests call the handler in-process (the suite already imported bpy); one
runs ``tools/vblend.py`` as a subprocess to prove the real entry point.
"""

import dataclasses
import importlib.util
import json
import os
import re
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import run, validate_cli_line
from gltf_validator import error_messages, validate
from scene_tools import subprocess_env, vblend_command

REPO_ROOT = Path(__file__).resolve().parents[3]
SIMPLE = "khronos_simpleskin/SimpleSkin.gltf"
FIGURE = "khronos_riggedfigure/RiggedFigure.glb"
ROBOT = "threejs_robotexpressive/RobotExpressive.glb"
FBX = "quaternius_male_casual_fbx/Male_Casual.fbx"


def as_blend(rigs_dir, rig, tmp_path, name=None) -> Path:
    """Import a rig into an empty file and save it as a .blend in tmp_path."""
    bpy.ops.wm.read_homefile(use_empty=True)
    path = str(rigs_dir / rig)
    if path.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    target = tmp_path / (name or Path(rig).stem + ".blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(target))
    bpy.ops.wm.read_homefile(use_empty=True)
    return target


def reopen(path: Path):
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
    return bpy.context.scene


def max_influences_in(vb, obj) -> int:
    return vb.operators.ui.panels.compute_facts(obj, bpy.context.scene).max_influences


def require_operator(cli, verb, tmp_path, capsys, *argv):
    """Skip (after checking the 'not available' path) when the verb's operator has not landed yet."""
    operator = cli.verbs.cli_verbs()[verb].idname
    if not hasattr(bpy.types, f"VBLEND_OT_{operator}"):
        code, lines = run(cli, tmp_path, verb, *argv)
        assert code == 2 and lines == []
        assert f"vblend.{operator}" in capsys.readouterr().err
        pytest.skip(f"vblend.{operator} is not registered yet")


# --- verify ----------------------------------------------------------------


def test_verify_batch_writes_one_line_per_file(cli, rigs_dir, tmp_path):
    files = [str(rigs_dir / rig) for rig in (SIMPLE, FIGURE, ROBOT, FBX)]
    code, lines = run(cli, tmp_path, "verify", *files)
    assert code == 0
    assert [line["file"] for line in lines] == files
    for line in lines:
        assert line["verb"] == "verify" and line["exit_code"] == 0 and line["passed"] is True
        assert line["error"] is None and line["saved"] is False
        assert line["objects"] and all(o["passed"] and o["frames"] for o in line["objects"])
    # RobotExpressive: two skinned hands, the rigid parts are not deformed by an armature.
    assert sorted(o["object"] for o in lines[2]["objects"]) == ["Hand.L", "Hand.R"]


def test_verify_runs_on_the_open_file_like_blender_b(cli, rigs_dir, tmp_path):
    blend = as_blend(rigs_dir, SIMPLE, tmp_path)
    reopen(blend)
    code, lines = run(cli, tmp_path, "verify", "--frames", "10:20:5", "--object", "Mesh_0")
    assert code == 0
    (line,) = lines
    assert line["file"] == str(blend)
    assert [f["frame"] for f in line["objects"][0]["frames"]] == [10, 15, 20]


def test_verify_over_tolerance_exits_1_and_worst_code_wins(vb, cli, rigs_dir, tmp_path, monkeypatch):
    real = vb.operators.verbs.verify.verify_steps

    def strict(*args, **kwargs):
        report = yield from real(*args, **kwargs)
        return dataclasses.replace(report, allowed_error=0.0)

    monkeypatch.setattr(vb.operators.verbs.verify, "verify_steps", strict)
    code, lines = run(cli, tmp_path, "verify", str(rigs_dir / SIMPLE))
    assert code == 1
    assert lines[0]["exit_code"] == 1 and lines[0]["passed"] is False and lines[0]["error"] is None
    code, lines = run(cli, tmp_path, "verify", str(rigs_dir / SIMPLE), str(tmp_path / "missing.blend"))
    assert code == 2
    assert [line["exit_code"] for line in lines] == [1, 2]
    assert "does not exist" in lines[1]["error"]


def test_json_to_stdout_is_json_only(cli, rigs_dir, capfd):
    code = cli.main(["verify", "--json", "-", str(rigs_dir / SIMPLE), str(rigs_dir / FBX)])
    out, err = capfd.readouterr()
    assert code == 0
    lines = out.splitlines()
    assert len(lines) == 2
    assert [validate_cli_line(json.loads(text))["passed"] for text in lines] == [True, True]
    # The importers' chatter and vblend's summaries went to stderr.
    assert "verify passed" in err


# --- usage and bad input ---------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["frobnicate"],
        ["verify", "--frames", "ten"],
        ["verify", "--frames", "1:2:3:4"],
        ["bake", "--frames", "9:1"],
        ["bake", "--frames", "1:9:0"],
        ["verify", "--tolerance", "tiny"],
        ["verify", "--no-such-option"],
        ["limit", "--method", "BEST"],
        ["limit", "--max-influences", "four"],
        ["palette", "--profile", "NO_SUCH_GPU"],
        ["export"],
        ["verify", "--json", "/no/such/folder/out.jsonl"],
        ["verify", "--save"],
        ["demo", "extra.blend"],
    ],
    ids=lambda argv: " ".join(argv) or "no-verb",
)
def test_usage_errors_exit_2(cli, argv, capsys):
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.strip()


def test_frames_of_other_digits_and_a_fifo_input_are_said_plainly(cli, tmp_path, capsys):
    # '²' passes str.isdigit(): argparse then said "invalid frames_value value", a function's name.
    assert cli.main(["verify", "--frames", "\u00b2:5", "x.blend"]) == 2
    assert "--frames: must be START:END or START:END:STEP, got '\u00b2:5'" in capsys.readouterr().err
    fifo = tmp_path / "pipe.glb"
    os.mkfifo(fifo)
    assert cli.main(["verify", str(fifo)]) == 2
    assert f"Input '{fifo}' is not a regular file." in capsys.readouterr().err
    for name in ("empty.fbx", "empty.glb", "empty.blend"):  # Blender said "ASCII FBX files are not supported"
        (tmp_path / name).write_bytes(b"")
        assert cli.main(["verify", str(tmp_path / name)]) == 2
        assert f"Input '{tmp_path / name}' is empty (0 bytes)." in capsys.readouterr().err


@pytest.mark.parametrize("verb", ["verify", "limit", "palette", "bake", "export", "demo"])
def test_help_per_verb(cli, verb, capsys):
    assert cli.main([verb, "--help"]) == 0
    out = capsys.readouterr().out
    assert f"usage: vblend {verb}" in out
    if verb != "demo":
        assert "--json" in out and "FILE" in out


def test_bad_input_files_exit_2_with_a_line_each(cli, rigs_dir, tmp_path):
    text_file = tmp_path / "notes.obj"
    text_file.write_text("v 0 0 0\n")
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"not a glb")
    code, lines = run(cli, tmp_path, "verify", str(text_file), str(broken), str(rigs_dir / SIMPLE))
    assert code == 2
    assert [line["exit_code"] for line in lines] == [2, 2, 0]
    assert "unsupported file type '.obj'" in lines[0]["error"]
    assert lines[1]["error"].startswith(f"Cannot read '{broken}'")


def test_unknown_object_and_no_deformed_mesh_exit_2(cli, rigs_dir, tmp_path):
    code, lines = run(cli, tmp_path, "verify", "--object", "Nobody", str(rigs_dir / SIMPLE))
    assert code == 2 and "No object named 'Nobody'" in lines[0]["error"]
    empty = tmp_path / "empty.blend"
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(empty))
    code, lines = run(cli, tmp_path, "verify", str(empty))
    assert code == 2 and "no mesh deformed by an armature" in lines[0]["error"]


def test_a_verb_whose_operator_is_not_registered_exits_2(vb, cli, rigs_dir, tmp_path, monkeypatch, capsys):
    registry = vb.operators.verbs.registry.VERBS
    missing = dataclasses.replace(registry["bake_shape_keys"], idname="bake_with_a_missing_operator")
    monkeypatch.setitem(registry, "bake_shape_keys", missing)
    code, lines = run(cli, tmp_path, "bake", str(rigs_dir / SIMPLE))
    assert code == 2 and lines == []
    err = capsys.readouterr().err
    assert "not available" in err and "vblend.bake_with_a_missing_operator" in err


def test_save_needs_a_blend_and_changes_nothing_otherwise(cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "bake", tmp_path, capsys, str(rigs_dir / SIMPLE))
    code, lines = run(cli, tmp_path, "bake", "--save", str(rigs_dir / SIMPLE))
    assert code == 2
    assert "--save writes the .blend back" in lines[0]["error"] and lines[0]["saved"] is False
    assert lines[0]["objects"] == []


# --- limit / palette -------------------------------------------------------


def test_limit_caps_influences_and_saves_only_when_asked(vb, cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "limit", tmp_path, capsys, str(rigs_dir / FBX))
    blend = as_blend(rigs_dir, FBX, tmp_path)
    code, lines = run(cli, tmp_path, "limit", "--max-influences", "4", "--method", "DROP_LOWEST", str(blend))
    assert code in (0, 1), lines
    assert lines[0]["saved"] is False and lines[0]["objects"][0]["object"] == "BaseHuman"
    assert max_influences_in(vb, reopen(blend).objects["BaseHuman"]) == 5  # not saved: unchanged on disk

    code, lines = run(cli, tmp_path, "limit", "--max-influences", "4", "--save", str(blend))
    assert code in (0, 1), lines
    assert lines[0]["saved"] is True
    assert max_influences_in(vb, reopen(blend).objects["BaseHuman"]) <= 4


def test_limit_over_tolerance_exits_1(cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "limit", tmp_path, capsys, str(rigs_dir / FBX))
    fbx = str(rigs_dir / FBX)
    code, lines = run(cli, tmp_path, "limit", "--max-influences", "1", "--method", "DROP_LOWEST", "--tolerance", "1e-9", fbx)
    assert code == 1 and lines[0]["passed"] is False and lines[0]["objects"][0]["tolerance"] == 1e-9
    code, lines = run(cli, tmp_path, "limit", "--max-influences", "4", "--tolerance", "0.5", fbx)
    assert code == 0 and lines[0]["passed"] is True


def test_limit_with_a_bad_cap_is_a_usage_error_before_any_file_loads(cli, rigs_dir, tmp_path, capsys):
    """The range comes from the one declaration the operator and the settings share (options.MAX_INFLUENCES)."""
    require_operator(cli, "limit", tmp_path, capsys, str(rigs_dir / SIMPLE))
    for cap in ("0", "8"):
        code, lines = run(cli, tmp_path, "limit", "--max-influences", cap, str(rigs_dir / SIMPLE))
        assert code == 2 and lines == []
        err = capsys.readouterr().err
        assert err.startswith("usage: vblend limit")
        assert re.search(rf"--max-influences: {cap} is outside 1\.\.4 \(", err), err


def test_palette_reports_subsets(cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "palette", tmp_path, capsys, str(rigs_dir / FIGURE))
    blend = as_blend(rigs_dir, FIGURE, tmp_path)
    code, lines = run(cli, tmp_path, "palette", "--profile", "CUSTOM", "--palette-size", "8", "--fit-faces", "--save", str(blend))
    assert code == 0, lines
    (line,) = lines
    assert line["saved"] is True and line["objects"][0]["object"] == "Proxy"
    assert len(line["objects"][0]) > 2, "the operator's JSON report is part of the line"


# --- bake / export ---------------------------------------------------------


def test_bake_then_export(vb, cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "bake", tmp_path, capsys, str(rigs_dir / SIMPLE))
    blend = as_blend(rigs_dir, SIMPLE, tmp_path, name="simple.blend")

    code, lines = run(cli, tmp_path, "bake", "--frames", "1:9:2", str(blend))
    assert code == 0, lines
    assert lines[0]["objects"][0]["baked_frames"] == 5 and lines[0]["saved"] is False
    assert reopen(blend).objects["Mesh_0"].data.shape_keys is None  # never written without --save

    code, lines = run(cli, tmp_path, "bake", "--frames", "1:9:2", "--save", str(blend))
    assert code == 0, lines
    entry = lines[0]["objects"][0]
    assert entry["shape_keys_before"] == 0 and entry["baked_frames"] == 5 and lines[0]["saved"] is True
    keys = reopen(blend).objects["Mesh_0"].data.shape_keys
    assert sum(vb.operators.names.is_baked_key_name(k.name) for k in keys.key_blocks) == 5

    require_operator(cli, "export", tmp_path, capsys, str(blend))
    template = str(tmp_path / "out" / "{stem}_{object}.npz")
    (tmp_path / "out").mkdir()
    code, lines = run(cli, tmp_path, "export", "--output", template, "--format", "NPZ", str(blend))
    assert code == 0, lines
    written = tmp_path / "out" / "simple_Mesh_0.npz"
    assert lines[0]["objects"][0]["output"] == str(written)
    assert lines[0]["objects"][0]["bytes"] == written.stat().st_size > 0
    with np.load(written) as archive:
        assert archive.files

    code, lines = run(cli, tmp_path, "export", "--output", template, "--format", "NPZ", str(blend))
    assert code == 2 and lines[0]["error"], "an existing file needs --overwrite"
    code, lines = run(cli, tmp_path, "export", "--output", template, "--format", "NPZ", "--overwrite", str(blend))
    assert code == 0, lines

    glb = tmp_path / "out" / "simple.glb"
    code, lines = run(cli, tmp_path, "export", "--output", str(tmp_path / "out" / "{stem}.glb"), str(blend))
    assert code == 0, lines
    assert glb.read_bytes()[:4] == b"glTF"


def test_export_refuses_to_write_one_path_twice(cli, rigs_dir, tmp_path, capsys):
    require_operator(cli, "bake", tmp_path, capsys, str(rigs_dir / ROBOT))
    require_operator(cli, "export", tmp_path, capsys, str(rigs_dir / ROBOT))
    blend = as_blend(rigs_dir, ROBOT, tmp_path, name="robot.blend")
    code, lines = run(cli, tmp_path, "bake", "--frames", "1:2", "--save", str(blend))
    assert code == 0, lines
    assert len(lines[0]["objects"]) == 2
    code, lines = run(cli, tmp_path, "export", "--output", str(tmp_path / "robot.npz"), "--format", "NPZ", str(blend))
    assert code == 2
    assert "written twice" in lines[0]["error"] and "{object}" in lines[0]["error"]


# --- demo and the real entry points ----------------------------------------


def test_demo_runs_the_whole_pipeline(cli, tmp_path):
    out = tmp_path / "exports"
    out.mkdir()
    code, lines = run(cli, tmp_path, "demo", "--output", str(out))
    assert code == 0
    assert [line["file"] for line in lines] == ["demo:Tube2", "demo:Tube6"]
    assert all(line["passed"] and line["exit_code"] == 0 for line in lines)
    for line in lines:
        (entry,) = line["objects"]
        steps = {step["step"]: step for step in entry["steps"]}
        assert list(steps) == ["verify", "limit", "verify after limit", "palette", "bake", "export GLB", "export NPZ"]
        assert steps["verify"]["passed"] and steps["verify after limit"]["passed"]
        assert steps["palette"]["profile"]["id"] == "D3D8_NONINDEXED_4"
        assert all(len(subset["palette"]) <= 4 for subset in steps["palette"]["subsets"])
        for fmt in ("GLB", "NPZ"):
            assert Path(steps[f"export {fmt}"]["output"]).parent == out
    # The 6-bone chain really is capped (5 influences to 4) and fitted to 4 matrices.
    tube6 = {step["step"]: step for step in lines[1]["objects"][0]["steps"]}
    assert tube6["limit"]["vertices_over_cap"] > 0
    assert tube6["palette"]["fitting"]["fitted_faces"] > 0
    # What a real-time pipeline would load: the validator finds no error in either GLB.
    for name in ("Tube2", "Tube6"):
        report = validate(out / f"{name}.glb")
        assert report["issues"]["numErrors"] == 0, error_messages(report)
        with np.load(out / f"{name}.npz") as frames:
            assert frames["positions"].shape[0] == 24


def test_demo_output_folder_must_exist(cli, tmp_path, capsys):
    code, lines = run(cli, tmp_path, "demo", "--output", str(tmp_path / "missing"))
    assert code == 2 and lines == []
    assert "does not exist" in capsys.readouterr().err


def _entry_module():
    spec = importlib.util.spec_from_file_location("vblend_entry", REPO_ROOT / "tools" / "vblend.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tools_entry_point_in_process_reuses_the_installed_extension(vb, rigs_dir, tmp_path):
    entry = _entry_module()
    assert entry.installed_vblend() is vb
    target = tmp_path / "lines.jsonl"
    assert entry.main(["verify", "--json", str(target), str(rigs_dir / SIMPLE)]) == 0
    assert json.loads(target.read_text())["passed"] is True


def test_tools_entry_point_as_a_subprocess(rigs_dir, tmp_path):
    result = subprocess.run(
        vblend_command("verify", "--json", "-", str(rigs_dir / SIMPLE)),
        capture_output=True,
        text=True,
        env=subprocess_env(),
        cwd=tmp_path,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    (line,) = result.stdout.splitlines()
    assert json.loads(line)["objects"][0]["object"] == "Mesh_0"
    usage = subprocess.run(
        vblend_command("verify", "--frames", "x"),
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=300,
        check=False,
    )
    assert usage.returncode == 2 and "--frames" in usage.stderr
    no_files = subprocess.run(
        vblend_command("verify"),
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=300,
        check=False,
    )
    assert no_files.returncode == 2 and "at least one FILE" in no_files.stderr
