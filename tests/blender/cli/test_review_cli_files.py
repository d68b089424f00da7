"""Review R1 of the command line and file safety (issue 26 items 1-7, 15-20, issue 27 item 1): what an
adversarial rerun found beyond the issue's probes, each case run against real Blender.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import bpy
import pytest
from cli_lines import validate_cli_line
from scene_tools import subprocess_env, vblend_command


def _saved_tube(vb, path: Path, name: str = "Tube") -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=3, max_influences=3)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def _vblend(cwd: Path, *argv: str) -> tuple[int, list[dict], str]:
    """(exit code, JSON lines, stderr) of one command line run in ``cwd`` with --json -."""
    run = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, env=subprocess_env(), cwd=cwd, timeout=600, check=False
    )
    stderr = run.stderr.decode("utf-8", "replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [validate_cli_line(json.loads(row)) for row in run.stdout.decode("utf-8").splitlines() if row.strip()]
    return run.returncode, lines, stderr


def _ours(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".vblend-tmp-"))


# --- A failed final rename leaves the backups as they were ----------------------------------------


def test_a_save_whose_final_rename_fails_keeps_the_earlier_backup(vb, tmp_path, monkeypatch):
    """--save's .blend1 was made (the older backup replaced) before the new file took the name; when that rename
    failed (EBUSY: the target a mount point; EPERM), the file was 'unchanged' but its earlier backup was gone."""
    files = vb.operators.files
    target = tmp_path / "hero.blend"
    target.write_bytes(b"current")
    (tmp_path / "hero.blend1").write_bytes(b"older backup")
    real_replace = os.replace

    def busy_target(src, dst, **kwargs):
        if os.path.basename(os.fspath(dst)) == target.name:  # (a path, or a name in the folder's descriptor)
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY), str(dst))
        return real_replace(src, dst, **kwargs)

    monkeypatch.setattr(os, "replace", busy_target)
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="busy"):
        files.write_via(str(target), lambda temp: Path(temp).write_bytes(b"new"), backup=1)
    monkeypatch.undo()
    assert target.read_bytes() == b"current"
    assert (tmp_path / "hero.blend1").read_bytes() == b"older backup"
    assert _ours(tmp_path) == []
    # And when the rename works, the backup is the file it replaced.
    files.write_via(str(target), lambda temp: Path(temp).write_bytes(b"new"), backup=1)
    assert target.read_bytes() == b"new" and (tmp_path / "hero.blend1").read_bytes() == b"current"
    assert _ours(tmp_path) == []


def _bind_mount(source: Path, onto: Path) -> bool:
    return subprocess.run(["mount", "--bind", str(source), str(onto)], capture_output=True, check=False).returncode == 0


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_save_over_a_mount_point_is_refused_and_keeps_the_earlier_backup(vb, tmp_path, jobs):
    hero = _saved_tube(vb, tmp_path / "hero.blend")
    other = _saved_tube(vb, tmp_path / "other.blend")
    backup = tmp_path / "hero.blend1"
    backup.write_bytes(b"older backup")
    if not _bind_mount(other, hero):
        pytest.skip("cannot bind-mount here (needs root)")
    try:
        code, lines, _stderr = _vblend(tmp_path, "limit", "--max-influences", "2", "--save", "hero.blend", "--jobs", jobs)
    finally:
        subprocess.run(["umount", str(hero)], check=True)
    assert code == 2 and lines[0]["saved"] is False and "busy" in lines[0]["error"]
    assert backup.read_bytes() == b"older backup"
    assert _ours(tmp_path) == []


# --- The target's folder swapped for a link while the file is produced ---------------------------


def test_a_folder_swapped_for_a_link_mid_write_does_not_redirect_the_file(vb, tmp_path):
    """The output folder renamed away and a link to another folder (an input's) put at its name while the
    exporter writes: the file goes where the folder went, never through the link."""
    files = vb.operators.files
    out = tmp_path / "out"
    out.mkdir()
    elsewhere = tmp_path / "inputs"
    elsewhere.mkdir()
    (elsewhere / "hero.glb").write_bytes(b"an input")
    moved = tmp_path / "out.moved"

    def produce(temp):
        Path(temp).write_bytes(b"new")
        os.rename(out, moved)
        os.symlink(elsewhere, out)

    try:
        files.write_via(str(out / "hero.glb"), produce)
    except vb.vblend_addon.errors.OutputPathError:
        pass  # refusing is fine too
    assert (elsewhere / "hero.glb").read_bytes() == b"an input"
    assert _ours(elsewhere) == [] and _ours(moved) == []


# --- One output folder by two paths that are not links ------------------------------------------


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_one_output_through_a_bind_mounted_folder_is_refused_the_second_time(vb, tmp_path, jobs):
    """out2 a bind mount of out: out/a.npz and out2/a.npz are one file (the real paths differ), so the second
    write replaced the first, both reported as exported."""
    _saved_tube(vb, tmp_path / "a.blend")
    _saved_tube(vb, tmp_path / "b.blend")
    (tmp_path / "out").mkdir()
    (tmp_path / "out2").mkdir()
    if not _bind_mount(tmp_path / "out", tmp_path / "out2"):
        pytest.skip("cannot bind-mount here (needs root)")
    try:
        code, lines, _stderr = _vblend(
            tmp_path, "bake,export", "--frames", "1:2", "--format", "NPZ", "--output", "out/{stem}.npz",
            "--output", "out2/{stem}.npz", "--overwrite", "a.blend", "b.blend", "--jobs", jobs,
        )
    finally:
        subprocess.run(["umount", str(tmp_path / "out2")], check=True)
    assert code == 2
    assert [line["exit_code"] for line in lines] == [2, 2]
    assert all("would be written twice" in line["error"] for line in lines), lines


# --- Names of files that are not UTF-8, with a carriage return or U+2028, in the JSON lines ----------------


def _strict_text_lines(data: bytes) -> list[dict]:
    """JSON lines read strictly: UTF-8, and no lone surrogate ('\\udcff' is no character; strict readers refuse it)."""
    lines = [json.loads(row) for row in data.decode("utf-8").splitlines() if row.strip()]
    json.dumps(lines, ensure_ascii=False).encode("utf-8")  # UnicodeEncodeError on a lone surrogate
    return [validate_cli_line(line) for line in lines]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_input_names_not_utf8_or_with_line_separators_give_strict_lines(vb, tmp_path, jobs):
    folder = tmp_path / "in"
    source = _saved_tube(vb, tmp_path / "source.blend")
    names = [b"bad\xff.blend", b"cr\r.blend", "ls\u2028x.blend".encode(), b"L" * 200 + b".blend"]
    folder.mkdir()
    for name in names:
        Path(os.fsdecode(bytes(folder)) + "/" + os.fsdecode(name)).write_bytes(source.read_bytes())
    run = subprocess.run(
        vblend_command("limit", "--max-influences", "2", "--save", "in", "--jobs", jobs, "--json", "-"),
        capture_output=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False,
    )
    assert run.returncode == 0, run.stderr.decode("utf-8", "replace")[-2000:]
    lines = _strict_text_lines(run.stdout)
    assert sorted(line["file"] for line in lines) == sorted(
        "in/" + name.decode("utf-8", "replace") for name in names
    )
    assert all(line["saved"] for line in lines)
    for name in names:  # each file was saved under its own name (its backup beside it), no other
        assert os.path.exists(bytes(folder) + b"/" + name + b"1")


# --- A UV map or attribute name that is not UTF-8 -------------------------------------------------


def _patched_tube(vb, path: Path, add, marker: bytes) -> Path:
    """A tube saved with ``add(mesh)`` run, then ``marker``'s last two bytes patched to b'\\xff\\xfe' in the file."""
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    add(obj.data)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    data = path.read_bytes()
    assert marker in data
    path.write_bytes(data.replace(marker, marker[:-2] + b"\xff\xfe"))
    return path


@pytest.mark.parametrize(
    ("add", "named"),
    [
        (lambda mesh: mesh.uv_layers.new(name="UVMapXQ"), "Float2Attribute 'UVMap\ufffd\ufffd' of Mesh"),
        (lambda mesh: mesh.attributes.new("AttrXQ", "FLOAT", "POINT"), "FloatAttribute 'Attr\ufffd\ufffd' of Mesh"),
    ],
    ids=["uv_map", "attribute"],
)
def test_a_uv_map_or_attribute_name_that_is_not_utf8_is_named_before_anything_runs(vb, tmp_path, add, named):
    """Such a name made Limit fail after the bake had run, with 'A name in this file is not valid UTF-8' and
    nothing to say which; it is named, with its mesh, before any verb runs, as an object's or a bone's is."""
    marker = b"UVMapXQ" if "UVMap" in named else b"AttrXQ"
    _patched_tube(vb, tmp_path / "odd.blend", add, marker)
    _saved_tube(vb, tmp_path / "good.blend")
    out = tmp_path / "out"
    out.mkdir()
    runs = []
    for jobs in ("1", "2"):
        for made in out.iterdir():
            made.unlink()
        code, lines, stderr = _vblend(
            tmp_path, "bake,limit,export", "--frames", "1:2", "--max-influences", "2", "--output", "out/{stem}.glb",
            "--save-as", "out/{stem}.blend", "odd.blend", "good.blend", "--jobs", jobs,
        )
        assert code == 2 and [line["exit_code"] for line in lines] == [2, 0], stderr[-2000:]
        assert lines[0]["error"].startswith(f"{named} 'Tube' has a name that is not valid UTF-8"), lines[0]["error"]
        assert all(step["status"] == "not run" for step in lines[0]["steps"])
        assert sorted(p.name for p in out.iterdir()) == ["good.blend", "good.glb"]
        runs.append([line["error"] for line in lines])
    assert runs[0] == runs[1]


# --- A worker that dies while its claim waits for an earlier file ---------------------------------

# For each {"file": PATH}: 'slow' sleeps a second, then claims; 'dies' claims and exits at once, unanswered;
# the others claim and answer their line with what the claim said.
DYING_WORKER = """import json, os, sys, time
for text in sys.stdin:
    path = json.loads(text).get("file")
    if path is None:
        continue
    if "slow" in path:
        time.sleep(1)
    print(json.dumps({"claim": path + ".npz", "by": path}), flush=True)
    if "dies" in path:
        os._exit(9)
    answer = sys.stdin.readline()
    print(json.dumps({"line": {"file": path, "taken_by": json.loads(answer)["taken_by"]}}), flush=True)
"""


def test_a_worker_that_dies_holding_a_claim_fails_its_file_and_the_batch_goes_on(cli):
    """The parent answered the dead worker's claim (once the earlier file had its line), the answer could not be
    sent, and that file never got a line: every later file's claim waited for it, and the batch hung."""
    import threading

    worker = [sys.executable, "-c", DYING_WORKER]
    paths = ["slow0", "dies1", "after2", "after3"]
    lines = []

    def run():
        cli.jobs.run_in_workers(
            worker, {}, paths, 2, lambda path, reason: {"file": path, "error": reason},
            lambda index, line: lines.append(line), lambda *_: None, lambda *_: None,
        )

    batch = threading.Thread(target=run, daemon=True)
    batch.start()
    batch.join(120)  # (a guard: the batch takes about a second; before the fix it never ended)
    assert not batch.is_alive(), "the batch hung"
    assert [line["file"] for line in lines] == paths
    assert lines[0] == {"file": "slow0", "taken_by": None}
    assert "worker process ended" in lines[1]["error"]
    assert lines[2:] == [{"file": "after2", "taken_by": None}, {"file": "after3", "taken_by": None}]


# --- Limit on a mesh disabled in viewports ---------------------------------------------------------


def _max_influences(obj) -> int:
    return max(sum(1 for g in v.groups if g.weight > 0) for v in obj.data.vertices)


@pytest.mark.parametrize("hidden_by", ["object", "collection"])
def test_limit_of_a_mesh_disabled_in_viewports_rewrites_its_groups(vb, tmp_path, hidden_by):
    """A batch limits every deformed mesh; one disabled in viewports (its monitor icon, or its collection's) ended
    in exit 3: Sort Vertex Groups refused it mid-rewrite, and the rollback failed the same way."""
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    obj.vertex_groups.new(name="Extra")  # last, and not rewritten: the rewritten groups must be sorted back before it
    order, name = [g.name for g in obj.vertex_groups], obj.name
    assert _max_influences(obj) == 3
    if hidden_by == "object":
        obj.hide_viewport = True
    else:
        collection = bpy.data.collections.new("Hidden")
        bpy.context.scene.collection.children.link(collection)
        for owner in obj.users_collection:
            owner.objects.unlink(obj)
        collection.objects.link(obj)
        collection.hide_viewport = True
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "hidden.blend"))
    _saved_tube(vb, tmp_path / "other.blend")
    for jobs in ("1", "2"):
        out = tmp_path / f"out{jobs}"
        out.mkdir()
        code, lines, stderr = _vblend(
            tmp_path, "limit", "--max-influences", "2", "--save-as", f"{out.name}/{{stem}}.blend", "hidden.blend",
            "other.blend", "--jobs", jobs,
        )
        assert code == 0 and [line["exit_code"] for line in lines] == [0, 0], stderr[-3000:]
        bpy.ops.wm.open_mainfile(filepath=str(out / "hidden.blend"))
        saved = bpy.data.objects[name]
        assert _max_influences(saved) == 2
        assert [g.name for g in saved.vertex_groups] == order
        assert saved.hide_viewport == (hidden_by == "object")


def test_ctrl_c_between_the_new_file_and_its_backup_keeps_the_previous_version(vb, tmp_path, monkeypatch, request):
    """--save's previous file becomes .blend1 after the new one took the name; a SIGINT between the two
    renames removed it with the private folder (the file then had neither the previous version nor its backup)."""
    from held_signals import ctrl_c_raises_until_the_end_of, interrupt_now

    files = vb.operators.files
    target = tmp_path / "hero.blend"
    target.write_bytes(b"previous")
    (tmp_path / "hero.blend1").write_bytes(b"older")
    real_rotate = files._rotate_backups

    def interrupted_rotate(private, versions):
        interrupt_now()  # raises at once, unless held (held_signals.py waits for a late thread)
        real_rotate(private, versions)

    monkeypatch.setattr(files, "_rotate_backups", interrupted_rotate)
    ctrl_c_raises_until_the_end_of(request)
    with pytest.raises(KeyboardInterrupt):
        files.write_via(str(target), lambda temp: Path(temp).write_bytes(b"new"), backup=1)
    assert target.read_bytes() == b"new"
    assert (tmp_path / "hero.blend1").read_bytes() == b"previous"
    assert _ours(tmp_path) == []


# --- --save-as into a folder reached through a symlink keeps linked data --------------------------


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_save_as_through_a_symlinked_folder_remaps_paths_for_the_path_given(vb, tmp_path, jobs):
    """out -> deep/er/out: Blender rebases // paths on the folder of the path it is given, and reopening
    out/a.blend resolves them from out/; they were rebased on the link's target, so the library was missing."""
    from test_file_safety_issue26 import _blend_with_linked_data

    src = tmp_path / "src"
    src.mkdir()
    source = _blend_with_linked_data(vb, src, "a")
    real = tmp_path / "deep" / "er" / f"out{jobs}"
    real.mkdir(parents=True)
    out = tmp_path / f"out{jobs}"
    out.symlink_to(real, target_is_directory=True)
    _blend_with_linked_data(vb, src, "b")
    code, lines, stderr = _vblend(
        tmp_path, "limit", "--save-as", f"{out.name}/{{stem}}.blend", str(source), str(src / "b.blend"), "--jobs", jobs
    )
    assert code == 0, stderr[-2000:]
    assert [line["saved_as"] for line in lines] == [str(out / "a.blend"), str(out / "b.blend")]
    # Blender reads the library back from out/ as it would after its own Save As there (its paths are lexical:
    # out/../src, not deep/er/src, so os.path.exists says nothing here).
    bpy.ops.wm.open_mainfile(filepath=str(out / "a.blend"), load_ui=False, use_scripts=False)
    assert [(lib.filepath, getattr(lib, "is_missing", False)) for lib in bpy.data.libraries] == [("//../src/lib.blend", False)]
    assert bpy.data.objects["LibCube"].data is not None
    assert [image.filepath for image in bpy.data.images] == ["//../src/tex.png"]
    bpy.ops.wm.read_homefile(use_empty=True)
    assert _ours(real) == []


# --- The signal a --jobs batch was stopped by names its files' lines -------------------------------

# For each {"file": PATH}: sleeps; on SIGTERM (the parent ending it) writes the stopped line a real worker writes.
TERMINATED_WORKER = """import json, signal, sys, time
path = None
def stopped(signum, frame):
    print(json.dumps({"line": {"file": path, "error": "interrupted by SIGTERM"}}), flush=True)
    sys.exit(128 + signum)
signal.signal(signal.SIGTERM, stopped)
for text in sys.stdin:
    path = json.loads(text).get("file")
    if path is not None:
        open(sys.argv[1] + "/" + path, "w").close()  # it has its file
        time.sleep(60)
"""


def test_a_batch_stopped_by_ctrl_c_names_sigint_in_every_stopped_line(cli, tmp_path):
    """Ctrl-C (SIGINT) to the parent: it ends its workers with SIGTERM, and a worker's own stopped line said
    'interrupted by SIGTERM', exit 143, beside the parent's 'SIGINT', 130, for a file waiting for its claim;
    one process says SIGINT. The parent's signal names each file under way."""
    import signal
    import threading

    worker = [sys.executable, "-c", TERMINATED_WORKER, str(tmp_path)]
    lines = []

    def interrupt(_signum, _frame):
        if (tmp_path / "f0").exists() and (tmp_path / "f1").exists():  # Ctrl-C once both workers have their file
            raise cli.output.Interrupted(signal.SIGINT)

    before = set(threading.enumerate())
    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 0.2, 0.2)
    try:
        with pytest.raises(cli.output.Interrupted):
            cli.jobs.run_in_workers(
                worker, {}, ["f0", "f1"], 2, lambda path, reason: {"file": path, "error": reason},
                lambda index, line: lines.append(line), lambda *_: None,
                lambda path, error: {"file": path, "error": f"interrupted by {signal.Signals(error.signum).name}"},
            )
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert lines == [{"file": "f0", "error": "interrupted by SIGINT"}, {"file": "f1", "error": "interrupted by SIGINT"}]
    assert set(threading.enumerate()) == before


# --- A save cut short by a file-size limit says so ---------------------------------------------------


def test_a_save_cut_short_by_a_file_size_limit_says_so(vb, tmp_path):
    """Blender's message for EFBIG (and a full disk) is 'No such file or directory' (bpy 5.0.1): the limit is
    added to it, as a fact. The file on disk is unchanged."""
    import resource

    hero = _saved_tube(vb, tmp_path / "hero.blend")
    before = hero.read_bytes()
    assert _vblend(tmp_path, "verify", "hero.blend")[0] == 0  # (the extension cache is built before the limit)
    limit = len(before) // 2

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    run = subprocess.run(
        vblend_command("limit", "--max-influences", "2", "--save", "hero.blend", "--json", "-"), capture_output=True,
        env=subprocess_env(), cwd=tmp_path, timeout=600, check=False, preexec_fn=limited,
    )
    line = validate_cli_line(json.loads(run.stdout.decode("utf-8").splitlines()[0]))
    assert run.returncode == 2 and line["saved"] is False
    assert f"this process may write files of at most {limit} bytes (ulimit -f)" in line["error"], line["error"]
    assert hero.read_bytes() == before and _ours(tmp_path) == []
