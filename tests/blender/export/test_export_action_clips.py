"""Issue 30: ``{action}`` in --output writes one file per action or NLA strip whose frames were baked.

A real armature with two actions in NLA strips (Walk on frames 1-10, Run on 11-20): each
file holds its strip's baked frames, played from time 0, its morph targets (and the NPZ's
positions) equal to the baked keys; overlapping strips, frames in no strip, unsafe and
colliding names, no NLA and no action at all, each as operators/verbs/action_clips.py decides,
the same with one process and with --jobs 2.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend as vblend
from gltf_validator import accessor, error_messages, read_glb, validate
from report_schemas import validate_report

FPS = 24
TO_GLTF = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)


def action_clips(vb, obj):
    """operators/verbs/action_clips.py's clips of ``obj`` (the module is imported by the CLI's runner, not at startup)."""
    return importlib.import_module(f"{vb.__name__}.operators.verbs.action_clips").action_clips(obj)


def key_action(arm, name: str, bend: float, frames=(1, 10)) -> bpy.types.Action:
    """A new action on ``arm`` bending its bones by ``bend`` over ``frames``, named ``name``; left unassigned."""
    arm.animation_data_create()
    arm.animation_data.action = None
    for i, pose_bone in enumerate(arm.pose.bones):
        pose_bone.rotation_mode = "XYZ"
        for frame, amount in ((frames[0], 0.0), ((frames[0] + frames[1]) // 2, 1.0), (frames[1], -0.5)):
            pose_bone.rotation_euler = (bend * amount * (1 + 0.25 * i), 0.0, 0.2 * amount)
            pose_bone.keyframe_insert("rotation_euler", frame=frame)
    action = arm.animation_data.action
    action.name = name
    arm.animation_data.action = None
    for pose_bone in arm.pose.bones:
        pose_bone.rotation_euler = (0.0, 0.0, 0.0)
    return action


def nla_rig(vb, scene, strips=(("Walk", 1), ("Run", 11)), actions=None, name: str = "Tube"):
    """The demo tube whose armature plays ``strips`` ((action name, start frame), one NLA track each), no active action."""
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=2, rings=4, sides=4, frames=(1, 10))
    old = arm.animation_data.action
    arm.animation_data.action = None
    bpy.data.actions.remove(old)
    made = {}
    for index, action_name in enumerate(actions or dict.fromkeys(n for n, _s in strips)):
        made[action_name] = key_action(arm, action_name, 0.5 + 0.4 * index)
    for action_name, start in strips:
        track = arm.animation_data.nla_tracks.new()
        track.name = f"{action_name} track"
        strip = track.strips.new(f"{action_name} strip", start, made[action_name])
        if hasattr(strip, "action_slot") and strip.action_slot is None:  # 4.4+: slotted actions (Push Down sets it)
            strip.action_slot = made[action_name].slots[0]
        # A strip Holds its first pose before it by default, and an upper track's Hold replaces the lower
        # tracks there (Run's rest pose would cover all of Walk): each strip plays its own range only.
        strip.extrapolation = "NOTHING"
    scene.frame_start, scene.frame_end = 1, 20
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    return obj, arm


def saved(vb, path: Path, build) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    build(bpy.context.scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)


def _blender_vertex_of(blender_positions: np.ndarray, gltf_positions: np.ndarray) -> np.ndarray:
    """(G,) int: the Blender vertex at each glTF vertex's position (the exporter may split vertices)."""
    by_position = {tuple(p): i for i, p in enumerate(np.round(blender_positions, 4).tolist())}
    return np.array([by_position[tuple(p)] for p in np.round(gltf_positions, 4).tolist()])


def _comparable(lines: list[dict], folder: str) -> list:
    out = []
    for line in lines:
        steps = [{k: v for k, v in step.items() if k != "seconds"} for step in line["steps"]]
        out.append(json.loads(json.dumps({**{k: v for k, v in line.items() if k not in ("seconds", "steps")},
                                          "steps": steps}).replace(folder, "OUT")))
    return out


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_one_file_per_nla_strip_each_from_time_zero_equal_to_the_baked_keys(vb, tmp_path, jobs):
    saved(vb, tmp_path / "in" / "a.blend", lambda scene: nla_rig(vb, scene, name="A"))
    saved(vb, tmp_path / "in" / "b.blend", lambda scene: nla_rig(vb, scene, name="B"))
    out = tmp_path / "out"
    out.mkdir()
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:20", "--output", "out/{stem}_{action}.glb",
        "--output", "out/{stem}_{action}.npz", "--save-as", "out/{stem}_baked.blend", "--jobs", jobs, "in",
    )
    assert code == 0, stderr[-3000:]
    assert "vblend: warning:" not in stderr
    for line, stem in zip(lines, "ab", strict=True):
        entries = line["steps"][1]["objects"]
        for entry in entries:
            validate_report(entry)
        assert [Path(e["output"]).name for e in entries] == [
            f"{stem}_Walk.glb", f"{stem}_Run.glb", f"{stem}_Walk.npz", f"{stem}_Run.npz"
        ]
        assert [(e["clip"]["action"], e["clip"]["strip"], e["clip"]["frames"]) for e in entries] == [
            ("Walk", "Walk strip", list(range(1, 11))), ("Run", "Run strip", list(range(11, 21))),
        ] * 2
        assert all("warnings" not in e for e in entries)
        bpy.ops.wm.open_mainfile(filepath=str(out / f"{stem}_baked.blend"))
        obj = bpy.data.objects[stem.upper()]
        keys = dict(vb.operators.verbs.bake.baked_keys(obj))
        read = vb.operators.bridge.read_shape_key_positions
        basis = read(obj.data.shape_keys.reference_key)
        # The strips really play, and pose differently: the middle of Run is not the middle of Walk.
        assert np.abs(read(keys[5]) - basis).max() > 0.05
        assert np.abs(read(keys[15]) - read(keys[5])).max() > 0.05
        for entry in entries[:2]:
            frames = entry["clip"]["frames"]
            assert entry["frames"] == len(frames) and entry["clip"]["first_frame"] == frames[0]
            checked = validate(Path(entry["output"]))
            assert checked["issues"]["numErrors"] == 0, error_messages(checked)
            document, binary = read_glb(Path(entry["output"]))
            (mesh,) = document["meshes"]
            assert mesh["extras"]["targetNames"] == [f"vblend_{frame:04d}" for frame in frames]
            (primitive,) = mesh["primitives"]
            source = _blender_vertex_of(basis @ TO_GLTF.T, accessor(document, binary, primitive["attributes"]["POSITION"]))
            for frame, target in zip(frames, primitive["targets"], strict=True):
                expected = ((read(keys[frame]) - basis) @ TO_GLTF.T)[source]
                np.testing.assert_allclose(accessor(document, binary, target["POSITION"]), expected, atol=1e-5)
            (animation,) = document["animations"]
            sampler = animation["samplers"][animation["channels"][0]["sampler"]]
            times = accessor(document, binary, sampler["input"])[:, 0]
            weights = accessor(document, binary, sampler["output"]).reshape(len(times), len(frames))
            assert times[0] == 0 and times[-1] == pytest.approx((frames[-1] - frames[0]) / FPS, abs=1e-4)
            for i, frame in enumerate(frames):
                row = int(np.argmin(np.abs(times - (frame - frames[0]) / FPS)))
                np.testing.assert_array_equal(weights[row], np.eye(len(frames), dtype=np.float32)[i])
        for entry in entries[2:]:
            loaded = vb.vblend_addon.frames.load_frames(entry["output"])
            assert loaded.frames.tolist() == entry["clip"]["frames"]
            for i, frame in enumerate(loaded.frames):
                np.testing.assert_array_equal(loaded.positions[i], read(keys[int(frame)]))
            assert loaded.bone_matrices.shape[0] == len(loaded.frames)


def test_overlaps_frames_in_no_strip_and_strips_without_frames(vb, empty_scene):
    """Overlapping strips share their frames; frames in no strip, and a strip without baked frames, are warned of."""
    obj, arm = nla_rig(vb, empty_scene, strips=(("Walk", 1), ("Run", 8), ("Jump", 40)))
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=22, frame_step=1) == {"FINISHED"}
    clips, warnings = action_clips(vb, obj)
    assert [(c.action, c.frames) for c in clips] == [("Walk", tuple(range(1, 11))), ("Run", tuple(range(8, 18)))]
    assert warnings[0].startswith("frames_in_no_strip: 5 baked frames (18 to 22) lie in no NLA strip of armature 'TubeRig'")
    assert warnings[1].startswith("strip_without_frames: NLA strip 'Jump strip' (track 'Jump track', action 'Jump', "
                                  "frames 40 to 49) holds no baked frame")
    # A muted strip and a muted track play nothing: Run's frames are then in no strip.
    arm.animation_data.nla_tracks["Run track"].strips[0].mute = True
    arm.animation_data.nla_tracks["Jump track"].mute = True
    clips, warnings = action_clips(vb, obj)
    assert [c.action for c in clips] == ["Walk"]
    assert warnings == [warnings[0]] and "12 baked frames (11 to 22)" in warnings[0]
    # A solo track is all that plays.
    arm.animation_data.nla_tracks["Run track"].strips[0].mute = False
    arm.animation_data.nla_tracks["Run track"].is_solo = True
    assert [c.action for c in action_clips(vb, obj)[0]] == ["Run"]


def test_without_nla_the_active_action_names_the_one_file_and_without_either_it_is_refused(vb, empty_scene):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=2, rings=4, sides=4, frames=(1, 6))
    arm.animation_data.action.name = "Wave/Hand: 1"
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=6, frame_step=1) == {"FINISHED"}
    (clip,), warnings = action_clips(vb, obj)
    assert (clip.action, clip.strip, clip.frames, warnings) == ("Wave/Hand: 1", None, tuple(range(1, 7)), [])
    assert clip.file_name == bpy.path.clean_name("Wave/Hand: 1") and "/" not in clip.file_name and ":" not in clip.file_name
    # NLA off: its strips do not play, the active action does.
    track = arm.animation_data.nla_tracks.new()
    track.strips.new("Other", 1, arm.animation_data.action.copy())
    arm.animation_data.use_nla = False
    assert [c.strip for c in action_clips(vb, obj)[0]] == [None]
    arm.animation_data.use_nla = True
    arm.animation_data.nla_tracks.remove(track)
    arm.animation_data.action = None
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError) as refused:
        action_clips(vb, obj)
    assert "armature 'TubeRig' has no active action and no NLA strip that plays" in str(refused.value)


@pytest.mark.parametrize(
    ("strips", "actions", "why"),
    [
        ((("Walk", 1), ("Walk", 11)), None, "one action in two strips"),
        ((("Walk.L", 1), ("Walk_L", 11)), None, "the same once made safe for a file name"),
        ((("Run", 1), ("run", 11)), None, "ignoring case"),
    ],
)
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_colliding_file_names_are_refused_with_nothing_written(vb, tmp_path, strips, actions, why, jobs):
    saved(vb, tmp_path / "in" / "a.blend", lambda scene: nla_rig(vb, scene, strips=strips, actions=actions, name="A"))
    (tmp_path / "out").mkdir()
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:20", "--output", "out/{stem}_{action}.glb", "--jobs", jobs, "in"
    )
    assert code == 2
    (line,) = lines
    error = line["steps"][1]["error"]
    assert error.startswith(f"Mesh 'A': NLA strip '{strips[0][0]} strip'") and why in error and "nothing was written" in error
    assert error in stderr
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_warnings_and_clip_frames_within_an_action_through_the_cli(vb, tmp_path, jobs):
    saved(vb, tmp_path / "in" / "a.blend", lambda scene: nla_rig(vb, scene, name="A"))
    (tmp_path / "out").mkdir()
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:24", "--clip-frames", "4", "--output", "out/{stem}_{action}_{clip}.glb",
        "--jobs", jobs, "in",
    )
    assert code == 0, stderr[-3000:]
    entries = lines[0]["steps"][1]["objects"]
    assert [Path(e["output"]).name for e in entries] == [
        "a_Walk_1.glb", "a_Walk_2.glb", "a_Walk_3.glb", "a_Run_1.glb", "a_Run_2.glb", "a_Run_3.glb"
    ]
    assert [e["clip"]["frames"] for e in entries] == [
        [1, 2, 3, 4], [5, 6, 7, 8], [9, 10], [11, 12, 13, 14], [15, 16, 17, 18], [19, 20]
    ]
    assert [e["clip"]["number"] for e in entries] == [1, 2, 3, 1, 2, 3]
    (warning,) = entries[0]["warnings"]
    assert warning.startswith("frames_in_no_strip: 4 baked frames (21 to 24)")
    assert all("warnings" not in e for e in entries[1:])
    assert stderr.count("vblend: warning: 'A': frames_in_no_strip: 4 baked frames (21 to 24)") == 1
    # Without {clip}: refused for the action that needs several files, nothing written.
    before = sorted(p.name for p in (tmp_path / "out").iterdir())
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:20", "--clip-frames", "4", "--output", "out/{stem}_{action}.glb",
        "--jobs", jobs, "in",
    )
    assert code == 2
    assert "splits the 10 baked frames of NLA strip 'Walk strip'" in lines[0]["steps"][1]["error"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == before
    # {action} is not SKINNED's: a usage error before any file loads.
    code, _lines, stderr = vblend(tmp_path, "export", "--format", "SKINNED", "--output", "out/{action}.glb", "in")
    assert code == 2 and "{action}" in stderr


def test_jobs_2_gives_the_lines_of_one_process(vb, tmp_path):
    saved(vb, tmp_path / "in" / "a.blend", lambda scene: nla_rig(vb, scene, name="A"))
    saved(vb, tmp_path / "in" / "b.blend", lambda scene: nla_rig(vb, scene, strips=(("Walk", 1), ("Walk", 11)), name="B"))
    found = {}
    for jobs in ("1", "2"):
        folder = tmp_path / f"out{jobs}"
        folder.mkdir()
        _code, lines, _stderr = vblend(
            tmp_path, "bake,export", "--frames", "1:24", "--output", f"out{jobs}/{{stem}}_{{action}}.glb", "--jobs", jobs, "in"
        )
        found[jobs] = _comparable(lines, f"out{jobs}")
    assert found["1"] == found["2"]
    assert [line["exit_code"] for line in found["1"]] == [0, 2]
