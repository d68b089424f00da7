"""The command line and the write paths against inputs nobody listed in issue #12 (a reviewer's odd inputs).

Each test names the input; the outcome is the one docs/refusals.md states.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import resource
import signal
import stat
import struct
import subprocess
import sys
from pathlib import Path

import bpy
import pytest
from cli_lines import validate_cli_line
from scene_tools import import_rig, refusal_of


def strict_lines(path) -> list[dict]:
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    lines = [json.loads(text, parse_constant=refuse) for text in Path(path).read_text().splitlines()]
    return [validate_cli_line(line) for line in lines]


def _saved_tube(vb, path: Path) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def test_a_corrupt_fbx_is_refused_without_the_importers_traceback(vb, cli, rigs_dir, tmp_path, capfd):
    garbage = tmp_path / "garbage.fbx"
    garbage.write_bytes(bytes(range(256)) * 4)
    truncated = tmp_path / "truncated.fbx"
    truncated.write_bytes((rigs_dir / "quaternius_male_casual_fbx" / "Male_Casual.fbx").read_bytes()[:20000])
    good = _saved_tube(vb, tmp_path / "good.blend")
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(garbage), str(truncated), str(good)]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert f"vblend: Cannot read '{garbage}': Couldn't open file" in err
    assert f"vblend: Cannot read '{truncated}': Couldn't open file" in err
    assert [line["exit_code"] for line in strict_lines(lines)] == [2, 2, 0]


def _simpleskin_with(rigs_dir, path: Path, accessor_of, index: int, fmt: str, values) -> Path:
    """A copy of SimpleSkin.gltf (embedded buffers) with one element of an accessor rewritten: an importer's bad input."""
    gltf = json.loads((rigs_dir / "khronos_simpleskin" / "SimpleSkin.gltf").read_text())
    accessor = gltf["accessors"][accessor_of(gltf)]
    view = gltf["bufferViews"][accessor["bufferView"]]
    buffer = gltf["buffers"][view["buffer"]]
    head, data = buffer["uri"].split(",", 1)
    data = bytearray(base64.b64decode(data))
    at = view.get("byteOffset", 0) + accessor.get("byteOffset", 0) + index * struct.calcsize(fmt)
    struct.pack_into(fmt, data, at, *values)
    buffer["uri"] = f"{head},{base64.b64encode(bytes(data)).decode()}"
    path.write_text(json.dumps(gltf))
    return path


def test_a_bone_with_a_nan_rest_matrix_and_an_importers_own_error_are_one_line_each(vb, cli, rigs_dir, tmp_path, capfd):
    nan_bind = _simpleskin_with(
        rigs_dir, tmp_path / "nan_bind.gltf", lambda g: g["skins"][0]["inverseBindMatrices"], 1, "<16f", [float("nan")] * 16
    )
    joints = lambda g: g["meshes"][0]["primitives"][0]["attributes"]["JOINTS_0"]  # noqa: E731
    bad_joint = _simpleskin_with(rigs_dir, tmp_path / "bad_joint.gltf", joints, 0, "<4H", [0, 7, 0, 0])
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(nan_bind), str(bad_joint)]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    nan_line = (
        "vblend: Armature 'Armature': bone 'Node_2' has a rest matrix (matrix_local) that is not finite "
        "(1 bones in all); Blender's modifier gives meaningless coordinates for its vertices."
    )
    assert nan_line in err.splitlines()
    # The glTF importer's IndexError, as its own line: not its traceback.
    assert f"vblend: Cannot read '{bad_joint}': IndexError: index 7 is out of bounds for axis 0 with size 2" in err.splitlines()
    written = strict_lines(lines)
    assert [line["exit_code"] for line in written] == [2, 2]
    assert all("\n" not in line["error"] for line in written)
    # The operators refuse the bone by name too (it was numpy's LinAlgError and its traceback).
    bpy.ops.wm.read_homefile(use_empty=True)
    (mesh,) = import_rig(nan_bind)
    bpy.context.view_layer.objects.active = mesh
    for operator in (bpy.ops.vblend.verify, bpy.ops.vblend.limit_influences):
        with pytest.raises(RuntimeError) as caught:
            operator()
        assert refusal_of(caught.value) == nan_line.removeprefix("vblend: ")


def test_blend_relative_paths_of_a_never_saved_file_are_refused(vb, cli, empty_scene, rigs_dir, tmp_path, monkeypatch):
    """``//`` in an unsaved file: Blender would make it relative to the working folder, silently."""
    monkeypatch.chdir(tmp_path)
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    with pytest.raises(RuntimeError, match=r"'//report.json' is relative to the .blend's folder \('//'\), but the open file"):
        bpy.ops.vblend.verify(report_path="//report.json")
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    for name, fmt in (("//frames.glb", "GLB"), ("//frames.npz", "NPZ")):
        with pytest.raises(RuntimeError, match="has never been saved"):
            bpy.ops.vblend.export_frames(filepath=name, format=fmt)
    # The CLI: a .gltf input is imported into a file that was never saved.
    rig = str(rigs_dir / "khronos_simpleskin" / "SimpleSkin.gltf")
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["export", "--output", "//{stem}.glb", "--json", str(lines), rig]) == 2
    assert "'//SimpleSkin.glb' is relative to the .blend's folder" in strict_lines(lines)[0]["error"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lines.jsonl"]
    # Saved: '//' is the .blend's folder, as in Blender.
    saved = tmp_path / "saved"
    saved.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(saved / "scene.blend"))
    assert bpy.ops.vblend.verify(report_path="//report.json") == {"FINISHED"}
    assert (saved / "report.json").is_file()


def test_json_through_a_dangling_symlink_creates_the_file_it_names(vb, cli, tmp_path, capsys):
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    link = tmp_path / "latest.jsonl"
    link.symlink_to(tmp_path / "runs" / "today.jsonl")
    assert cli.main(["verify", "--json", str(link), str(tube)]) == 2
    assert f"--json: '{link}' links to '{tmp_path / 'runs' / 'today.jsonl'}', whose folder does not exist" in (
        capsys.readouterr().err
    )
    (tmp_path / "runs").mkdir()
    assert cli.main(["verify", "--json", str(link), str(tube)]) == 0
    assert cli.main(["verify", "--json", str(link), str(tube)]) == 0
    assert link.is_symlink()
    assert [line["exit_code"] for line in strict_lines(tmp_path / "runs" / "today.jsonl")] == [0, 0]


@pytest.mark.parametrize("fmt", ["GLB", "NPZ"])
def test_an_export_path_that_is_a_symlink_to_the_open_blend_is_refused(vb, tmp_path, fmt):
    scene_file = _saved_tube(vb, tmp_path / "scene.blend")
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    obj = bpy.data.objects["Tube"]
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    before = scene_file.read_bytes()
    link = tmp_path / f"frames.{fmt.lower()}"
    link.symlink_to(scene_file)
    refusal = f"'{link}' is a symlink to '{scene_file}', which does not end in .{fmt.lower()}: vblend does not write a {fmt} file over it."
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(link), format=fmt, overwrite=True)
    assert str(caught.value).strip() == "Error: " + vb.operators.common.ui_message(refusal)  # long paths shortened in the UI
    assert scene_file.read_bytes() == before and link.is_symlink()
    # A symlink to a file of the format is followed: the file it names is replaced, the link stays.
    real = tmp_path / f"real.{fmt.lower()}"
    real.write_bytes(b"old")
    link.unlink()
    link.symlink_to(real)
    assert bpy.ops.vblend.export_frames(filepath=str(link), format=fmt, overwrite=True) == {"FINISHED"}
    assert link.is_symlink() and real.read_bytes() != b"old"


def test_a_folder_given_as_an_input_is_named_as_a_folder(vb, cli, tmp_path):
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    plain, suffixed = tmp_path / "rigs", tmp_path / "old.blend"
    plain.mkdir()
    suffixed.mkdir()
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(plain), str(suffixed), str(tube)]) == 2
    first, second, third = strict_lines(lines)
    assert first["error"] == second["error"].replace(str(suffixed), str(plain))
    # A folder is an input now (its supported files); one without any says so.
    assert second["error"] == f"Input '{suffixed}' is a folder with no .blend, .glb, .gltf, .fbx file in it."
    assert third["exit_code"] == 0


def _saved_baked_tube(vb, path: Path) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def test_stem_of_two_inputs_of_one_name_in_different_folders_names_the_first(vb, cli, tmp_path):
    first = _saved_baked_tube(vb, tmp_path / "a" / "hero.blend")
    second = _saved_baked_tube(vb, tmp_path / "b" / "hero.blend")
    out = tmp_path / "out"
    out.mkdir()
    lines = tmp_path / "lines.jsonl"
    argv = ["export", "--overwrite", "--output", str(out / "{stem}.glb"), "--json", str(lines)]
    assert cli.main([*argv, str(first), str(second)]) == 2
    done, refused = strict_lines(lines)
    assert done["exit_code"] == 0 and done["objects"][0]["output"] == str(out / "hero.glb")
    assert refused["error"].startswith(
        f"'{out / 'hero.glb'}' would be written twice in one run (already by 'Tube' of '{first}'): "
    )
    assert sorted(p.name for p in out.iterdir()) == ["hero.glb"]


INTERRUPTED_EXPORT = """
import os, signal, sys
sys.path.insert(0, sys.argv[1])
import vblend
export = vblend.installed_vblend().operators.verbs.export
signum = getattr(signal, sys.argv[2])

def half_written_then_signalled(filepath, clip=False):
    with open(filepath, "wb") as handle:
        handle.write(b"glTF, half of it")
    os.kill(os.getpid(), signum)
    return {"FINISHED"}

export._gltf_export = half_written_then_signalled
sys.exit(vblend.main(["export", "--overwrite", "--output", sys.argv[3], "--json", "-", *sys.argv[4:]]))
"""


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGINT", "SIGHUP"])
def test_a_signal_during_an_export_removes_the_temporary_file_and_stops_the_batch(vb, tmp_path, signal_name):
    """A pipeline's timeout (SIGTERM), Ctrl-C, a closed terminal: the previous file stays, no .vblend-tmp-* is left."""
    first = _saved_baked_tube(vb, tmp_path / "first.blend")
    second = _saved_baked_tube(vb, tmp_path / "second.blend")
    out = tmp_path / "out"
    out.mkdir()
    (out / "first.glb").write_bytes(b"the previous export")
    script = tmp_path / "interrupted.py"
    script.write_text(INTERRUPTED_EXPORT)
    env = {k: v for k, v in os.environ.items() if k != "BLENDER_USER_RESOURCES"}
    if os.environ.get("VBLEND_TEST_LINKED") == "1":
        env["VBLEND_LINKED"] = "1"
    tools = Path(__file__).resolve().parents[3] / "tools"
    argv = [sys.executable, str(script), str(tools), signal_name, str(out / "{stem}.glb"), str(first), str(second)]
    run = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False)
    signum = getattr(signal, signal_name)
    assert run.returncode == 128 + signum, run.stderr
    assert sorted(p.name for p in out.iterdir()) == ["first.glb"]
    assert (out / "first.glb").read_bytes() == b"the previous export"
    lines = [line for line in run.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1  # second.blend was not run
    assert json.loads(lines[0])["exit_code"] == 128 + signum
    assert f"vblend: interrupted by {signal_name}; nothing partial was left" in run.stderr


def test_an_empty_json_path_is_a_usage_error(vb, cli, tmp_path, capsys):
    """``--json "$OUT"`` with OUT unset: refused before any input loads, not a run with no JSON."""
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    assert cli.main(["verify", "--json", "", str(tube)]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip() == "--json: the path is empty (give a file, or '-' for stdout)"
    assert "verify passed" not in captured.out


@contextlib.contextmanager
def immutable(folder: Path):
    """A folder nobody, root included, can create files in (chattr +i); skip where that is unavailable."""
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False).returncode != 0:
        pytest.skip("chattr +i is not available here")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=False)


def test_save_into_a_folder_that_allows_no_new_file_says_why_once(vb, cli, tmp_path):
    folder = tmp_path / "locked"
    folder.mkdir()
    blend = _saved_tube(vb, folder / "hero.blend")
    before = blend.read_bytes()
    lines = tmp_path / "lines.jsonl"
    with immutable(folder):
        assert cli.main(["limit", "--save", "--json", str(lines), str(blend)]) == 2
    (line,) = strict_lines(lines)
    assert line["saved"] is False
    assert line["error"].startswith(f"Cannot save '{blend}': Operation not permitted (every write goes to a new")
    assert line["error"].endswith(f"in '{folder}' first, and that folder does not allow one); the file on disk is unchanged.")
    assert line["error"].count("Cannot") == 1
    assert blend.read_bytes() == before


def _run_with_closed(stream: str, *argv: str, cwd: Path) -> subprocess.CompletedProcess:
    """tools/vblend.py with stdout (``>&-``) or stderr (``2>&-``) closed, as a careless shell script runs it."""
    env = {k: v for k, v in os.environ.items() if k != "BLENDER_USER_RESOURCES"}
    if os.environ.get("VBLEND_TEST_LINKED") == "1":
        env["VBLEND_LINKED"] = "1"
    tools = Path(__file__).resolve().parents[3] / "tools"
    closing = {"stdout": ">&-", "stderr": "2>&-"}[stream]
    command = f'exec "$@" {closing}'
    return subprocess.run(
        ["bash", "-c", command, "vblend", sys.executable, str(tools / "vblend.py"), *argv],
        capture_output=True, text=True, env=env, cwd=cwd, timeout=300, check=False
    )


def test_closed_stdout_or_stderr_neither_crashes_nor_lands_in_an_output_file(vb, tmp_path):
    """A closed fd 1 is taken by the next file opened: Blender's prints would land in the JSON file."""
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    lines = tmp_path / "lines.jsonl"
    run = _run_with_closed("stdout", "verify", "--json", str(lines), str(tube), cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    assert [line["exit_code"] for line in strict_lines(lines)] == [0]
    run = _run_with_closed("stdout", "verify", "--json", "-", str(tube), cwd=tmp_path)
    assert run.returncode == 2
    assert "vblend: --json -: stdout is closed, so no JSON line can be written; the files still run" in run.stderr
    run = _run_with_closed("stderr", "verify", "--json", "-", str(tube), cwd=tmp_path)
    assert run.returncode == 0
    assert [json.loads(text)["exit_code"] for text in run.stdout.splitlines()] == [0]


def test_an_unknown_output_placeholder_is_a_usage_error(vb, cli, tmp_path, capsys):
    baked = _saved_baked_tube(vb, tmp_path / "hero.blend")
    template = str(tmp_path / "{stem}_{obj}.glb")
    assert cli.main(["export", "--output", template, str(baked)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("usage: vblend export")  # usage errors show the usage line
    assert err.splitlines()[-1] == (
        f"vblend export: error: --output '{template}' has unknown placeholder(s) {{obj}}; it knows {{stem}}, {{object}} and {{action}}"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hero.blend"]


def test_demo_replaces_no_file_in_the_users_output_folder(cli, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "Tube6.npz").write_bytes(b"the user's own file")
    assert cli.main(["demo", "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"vblend demo: --output folder '{out}' already has Tube6.npz; the demo writes " in err
    assert (out / "Tube6.npz").read_bytes() == b"the user's own file"
    assert sorted(p.name for p in out.iterdir()) == ["Tube6.npz"]


def test_a_report_or_export_path_that_is_a_fifo_is_not_replaced(vb, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    report = tmp_path / "report.json"
    os.mkfifo(report)
    with pytest.raises(RuntimeError, match=rf"Cannot write '{report}': it is a FIFO; vblend writes only regular files"):
        bpy.ops.vblend.verify(report_path=str(report))
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    frames = tmp_path / "frames.npz"
    os.mkfifo(frames)
    with pytest.raises(RuntimeError, match=rf"Cannot write '{frames}': it is a FIFO"):
        bpy.ops.vblend.export_frames(filepath=str(frames), format="NPZ", overwrite=True)
    assert stat.S_ISFIFO(report.stat().st_mode) and stat.S_ISFIFO(frames.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.npz", "report.json"]


def _full_disk_in_child(limit: int):
    def limit_file_size():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    return limit_file_size


def test_a_full_temp_folder_while_installing_is_one_line_and_exit_2(vb, tmp_path):
    """The zip build is the first write of a run: a full disk there was a traceback and exit 1 ("over tolerance")."""
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    env = {k: v for k, v in os.environ.items() if k not in ("BLENDER_USER_RESOURCES", "VBLEND_LINKED")}
    env["VBLEND_CACHE_DIR"] = str(tmp_path / "cache")  # empty: the run builds (a cached extension writes nothing)
    tools = Path(__file__).resolve().parents[3] / "tools"
    run = subprocess.run(
        [sys.executable, str(tools / "vblend.py"), "verify", "--json", "-", str(tube)],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False,
        preexec_fn=_full_disk_in_child(4096),
    )
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("vblend: cannot install vblend into its temporary Blender profile: ")
    assert "File too large" in run.stderr and "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1


def test_json_to_stdout_redirected_to_a_file_on_a_full_disk_leaves_no_partial_line(vb, tmp_path):
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    other = _saved_tube(vb, tmp_path / "other.blend")  # one file named twice is refused (issue 26)
    env = {k: v for k, v in os.environ.items() if k != "BLENDER_USER_RESOURCES"}
    env["VBLEND_LINKED"] = "1"  # the zip build would hit the limit first (tested above)
    tools = Path(__file__).resolve().parents[3] / "tools"
    redirected = tmp_path / "stdout.jsonl"
    with open(redirected, "wb") as stdout:  # vblend.py ... --json - > stdout.jsonl
        run = subprocess.run(
            [sys.executable, str(tools / "vblend.py"), "verify", "--json", "-", str(tube), str(other)],
            stdout=stdout, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path, timeout=300, check=False,
            preexec_fn=_full_disk_in_child(4096),
        )
    assert run.returncode == 2, run.stderr
    assert run.stderr.count("vblend: --json: cannot write to stdout: File too large") == 1
    text = redirected.read_text()
    assert text == "" or text.endswith("\n")  # whole lines only
    assert len(strict_lines(redirected)) < 2


def test_an_object_named_twice_is_processed_once(vb, cli, tmp_path):
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["bake", "--frames", "1:3", "--object", "Tube", "--object", "Tube", "--json", str(lines), str(tube)]) == 0
    (line,) = strict_lines(lines)
    assert [entry["object"] for entry in line["objects"]] == ["Tube"]
    assert line["objects"][0]["baked_frames"] == 3


@pytest.mark.parametrize("compression", ["none", "gzip", "zstd"])
def test_save_refuses_a_blend_written_by_a_newer_blender(vb, cli, tmp_path, compression):
    """Blender reads it with "expect loss of data!"; --save would write it back in this version's format."""
    import gzip

    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    plain = tmp_path / "plain.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(plain), compress=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    data = bytearray(plain.read_bytes())
    if data[7:8] in (b"_", b"-"):  # the header before 5.0: BLENDER_v405 (three digits)
        data[9:12] = b"900"  # a Blender 9.0 file
    else:
        this = f"v{bpy.app.version[0]:02d}{bpy.app.version[1]:02d}".encode()
        at = data.index(this, 0, 20)
        data[at : at + 5] = b"v0900"  # the header of a Blender 9.0 file
    if compression == "gzip":
        data = gzip.compress(bytes(data))
    elif compression == "zstd":
        zstandard = pytest.importorskip("zstandard")
        data = zstandard.ZstdCompressor().compress(bytes(data))
    future = tmp_path / "future.blend"
    future.write_bytes(bytes(data))
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["limit", "--save", "--json", str(lines), str(future)]) == 2
    (line,) = strict_lines(lines)
    assert line["saved"] is False and line["objects"] == []
    assert line["error"].startswith(f"--save: '{future}' was written by Blender 9.0, newer than this Blender")
    assert future.read_bytes() == bytes(data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["future.blend", "lines.jsonl", "plain.blend"]
    # Without --save nothing is written, so the file is read (Blender warns) and checked as usual.
    assert cli.main(["verify", "--json", str(lines), str(future)]) == 0


def test_json_at_the_backup_name_of_a_saved_blend_is_a_usage_error(vb, cli, tmp_path, capsys):
    """``--json hero.blend1 --save hero.blend``: the backup rename would replace the JSON file, its lines lost."""
    hero = _saved_tube(vb, tmp_path / "hero.blend")
    backup = tmp_path / "hero.blend1"
    assert cli.main(["limit", "--save", "--json", str(backup), str(hero)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"--json: '{backup}' is where --save keeps the backup of '{hero}'; give another path"
    )
    assert not backup.exists()


def _child_script(tmp_path, name: str, text: str, linked: bool = False) -> tuple[Path, dict, Path]:
    """A Python script for a child process, written to tmp_path; its environment (its own Blender profile) and tools/."""
    script = tmp_path / name
    script.write_text(text)
    env = {k: v for k, v in os.environ.items() if k != "BLENDER_USER_RESOURCES"}
    if linked:
        env["VBLEND_LINKED"] = "1"
    return script, env, Path(__file__).resolve().parents[3] / "tools"


BETWEEN_FILES = """
import os, signal, sys
sys.path.insert(0, sys.argv[1])
import vblend
cli = vblend.installed_vblend().operators.cli
sanitize = cli._sanitize

def signalled_after_the_first_file(line):
    os.kill(os.getpid(), signal.SIGTERM)  # after one file ran, before its line is written
    return sanitize(line)

cli._sanitize = signalled_after_the_first_file
sys.exit(vblend.main(["verify", "--json", "-", *sys.argv[2:]]))
"""


def test_a_signal_between_two_files_stops_the_batch_too(vb, tmp_path):
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    other = _saved_tube(vb, tmp_path / "other.blend")
    script, env, tools = _child_script(tmp_path, "between.py", BETWEEN_FILES, linked=True)
    run = subprocess.run(
        [sys.executable, str(script), str(tools), str(tube), str(other)],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False,
    )
    assert run.returncode == 128 + signal.SIGTERM, run.stderr
    (line,) = [json.loads(text) for text in run.stdout.splitlines()]
    assert line["error"] == "interrupted by SIGTERM"


def test_a_signal_after_a_files_line_gives_no_second_line_for_it(vb, cli, tmp_path, monkeypatch):
    # Between two files nothing is under way: the stopped line named the finished file again.
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    other = _saved_tube(vb, tmp_path / "other.blend")
    process_file, calls = cli.process_file, []

    def signalled_before_the_second_file(run, path):
        calls.append(path)
        if len(calls) == 2:
            raise cli.output.Interrupted(signal.SIGTERM)
        return process_file(run, path)

    monkeypatch.setattr(cli, "process_file", signalled_before_the_second_file)
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(tube), str(other)]) == 128 + signal.SIGTERM
    written = [json.loads(text) for text in lines.read_text().splitlines()]
    assert [(line["file"], line["exit_code"]) for line in written] == [(str(tube), 0)]


def test_a_signal_on_the_unsaved_open_file_gives_its_stopped_line(vb, cli, tmp_path, monkeypatch):
    # blender -b --command vblend on a scene never saved: the file name is "", and no line was written.
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    assert bpy.data.filepath == ""

    def signalled(*_args):
        raise cli.output.Interrupted(signal.SIGINT)

    monkeypatch.setattr(cli.runner, "_run_step", signalled)
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines)]) == 128 + signal.SIGINT
    (line,) = [json.loads(text) for text in lines.read_text().splitlines()]
    assert (line["file"], line["error"]) == ("", "interrupted by SIGINT")


DURING_INSTALL = """
import os, signal, sys
sys.path.insert(0, sys.argv[1])
import vblend
print(vblend.extension._SESSION, file=sys.stderr, flush=True)

def signalled_while_installing(linked=False, **_options):
    os.kill(os.getpid(), signal.SIGTERM)

vblend.extension.install = signalled_while_installing
sys.exit(vblend.main(["verify", "--json", "-", "x.blend"]))
"""


def test_a_signal_while_installing_removes_the_session_folder(tmp_path):
    script, env, tools = _child_script(tmp_path, "install.py", DURING_INSTALL)
    run = subprocess.run(
        [sys.executable, str(script), str(tools)], capture_output=True, text=True, env=env, timeout=300, check=False
    )
    assert run.returncode == 128 + signal.SIGTERM, run.stderr
    session, message = run.stderr.strip().splitlines()
    assert message == "vblend: interrupted by SIGTERM while installing; nothing was run"
    assert not Path(session).exists()


SLOW_ROLLBACK = """
import os, signal, sys, time
sys.path.insert(0, sys.argv[1])
import vblend
operators = vblend.installed_vblend().operators
bake, output = operators.verbs.bake, operators.cli.output
rollback, stage, on_signal = bake._Staging.rollback, bake._stage_key, output._on_signal

def said_on_signal(signum, frame):  # the test sends the next signal once the last one was handled
    try:
        on_signal(signum, frame)
    finally:
        print(f"handled signal {len(output.SIGNALS_RECEIVED)}", file=sys.stderr, flush=True)

def slow_rollback(self):  # as a roll-back of 100k staged shape keys
    print("rolling back", file=sys.stderr, flush=True)
    time.sleep(120)
    rollback(self)

def stage_then_signal(*args):
    block = stage(*args)
    os.kill(os.getpid(), signal.SIGTERM)
    return block

bake._Staging.rollback, bake._stage_key, output._on_signal = slow_rollback, stage_then_signal, said_on_signal
sys.exit(vblend.main(["bake", "--frames", "1:5", sys.argv[2]]))
"""


def test_a_third_signal_ends_a_long_clean_up_at_once(vb, tmp_path):
    # Ctrl-C during a bake of 200k frames waited minutes for the roll-back, and later signals were ignored.
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    before = tube.read_bytes()
    script, env, tools = _child_script(tmp_path, "rollback.py", SLOW_ROLLBACK, linked=True)
    child = subprocess.Popen(
        [sys.executable, str(script), str(tools), str(tube)], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env
    )
    try:
        for line in child.stderr:
            if line.strip() == "rolling back":
                break
        child.send_signal(signal.SIGTERM)  # the second: still cleaning up
        # Sent only once the second was handled: a third sent while the second was still pending (after a fixed
        # half second under load) merged with it, and the child, seeing two signals, kept cleaning up.
        for line in child.stderr:
            if line.strip() == "handled signal 2":
                break
        assert child.poll() is None
        child.send_signal(signal.SIGTERM)  # the third: now
        assert child.wait(timeout=30) == 128 + signal.SIGTERM
        assert "vblend: SIGTERM again: exiting now without finishing the clean-up" in child.stderr.read()
    finally:
        child.kill()
        child.wait()
        child.stderr.close()
    assert tube.read_bytes() == before


INSIDE_REGISTER = """
import os, signal, sys, time
sys.path.insert(0, sys.argv[1])
import vblend
real_install = vblend.extension.install

def a_signal_inside_register(linked=False, **options):
    try:  # as Blender's add-on register() code: it catches whatever it meets and goes on
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)
    except BaseException:
        print("swallowed by register()", file=sys.stderr)
    return real_install(linked=True, **options)

vblend.extension.install = a_signal_inside_register
sys.exit(vblend.main(["limit", "--max-influences", "1", "--save", sys.argv[2]]))
"""


def test_a_signal_inside_blenders_start_up_still_stops_the_run_before_anything_is_written(vb, tmp_path):
    # A pipeline's SIGTERM in the first second used to be raised inside import bpy or an add-on's
    # register(), which swallowed it: the run went on and --save wrote the file (exit 0), or crashed.
    tube = _saved_tube(vb, tmp_path / "tube.blend")
    before = tube.read_bytes()
    script, env, tools = _child_script(tmp_path, "register.py", INSIDE_REGISTER)
    run = subprocess.run(
        [sys.executable, str(script), str(tools), str(tube)], capture_output=True, text=True, env=env, timeout=300, check=False
    )
    assert run.returncode == 128 + signal.SIGTERM, run.stderr
    assert run.stderr.strip().splitlines()[-1] == "vblend: interrupted by SIGTERM while installing; nothing was run"
    assert "swallowed" not in run.stderr
    assert tube.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["register.py", "tube.blend"]


class _FailingExporter(bpy.types.Operator):
    """Stands in for a glTF exporter with a bug: writes part of the file, then raises."""

    bl_idname = "vblend_test.failing_exporter"
    bl_label = "Failing exporter"
    filepath: bpy.props.StringProperty()

    def execute(self, context):
        with open(self.filepath, "wb") as handle:
            handle.write(b"glTF, part of it")
        raise ValueError("the exporter's own bug")


@pytest.fixture
def failing_exporter(vb, monkeypatch):
    bpy.utils.register_class(_FailingExporter)
    monkeypatch.setattr(vb.operators.verbs.export, "_gltf_export", lambda path, clip=False: bpy.ops.vblend_test.failing_exporter(filepath=path))
    yield
    bpy.utils.unregister_class(_FailingExporter)


def test_an_exporter_that_raises_keeps_the_previous_glb_and_says_why_in_one_line(vb, cli, failing_exporter, tmp_path, capfd):
    baked = _saved_baked_tube(vb, tmp_path / "hero.blend")
    out = tmp_path / "out"
    out.mkdir()
    (out / "hero.glb").write_bytes(b"the previous export")
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["export", "--overwrite", "--output", str(out / "{stem}.glb"), "--json", str(lines), str(baked)]) == 2
    (line,) = strict_lines(lines)
    assert line["error"] == (
        f"Blender's glTF exporter failed on '{out / 'hero.glb'}' (ValueError: the exporter's own bug); "
        "the previous file, if any, is as it was."
    )
    assert (out / "hero.glb").read_bytes() == b"the previous export"
    assert sorted(p.name for p in out.iterdir()) == ["hero.glb"]
    assert "vblend: Blender's glTF exporter failed" in capfd.readouterr().err


def test_save_through_a_symlink_in_another_folder_keeps_relative_paths_as_written(vb, cli, tmp_path):
    """The copy is saved beside the real file; remapping from the link's folder rewrote '//tex/x.png'."""
    real_folder, link_folder = tmp_path / "real", tmp_path / "links"
    (real_folder / "tex").mkdir(parents=True)
    link_folder.mkdir()
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    image = bpy.data.images.new("tex", 4, 4)
    image.filepath_raw = str(real_folder / "tex" / "x.png")
    image.file_format = "PNG"
    image.save()
    image.use_fake_user = True
    real = real_folder / "hero.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(real), relative_remap=True)
    assert bpy.data.images["tex"].filepath == "//tex/x.png"
    link = link_folder / "hero.blend"
    link.symlink_to(real)
    assert cli.main(["limit", "--save", "--json", str(tmp_path / "lines.jsonl"), str(link)]) == 0
    assert link.is_symlink()
    bpy.ops.wm.open_mainfile(filepath=str(real))
    assert bpy.data.images["tex"].filepath == "//tex/x.png"
    assert "vblend_blend_weights" in bpy.data.objects["Tube"].data.attributes  # the save did happen


def test_blend_file_version_reads_both_header_layouts(cli, tmp_path):
    for header, version in ((b"BLENDER-v279REND", 279), (b"BLENDER_V280REND", 280), (b"BLENDER17-01v0502", 502)):
        path = tmp_path / "x.blend"
        path.write_bytes(header + bytes(64))
        assert cli.blend_file_version(str(path)) == version
    (tmp_path / "x.blend").write_bytes(b"not a blend file")
    assert cli.blend_file_version(str(tmp_path / "x.blend")) is None
    assert cli.blend_file_version(str(tmp_path / "missing.blend")) is None
