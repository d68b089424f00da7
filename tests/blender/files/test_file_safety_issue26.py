"""Issue 26, the file-safety items: a link planted at a temporary name (1), --save-as and linked data (7),
--save after a failed step (15), --save of a file from an older Blender (16), an append-only folder (18).

Each CLI case runs in one process and with ``--jobs 2``, which must give the same lines.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import subprocess
import tempfile
from pathlib import Path

import bpy
import pytest
from cli_lines import validate_cli_line
from scene_tools import make_active, subprocess_env, vblend_command

TEMP_PREFIX = ".vblend-tmp-"


def _saved_tube(vb, path: Path, compress: bool = False) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=compress)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def _lines(text: str) -> list[dict]:
    return [validate_cli_line(json.loads(row)) for row in text.splitlines() if row.startswith('{"schema"')]


def _in_process(cli, tmp_path: Path, *argv: str) -> tuple[int, list[dict]]:
    lines = tmp_path / "lines.jsonl"
    lines.unlink(missing_ok=True)
    code = cli.main([*argv, "--json", str(lines)])
    return code, _lines(lines.read_text()) if lines.exists() else []


def _child(cwd: Path, *argv: str) -> tuple[int, list[dict], str]:
    run = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, text=True, env=subprocess_env(), cwd=cwd, timeout=600,
        check=False,
    )
    return run.returncode, _lines(run.stdout), run.stderr


def _comparable(lines: list[dict]) -> list[dict]:
    """The lines without their times (the only thing --jobs may change)."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k not in ("seconds", "elapsed_seconds")}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value

    return strip(lines)


def _ours(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TEMP_PREFIX) or p.name.endswith("@"))


# --- 1. A link planted at a temporary name ------------------------------------------------------


class _Attacker:
    """Another user of a shared output folder (mode 777, as a group-writable team share): may create, rename and
    remove entries in it, and sees every name created there (inotify), but cannot enter a folder of ours (mode 700).

    Before the producer writes, it puts a link to ``victim`` at every name it has seen created in the share
    (and at that name + '@', where Blender's save writes first), and swaps every temporary folder there for one
    of its own holding such links; after the producer, it replaces every temporary file there with a link.
    """

    def __init__(self, share: Path, victim: Path, monkeypatch):
        self.share, self.victim, self.seen, self.moved, self.swapped = share, victim, [], [], []
        for name in ("mkstemp", "mkdtemp"):
            real = getattr(tempfile, name)

            def watched(*args, _real=real, **kwargs):
                made = _real(*args, **kwargs)
                path = made[1] if isinstance(made, tuple) else made
                if os.path.dirname(os.path.abspath(path)) == str(self.share):  # only names in the share are seen
                    self.seen.append(path)
                return made

            monkeypatch.setattr(tempfile, name, watched)

    def _may_write_in(self, folder: str) -> bool:
        """Create, rename and remove entries there: a folder open to all, and not sticky."""
        mode = os.stat(folder).st_mode
        return bool(mode & stat.S_IWOTH) and not mode & stat.S_ISVTX

    def _plant(self, path: str) -> None:
        with contextlib.suppress(FileExistsError, FileNotFoundError):
            os.symlink(self.victim, path)

    def before(self, produced: str) -> None:
        for seen in self.seen:
            if os.path.isdir(seen) and not os.path.islink(seen) and self._may_write_in(os.path.dirname(seen)):
                moved = seen + "-moved"
                os.rename(seen, moved)  # the share is not sticky: anyone may rename anything in it
                self.moved.append(moved)
                os.mkdir(seen)
                os.chmod(seen, 0o777)
                self.swapped.append(os.path.basename(seen))
                for name in (os.path.basename(produced), os.path.basename(produced) + "@"):
                    self._plant(os.path.join(seen, name))
            elif not os.path.lexists(seen) and self._may_write_in(os.path.dirname(seen)):
                self._plant(seen)  # a name freed after it was created
                self._plant(seen + "@")

    def after(self) -> None:
        for entry in self.share.iterdir():
            if entry.name.startswith(TEMP_PREFIX) and entry.is_file() and not entry.is_symlink():
                entry.unlink()
                os.symlink(self.victim, entry)


@pytest.fixture
def attacked(vb, tmp_path, monkeypatch):
    """(share, victim, attacker): every write through files.write_via in ``share`` is attacked around its producer."""
    share = tmp_path / "share"
    share.mkdir()
    os.chmod(share, 0o777)
    victim = tmp_path / "private.txt"
    victim.write_bytes(b"private data")
    os.chmod(victim, 0o600)
    attacker = _Attacker(share, victim, monkeypatch)
    files = vb.operators.files
    real_write_via = files.write_via

    def attacked_write_via(path, produce, **options):
        def produce_attacked(temp):
            attacker.before(temp)
            produce(temp)
            attacker.after()

        return real_write_via(path, produce_attacked, **options)

    monkeypatch.setattr(files, "write_via", attacked_write_via)
    return share, victim, attacker


def _victim_untouched(victim: Path) -> None:
    assert victim.read_bytes() == b"private data"
    assert stat.S_IMODE(os.stat(victim).st_mode) == 0o600


def _no_leftover_of_ours(attacker: _Attacker) -> None:
    assert attacker.moved  # the attack ran
    assert [p for p in attacker.moved if os.path.lexists(p)] == []  # our private folder was found and removed
    assert set(_ours(attacker.share)) <= set(attacker.swapped)  # what is left is the attacker's own


def test_a_link_planted_at_a_temporary_name_does_not_redirect_a_glb_export(vb, tube, attacked):
    share, victim, attacker = attacked
    obj, _arm = tube
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    target = share / "o.glb"
    make_active(obj)
    bpy.ops.vblend.export_frames(filepath=str(target), format="GLB")
    _victim_untouched(victim)
    assert not target.is_symlink() and target.read_bytes()[:4] == b"glTF"
    _no_leftover_of_ours(attacker)


def test_a_link_planted_at_a_temporary_name_does_not_redirect_save(vb, cli, attacked):
    share, victim, attacker = attacked
    hero = _saved_tube(vb, share / "hero.blend")
    code, (line,) = _in_process(cli, share.parent, "limit", "--max-influences", "2", "--save", str(hero))
    assert code == 0 and line["saved"] is True, line
    _victim_untouched(victim)
    assert not hero.is_symlink() and hero.read_bytes()[:7] == b"BLENDER"
    assert not (share / "hero.blend1").is_symlink() and (share / "hero.blend1").is_file()
    _no_leftover_of_ours(attacker)


def test_a_file_swapped_for_a_link_after_save_as_wrote_it_is_refused(vb, cli, attacked):
    """--save-as lets Blender write a random name in the target's folder (for its path remap); whatever is there
    after the save is checked with lstat before it is moved: a link is refused, nothing is written."""
    share, victim, attacker = attacked
    hero = _saved_tube(vb, share.parent / "hero.blend")
    code, (line,) = _in_process(cli, share.parent, "limit", "--save-as", str(share / "{stem}.blend"), str(hero))
    assert code == 2 and line["saved_as"] is None
    assert line["error"] == (
        f"Cannot save '{share / 'hero.blend'}': its temporary file is not a plain file vblend wrote (a link, or "
        "another user's); nothing was written; the file on disk is unchanged."
    )
    _victim_untouched(victim)
    assert not (share / "hero.blend").exists() and not (share / "hero.blend").is_symlink()
    _no_leftover_of_ours(attacker)


def test_files_never_frees_a_temporary_name_nor_writes_outside_its_private_folder(vb, tmp_path, monkeypatch):
    """The producer is given a path in a folder of mode 700 made for this write; no name is freed and used again."""
    files = vb.operators.files
    given = []

    def produce(path):
        given.append(path)
        real = os.path.realpath(os.path.dirname(path))
        assert os.path.dirname(real) == str(tmp_path) and os.path.basename(real).startswith(TEMP_PREFIX)
        assert stat.S_IMODE(os.stat(real).st_mode) == 0o700
        Path(path).write_bytes(b"produced")

    target = tmp_path / "out.bin"
    assert files.write_via(str(target), produce) == str(target)
    assert target.read_bytes() == b"produced" and _ours(tmp_path) == []
    # A producer that leaves a link instead of a file is refused, and nothing it points to is touched.
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"victim")

    def links(path):
        os.symlink(victim, path)

    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="not a plain file vblend wrote"):
        files.write_via(str(target), links)
    assert target.read_bytes() == b"produced" and victim.read_bytes() == b"victim" and _ours(tmp_path) == []


def test_a_temporary_file_swapped_for_a_link_while_a_report_is_written_changes_nothing_outside(vb, attacked):
    """atomic_writer (reports, NPZ): the file is created in the private folder, and its mode is set and it is
    renamed there, so swapping the temporary file or its folder for links neither chmods nor replaces the victim."""
    share, victim, attacker = attacked
    target = share / "report.json"
    with vb.operators.files.atomic_writer(str(target)) as handle:
        attacker.before(str(target))
        handle.write(b"{}")
        attacker.after()
    _victim_untouched(victim)
    assert not target.is_symlink() and target.read_bytes() == b"{}"
    _no_leftover_of_ours(attacker)


# --- 18. An append-only folder -------------------------------------------------------------------


@contextlib.contextmanager
def append_only(folder: Path):
    """chattr +a: files can be created in the folder but not renamed or removed (root included); skip without it."""
    if subprocess.run(["chattr", "+a", str(folder)], capture_output=True, check=False).returncode != 0:
        pytest.skip("chattr +a is not available on this file system")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-a", str(folder)], check=False)


def test_save_and_export_in_an_append_only_folder_are_refused_before_anything_is_written(vb, cli, tmp_path):
    folder = tmp_path / "append_only"
    folder.mkdir()
    heroes = [_saved_tube(vb, folder / f"{name}.blend") for name in ("hero", "villain")]
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with append_only(folder):
        code, lines = _in_process(cli, tmp_path, "limit", "--max-influences", "2", "--save", *map(str, heroes))
        assert code == 2
        for line, hero in zip(lines, heroes, strict=True):
            assert line["saved"] is False and line["objects"] == []
            assert line["error"] == (
                f"Cannot save '{hero}': its folder '{folder}' is append-only (chattr +a), so no file there can be "
                "renamed or removed, and every write goes to a temporary file in that folder first, then is renamed "
                "into place; nothing was changed."
            )
        jobs_code, jobs_lines, stderr = _child(tmp_path, "limit", "--max-influences", "2", "--save", "--jobs", "2", *map(str, heroes))
        assert jobs_code == 2 and "Traceback" not in stderr
        assert _comparable(jobs_lines) == _comparable(lines)
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    # The export, with --overwrite over a file there (baked.glb) and to a new name (baked2.glb, the NPZ).
    baked = [_saved_tube(vb, tmp_path / f"{name}.blend") for name in ("baked", "baked2")]
    for path in baked:
        assert cli.main(["bake", "--frames", "1:3", "--save", str(path)]) == 0
    (folder / "baked.glb").write_bytes(b"the previous export")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with append_only(folder):
        for output in ("{stem}.glb", "{stem}.npz"):
            argv = ["export", "--overwrite", "--output", str(folder / output), *map(str, baked)]
            code, lines = _in_process(cli, tmp_path, *argv)
            assert code == 2
            for line, path in zip(lines, baked, strict=True):
                written = str(folder / output.replace("{stem}", path.stem))
                assert f"Cannot write '{written}': its folder '{folder}' is append-only" in line["error"], line
            jobs_code, jobs_lines, stderr = _child(tmp_path, *argv, "--jobs", "2")
            assert jobs_code == 2 and "Traceback" not in stderr
            assert _comparable(jobs_lines) == _comparable(lines)
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_files_refuses_an_append_only_folder_with_nothing_left_behind(vb, tmp_path):
    files, errors = vb.operators.files, vb.vblend_addon.errors
    folder = tmp_path / "append_only"
    folder.mkdir()
    (folder / "report.json").write_text("{}")
    with append_only(folder):
        for write in (
            lambda: files.write_json(str(folder / "report.json"), {"a": 1}),
            lambda: files.write_bytes(str(folder / "new.bin"), b"x", overwrite=False),
            lambda: files.write_via(str(folder / "new.glb"), lambda path: Path(path).write_bytes(b"x")),
        ):
            with pytest.raises(errors.OutputPathError, match="is append-only"):
                write()
        assert sorted(p.name for p in folder.iterdir()) == ["report.json"]


# --- 7. --save-as into another folder keeps linked data ------------------------------------------


def _blend_with_linked_data(vb, src: Path, name: str) -> Path:
    """A tube rig in src/ that links an object from //lib.blend and uses the image //tex.png."""
    if not (src / "lib.blend").exists():
        bpy.ops.wm.read_homefile(use_empty=True)
        mesh = bpy.data.meshes.new("LibMesh")
        bpy.context.scene.collection.objects.link(bpy.data.objects.new("LibCube", mesh))
        bpy.ops.wm.save_as_mainfile(filepath=str(src / "lib.blend"))
        image = bpy.data.images.new("tex", 4, 4)
        image.filepath_raw = str(src / "tex.png")
        image.file_format = "PNG"
        image.save()
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    with bpy.data.libraries.load(str(src / "lib.blend"), link=True, relative=True) as (_data_from, data_to):
        data_to.objects = ["LibCube"]
    bpy.context.scene.collection.objects.link(data_to.objects[0])
    bpy.data.images.load(str(src / "tex.png")).use_fake_user = True
    path = src / f"{name}.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), relative_remap=True)
    bpy.ops.file.make_paths_relative()
    bpy.ops.wm.save_mainfile()
    assert [lib.filepath for lib in bpy.data.libraries] == ["//lib.blend"]
    assert [image.filepath for image in bpy.data.images] == ["//tex.png"]
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def _linked_paths(path: Path) -> list[tuple[str, bool]]:
    """Each library and image path of a reopened .blend, and whether it resolves to an existing file."""
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
    found = [(lib.filepath, os.path.exists(bpy.path.abspath(lib.filepath))) for lib in bpy.data.libraries]
    found += [(image.filepath, os.path.exists(bpy.path.abspath(image.filepath))) for image in bpy.data.images]
    assert "LibCube" in bpy.data.objects and bpy.data.objects["LibCube"].library is not None
    bpy.ops.wm.read_homefile(use_empty=True)
    return found


def test_save_as_into_another_folder_remaps_relative_paths_and_save_keeps_them(vb, cli, tmp_path):
    src, out, jobs_out = tmp_path / "src", tmp_path / "out", tmp_path / "jobs_out"
    for folder in (src, out, jobs_out):
        folder.mkdir()
    inputs = [_blend_with_linked_data(vb, src, name) for name in ("a", "b")]
    code, lines = _in_process(cli, tmp_path, "limit", "--save-as", str(out / "{stem}.blend"), *map(str, inputs))
    assert code == 0 and [line["saved_as"] for line in lines] == [str(out / "a.blend"), str(out / "b.blend")]
    for name in ("a", "b"):
        assert _linked_paths(out / f"{name}.blend") == [("//../src/lib.blend", True), ("//../src/tex.png", True)]
    assert _ours(out) == []
    # --jobs 2: the same lines (the folder aside) and the same remapped paths.
    jobs_code, jobs_lines, _err = _child(tmp_path, "limit", "--save-as", str(jobs_out / "{stem}.blend"), "--jobs", "2", *map(str, inputs))
    assert jobs_code == 0
    assert _comparable(jobs_lines) == json.loads(json.dumps(_comparable(lines)).replace(str(out), str(jobs_out)))
    assert _linked_paths(jobs_out / "a.blend") == [("//../src/lib.blend", True), ("//../src/tex.png", True)]
    # --save-as in the input's own folder, and --save, keep the // paths as written.
    code, _lines_ = _in_process(cli, tmp_path, "limit", "--save-as", str(src / "{stem}_capped.blend"), str(inputs[0]))
    assert code == 0 and _linked_paths(src / "a_capped.blend") == [("//lib.blend", True), ("//tex.png", True)]
    code, _lines_ = _in_process(cli, tmp_path, "limit", "--save", str(inputs[0]))
    assert code == 0 and _linked_paths(inputs[0]) == [("//lib.blend", True), ("//tex.png", True)]
    assert _ours(src) == []


# --- 16. --save of a file from an older Blender ----------------------------------------------------


def _older_blend(vb, path: Path) -> tuple[Path, str]:
    """A .blend whose header says an older Blender (4.2; 4.1 on 4.2) wrote it; and that version as text."""
    plain = _saved_tube(vb, path.with_name("plain_" + path.name))
    data = bytearray(plain.read_bytes())
    plain.unlink()
    this = bpy.app.version[0] * 100 + bpy.app.version[1]
    older = 402 if this > 402 else 401
    if data[7:8] in (b"_", b"-"):  # the header before 5.0: BLENDER_v405 (three digits)
        data[9:12] = str(older).encode()
    else:
        mark = f"v{bpy.app.version[0]:02d}{bpy.app.version[1]:02d}".encode()
        at = data.index(mark, 0, 20)
        data[at : at + 5] = f"v{older:04d}".encode()
    path.write_bytes(bytes(data))
    assert vb.operators.cli.inputs.blend_file_version(str(path)) == older
    return path, f"{older // 100}.{older % 100}"


def test_save_refuses_a_blend_written_by_an_older_blender_unless_asked_to_upgrade(vb, cli, tmp_path):
    this = f"{bpy.app.version[0]}.{bpy.app.version[1]}"
    olds = []
    for name in ("old", "older"):
        path, version = _older_blend(vb, tmp_path / f"{name}.blend")
        olds.append(path)
    before = {p: p.read_bytes() for p in olds}
    code, lines = _in_process(cli, tmp_path, "limit", "--max-influences", "2", "--save", *map(str, olds))
    assert code == 2
    for line, path in zip(lines, olds, strict=True):
        assert line["saved"] is False and line["objects"] == []
        assert line["error"] == (
            f"--save: '{path}' was written by Blender {version}, older than this Blender {this}; saving it here would "
            f"rewrite it in Blender {this}'s format, which Blender {version} may not read. Nothing was changed: run "
            f"without --save, with --save-as (a new file), or with --upgrade-file to rewrite it in {this}'s format."
        )
    jobs_code, jobs_lines, _err = _child(tmp_path, "limit", "--max-influences", "2", "--save", "--jobs", "2", *map(str, olds))
    assert jobs_code == 2 and _comparable(jobs_lines) == _comparable(lines)
    assert {p: p.read_bytes() for p in olds} == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix.startswith(".blend")) == ["old.blend", "older.blend"]
    # --save-as leaves the input as it is: no option needed.
    code, (line,) = _in_process(cli, tmp_path, "limit", "--save-as", str(tmp_path / "{stem}_new.blend"), str(olds[0]))
    assert code == 0 and line["saved_as"] == str(tmp_path / "old_new.blend") and olds[0].read_bytes() == before[olds[0]]
    # --upgrade-file: written back in this version's format, the original kept as .blend1 by Blender's backup rule.
    code, (line,) = _in_process(cli, tmp_path, "limit", "--save", "--upgrade-file", str(olds[0]))
    assert code == 0 and line["saved"] is True
    this_number = bpy.app.version[0] * 100 + bpy.app.version[1]
    assert cli.inputs.blend_file_version(str(olds[0])) == this_number
    # --upgrade-file without --save says so.
    assert cli.main(["limit", "--upgrade-file", str(olds[1])]) == 2
    assert olds[1].read_bytes() == before[olds[1]]


# --- 15. --save after a step that failed its check ------------------------------------------------


@pytest.mark.parametrize("chain", [["limit"], ["verify", "limit"]])
def test_a_step_that_fails_its_check_writes_nothing_back_unless_asked(vb, cli, tmp_path, chain):
    heroes = [_saved_tube(vb, tmp_path / f"{name}.blend") for name in ("hero", "villain")]
    before = {p: p.read_bytes() for p in heroes}
    argv = [",".join(chain), "--max-influences", "2", "--tolerance", "1e-9"]
    code, lines = _in_process(cli, tmp_path, *argv, "--save", *map(str, heroes))
    assert code == 1
    for line in lines:
        assert line["exit_code"] == 1 and line["saved"] is False, line
        assert re.fullmatch(
            r"'(verify|limit)' failed its check on this file, and nothing is written back then \(--save-failed saves anyway\)",
            line["not_saved"],
        ), line["not_saved"]
    assert {p: p.read_bytes() for p in heroes} == before and not (tmp_path / "hero.blend1").exists()
    jobs_code, jobs_lines, _err = _child(tmp_path, *argv, "--save", "--jobs", "2", *map(str, heroes))
    assert jobs_code == 1 and _comparable(jobs_lines) == _comparable(lines)
    assert {p: p.read_bytes() for p in heroes} == before
    # --save-as neither.
    code, lines = _in_process(cli, tmp_path, *argv, "--save-as", str(tmp_path / "{stem}_capped.blend"), str(heroes[0]))
    assert code == 1 and lines[0]["saved_as"] is None and "failed its check" in lines[0]["not_saved"]
    assert not (tmp_path / "hero_capped.blend").exists()
    # --save-failed: written back, still exit 1.
    code, (line,) = _in_process(cli, tmp_path, *argv, "--save", "--save-failed", str(heroes[0]))
    assert code == 1 and line["saved"] is True and "not_saved" not in line
    assert heroes[0].read_bytes() != before[heroes[0]] and (tmp_path / "hero.blend1").read_bytes() == before[heroes[0]]
    # A chain that passes saves as before.
    code, (line,) = _in_process(cli, tmp_path, ",".join(chain), "--max-influences", "2", "--save", str(heroes[1]))
    assert code == 0 and line["saved"] is True and "not_saved" not in line


def test_save_failed_without_save_is_a_usage_error(vb, cli, tmp_path, capsys):
    hero = _saved_tube(vb, tmp_path / "hero.blend")
    assert cli.main(["limit", "--save-failed", str(hero)]) == 2
    assert "--save-failed goes with --save or --save-as" in capsys.readouterr().err
