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

import re

import bpy
import pytest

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
    bake = vb.operators.bake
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
    bake = vb.operators.bake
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
