"""Verb chains, --save-as, batches of folders and globs, and the grammar as people expect it (issue 15).

Also the verb registry the grammar, the panel and the operators share (issue 14).
Every JSON line parsed here is checked against docs/schemas/cli-line.schema.json.
"""

from __future__ import annotations

import dataclasses
import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from cli_lines import cli_line_errors, read_lines, run, validate_cli_line
from gltf_validator import error_messages, validate
from scene_tools import subprocess_env, vblend_command

SIMPLE = "khronos_simpleskin/SimpleSkin.gltf"
FIGURE = "khronos_riggedfigure/RiggedFigure.glb"


def saved_tube(vb, path: Path, **rig) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, **({"bone_count": 3, "max_influences": 3} | rig))
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def baked_keys(vb, blend: Path, name: str) -> int:
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=False)
    keys = bpy.data.objects[name].data.shape_keys
    return sum(vb.operators.names.is_baked_key_name(k.name) for k in keys.key_blocks) if keys else 0


# --- Chains --------------------------------------------------------------------------------------


def test_a_chain_runs_each_verb_on_the_state_the_previous_left(vb, cli, rigs_dir, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    gltf = rigs_dir / SIMPLE
    before = gltf.read_bytes()
    # Options after the files work too.
    code, lines = run(
        cli, tmp_path, "limit,palette,bake,export", str(gltf), "--frames", "1:9:2", "--max-influences", "2",
        "--output", str(out / "{stem}_{object}.glb"), "--output", str(out / "{stem}_{object}.npz"),
        "--save-as", str(out / "{stem}.blend"),
    )
    assert code == 0, lines
    (line,) = lines
    assert line["verb"] == "limit,palette,bake,export" and line["passed"] is True
    assert [step["verb"] for step in line["steps"]] == ["limit", "palette", "bake", "export"]
    assert all(step["status"] == "passed" and step["exit_code"] == 0 for step in line["steps"])
    limit, palette, bake, export = line["steps"]
    assert limit["objects"][0]["max_influences"] == 2
    # The palette saw the capped weights: at most 2 bones per vertex.
    assert palette["objects"][0]["profile"]["id"] == "D3D_INDEXED_58"
    assert bake["objects"][0]["baked_frames"] == 5
    assert sorted(Path(e["output"]).name for e in export["objects"]) == ["SimpleSkin_Mesh_0.glb", "SimpleSkin_Mesh_0.npz"]
    report = validate(out / "SimpleSkin_Mesh_0.glb")
    assert report["issues"]["numErrors"] == 0, error_messages(report)
    with np.load(out / "SimpleSkin_Mesh_0.npz") as frames:
        assert list(frames["frames"]) == [1, 3, 5, 7, 9]
    # --save-as wrote the scene the chain left (a .gltf input), and the input is as it was.
    assert line["saved_as"] == str(out / "SimpleSkin.blend") and line["saved"] is False
    assert baked_keys(vb, out / "SimpleSkin.blend", "Mesh_0") == 5
    assert gltf.read_bytes() == before


@pytest.mark.parametrize("flag", ["--output", "--save-as"])
def test_a_missing_output_folder_is_refused_before_any_file_runs(vb, cli, tmp_path, capsys, flag):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    before = tube.read_bytes()
    target = tmp_path / "nowhere" / ("{stem}.npz" if flag == "--output" else "{stem}.blend")
    code, lines = run(cli, tmp_path, "limit,bake,export", "--frames", "1:3", flag, str(target), str(tube),
                      *(["--output", str(tmp_path / "{stem}.npz")] if flag == "--save-as" else []))
    assert code == 2 and lines == []
    assert not (tmp_path / "lines.jsonl").exists()  # a usage error creates no --json file
    assert f"{flag} '{target}': the folder '{tmp_path / 'nowhere'}' does not exist; no file was run." in capsys.readouterr().err
    assert tube.read_bytes() == before and not (tmp_path / "tube.npz").exists()


@pytest.mark.parametrize("flag", ["--output", "--save-as"])
def test_one_output_path_for_several_files_is_refused_before_any_file_runs(vb, cli, tmp_path, capsys, flag):
    tubes = [saved_tube(vb, tmp_path / f"tube{i}.blend") for i in (1, 2)]
    target = tmp_path / ("frames.npz" if flag == "--output" else "scene.blend")
    extra = ["--output", str(tmp_path / "{stem}.npz")] if flag == "--save-as" else []
    code, lines = run(cli, tmp_path, "bake,export", "--frames", "1:3", flag, str(target), *extra, *map(str, tubes))
    assert code == 2 and lines == []
    assert f"{flag} '{target}' has no {{stem}}, so the 2 files would all write it; no file was run." in capsys.readouterr().err
    assert not target.exists() and not list(tmp_path.glob("tube*.npz"))


def test_a_failing_step_stops_that_files_chain_and_the_other_files_run(vb, cli, tmp_path):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    missing = tmp_path / "missing.blend"
    argv = ["limit,bake", "--max-influences", "1", "--method", "DROP_LOWEST", "--tolerance", "1e-12", "--frames", "1:3"]
    code, lines = run(cli, tmp_path, *argv, str(missing), str(tube))
    assert code == 2  # the worst code wins: the missing file's
    first, second = lines
    assert first["exit_code"] == 2 and "does not exist" in first["error"]
    assert [(s["verb"], s["status"]) for s in first["steps"]] == [("limit", "not run"), ("bake", "not run")]
    assert all("does not exist" in s["reason"] for s in first["steps"])
    # Over the tolerance: limit fails (exit 1), the bake is not run, and says why.
    assert second["exit_code"] == 1 and second["passed"] is False and second["error"] is None
    limit, bake = second["steps"]
    assert limit["status"] == "failed" and limit["objects"][0]["tolerance"] == 1e-12
    assert bake == {"verb": "bake", "status": "not run", "exit_code": None, "objects": [], "error": None,
                    "reason": "'limit' failed on this file"}


def test_an_error_in_a_step_leaves_the_earlier_steps_reports_and_saves_nothing(vb, cli, tmp_path):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    before = tube.read_bytes()
    # Custom palette of 1 matrix: faces need more, and without --fit-faces the palette refuses.
    code, lines = run(
        cli, tmp_path, "bake,palette,export", "--frames", "1:2", "--profile", "CUSTOM", "--palette-size", "1",
        "--output", str(tmp_path / "{stem}.npz"), "--save", str(tube),
    )
    assert code == 2
    (line,) = lines
    bake, palette, export = line["steps"]
    assert bake["status"] == "passed" and bake["objects"][0]["baked_frames"] == 2
    assert palette["status"] == "error" and palette["error"] == line["error"] and "Tube" in palette["error"]
    assert export["status"] == "not run" and export["reason"] == "'palette' stopped with an error on this file"
    assert line["saved"] is False and tube.read_bytes() == before
    assert not (tmp_path / "tube.npz").exists()


def test_a_verb_may_come_twice_in_a_chain(vb, cli, tmp_path):
    """verify,limit,verify: the second verify checks the capped weights (the demo's 'verify after limit')."""
    tube = saved_tube(vb, tmp_path / "tube.blend", max_influences=3)
    code, (line,) = run(cli, tmp_path, "verify,limit,verify", "--max-influences", "2", str(tube))
    assert code == 0 and line["verb"] == "verify,limit,verify"
    assert [(s["verb"], s["status"]) for s in line["steps"]] == [("verify", "passed"), ("limit", "passed"), ("verify", "passed")]
    assert line["steps"][1]["objects"][0]["vertices_over_cap"] > 0


def test_blender_command_line_runs_the_same_handler(vb, cli):
    """``blender -b --command vblend ...`` calls the handler registered here: cli.main, chains included."""
    if not hasattr(bpy.utils, "register_cli_command"):
        pytest.skip("this Blender has no register_cli_command")
    assert cli._cli_handle is not None  # register() gave Blender cli.main, the handler every test here runs


# --- --save-as -----------------------------------------------------------------------------------


def test_save_as_never_writes_over_an_input_or_an_existing_file(vb, cli, tmp_path):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    before = tube.read_bytes()
    code, lines = run(cli, tmp_path, "bake", "--frames", "1:2", "--save-as", str(tmp_path / "{stem}.blend"), str(tube))
    assert code == 2 and "an input" in lines[0]["error"] and lines[0]["saved_as"] is None
    assert tube.read_bytes() == before
    made = tmp_path / "made.blend"
    made.write_bytes(b"the user's file")
    code, lines = run(cli, tmp_path, "bake", "--frames", "1:2", "--save-as", str(made), str(tube))
    assert code == 2 and "already exists" in lines[0]["error"] and made.read_bytes() == b"the user's file"
    assert "--overwrite" in lines[0]["error"]
    code, lines = run(cli, tmp_path, "bake", "--frames", "1:2", "--save-as", str(made), "--overwrite", str(tube))
    assert code == 0 and lines[0]["saved_as"] == str(made)
    assert baked_keys(vb, made, "Tube") == 2
    assert [p.name for p in tmp_path.iterdir() if ".vblend-tmp" in p.name] == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bake", "--save-as", "out.glb"], "does not end in .blend"),
        (["bake", "--save-as", "{object}.blend"], "unknown placeholder(s) {object}"),
        (["bake", "--save", "--save-as", "x.blend"], "give one"),
        (["verify", "--save"], "unrecognized arguments: --save"),
        (["bake,export"], "the export needs --output"),
        (["export", "--output", "a.npz", "--format", "GLB"], "does not end in .glb"),
        (["export", "--output", "a.glb", "--output", "a.glb"], "the same path is given twice"),
        (["verify", "--jobs", "0"], "must be at least 1"),
        (["verify,frobnicate"], "unknown verb 'frobnicate'"),
        (["verify,demo"], "'demo' runs alone"),
        (["limit", "--max-influences", "8"], "8 is outside 1..4"),
        (["palette", "--palette-size", "300"], "300 is outside 0..256"),
        (["palette", "--profile", "CUSTOM"], "Profile CUSTOM needs a palette size (1..256)."),
        (["limit,palette", "--palette-size", "5"], "profile D3D_INDEXED_58 has a fixed palette of 58; use CUSTOM."),
        (["bake", "--frames", "5:1"], "END must not be before START"),
    ],
    ids=lambda value: " ".join(value) if isinstance(value, list) else None,
)
def test_option_values_are_usage_errors_before_any_file_loads(cli, tmp_path, capsys, argv, message):
    missing = tmp_path / "missing.blend"
    lines = tmp_path / "lines.jsonl"
    assert cli.main([*argv, "--json", str(lines), str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: vblend") and message in err, err
    assert not lines.exists() or lines.read_text() == ""  # no file was loaded, so no line


@pytest.mark.parametrize("value", ["two", "0", "1.5"])
def test_a_bad_thread_count_is_a_usage_error_naming_the_variable(cli, tmp_path, capsys, monkeypatch, value):
    monkeypatch.setenv("VBLEND_THREADS", value)
    lines = tmp_path / "lines.jsonl"
    for argv in (["verify", str(tmp_path / "missing.blend")], ["demo"]):
        assert cli.main([*argv, "--json", str(lines)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("usage: vblend") and f"VBLEND_THREADS='{value}' is not a whole number" in err, err
        assert not lines.exists()


# --- Batches -------------------------------------------------------------------------------------


def test_folders_and_globs_give_their_supported_files_sorted(vb, cli, tmp_path):
    folder = tmp_path / "assets"
    folder.mkdir()
    for name in ("b.blend", "a.blend"):
        saved_tube(vb, folder / name)
    (folder / "notes.txt").write_text("not an asset")
    (folder / "sub").mkdir()
    code, lines = run(cli, tmp_path, "verify", str(folder))
    assert code == 0
    assert [line["file"] for line in lines] == [str(folder / "a.blend"), str(folder / "b.blend")]
    code, lines = run(cli, tmp_path, "verify", str(folder / "b*.blend"), str(tmp_path / "none-*.glb"))
    assert code == 2
    assert [line["file"] for line in lines] == [str(folder / "b.blend"), str(tmp_path / "none-*.glb")]
    assert "does not exist" in lines[1]["error"]


def test_after_a_double_dash_every_word_is_a_file(vb, cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("-draft.blend", "--object.blend", "plain.blend"):
        saved_tube(vb, tmp_path / name)
    lines = tmp_path / "lines.jsonl"
    # "--" first (argparse alone refuses "-draft.blend" there), then in the middle.
    for argv in (["--", "-draft.blend", "--object.blend"], ["plain.blend", "--", "-draft.blend", "--object.blend"]):
        lines.unlink(missing_ok=True)
        assert cli.main(["verify", "--json", str(lines), *argv]) == 0
        files = [Path(line["file"]).name for line in read_lines(lines)]
        assert files == [name for name in argv if name != "--"]
    # The workers of --jobs get their files from the parent: their command line is the user's, --worker after the verb
    # (in worker mode its FILEs are ignored), so nothing after "--" is taken for an option.
    argv = ["verify", "--object", "Body", "plain.blend", "--jobs", "2", "--", "--json", "-x.blend"]
    kept = vb.operators.cli.jobs.worker_argv(argv)
    assert kept == ["verify", "--worker", "--object", "Body", "plain.blend", "--jobs", "2", "--", "--json", "-x.blend"]


def test_a_long_step_says_how_far_it_is_on_stderr(vb, cli, tmp_path, capsys, monkeypatch):
    # A pipeline's log shows a long bake or verify moving (every 10 s; here every step).
    tube = saved_tube(vb, tmp_path / "tube.blend")
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.0)
    assert cli.main(["verify,bake", "--frames", "1:6", str(tube)]) == 0
    err = capsys.readouterr().err.splitlines()
    for label in ("Verify", "Bake Shape Keys"):
        said = [line for line in err if line.startswith(f"vblend: {label} '")]
        assert said and all(re.search(r"': \d+ of \d+ steps \(\d+%\), \d+ s(; .+)?$", line) for line in said), err


def test_a_batch_ends_with_a_summary_line(vb, cli, tmp_path, capsys):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    assert cli.main(["verify", str(tube), str(tmp_path / "missing.blend")]) == 2
    last = capsys.readouterr().out.splitlines()[-1]
    assert re.fullmatch(r"vblend: 2 files: 1 passed, 1 failed, in \d+\.\d s", last), last


# --- The grammar ---------------------------------------------------------------------------------


def _option_help(text: str) -> dict[str, str]:
    """--flag -> its help text, from argparse's help output."""
    helps: dict[str, str] = {}
    current = None
    for row in text.splitlines():
        match = re.match(r"^  (-\S+)(?:[ ,][^ ].*?)?(?:\s{2,}(.*))?$", row)
        if match and match.group(1).startswith("--"):
            current = match.group(1)
            helps[current] = match.group(2) or ""
        elif current and row.startswith(" " * 10):
            helps[current] += " " + row.strip()
        elif not row.strip():
            current = None
    return helps


@pytest.mark.parametrize("verb", ["verify", "limit", "palette", "bake", "export", "limit,palette,bake,export"])
def test_help_gives_every_option_a_help_text_and_its_default(vb, cli, verb, capsys):
    assert cli.main([verb, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: vblend {verb}")
    helps = _option_help(out)
    names = {v.cli: v for v in vb.operators.verbs.registry.cli_verbs().values()}
    # (an option without a flag is the operator's alone: report_path, show_colors)
    declared = {option.flag for part in verb.split(",") for option in names[part].options if option.flag}
    assert declared | {"--object", "--json", "--save-as", "--jobs"} <= set(helps)
    assert all(text.strip() for text in helps.values()), helps
    if "limit" in verb:
        assert "(default: 4)" in helps["--max-influences"] and "(default: OPTIMAL)" in helps["--method"]
    assert "(default: 1)" in helps["--jobs"]


def test_version_names_vblend_and_blender(vb, cli, capsys):
    assert cli.main(["--version"]) == 0
    out = capsys.readouterr().out.strip()
    manifest = (Path(vb.__file__).parent / "blender_manifest.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', manifest, re.M).group(1)
    assert out == f"vblend {version} (Blender {bpy.app.version_string})"


def test_top_level_help_lists_every_verb_of_the_registry(vb, cli, capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in [*vb.operators.verbs.registry.cli_verbs(), "demo"]:
        assert re.search(rf"^  {name} ", out, re.M), name
    assert cli.main([]) == 2
    assert capsys.readouterr().err.startswith("usage: vblend VERB[,VERB...]")


def test_without_json_blenders_messages_stay_off_stdout(rigs_dir, tmp_path):
    """Importer and glTF exporter logs and Blender's Info: lines go to stderr; stdout has vblend's own lines."""
    argv = ["bake,export", "--frames", "1:3", "--output", str(tmp_path / "{stem}.glb"), str(rigs_dir / SIMPLE)]
    result = subprocess.run(
        vblend_command(*argv), capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout.splitlines()
    assert out[0].startswith("Baked 3 frames") and out[1].startswith("Exported 3 baked frames")
    assert re.fullmatch(rf"vblend: {re.escape(str(rigs_dir / SIMPLE))}: passed in \d+\.\d s", out[2])
    assert re.fullmatch(r"vblend: 1 file: 1 passed, 0 failed, in \d+\.\d s", out[-1])
    assert len(out) == 4, out
    assert "INFO" in result.stderr  # the importer's log went there


# --- The registry --------------------------------------------------------------------------------


def test_a_verb_declared_in_the_registry_gets_its_grammar_and_button(vb, cli, monkeypatch, capsys):
    verbs = vb.operators.verbs.registry
    bake = verbs.VERBS["bake_shape_keys"]
    extra = vb.operators.verbs.options.Option("extra_thing", "bool", "Extra Thing", "a new option, only declared")
    monkeypatch.setitem(
        verbs.VERBS, "bake_shape_keys",
        dataclasses.replace(bake, cli="rebake", options=(*bake.options, extra), menus={**bake.menus, "facts": 99}),
    )
    assert cli.main(["rebake", "--help"]) == 0
    assert "--extra-thing" in capsys.readouterr().out
    assert verbs.menu_entries("facts")[-1] == "bake_shape_keys"
    assert verbs.BUTTONS["bake_shape_keys"] == (bake.label, bake.icon, bake.settings)


def test_every_registered_verb_is_in_the_object_menu_for_f3(vb, empty_scene):
    """F3 searches the menus: the Object menu's 'Vertex Blending' lists every verb of the registry."""
    verbs, panels = vb.operators.verbs.registry, vb.operators.ui.panels
    assert panels.draw_vertex_blending_menu in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()

    class Layout:
        def __init__(self):
            self.buttons = {}

        def operator(self, idname, text="", icon="NONE"):
            self.buttons[idname] = (text, icon, SimpleNamespace())
            return self.buttons[idname][2]

    layout = Layout()
    panels.VBLEND_MT_vertex_blending.draw(SimpleNamespace(layout=layout), SimpleNamespace(scene=empty_scene))
    registered = [idname for idname in verbs.VERBS if verbs.operator_available(idname)]
    assert sorted(layout.buttons) == sorted(f"vblend.{idname}" for idname in registered)
    assert layout.buttons["vblend.limit_influences"][:2] == ("Limit Influences", "MOD_VERTEX_WEIGHT")
    assert layout.buttons["vblend.limit_influences"][2].max_influences == empty_scene.vblend.max_influences


def test_operators_and_the_command_line_call_the_same_plan_and_apply(vb, cli, tmp_path, monkeypatch):
    influences = vb.operators.verbs.influences
    calls = []
    real = influences.apply_limit

    def recorded(plan):
        calls.append(plan.capping.obj.name)
        return real(plan)

    monkeypatch.setattr(influences, "apply_limit", recorded)  # the operator's execute looks it up here
    monkeypatch.setitem(
        vb.operators.verbs.registry.VERBS, "limit_influences",
        dataclasses.replace(vb.operators.verbs.registry.VERBS["limit_influences"], apply=recorded),
    )
    tube = saved_tube(vb, tmp_path / "tube.blend")
    assert cli.main(["limit", "--max-influences", "2", str(tube)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(tube), load_ui=False, use_scripts=False)
    bpy.context.view_layer.objects.active = bpy.data.objects["Tube"]
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    assert calls == ["Tube", "Tube"]


def test_the_command_line_does_not_import_the_panels():
    root = Path(__file__).resolve().parents[3] / "operators" / "cli"
    for path in root.glob("*.py"):
        assert not re.search(r"^from \.\.ui\b|^from \.\. import .*\bui\b|\bpanels\b", path.read_text(), re.M), path


def test_the_line_schema_refuses_what_it_should(vb, cli, tmp_path):
    tube = saved_tube(vb, tmp_path / "tube.blend")
    _code, (line,) = run(cli, tmp_path, "verify", str(tube))
    assert cli_line_errors(line) == []
    assert cli_line_errors({**line, "surprise": 1})
    assert cli_line_errors({**line, "schema": "vblend.cli-line/1"})
    assert cli_line_errors({**line, "steps": [{**line["steps"][0], "status": "fine"}]})
    broken = dict(line)
    del broken["vblend_version"]
    assert cli_line_errors(broken)


# --- Done when: the whole pipeline on every rig, and --jobs 2 as --jobs 1 --------------------------


def _without_times(value):
    """The line with every time (``seconds``, ``*_seconds``) removed: what must match between runs."""
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def _demo_blends(vb, folder: Path) -> list[Path]:
    """The built-in demo rigs, each saved as a .blend."""
    paths = []
    for name, bones, influences, falloff in vb.operators.verbs.demo.DEMO_RIGS:
        bpy.ops.wm.read_homefile(use_empty=True)
        vb.operators.verbs.demo.build_tube_rig(
            bpy.context.scene, name=name, bone_count=bones, max_influences=influences, falloff=falloff
        )
        path = folder / f"{name}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        paths.append(path)
    bpy.ops.wm.read_homefile(use_empty=True)
    return paths


PIPELINE = ["verify,limit,palette,bake,export", "--frames", "1:12", "--fit-faces"]


def _pipeline_argv(out: Path) -> list[str]:
    return [
        *PIPELINE,
        "--output", str(out / "{stem}_{object}.glb"), "--output", str(out / "{stem}_{object}.npz"),
        "--save-as", str(out / "{stem}.blend"),
    ]


def test_one_command_runs_the_whole_pipeline_on_every_rig_and_jobs_2_gives_the_same(vb, cli, rigs_dir, tmp_path):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    demo_blends = _demo_blends(vb, inputs)
    rigs = sorted(p for p in rigs_dir.rglob("*") if p.suffix.lower() in (".blend", ".glb", ".gltf", ".fbx"))
    assert rigs, f"no rigs in {rigs_dir}"
    files = [str(p) for p in (*rigs, *demo_blends)]

    one = tmp_path / "one"
    one.mkdir()
    code, lines = run(cli, tmp_path, *_pipeline_argv(one), *files)
    assert code == 0, [(line["file"], line["error"]) for line in lines if line["exit_code"]]
    assert [line["file"] for line in lines] == files
    for line in lines:
        assert [step["verb"] for step in line["steps"]] == ["verify", "limit", "palette", "bake", "export"]
        stem = Path(line["file"]).stem
        assert Path(line["saved_as"]) == one / f"{stem}.blend" and (one / f"{stem}.blend").is_file()
        exported = [entry["output"] for entry in line["steps"][-1]["objects"]]
        assert {Path(p).suffix for p in exported} == {".glb", ".npz"}
        for path in exported:
            if path.endswith(".glb"):
                report = validate(path)
                assert report["issues"]["numErrors"] == 0, (path, error_messages(report))
            else:
                with np.load(path) as frames:
                    assert frames["positions"].shape[0] == 12

    # The same command in two worker processes: the same lines (times aside, paths in the other folder), same NPZ bytes.
    two = tmp_path / "two"
    two.mkdir()
    result = subprocess.run(
        vblend_command(*_pipeline_argv(two), "--jobs", "2", "--json", "-", *files),
        capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=1200, check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    parallel = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
    expected = json.loads(json.dumps(_without_times(lines)).replace(str(one), str(two)))
    assert _without_times(parallel) == expected
    # One progress line per file on stderr, with its time.
    progress = [row for row in result.stderr.splitlines() if re.fullmatch(r"vblend: .+: passed in \d+\.\d s", row)]
    assert len(progress) == len(files)
    npz = sorted(p.name for p in one.glob("*.npz"))
    assert npz and npz == sorted(p.name for p in two.glob("*.npz"))
    for name in npz:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name


# A stand-in --worker (operators/cli/jobs.py's protocol): {"file": PATH} in, {"line": {"file": PATH}} out.
STAND_IN_WORKER = """import json, sys, time
for text in sys.stdin:
    path = json.loads(text).get("file")
    if path is None:
        continue
    time.sleep({delay})
    print(json.dumps({{"line": {{"file": path}}}}), flush=True)
"""


def test_jobs_workers_threads_are_joined_before_it_returns(vb, monkeypatch):
    """--jobs: every line in input order, and none of the feeding threads left running after."""
    jobs = vb.operators.cli.jobs
    feed = jobs._worker_loop

    def slow_to_end(*args):
        feed(*args)
        time.sleep(0.2)  # a thread that has said "done" but not yet ended

    monkeypatch.setattr(jobs, "_worker_loop", slow_to_end)
    # A stand-in worker process speaking the --worker protocol (JSON lines): a file request in, its line out.
    worker = [sys.executable, "-c", STAND_IN_WORKER.format(delay="0")]
    paths = [f"file{i}.blend" for i in range(7)]
    before = set(threading.enumerate())
    lines = []
    jobs.run_in_workers(
        worker, {}, paths, 3, lambda path, reason: {"file": path, "error": reason},
        lambda index, line: lines.append((index, line["file"])), lambda path, line, seconds: None, lambda path, error: None,
    )
    assert lines == list(enumerate(paths))
    assert set(threading.enumerate()) == before


def test_jobs_stopped_by_a_signal_write_the_finished_lines_and_one_for_each_file_under_way(vb):
    # The parent wrote one line with "file": "" and lost the lines it held for an earlier file (found by a review helper).
    jobs, output = vb.operators.cli.jobs, vb.operators.cli.output
    worker = [sys.executable, "-c", STAND_IN_WORKER.format(delay="60 if 'slow' in path else 0")]
    paths = ["slow0", "fast1", "slow2", "slow3"]  # two workers: slow0 | fast1 then slow2; slow3 never starts
    lines = []

    def interrupt(_signum, _frame):
        raise output.Interrupted(signal.SIGTERM)

    before = set(threading.enumerate())
    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 2.0)
    started = time.perf_counter()
    try:
        with pytest.raises(output.Interrupted):
            jobs.run_in_workers(
                worker, {}, paths, 2, lambda path, reason: {"file": path, "error": reason},
                lambda index, line: lines.append((index, line)), lambda path, line, seconds: None,
                lambda path, error: {"file": path, "error": f"stopped by {error.signum}"},
            )
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert lines == [
        (0, {"file": "slow0", "error": f"stopped by {signal.SIGTERM}"}),
        (1, {"file": "fast1"}),
        (2, {"file": "slow2", "error": f"stopped by {signal.SIGTERM}"}),
    ]
    assert time.perf_counter() - started < 30  # the workers were ended, not waited for
    assert set(threading.enumerate()) == before


def test_jobs_refuses_an_output_every_file_would_write(vb, cli, tmp_path, capsys):
    first, second = tmp_path / "a" / "hero.blend", tmp_path / "b" / "hero.blend"
    for path in (first, second):
        path.parent.mkdir()
        saved_tube(vb, path)
    never = ["/nonexistent/worker"]  # refused before any worker starts
    argv = ["bake,export", "--frames", "1:2", "--jobs", "2"]
    lines = tmp_path / "lines.jsonl"
    assert cli.main([*argv, "--json", str(lines), "--output", str(tmp_path / "all.glb"), str(first), str(second)], worker_command=never) == 2
    assert "has no {stem}" in capsys.readouterr().err
    assert not lines.exists()
    # Inputs of one name: no longer refused before the run (issue 26): the workers claim each path through the
    # parent, and the second file gets the refusal one process gives (tests/blender/cli/test_cli_jobs_parity.py).
    assert cli.main(["verify", "--jobs", "2", str(first), str(second)]) == 2  # in-process: no worker command
    assert "--jobs needs" in capsys.readouterr().err
    assert list(tmp_path.glob("*.glb")) == []


def test_a_worker_that_dies_gives_its_files_a_line_each(vb, cli, tmp_path):
    files = [str(saved_tube(vb, tmp_path / f"{name}.blend")) for name in ("a", "b", "c")]
    quits = [sys.executable, "-c", "import sys; sys.stdin.readline()"]  # reads one path, answers nothing
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--jobs", "2", "--json", str(lines), *files], worker_command=quits) == 3
    parsed = read_lines(lines)
    assert [line["file"] for line in parsed] == files
    assert all(line["exit_code"] == 3 and line["steps"][0]["status"] == "not run" for line in parsed)
    assert "worker process ended" in parsed[0]["error"]


ROBOT = "threejs_robotexpressive/RobotExpressive.glb"


def test_kernel_threads_in_the_cli_neither_crash_nor_change_the_lines(rigs_dir, tmp_path):
    """VBLEND_THREADS=2 gives the lines VBLEND_THREADS=1 gives, with no allocation outside the GIL.

    A thread running beside Blender's own code once crashed the CLI (SIGSEGV): ``evaluated_depsgraph_get()``
    inside the CLI's ``temp_override`` reads the override dict without the GIL whenever another thread holds
    it (Blender asks PyC_IsInterpreterActive, which answers for any thread). PYTHONMALLOC=debug turns every
    such allocation into an abort ("Python memory allocator called without holding the GIL").
    """
    lines = {}
    for threads in ("1", "2", "2"):
        target = tmp_path / "lines.jsonl"
        target.unlink(missing_ok=True)
        env = subprocess_env() | {"VBLEND_THREADS": threads, "PYTHONMALLOC": "debug"}
        result = subprocess.run(
            vblend_command("verify,bake", str(rigs_dir / ROBOT), "--json", str(target)),
            capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False,
        )
        assert "without holding the GIL" not in result.stderr, result.stderr[-3000:]
        assert result.returncode == 0, result.stderr[-3000:]
        lines.setdefault(threads, []).append(_without_times(read_lines(target)))
    assert all(found == lines["1"][0] for found in lines["2"])


def test_frame_work_beside_blender_neither_crashes_nor_changes_the_lines(vb, empty_scene, tmp_path):
    """Verify and bake blend each block of frames on a background thread while Blender sets the next
    frames (`parallel.Background`); here on a mesh big enough that they overlap (96k vertices, 20 frames),
    with a shape key and a modifier before the armature, so every frame read evaluates the depsgraph
    again (``depsgraph.update()``) beside the thread. Under PYTHONMALLOC=debug a Python allocation
    without the GIL aborts the run; the lines must be those of the run without the thread.
    """
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(
        empty_scene, bone_count=8, max_influences=4, rings=400, sides=240, frames=(1, 20)
    )
    obj.shape_key_add(name="Basis", from_mix=False)
    raised = obj.shape_key_add(name="Raised", from_mix=False)
    raised.value = 0.5
    positions = np.empty(len(raised.points) * 3, np.float32)
    raised.points.foreach_get("co", positions)
    raised.points.foreach_set("co", positions + 0.01)
    before = obj.modifiers.new("Before", "DISPLACE")  # keeps the topology; runs before the armature
    before.strength = 0.02
    obj.modifiers.move(len(obj.modifiers) - 1, 0)
    assert [m.type for m in obj.modifiers] == ["DISPLACE", "ARMATURE"]
    path = tmp_path / "tube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    lines = {}
    for threads in ("1", "2"):
        target = tmp_path / f"lines_{threads}.jsonl"
        env = subprocess_env() | {"VBLEND_THREADS": threads, "PYTHONMALLOC": "debug"}
        result = subprocess.run(
            vblend_command("verify,bake,verify", str(path), "--json", str(target)),
            capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600, check=False,
        )
        assert "without holding the GIL" not in result.stderr, result.stderr[-3000:]
        assert result.returncode == 0, result.stderr[-3000:]
        lines[threads] = _without_times(read_lines(target))
    assert lines["2"] == lines["1"]
