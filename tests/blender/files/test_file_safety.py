"""Nothing a user owns is lost: atomic writes under a full disk, refused paths, racing writers, CLI output errors.

A full disk is a file-size limit (RLIMIT_FSIZE with SIGXFSZ ignored): a write
past the limit fails with EFBIG. In-process, the limit is set just around the
one write and restored in ``finally``; races and pipes run ``tools/vblend.py``
in subprocesses.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import resource
import signal
import subprocess
import threading
from pathlib import Path

import bpy
import numpy as np
import pytest
from gltf_validator import error_messages, read_glb, validate
from report_schemas import validate_reports_in
from scene_tools import make_active, subprocess_env, vblend_command

REPO_ROOT = Path(__file__).resolve().parents[3]
SIMPLE = "khronos_simpleskin/SimpleSkin.gltf"
ROBOT = "threejs_robotexpressive/RobotExpressive.glb"
TEMP_PREFIX = ".vblend-tmp-"


def strict_json(text: str):
    """json.loads that refuses NaN and Infinity (RFC 8259), as any strict reader would."""

    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    document = json.loads(text, parse_constant=refuse)
    validate_reports_in(document)  # and every report in it matches its schema
    return document


def strict_lines(path) -> list[dict]:
    return [strict_json(text) for text in Path(path).read_text().splitlines()]


@contextlib.contextmanager
def disk_full_after(size: int):
    """Writes past ``size`` bytes of any file fail with EFBIG, inside the block only."""
    previous_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous_handler)


def temp_files(folder) -> list[str]:
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith(TEMP_PREFIX) or p.name.endswith("@"))


TUBE_RIG = {"bone_count": 3, "max_influences": 3}


@pytest.fixture
def baked(vb, tube):
    obj, arm = tube
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=12) == {"FINISHED"}
    return obj, arm


def export(obj, path, **options):
    make_active(obj)
    return bpy.ops.vblend.export_frames(filepath=str(path), **options)


# --- The safe-write module ---------------------------------------------------------------------


def test_atomic_write_keeps_the_previous_file_on_a_full_disk_and_a_failed_rename(vb, tmp_path, monkeypatch):
    files = vb.operators.files
    target = tmp_path / "data.bin"
    target.write_bytes(b"previous")
    with disk_full_after(1024), pytest.raises(vb.vblend_addon.errors.OutputPathError, match="File too large"):
        files.write_bytes(str(target), b"x" * 4096)
    assert target.read_bytes() == b"previous" and temp_files(tmp_path) == []

    def failing_replace(src, dst, **_dir_fds):  # (files renames through the folder's descriptor)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "replace", failing_replace)
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="No space left"):
        files.write_json(str(target), {"a": 1})
    monkeypatch.undo()
    assert target.read_bytes() == b"previous" and temp_files(tmp_path) == []

    assert files.write_json(str(target), {"a": 1}) == str(target)
    assert strict_json(target.read_text()) == {"a": 1}
    with pytest.raises(ValueError):
        files.write_json(str(target), {"a": float("nan")})  # strict JSON, refused before writing
    assert strict_json(target.read_text()) == {"a": 1} and temp_files(tmp_path) == []


def test_exclusive_create_refuses_an_existing_file_and_a_failed_check_writes_nothing(vb, tmp_path):
    files, errors = vb.operators.files, vb.vblend_addon.errors
    target = tmp_path / "new.bin"
    files.write_bytes(str(target), b"first", overwrite=False)
    with pytest.raises(errors.OutputPathError, match="already exists"):
        files.write_bytes(str(target), b"second", overwrite=False)
    assert target.read_bytes() == b"first"

    def produce(path):
        Path(path).write_bytes(b"bad")

    def check(path):
        raise errors.OutputPathError("refused by the check")

    with pytest.raises(errors.OutputPathError, match="refused by the check"):
        files.write_via(str(target), produce, check=check)
    assert target.read_bytes() == b"first" and temp_files(tmp_path) == []


# --- Reports ------------------------------------------------------------------------------------


def test_report_json_survives_a_full_disk(baked, tmp_path):
    report = tmp_path / "verify.json"
    assert bpy.ops.vblend.verify(report_path=str(report)) == {"FINISHED"}
    previous = report.read_bytes()
    strict_json(previous.decode())
    with disk_full_after(len(previous) // 2), pytest.raises(RuntimeError, match="File too large"):
        bpy.ops.vblend.verify(report_path=str(report))
    assert report.read_bytes() == previous and temp_files(tmp_path) == []


def test_report_path_must_end_in_json_and_never_replaces_the_open_blend(baked, tmp_path):
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    before = blend.read_bytes()
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.verify(report_path="//scene.blend")
    assert str(caught.value).strip() == (
        f"Error: Report path '{blend}' does not end in .json: vblend writes reports only to .json files."
    )
    assert blend.read_bytes() == before
    for operator in (bpy.ops.vblend.limit_influences, bpy.ops.vblend.build_palette):
        with pytest.raises(RuntimeError, match="does not end in .json"):
            operator(report_path=str(tmp_path / "report.txt"))
    link = tmp_path / "report.json"
    link.symlink_to(blend)  # a .json name that leads to the .blend
    with pytest.raises(RuntimeError, match=f"Report path '{blend}' does not end in .json"):
        bpy.ops.vblend.verify(report_path=str(link))
    link.unlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.blend"]
    # A .json path is written (relative to the .blend) and replaced whole on the next run.
    assert bpy.ops.vblend.verify(report_path="//r.json") == {"FINISHED"}
    assert strict_json((tmp_path / "r.json").read_text())["passed"] is True


# --- NPZ and GLB --------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["NPZ", "GLB"])
def test_export_over_a_good_file_survives_a_full_disk(baked, tmp_path, fmt, capfd):
    obj, _arm = baked
    path = tmp_path / f"frames.{fmt.lower()}"
    assert export(obj, path, format=fmt) == {"FINISHED"}
    previous = path.read_bytes()
    capfd.readouterr()
    with disk_full_after(len(previous) // 2), pytest.raises(RuntimeError, match="File too large|Cannot write"):
        export(obj, path, format=fmt, overwrite=True)
    assert path.read_bytes() == previous and temp_files(tmp_path) == []
    assert "Traceback" not in capfd.readouterr().err  # the glTF exporter's own is held back, and dropped


@pytest.mark.parametrize("fmt", ["NPZ", "GLB"])
def test_a_file_appearing_during_the_export_wins_over_it(vb, baked, tmp_path, monkeypatch, fmt):
    # Another writer creates the target after the path check: without overwrite it is kept, not replaced.
    obj, _arm = baked
    path = tmp_path / f"frames.{fmt.lower()}"
    export_module = vb.operators.verbs.export
    if fmt == "GLB":
        real = export_module._gltf_export

        def racing(temp, clip=False):
            path.write_bytes(b"the other writer")
            return real(temp, clip)

        monkeypatch.setattr(export_module, "_gltf_export", racing)
    else:
        real = export_module.save_frames

        def racing(handle, frames, *precision):
            path.write_bytes(b"the other writer")
            return real(handle, frames, *precision)

        monkeypatch.setattr(export_module, "save_frames", racing)
    with pytest.raises(RuntimeError, match="already exists: turn on Overwrite"):
        export(obj, path, format=fmt)
    assert path.read_bytes() == b"the other writer" and temp_files(tmp_path) == []


def _user_key_tube(vb, scene, mute_user_key=False):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, bone_count=3, max_influences=3)
    obj.shape_key_add(name="Basis")
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    co = np.empty(len(smile.points) * 3, np.float32)
    smile.points.foreach_get("co", co)
    smile.points.foreach_set("co", co * 1.1)
    smile.value = 0.5
    smile.mute = mute_user_key
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24) == {"FINISHED"}
    return obj


def test_glb_exports_the_users_own_shape_keys_as_extra_targets(vb, empty_scene, tmp_path):
    obj = _user_key_tube(vb, empty_scene)
    baked_names = [kb.name for _f, kb in vb.operators.scene.baked.baked_keys(obj)]
    assert len(baked_names) == 24
    path = tmp_path / "smile.glb"
    path.write_bytes(b"previous export")
    assert export(obj, path, overwrite=True) == {"FINISHED"}
    report = validate(path)
    assert report["issues"]["numErrors"] == 0, error_messages(report)
    document, _binary = read_glb(path)
    (mesh,) = document["meshes"]
    assert mesh["extras"]["targetNames"] == ["Smile", *baked_names]
    assert [len(p["targets"]) for p in mesh["primitives"]] == [25]


def test_glb_of_a_muted_user_key_leaves_it_out_and_a_muted_baked_key_is_refused(vb, empty_scene, tmp_path):
    obj = _user_key_tube(vb, empty_scene, mute_user_key=True)
    path = tmp_path / "muted.glb"
    assert export(obj, path) == {"FINISHED"}
    document, _binary = read_glb(path)
    assert "Smile" not in document["meshes"][0]["extras"]["targetNames"]
    previous = path.read_bytes()
    _frame, block = vb.operators.scene.baked.baked_keys(obj)[3]
    block.mute = True
    with pytest.raises(RuntimeError) as caught:
        export(obj, path, overwrite=True)
    assert str(caught.value).strip() == (
        f"Error: Mesh 'Tube': baked key '{block.name}' muted; Blender's glTF exporter leaves muted keys out: "
        "unmute them before exporting."
    )
    assert path.read_bytes() == previous


def test_glb_check_that_fails_keeps_the_previous_file(vb, baked, tmp_path, monkeypatch):
    obj, _arm = baked
    path = tmp_path / "frames.glb"
    path.write_bytes(b"previous export")
    monkeypatch.setattr(vb.operators.verbs.export, "exported_key_names", lambda o: ["not", "what", "was", "exported"])
    with pytest.raises(RuntimeError, match="left mesh 'Tube' or some of its 12 baked frames out"):
        export(obj, path, overwrite=True)
    assert path.read_bytes() == b"previous export" and temp_files(tmp_path) == []


def test_robot_expressive_with_its_own_morph_targets_exports_and_validates(vb, rigs_dir, tmp_path):
    # The robot's Head carries its own morph targets (Angry, Surprised, Sad) and follows its bone by
    # bone parenting; skinned to that bone instead (what "Parent with Armature" does), it is baked.
    bpy.ops.import_scene.gltf(filepath=str(rigs_dir / ROBOT))
    head = bpy.data.objects["Head"]
    armature = head.parent
    own = [kb.name for kb in head.data.shape_keys.key_blocks[1:]]
    assert len(own) == 3
    world = head.matrix_world.copy()
    bone = head.parent_bone
    head.parent_type, head.parent_bone = "OBJECT", ""
    head.matrix_world = world
    head.vertex_groups.new(name=bone).add(list(range(len(head.data.vertices))), 1.0, "REPLACE")
    head.modifiers.new("Armature", "ARMATURE").object = armature
    make_active(head)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=1, frame_end=6) == {"FINISHED"}
    baked_names = [kb.name for _f, kb in vb.operators.scene.baked.baked_keys(head)]
    assert len(baked_names) == 6
    path = tmp_path / "robot_head.glb"
    assert export(head, path) == {"FINISHED"}
    report = validate(path)
    assert report["issues"]["numErrors"] == 0, error_messages(report)
    document, _binary = read_glb(path)
    (mesh,) = document["meshes"]
    assert mesh["extras"]["targetNames"] == [*own, *baked_names]
    assert {len(p["targets"]) for p in mesh["primitives"]} == {len(own) + len(baked_names)}


# --- The command line: --json ------------------------------------------------------------------


def _saved_tube(vb, scene, path: Path, compress: bool = True) -> Path:
    vb.operators.verbs.demo.build_tube_rig(scene, bone_count=3, max_influences=3)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=compress)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def test_json_never_replaces_an_input_or_a_foreign_file(vb, cli, empty_scene, tmp_path, capsys):
    hero = _saved_tube(vb, empty_scene, tmp_path / "hero.blend")
    robot = _saved_tube(vb, bpy.context.scene, tmp_path / "robot.blend")
    hero_bytes = hero.read_bytes()
    # The forgotten '-': --json takes hero.blend, robot.blend is the only input.
    assert cli.main(["verify", "--json", str(hero), str(robot)]) == 2
    assert f"--json: '{hero}' exists and is not a vblend JSON-lines file" in capsys.readouterr().err
    assert hero.read_bytes() == hero_bytes
    assert cli.main(["verify", "--json", str(hero), str(hero)]) == 2
    assert f"--json: '{hero}' is the input file '{hero}'" in capsys.readouterr().err
    link = tmp_path / "hero-link.jsonl"
    link.symlink_to(hero)
    assert cli.main(["verify", "--json", str(link), str(hero)]) == 2
    assert "is the input file" in capsys.readouterr().err
    notes = tmp_path / "notes.json"
    notes.write_text('{"verb": "mine", "exit_code": 0}\n')
    assert cli.main(["verify", "--json", str(notes), str(robot)]) == 2
    assert notes.read_text() == '{"verb": "mine", "exit_code": 0}\n'
    assert hero.read_bytes() == hero_bytes

    # New, empty, or an earlier vblend output: appended to, one whole line per file.
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(hero)]) == 0
    assert cli.main(["verify", "--json", str(lines), str(robot), str(hero)]) == 0
    assert [line["file"] for line in strict_lines(lines)] == [str(hero), str(robot), str(hero)]
    cut = tmp_path / "cut.jsonl"  # an earlier output whose last newline is missing
    cut.write_text(json.dumps(strict_lines(lines)[0]))
    assert cli.main(["verify", "--json", str(cut), str(hero)]) == 0
    assert len(strict_lines(cut)) == 2
    empty = tmp_path / "empty.jsonl"
    empty.write_bytes(b"")
    assert cli.main(["verify", "--json", str(empty), str(hero)]) == 0
    assert len(strict_lines(empty)) == 1


def test_json_lines_survive_a_full_disk(vb, cli, empty_scene, tmp_path, capsys):
    hero = _saved_tube(vb, empty_scene, tmp_path / "hero.blend")
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(hero)]) == 0
    previous = lines.read_bytes()
    capsys.readouterr()
    with disk_full_after(len(previous) + 20):
        code = cli.main(["verify", "--json", str(lines), str(hero)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"vblend: --json: cannot write to '{lines}': File too large; the remaining files still run" in err
    assert "Traceback" not in err
    assert lines.read_bytes() == previous


def test_json_to_dev_full_and_to_a_folder_exit_2_with_one_line(vb, cli, empty_scene, tmp_path, capsys):
    hero = _saved_tube(vb, empty_scene, tmp_path / "hero.blend")
    other = _saved_tube(vb, bpy.context.scene, tmp_path / "other.blend")  # one file named twice is refused (issue 26)
    if os.path.exists("/dev/full"):
        assert cli.main(["verify", "--json", "/dev/full", str(hero), str(other)]) == 2
        err = capsys.readouterr().err
        assert err.count("cannot write to '/dev/full': No space left on device") == 1 and "Traceback" not in err
    assert cli.main(["verify", "--json", str(tmp_path), str(hero)]) == 2
    assert capsys.readouterr().err.strip() == f"--json: '{tmp_path}' is a folder"


def test_sanitize_writes_non_finite_numbers_as_null(cli):
    value = {"a": float("inf"), "b": [float("nan"), 1.5], "c": np.float64("-inf"), "d": np.array([1.0, np.inf])}
    assert cli._sanitize(value) == {"a": None, "b": [None, 1.5], "c": None, "d": [1.0, None]}
    json.dumps(cli._sanitize(value), allow_nan=False)


def _tubes(vb, folder: Path, count: int) -> list[str]:
    """``count`` tube rigs, each its own file (one file named twice is refused, issue 26)."""
    paths = []
    for index in range(count):
        bpy.ops.wm.read_homefile(use_empty=True)
        vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
        paths.append(str(folder / f"tube{index}.blend"))
        bpy.ops.wm.save_as_mainfile(filepath=paths[-1])
    bpy.ops.wm.read_homefile(use_empty=True)
    return paths


def test_a_closed_pipe_exits_2_with_one_line_and_no_traceback(vb, tmp_path):
    rigs = _tubes(vb, tmp_path, 4)
    for argv in (["verify", "--json", "-", *rigs], ["verify", *rigs]):
        producer = subprocess.Popen(
            vblend_command(*argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(), cwd=tmp_path
        )
        head = subprocess.Popen(["head", "-c", "10"], stdin=producer.stdout, stdout=subprocess.PIPE)
        producer.stdout.close()  # head alone reads now: the pipe breaks as soon as head exits
        head_out, _ = head.communicate(timeout=300)
        err = producer.stderr.read().decode()
        assert producer.wait(timeout=300) == 2, err
        assert len(head_out) == 10
        assert "Traceback" not in err
        assert err.count("Broken pipe; the remaining files still run") == 1, err


def test_concurrent_runs_on_one_json_file_write_whole_lines(vb, tmp_path):
    rigs = _tubes(vb, tmp_path, 6)
    lines = tmp_path / "shared.jsonl"
    runs = [
        subprocess.Popen(
            vblend_command("verify", "--json", str(lines), *rigs),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=subprocess_env(),
            cwd=tmp_path,
        )
        for _ in range(2)
    ]
    for process in runs:
        err = process.stderr.read().decode()
        assert process.wait(timeout=600) == 0, err
    written = strict_lines(lines)
    assert len(written) == 12 and all(line["passed"] for line in written)


def test_a_new_files_mode_reads_the_umask_without_setting_it(vb, tmp_path, monkeypatch):
    """os.umask(0) would change the mask for every thread (a background job's) for a moment."""
    files = vb.operators.files
    real_umask = os.umask
    previous = real_umask(0o027)
    try:
        with monkeypatch.context() as patch:

            def refuse(mask):
                raise AssertionError("os.umask called: it sets the mask for every thread")

            patch.setattr(os, "umask", refuse)
            written = files.write_text(str(tmp_path / "new.json"), "{}")
            assert os.stat(written).st_mode & 0o777 == 0o640
    finally:
        real_umask(previous)


def test_a_line_another_run_is_writing_is_not_read_half_written(vb, tmp_path):
    """The check that a --json file is vblend's waits for the other run's line (CI saw it refuse mid-line)."""
    output = vb.operators.cli.output
    lines = tmp_path / "shared.jsonl"
    whole = json.dumps({"verb": "verify", "exit_code": 0, "passed": True}) + "\n"
    lines.write_text(whole)
    outcome = {}

    def open_it():
        try:
            outcome["lines"] = output.JsonLines(str(lines), inputs=[])
        except Exception as error:  # noqa: BLE001  (the test reports it)
            outcome["error"] = error

    writer = os.open(lines, os.O_WRONLY | os.O_APPEND)
    try:
        fcntl.flock(writer, fcntl.LOCK_EX)  # what JsonLines._append holds while it writes a line
        os.write(writer, whole[:20].encode())
        opener = threading.Thread(target=open_it)
        opener.start()
        opener.join(0.5)
        assert opener.is_alive(), f"read the half-written line: {outcome}"
        os.write(writer, whole[20:].encode())
        fcntl.flock(writer, fcntl.LOCK_UN)
        opener.join(60)
    finally:
        os.close(writer)
    assert "error" not in outcome, outcome["error"]
    outcome["lines"].write({"verb": "verify", "exit_code": 0, "passed": True})
    outcome["lines"].close()
    assert strict_lines(lines) == [json.loads(whole)] * 3


# --- The command line: exports, --save, {stem}, Edit Mode, temp folders -------------------------


def test_racing_exports_without_overwrite_one_wins(vb, cli, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24) == {"FINISHED"}
    blend = tmp_path / "baked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    for fmt in ("GLB", "NPZ"):
        output = tmp_path / f"race.{fmt.lower()}"
        runs = [
            subprocess.Popen(
                vblend_command("export", "--format", fmt, "--output", str(output), "--json", "-", str(blend)),
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                env=subprocess_env(),
                cwd=tmp_path,
            )
            for _ in range(2)
        ]
        results = [(process.wait(timeout=600), strict_json(process.stdout.read().decode())) for process in runs]
        assert sorted(code for code, _line in results) == [0, 2], results
        (loser,) = [line for code, line in results if code == 2]
        assert "already exists" in loser["error"]
        assert temp_files(tmp_path) == []
        if fmt == "NPZ":
            assert vb.vblend_addon.frames.load_frames(str(output)).frame_count == 24
        else:
            assert validate(output)["issues"]["numErrors"] == 0


def test_save_that_cannot_complete_leaves_the_blend_untouched(vb, cli, empty_scene, tmp_path, capfd):
    blend = _saved_tube(vb, empty_scene, tmp_path / "hero.blend", compress=False)
    before = blend.read_bytes()
    capfd.readouterr()
    with disk_full_after(len(before) // 2):
        code = cli.main(["limit", "--max-influences", "2", "--save", "--json", "-", str(blend)])
    out, err = capfd.readouterr()
    assert code == 2
    # (under capfd Blender's C log can land on the captured stdout; the real stdout is JSON only)
    (line,) = [strict_json(text) for text in out.splitlines() if text.startswith('{"schema"')]
    assert line["saved"] is False
    assert line["error"].startswith(f"Cannot save '{blend}': ") and "the file on disk is unchanged" in line["error"]
    assert "Traceback" not in err
    assert blend.read_bytes() == before and temp_files(tmp_path) == []
    # Without the limit it saves, replacing the file whole, and keeps Blender's .blend1 backup.
    assert cli.main(["limit", "--max-influences", "2", "--save", str(blend)]) == 0
    assert bpy.data.filepath == str(blend)  # save_as_mainfile(copy=True) to the temporary file kept the path
    assert (tmp_path / "hero.blend1").read_bytes() == before
    assert blend.read_bytes()[:7] == b"BLENDER"  # saved uncompressed, as the file was
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False, use_scripts=False)
    assert vb.operators.ui.panels.compute_facts(bpy.data.objects["Tube"], bpy.context.scene).max_influences == 2
    assert temp_files(tmp_path) == []


def test_stem_is_the_input_name_for_glb_inputs_and_an_input_is_never_an_output(vb, cli, baked, tmp_path):
    obj, _arm = baked
    glb = tmp_path / "walker.glb"
    assert export(obj, glb) == {"FINISHED"}  # its morph targets come back as vblend_#### keys
    template = str(tmp_path / "{stem}_{object}.npz")
    assert cli.main(["export", "--format", "NPZ", "--object", "Tube", "--output", template, str(glb)]) == 0
    assert (tmp_path / "walker_Tube.npz").is_file()
    before = glb.read_bytes()
    code = cli.main(["export", "--object", "Tube", "--overwrite", "--output", str(tmp_path / "{stem}.glb"), str(glb)])
    assert code == 2 and glb.read_bytes() == before


@pytest.mark.parametrize("editing", ["mesh", "armature"])
def test_a_blend_saved_in_edit_mode_is_verified(vb, cli, tube, tmp_path, capsys, editing):
    obj, arm = tube
    edited = obj if editing == "mesh" else arm
    make_active(edited)
    bpy.ops.object.mode_set(mode="EDIT")
    assert edited.mode == "EDIT"
    edited_name = edited.name
    blend = tmp_path / "editing.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_homefile(use_empty=True)
    before = blend.read_bytes()
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(blend)]) == 0
    (line,) = strict_lines(lines)
    assert line["passed"] is True and line["objects"][0]["object"] == "Tube"
    assert f"switched '{edited_name}' to Object Mode" in capsys.readouterr().out
    assert blend.read_bytes() == before  # only --save writes


def test_a_cli_run_leaves_nothing_in_the_temp_folder(rigs_dir, tmp_path):
    temp = tmp_path / "tmp"
    temp.mkdir()
    env = dict(subprocess_env(), TMPDIR=str(temp))
    result = subprocess.run(
        vblend_command("verify", "--json", "-", str(rigs_dir / SIMPLE)),
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert strict_json(result.stdout)["passed"] is True
    assert sorted(os.listdir(temp)) == []


@pytest.mark.parametrize("operator", ["verify", "limit_influences", "restore_influences", "build_palette"])
def test_report_paths_are_not_carried_over_to_the_next_click(vb, operator):
    """SKIP_SAVE: a report path typed once in the redo panel is not silently reused by later clicks."""
    prop = getattr(bpy.ops.vblend, operator).get_rna_type().properties["report_path"]
    assert prop.is_skip_save
    if "is_path_supports_blend_relative" in prop.bl_rna.properties:  # 4.5+
        assert prop.is_path_supports_blend_relative
