"""--jobs N gives the refusals and lines one process gives (issue 26, items 2, 3, 4, 5, 17, 19, 20).

Each probe runs the real command line (tools/vblend.py, real Blender) with one
process and with --jobs 2 and compares the lines, times aside. Every JSON line
is read as strict JSON from strict UTF-8 and checked against the line schema.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import bpy
import pytest
from cli_lines import validate_cli_line
from scene_tools import subprocess_env, vblend_command

NEVER = ["/nonexistent/vblend-worker"]  # a refusal before any worker starts never needs one


def saved_tube(vb, path: Path, name: str = "Tube", compress: bool = True) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=3, max_influences=3)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=compress)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def strict_lines(data: bytes) -> list[dict]:
    """The JSON lines of ``data``: strict UTF-8, no NaN or Infinity, no lone surrogate, each a valid line."""

    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    text = data.decode("utf-8")  # strict: raises on a byte that is not UTF-8
    lines = [json.loads(row, parse_constant=refuse) for row in text.splitlines() if row.strip()]
    json.dumps(lines, ensure_ascii=False).encode("utf-8")  # a lone surrogate ("\udcff") cannot be encoded
    return [validate_cli_line(line) for line in lines]


def without_times(value):
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def vblend(cwd: Path, *argv: str) -> tuple[int, list[dict], str]:
    """(exit code, strict JSON lines, stderr) of one command line run in ``cwd`` with --json -."""
    result = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, env=subprocess_env(), cwd=cwd, timeout=900, check=False
    )
    stderr = result.stderr.decode("utf-8", "replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    return result.returncode, strict_lines(result.stdout), stderr


def one_and_two(cwd: Path, *argv: str, before_each=None) -> tuple[tuple[int, list[dict], str], tuple[int, list[dict], str]]:
    """The same command with one process and with --jobs 2; ``before_each()`` rebuilds the files first."""
    runs = []
    for jobs in ("1", "2"):
        if before_each is not None:
            before_each()
        runs.append(vblend(cwd, *argv, "--jobs", jobs))
    (one_code, one_lines, _), (two_code, two_lines, _) = runs
    assert two_code == one_code, runs[1][2][-3000:]
    assert without_times(two_lines) == without_times(one_lines)
    return runs[0], runs[1]


# --- 2. A newline in an input's name -------------------------------------------------------------


def test_a_newline_in_an_input_name_loads_that_file_and_no_other(vb, tmp_path):
    # The worker read 'in/x' and 'victim.blend' (from the working folder): it limited and saved a file nobody named.
    victim = saved_tube(vb, tmp_path / "victim.blend")
    victim_bytes = victim.read_bytes()
    folder = tmp_path / "in"
    odd = folder / "x\nvictim.blend"

    def inputs():
        shutil.rmtree(folder, ignore_errors=True)
        saved_tube(vb, odd, name="Odd")
        saved_tube(vb, folder / "plain.blend")

    one, two = one_and_two(tmp_path, "limit", "--max-influences", "2", "--save", "in", before_each=inputs)
    for code, lines, err in (one, two):
        assert code == 0
        assert "vblend: in/x\\nvictim.blend: passed in" in err  # the human line names it on one line too
        assert [line["file"] for line in lines] == [str(Path("in") / "plain.blend"), str(Path("in") / odd.name)]
        assert [line["objects"][0]["object"] for line in lines] == ["Tube", "Odd"]
        assert all(line["saved"] for line in lines)
    assert victim.read_bytes() == victim_bytes
    assert not (tmp_path / "victim.blend1").exists()


# --- 3. ':' in an input's folder -----------------------------------------------------------------


def test_an_input_in_a_folder_with_a_colon_is_never_an_output(vb, tmp_path):
    # The protected list went to the workers joined on ':', so 'd:1/X_b.glb' was no input there and was overwritten.
    folder = tmp_path / "d:1"
    saved_tube(vb, folder / "b.blend", name="X")
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name="Y", bone_count=2, max_influences=2)
    bpy.ops.export_scene.gltf(filepath=str(folder / "X_b.glb"), export_format="GLB")
    bpy.ops.wm.read_homefile(use_empty=True)
    glb = (folder / "X_b.glb").read_bytes()

    def clean():
        for made in folder.glob("*_X_b.glb"):
            made.unlink()

    one, _two = one_and_two(
        tmp_path, "bake,export", "--frames", "1:2", "--output", "d:1/{object}_{stem}.glb", "--overwrite", "d:1",
        before_each=clean,
    )
    code, lines, _err = one
    assert code == 2
    by_file = {Path(line["file"]).name: line for line in lines}
    assert by_file["b.blend"]["exit_code"] == 2
    assert "an input or the --json file of this run" in by_file["b.blend"]["error"]
    assert (folder / "X_b.glb").read_bytes() == glb


# --- 4. Two files filling one output path --------------------------------------------------------


def test_two_files_filling_one_output_path_are_refused_as_one_process_refuses(vb, tmp_path):
    # 'a_b.blend' (object 'c') and 'a.blend' (object 'b_c') both fill out/{stem}_{object}.npz as out/a_b_c.npz.
    inputs = tmp_path / "in"
    first = saved_tube(vb, inputs / "a_b.blend", name="c")
    second = saved_tube(vb, inputs / "a.blend", name="b_c")
    out = tmp_path / "out"
    out.mkdir()

    def clean():
        for made in out.iterdir():
            made.unlink()

    one, _two = one_and_two(
        tmp_path, "bake,export", "--frames", "1:2", "--output", str(out / "{stem}_{object}.npz"), "--overwrite",
        str(first), str(second), before_each=clean,
    )
    code, lines, _err = one
    assert code == 2
    assert [line["exit_code"] for line in lines] == [0, 2]
    assert lines[1]["error"].startswith(
        f"'{out / 'a_b_c.npz'}' would be written twice in one run (already by 'c' of '{first}')"
    )
    assert [p.name for p in out.iterdir()] == ["a_b_c.npz"]


@pytest.mark.parametrize("template", ["{object}.npz", "{stem}.npz"])
def test_inputs_of_one_name_in_two_folders_get_the_refusals_of_one_process(vb, tmp_path, template):
    # --jobs refused these as a usage error before any file ran; one process runs the first and refuses the second.
    first = saved_tube(vb, tmp_path / "a" / "hero.blend")
    second = saved_tube(vb, tmp_path / "b" / "hero.blend")
    out = tmp_path / "out"
    out.mkdir()

    def clean():
        for made in out.iterdir():
            made.unlink()

    one, _two = one_and_two(
        tmp_path, "bake,export", "--frames", "1:2", "--output", str(out / template), "--save-as", str(out / "{stem}.blend"),
        str(first), str(second), before_each=clean,
    )
    code, lines, _err = one
    assert code == 2 and [line["exit_code"] for line in lines] == [0, 2]
    assert "would be written twice in one run" in lines[1]["error"]
    assert lines[0]["saved_as"] == str(out / "hero.blend") and lines[1]["saved_as"] is None


def test_one_output_file_through_a_symlinked_folder_is_refused_the_second_time(vb, tmp_path):
    # out/a.npz and link/a.npz (link -> out) are one file: the second export replaced the first unnoticed.
    first = saved_tube(vb, tmp_path / "in" / "a.blend")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink("out", tmp_path / "link")

    def clean():
        for made in out.iterdir():
            made.unlink()

    one, _two = one_and_two(
        tmp_path, "bake,export", "--frames", "1:2", "--output", "out/{stem}.npz", "--output", "link/{stem}.npz",
        "--overwrite", str(first), str(saved_tube(vb, tmp_path / "in" / "b.blend")), before_each=clean,
    )
    code, lines, _err = one
    assert code == 2 and [line["exit_code"] for line in lines] == [2, 2]
    assert lines[0]["error"].startswith(f"'{tmp_path / 'link' / 'a.npz'}' would be written twice in one run")


# --- 5. One file named twice ---------------------------------------------------------------------


@pytest.mark.parametrize("second", ["same", "symlink", "hardlink", "dotdot", "folder"])
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_one_file_named_twice_is_a_usage_error_naming_both(vb, cli, tmp_path, capsys, monkeypatch, second, jobs):
    # Run and saved twice, both lines said saved: true and a.blend1 no longer held the original.
    monkeypatch.chdir(tmp_path)
    original = saved_tube(vb, tmp_path / "a.blend").read_bytes()
    (tmp_path / "x").mkdir()
    if second == "symlink":
        os.symlink("a.blend", "link.blend")
    if second == "hardlink":
        os.link("a.blend", "hard.blend")
    arguments = {
        "same": ["a.blend", "a.blend"],
        "symlink": ["a.blend", "link.blend"],
        "hardlink": ["hard.blend", "a.blend"],
        "dotdot": ["a.blend", "./x/../a.blend"],
        "folder": [".", "a.blend"],
    }[second]
    lines = tmp_path / "lines.jsonl"
    argv = ["limit", "--max-influences", "2", "--save", "--jobs", jobs, "--json", str(lines), *arguments]
    assert cli.main(argv, worker_command=NEVER) == 2
    err = capsys.readouterr().err
    named = arguments if second != "folder" else [os.path.join(".", "a.blend"), "a.blend"]
    assert f"'{named[0]}' and '{named[1]}' are the same file, named twice" in err, err
    assert (tmp_path / "a.blend").read_bytes() == original
    assert not (tmp_path / "a.blend1").exists() and not lines.exists()


def test_two_files_with_one_content_are_still_two_files(vb, cli, tmp_path):
    # A copy is another file (its own --save, its own backup): only one file named twice is refused.
    first = saved_tube(vb, tmp_path / "a.blend")
    copy = tmp_path / "copy.blend"
    shutil.copyfile(first, copy)
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--json", str(lines), str(first), str(copy)]) == 0
    assert len(lines.read_text().splitlines()) == 2


# --- 17. A FILE equal to an option's value -------------------------------------------------------


def test_a_file_named_like_an_option_value_stays_in_the_workers_command_line(vb, tmp_path):
    # verify --object Body ... Body: the worker argv lost '--object Body''s value and both files ended with exit 3.
    for name in ("r1", "r2"):
        saved_tube(vb, tmp_path / "Body" / f"{name}.blend", name="Body")
    one, _two = one_and_two(tmp_path, "verify", "--object", "Body", "--tolerance", "1e-4", "Body")
    code, lines, _err = one
    assert code == 0 and [line["passed"] for line in lines] == [True, True]
    assert [line["objects"][0]["object"] for line in lines] == ["Body", "Body"]


def test_the_worker_command_line_is_the_users_with_worker_after_the_verb(cli):
    argv = ["verify", "--object", "Body", "--tolerance", "1e-4", "Body", "--jobs", "2", "--json", "x.jsonl", "--", "Body"]
    assert cli.jobs.worker_argv(argv) == ["verify", "--worker", *argv[1:]]


# --- 19. An object name that is not UTF-8 --------------------------------------------------------


def _not_utf8_named(vb, path: Path) -> Path:
    """A tube whose object 'Body' is named b'\\xff\\xfeod' in the file (the mesh keeps 'Body')."""
    saved_tube(vb, path, name="Body", compress=False)
    data = path.read_bytes()
    assert data.count(b"OBBody\0") == 1
    path.write_bytes(data.replace(b"OBBody\0", b"OB\xff\xfeod\0"))
    return path


@pytest.mark.parametrize(
    "verb", [["verify"], ["limit", "--max-influences", "2"], ["palette"], ["bake", "--frames", "1:2"], ["export"]]
)
def test_an_object_name_that_is_not_utf8_is_named_and_the_batch_goes_on(vb, tmp_path, verb):
    # UnicodeDecodeError in the runner, exit 3, for every verb.
    bad = _not_utf8_named(vb, tmp_path / "bad.blend")
    good = saved_tube(vb, tmp_path / "good.blend")
    extra = ["--output", str(tmp_path / "{stem}_{object}.npz")] if verb == ["export"] else []
    one, _two = one_and_two(tmp_path, *verb, *extra, str(bad), str(good))
    code, lines, _err = one
    assert [line["file"] for line in lines] == [str(bad), str(good)]
    assert code == 2 and lines[0]["exit_code"] == 2
    assert lines[0]["error"].startswith("Object '\ufffd\ufffdod' has a name that is not valid UTF-8")
    assert lines[1]["exit_code"] in (0, 2) and "UTF-8" not in (lines[1]["error"] or "")
    if verb != ["export"]:  # (the export of an unbaked tube is refused by its own check)
        assert lines[1]["exit_code"] == 0


@pytest.mark.parametrize(
    ("patch", "named"),
    [
        ((b"Bone.001\0", b"\xffone.001\0"), "Bone '\ufffdone.001' of Armature 'TubeRig'"),
        ((b"METube\0", b"ME\xffube\0"), "Mesh '\ufffdube'"),  # read back by --save-as, and by the glTF exporter
    ],
)
def test_a_bone_or_mesh_name_that_is_not_utf8_is_named_before_anything_runs(vb, tmp_path, patch, named):
    path = saved_tube(vb, tmp_path / "odd.blend", compress=False)
    data = path.read_bytes()
    assert patch[0] in data
    path.write_bytes(data.replace(*patch))
    good = saved_tube(vb, tmp_path / "good.blend")
    out = tmp_path / "out"
    out.mkdir()

    def clean():
        for made in out.iterdir():
            made.unlink()

    one, _two = one_and_two(
        tmp_path, "limit", "--max-influences", "2", "--save-as", str(out / "{stem}.blend"), str(path), str(good),
        before_each=clean,
    )
    code, lines, _err = one
    assert code == 2 and [line["exit_code"] for line in lines] == [2, 0]
    assert lines[0]["error"].startswith(f"{named} has a name that is not valid UTF-8"), lines[0]["error"]
    assert sorted(p.name for p in out.iterdir()) == ["good.blend"]


# --- 20. --json into a FIFO ----------------------------------------------------------------------


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_json_into_a_fifo_nobody_reads_is_a_usage_error(vb, cli, tmp_path, capsys, jobs):
    fifo = tmp_path / "lines.fifo"
    os.mkfifo(fifo)
    files = [str(saved_tube(vb, tmp_path / f"{name}.blend")) for name in ("a", "b")]
    assert cli.main(["verify", "--jobs", jobs, "--json", str(fifo), *files], worker_command=NEVER) == 2
    err = capsys.readouterr().err
    assert f"--json: '{fifo}' is a FIFO (named pipe) that no process is reading" in err, err


def _read_one_line_then_leave(fd: int, got: list) -> None:
    """A FIFO's reader that reads up to the first newline, a byte at a time, and closes its end."""
    data = b""
    while not data.endswith(b"\n"):
        select.select([fd], [], [])
        byte = os.read(fd, 1)
        if not byte:
            break
        data += byte
    got.append(data)
    os.close(fd)


def test_a_fifo_whose_reader_leaves_is_said_once_and_exits_2(vb, cli, tmp_path, capsys, monkeypatch):
    # vblend opened the FIFO read-write: it was a reader itself, never got EPIPE and, its buffer full, hung.
    fifo = tmp_path / "lines.fifo"
    os.mkfifo(fifo)
    files = [str(saved_tube(vb, tmp_path / f"{name}.blend")) for name in ("a", "b", "c")]
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    got: list = []
    thread = threading.Thread(target=_read_one_line_then_leave, args=(reader, got))
    process_file, calls = cli.process_file, []

    def after_the_first_line_is_read(run, path):
        calls.append(path)
        if len(calls) == 2:
            thread.join(timeout=300)  # the reader has the first line and is gone
        return process_file(run, path)

    monkeypatch.setattr(cli, "process_file", after_the_first_line_is_read)
    thread.start()
    assert cli.main(["verify", "--json", str(fifo), *files]) == 2
    assert not thread.is_alive()
    (first,) = [json.loads(line) for line in got]
    assert first["file"] == files[0]
    err = capsys.readouterr().err
    assert err.count(f"--json: cannot write to '{fifo}': Broken pipe; the remaining files still run") == 1, err


def test_a_fifo_whose_reader_leaves_with_jobs_2_exits_2(vb, cli, tmp_path, capsys, monkeypatch):
    # The parent writes the lines: the second waits until the reader has the first and is gone (a pipe's
    # buffer would otherwise take every line before the reader leaves, and no write would fail).
    fifo = tmp_path / "lines.fifo"
    os.mkfifo(fifo)
    files = [str(saved_tube(vb, tmp_path / f"{name}.blend")) for name in ("a", "b", "c", "d")]
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    got: list = []
    thread = threading.Thread(target=_read_one_line_then_leave, args=(reader, got))
    write, written = cli.output.JsonLines.write, []

    def after_the_reader_left(self, line):
        written.append(line)
        if len(written) == 2:
            thread.join(timeout=300)
        return write(self, line)

    monkeypatch.setattr(cli.output.JsonLines, "write", after_the_reader_left)
    thread.start()
    env = {name: value for name, value in subprocess_env().items() if os.environ.get(name) != value}
    code = cli.main(
        ["verify", "--jobs", "2", "--json", str(fifo), *files],
        worker_command=vblend_command(),
        worker_env={**env, "BLENDER_USER_RESOURCES": None},
    )
    assert code == 2
    assert not thread.is_alive()
    err = capsys.readouterr().err
    assert err.count(f"--json: cannot write to '{fifo}': Broken pipe") == 1, err[-3000:]
    assert "Traceback" not in err
    assert json.loads(got[0])["file"] == files[0]


# --- The parent's answers to claims, with stand-in workers speaking the protocol -----------------

# For each {"file": PATH}: sleep (SLOW seconds if 'slow' is in PATH), claim 'out.npz', then answer the line
# {"file": PATH, "taken_by": ...}; at the end of its input (an unanswered claim), a line saying so, as the
# real worker's stopped line.
CLAIMING_WORKER = """import json, sys, time
for text in sys.stdin:
    path = json.loads(text).get("file")
    if path is None:
        continue
    time.sleep({slow} if "slow" in path else 0)
    print(json.dumps({{"claim": "out.npz", "by": path}}), flush=True)
    answer = sys.stdin.readline()
    if not answer:
        print(json.dumps({{"line": {{"file": path, "error": "no answer"}}}}), flush=True)
        sys.exit(0)
    print(json.dumps({{"line": {{"file": path, "taken_by": json.loads(answer)["taken_by"]}}}}), flush=True)
"""


def _failed(path, reason):
    return {"file": path, "error": reason}


def test_a_claim_is_answered_in_input_order_whichever_worker_asks_first(cli):
    # fast1 asks for out.npz first, but slow0 comes first in the batch: slow0 gets it, as with one process.
    worker = [sys.executable, "-c", CLAIMING_WORKER.format(slow="1")]
    paths = ["slow0", "fast1", "fast2"]
    lines = []
    cli.jobs.run_in_workers(
        worker, {}, paths, 2, _failed, lambda index, line: lines.append(line), lambda *_: None, lambda *_: None
    )
    assert lines == [
        {"file": "slow0", "taken_by": None},
        {"file": "fast1", "taken_by": "slow0"},
        {"file": "fast2", "taken_by": "slow0"},
    ]


def test_a_signal_while_a_worker_waits_for_its_claim_stops_it_too(cli):
    # fast1 waits for slow0's line to learn whether out.npz is free; a signal then must neither hang nor
    # leave fast1 without its stopped line.
    worker = [sys.executable, "-c", CLAIMING_WORKER.format(slow="60")]
    paths = ["slow0", "fast1", "slow2"]
    lines = []

    def interrupt(_signum, _frame):
        raise cli.output.Interrupted(signal.SIGTERM)

    before = set(threading.enumerate())
    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 2.0)
    try:
        with pytest.raises(cli.output.Interrupted):
            cli.jobs.run_in_workers(
                worker, {}, paths, 2, _failed, lambda index, line: lines.append((index, line)), lambda *_: None,
                lambda path, error: {"file": path, "error": f"stopped by {error.signum}"},
            )
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    stopped = f"stopped by {signal.SIGTERM}"
    assert lines == [(0, {"file": "slow0", "error": stopped}), (1, {"file": "fast1", "error": stopped})]
    assert set(threading.enumerate()) == before
