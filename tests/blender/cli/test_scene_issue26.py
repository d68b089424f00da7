"""Issue 26, items 13, 14 and 21: what the scene shows after vblend, and what it says while it works.

13. A modifier before the armature shown in the render but not the viewport
    (or the reverse), baked with Turn Off Armature: the render would show
    another mesh than before the bake, so it is refused by name.
14. A Python driver that cannot run (scripts are off) leaves the pose stuck:
    the drivers are named, in the JSON line and on stderr, and the file does
    not pass unless --enable-autoexec runs the file's scripts.
21. A long bake says how far it is in every phase, the commit, keyframes and
    roll-back included (no timing: the report interval is set to 0, so every
    beat prints, and each phase must print while it runs).
"""

from __future__ import annotations

import json
import re
import subprocess

import bpy
import numpy as np
import pytest
from cli_lines import validate_cli_line
from scene_tools import subprocess_env, vblend_command

FRAMES = list(range(1, 25))


# --- 21. progress in every phase of a long bake --------------------------------------------------


def _watch(monkeypatch, capsys, owner, name: str, said: dict) -> None:
    """Replace ``owner.name`` by a wrapper that keeps the stderr lines written while it runs in ``said[name]``."""
    function = getattr(owner, name)

    def watched(*args, **kwargs):
        capsys.readouterr()
        try:
            return function(*args, **kwargs)
        finally:
            said.setdefault(name, []).extend(capsys.readouterr().err.splitlines())

    monkeypatch.setattr(owner, name, watched)


def _progress_lines(lines: list[str], obj) -> list[str]:
    name = obj if isinstance(obj, str) else obj.name
    pattern = re.escape(f"vblend: Bake Shape Keys '{name}': ") + r"\d+ of \d+ steps \(\d+%\), \d+ s(; .+)?"
    return [line for line in lines if re.fullmatch(pattern, line)]


def test_every_phase_of_a_bake_says_how_far_it_is(vb, tube, monkeypatch, capsys):
    obj, _arm = tube
    bake = vb.operators.verbs.bake
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.0)
    said: dict[str, list[str]] = {}
    for name in ("_write_playback", "_commit"):
        _watch(monkeypatch, capsys, bake, name, said)
    bake.BakeJob(obj, bpy.context.scene, FRAMES, disable_modifier=True, chunk=8).run()
    assert len(_progress_lines(said["_write_playback"], obj)) >= len(FRAMES) - 1, said
    renamed = [line for line in _progress_lines(said["_commit"], obj) if "; committing: baked keys renamed: " in line]
    assert len(renamed) >= len(FRAMES) - 1, said
    # A re-bake also removes the earlier bake's keys and F-Curves inside the commit.
    for mod in obj.modifiers:
        mod.show_viewport = mod.show_render = True
    said.clear()
    bake.BakeJob(obj, bpy.context.scene, FRAMES, chunk=8).run()
    commit = " ".join(_progress_lines(said["_commit"], obj))
    assert "earlier F-Curves removed" in commit and "earlier baked keys removed" in commit, said


def test_a_bakes_roll_back_says_how_far_it_is(vb, tube, monkeypatch, capsys):
    obj, _arm = tube
    bake = vb.operators.verbs.bake
    bake.BakeJob(obj, bpy.context.scene, FRAMES[:2]).run()  # a Basis exists: the roll-back removes key by key
    keys_before = [kb.name for kb in obj.data.shape_keys.key_blocks]
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.0)

    def failing_playback(*args, **kwargs):
        raise vb.vblend_addon.errors.InvalidRigError("a failure after every key was staged")

    monkeypatch.setattr(bake, "_write_playback", failing_playback)
    said: dict[str, list[str]] = {}
    _watch(monkeypatch, capsys, bake._Staging, "rollback", said)
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError):
        bake.BakeJob(obj, bpy.context.scene, FRAMES, chunk=8).run()
    assert [kb.name for kb in obj.data.shape_keys.key_blocks] == keys_before
    removed = [line for line in _progress_lines(said["rollback"], obj) if "; rolling back: staged keys removed: " in line]
    assert len(removed) >= len(FRAMES) - 1, said


def test_the_command_lines_bake_says_how_far_its_commit_is(vb, tube, tmp_path, monkeypatch, capsys):
    obj, _arm = tube
    name, blend = obj.name, tmp_path / "tube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.0)
    assert vb.operators.cli.main(["bake", "--frames", "1:30", str(blend)]) == 0
    lines = _progress_lines(capsys.readouterr().err.splitlines(), name)
    phases = {re.sub(r"^(committing|rolling back): |: \d+ of \d+$", "", line.split("; ", 1)[1]) for line in lines if "; " in line}
    assert {"playback keyframes written", "baked keys renamed"} <= phases, lines


# --- 13. the render after a bake with Turn Off Armature ------------------------------------------


def render_positions(obj, frame: int) -> np.ndarray:
    """(V, 3) float32: the evaluated mesh as the render sees it at ``frame`` (each modifier's Show in Renders).

    Headless bpy evaluates the viewport depsgraph only, so each modifier's viewport flag is set to its
    render flag for the read, then put back.
    """
    saved = [(m, m.show_viewport) for m in obj.modifiers]
    try:
        for m in obj.modifiers:
            m.show_viewport = m.show_render
        bpy.context.scene.frame_set(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        depsgraph.update()
        mesh = obj.evaluated_get(depsgraph).data
        positions = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", positions)
        return positions.reshape(-1, 3)
    finally:
        for m, shown in saved:
            m.show_viewport = shown


def displace_first(obj, viewport: bool, render: bool):
    """A Displace modifier (no texture: along the normals) at the top of the stack, before the armature."""
    mod = obj.modifiers.new("Displace", "DISPLACE")
    mod.strength = 0.4
    mod.show_viewport, mod.show_render = viewport, render
    obj.modifiers.move(len(obj.modifiers) - 1, 0)
    return mod


def stack_state(obj) -> list:
    keys = obj.data.shape_keys
    return [[(m.name, m.show_viewport, m.show_render) for m in obj.modifiers], keys.key_blocks.keys() if keys else []]


@pytest.mark.parametrize(
    ("where", "viewport", "render", "shown"),
    [
        ("before", False, True, "render but not in the viewport"),
        ("before", True, False, "viewport but not in the render"),
        ("armature", True, False, "viewport but not in the render"),
    ],
    ids=["render-only Displace", "viewport-only Displace", "viewport-only Armature"],
)
def test_turn_off_armature_refuses_a_stack_the_render_shows_otherwise(vb, tube, where, viewport, render, shown):
    obj, _arm = tube
    if where == "before":
        name = displace_first(obj, viewport, render).name
        what = f"modifier '{name}' (DISPLACE), before the Armature modifier,"
    else:
        mod = next(m for m in obj.modifiers if m.type == "ARMATURE")
        mod.show_viewport, mod.show_render = viewport, render
        what = f"Armature modifier '{mod.name}'"
    before = stack_state(obj)
    render_before = render_positions(obj, 7)
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError) as refused:
        vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES, disable_modifier=True)
    assert f"Mesh '{obj.name}': {what} is shown in the {shown}." in str(refused.value)
    assert stack_state(obj) == before
    # The operator refuses the same way (CANCELLED, nothing written).
    with pytest.raises(RuntimeError, match=re.escape(what)):
        bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=1, frame_end=24, disable_modifier=True)
    assert stack_state(obj) == before
    np.testing.assert_array_equal(render_positions(obj, 7), render_before)
    # Without Turn Off Armature nothing is switched off, and the bake runs.
    vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES).run()


def test_turn_off_armature_keeps_what_the_render_shows(vb, tube):
    """The point of the refusal: where it bakes, the render after the bake equals Blender's render before."""
    obj, _arm = tube
    displace_first(obj, True, True)
    obj.modifiers.new("Subdivision", "SUBSURF").show_viewport = False  # after the armature: it acts on both sides
    before = {frame: render_positions(obj, frame) for frame in (1, 9, 17, 24)}
    vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES, disable_modifier=True).run()
    for frame, positions in before.items():
        np.testing.assert_allclose(render_positions(obj, frame), positions, atol=2e-5, err_msg=f"frame {frame}")


def _saved_displaced_tube(vb, path, viewport: bool, render: bool):
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
    displace_first(obj, viewport, render)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return obj.name


def test_the_command_line_refuses_it_with_one_process_and_with_jobs(vb, tmp_path):
    render_only = tmp_path / "render_only.blend"
    name = _saved_displaced_tube(vb, render_only, False, True)
    viewport_only = tmp_path / "viewport_only.blend"
    _saved_displaced_tube(vb, viewport_only, True, False)
    plain = tmp_path / "plain.blend"
    _saved_displaced_tube(vb, plain, True, True)
    results = {}
    for jobs in ("1", "2"):
        argv = ["bake", "--frames", "1:4", "--disable-modifier", "--jobs", jobs, "--json", "-", str(render_only), str(viewport_only), str(plain)]
        result = subprocess.run(
            vblend_command(*argv), capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False
        )
        assert result.returncode == 2, result.stderr[-3000:]
        lines = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
        results[jobs] = [(line["file"], line["exit_code"], line["error"]) for line in lines]
    assert results["1"] == results["2"]
    (_, code_r, error_r), (_, code_v, error_v), (_, code_p, error_p) = results["1"]
    assert (code_r, code_v, code_p) == (2, 2, 0)
    assert f"Mesh '{name}': modifier 'Displace' (DISPLACE), before the Armature modifier, is shown in the render but not in the viewport" in error_r
    assert "is shown in the viewport but not in the render" in error_v and error_p is None


# --- 14. Python drivers that cannot run ----------------------------------------------------------

BEND = "vb_bend(f / 10)"


def saved_pydriver_tube(vb, path, registered: bool = True, expression: str = BEND):
    """A tube whose middle bone's X rotation is driven by a function its own text block registers (Rigify's way).

    Returns (mesh name, armature name). With ``registered`` False the text block does not register it (a broken rig).
    """
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
    text = bpy.data.texts.new("rig_ui.py")
    text.write("import bpy\n\ndef vb_bend(x):\n    return 0.5 * x + 0.2\n\n")
    if registered:
        text.write("bpy.app.driver_namespace['vb_bend'] = vb_bend\n")
    text.use_module = True  # run when the file loads, if scripts are allowed
    bone = arm.pose.bones[1]
    bone.rotation_mode = "XYZ"
    driver = bone.driver_add("rotation_euler", 0).driver
    driver.type = "SCRIPTED"
    variable = driver.variables.new()
    variable.name, variable.type = "f", "SINGLE_PROP"
    variable.targets[0].id_type = "SCENE"
    variable.targets[0].id = bpy.context.scene
    variable.targets[0].data_path = "frame_current"
    driver.expression = expression
    # A simple expression (Blender's own evaluator) and a safe one (restricted Python) run with scripts off.
    arm.pose.bones[2].driver_add("location", 1).driver.expression = "0.1 * 2"
    arm.pose.bones[2].driver_add("rotation_euler", 2).driver.expression = "max([frame, 2]) * 0.01"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    names = obj.name, arm.name
    bpy.ops.wm.read_homefile(use_empty=True)
    return names


def test_a_driver_that_cannot_run_is_named_and_refused(vb, tmp_path, capsys):
    blend = tmp_path / "pydriver.blend"
    mesh, arm = saved_pydriver_tube(vb, blend)
    lines = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["verify", "--frames", "1:5", "--json", str(lines), str(blend)]) == 2
    [line] = [validate_cli_line(json.loads(row)) for row in lines.read_text().splitlines()]
    expected = {"owner": f"Object '{arm}'", "data_path": 'pose.bones["Bone.001"].rotation_euler', "index": 0, "expression": BEND}
    assert line["drivers_not_run"] == [expected]  # the simple and the restricted one ran
    assert line["passed"] is False and line["exit_code"] == 2
    label = f"""Object '{arm}' pose.bones["Bone.001"].rotation_euler[0] = '{BEND}'"""
    assert f"'{blend}': 1 Python driver could not run, because the file's scripts are off" in line["error"]
    assert label in line["error"] and "--enable-autoexec" in line["error"]
    assert label in capsys.readouterr().err
    assert [step["status"] for step in line["steps"]] == ["not run"]


def test_enable_autoexec_runs_the_files_scripts_and_the_pose_is_the_artists(vb, tmp_path, capsys):
    blend = tmp_path / "pydriver.blend"
    mesh, arm = saved_pydriver_tube(vb, blend)
    lines = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["verify", "--frames", "1:5", "--enable-autoexec", "--json", str(lines), str(blend)]) == 0
    [line] = [validate_cli_line(json.loads(row)) for row in lines.read_text().splitlines()]
    assert line["passed"] and "drivers_not_run" not in line
    # The bone moved as the file's function says (what the artist's Blender shows), not stuck at its rest value.
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=True)
    bpy.context.scene.frame_set(5)
    assert bpy.data.objects[arm].pose.bones[1].rotation_euler[0] == pytest.approx(0.5 * 0.5 + 0.2)
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=False)
    bpy.context.scene.frame_set(5)
    assert bpy.data.objects[arm].pose.bones[1].rotation_euler[0] != pytest.approx(0.5 * 0.5 + 0.2)


def test_with_scripts_on_a_driver_whose_python_fails_is_named_but_not_refused(vb, tmp_path, capsys):
    """Blender's own evaluation fails too, with the file's scripts run: that is the file as its artist sees it."""
    blend = tmp_path / "broken.blend"
    mesh, arm = saved_pydriver_tube(vb, blend, registered=False)
    lines = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["verify", "--frames", "1:5", "--enable-autoexec", "--json", str(lines), str(blend)]) == 0
    [line] = [validate_cli_line(json.loads(row)) for row in lines.read_text().splitlines()]
    assert [d["expression"] for d in line["drivers_not_run"]] == [BEND] and line["passed"]
    assert "vblend: warning: " in capsys.readouterr().err


def test_every_verb_refuses_it_with_one_process_and_with_jobs(vb, tmp_path):
    first = tmp_path / "a.blend"
    _mesh, arm = saved_pydriver_tube(vb, first)
    second = tmp_path / "b.blend"
    saved_pydriver_tube(vb, second)
    plain = tmp_path / "plain.blend"
    _saved_displaced_tube(vb, plain, True, True)
    results = {}
    for jobs in ("1", "2"):
        argv = ["limit,bake", "--frames", "1:4", "--jobs", jobs, "--json", "-", str(first), str(second), str(plain)]
        result = subprocess.run(
            vblend_command(*argv), capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False
        )
        assert result.returncode == 2, result.stderr[-3000:]
        lines = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
        results[jobs] = [(line["file"], line["exit_code"], line["error"], line.get("drivers_not_run")) for line in lines]
        assert result.stderr.count("could not run, because the file's scripts are off") == 2
    assert results["1"] == results["2"]
    assert [code for _file, code, _error, _drivers in results["1"]] == [2, 2, 0]
    assert results["1"][0][3] == [{"owner": f"Object '{arm}'", "data_path": 'pose.bones["Bone.001"].rotation_euler', "index": 0, "expression": BEND}]
    # With the option both processes run the scripts and pass.
    for jobs in ("1", "2"):
        argv = ["verify", "--frames", "1:4", "--enable-autoexec", "--jobs", jobs, "--json", "-", str(first), str(second)]
        result = subprocess.run(
            vblend_command(*argv), capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False
        )
        assert result.returncode == 0, result.stderr[-3000:]


def test_the_open_file_is_refused_when_blender_opened_it_with_scripts_off(vb, tmp_path, capsys):
    """``blender -b rig.blend --command vblend verify``: the open file; without -y its scripts were off."""
    blend = tmp_path / "pydriver.blend"
    saved_pydriver_tube(vb, blend)
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=False)
    assert vb.operators.cli.main(["verify", "--frames", "1:3"]) == 2
    err = capsys.readouterr().err
    assert "the open file: 1 Python driver could not run" in err and "start Blender with -y" in err
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=True)  # blender -y
    assert vb.operators.cli.main(["verify", "--frames", "1:3"]) == 0
