"""Issue 26, items 8-12: the export's files describe what Blender shows, or the export says why not.

Each test compares a file vblend wrote with Blender's own evaluation: the NPZ's blend stream
re-skinned with numpy against the depsgraph-evaluated vertices, the GLB's vertices and
animation against the mesh Blender shows.
"""

from __future__ import annotations

import json
import subprocess
import zipfile

import bpy
import numpy as np
import pytest
from cli_lines import read_lines, validate_cli_line
from gltf_validator import accessor, read_glb
from scene_tools import make_active, refusal_of, subprocess_env, vblend_command


def _tube(vb, scene, **rig):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, **({"bone_count": 6, "max_influences": 5, "falloff": 1.0} | rig))
    make_active(obj)
    return obj, arm


def _blender_frames(vb, obj, frames) -> np.ndarray:
    """(N, V, 3) float32: Blender's depsgraph evaluation of the mesh (its whole stack) at each frame."""
    scene = bpy.context.scene
    out = []
    for frame in frames:
        scene.frame_set(frame)
        out.append(vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get()))
    return np.array(out)


def _reskin(baked) -> np.ndarray:
    """(N, V, 3) float64: the NPZ's blend stream (weights, indices) applied to its rest_positions and bone matrices."""
    idx, explicit = baked.optional["blend_indices"], baked.optional["blend_weights"]
    weights = np.concatenate([explicit, 1.0 - explicit.sum(axis=1, keepdims=True)], axis=1).astype(np.float64)
    p = np.concatenate([baked.rest_positions, np.ones((len(idx), 1), np.float32)], axis=1).astype(np.float64)
    return np.array([
        np.einsum("vk,vkij,vj->vi", weights, baked.bone_matrices[f].astype(np.float64)[idx], p)[:, :3]
        for f in range(baked.frame_count)
    ])


def _export_npz(vb, obj, path):
    make_active(obj)
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ") == {"FINISHED"}
    return vb.vblend_addon.frames.load_frames(str(path))


# --- 8. bake, limit, export: stale frames beside the capped stream ---------------------------------


def test_npz_of_frames_baked_before_limit_is_refused_until_rebaked(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    assert bpy.ops.vblend.limit_influences(max_influences=2, method="DROP_LOWEST") == {"FINISHED"}
    path = tmp_path / "stale.npz"
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ")
    message = refusal_of(caught.value)
    assert "Mesh 'Tube'" in message and "rebake after Limit" in message, message
    assert not path.exists()
    # Rebaked from the capped weights, the stream re-skins to its own frames, and those are Blender's.
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    baked = _export_npz(vb, obj, path)
    assert np.abs(_reskin(baked) - baked.positions).max() < 1e-5
    assert list(baked.provenance["frames_source"]) == [str(baked.provenance["stream_source"])]


def _bad_source(path, out):
    """A copy of the NPZ at ``path`` whose frames_source names other weights than its stream."""
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(out, "w") as target:
        for item in source.infolist():
            data = source.read(item)
            if item.filename == "frames_source.npy":
                with target.open(item.filename, "w") as member:
                    np.lib.format.write_array(member, np.array(["0" * 64]))
                continue
            target.writestr(item, data)


def test_load_frames_refuses_an_npz_whose_stream_and_frames_disagree(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene)
    assert bpy.ops.vblend.limit_influences(max_influences=2, method="DROP_LOWEST") == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=8) == {"FINISHED"}
    good = tmp_path / "good.npz"
    _export_npz(vb, obj, good)
    _bad_source(good, tmp_path / "bad.npz")
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="rebake after Limit"):
        vb.vblend_addon.frames.load_frames(str(tmp_path / "bad.npz"))


def _saved_tube(vb, path):
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=6, max_influences=5, falloff=1.0)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def _chain(verbs: str, out):
    return [verbs, "--frames", "1:24:4", "--max-influences", "2", "--method", "DROP_LOWEST", "--output", str(out / "{stem}.npz")]


def _lines_without_times(lines):
    text = json.dumps(lines)
    return [{k: v for k, v in line.items() if k not in ("seconds",)} for line in json.loads(text)]


def test_cli_bake_limit_export_is_refused_alike_in_one_process_and_with_jobs(vb, empty_scene, tmp_path):
    files = [str(_saved_tube(vb, tmp_path / f"{stem}.blend")) for stem in ("a", "b")]
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    lines = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main([*_chain("bake,limit,export", one), "--json", str(lines), *files]) == 2
    parsed = read_lines(lines)
    for line in parsed:
        assert line["exit_code"] == 2 and "rebake after Limit" in line["error"] and "Mesh 'Tube'" in line["error"]
        assert [s["status"] for s in line["steps"]] == ["passed", "passed", "error"]
    assert list(one.iterdir()) == []
    result = subprocess.run(
        vblend_command(*_chain("bake,limit,export", two), "--jobs", "2", "--json", "-", *files),
        capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False,
    )
    assert result.returncode == 2, result.stderr[-3000:]
    parallel = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
    assert [(p["file"], p["exit_code"], p["error"]) for p in parallel] == [(p["file"], p["exit_code"], p["error"]) for p in parsed]
    assert list(two.iterdir()) == []
    # limit,bake,export: the frames come from the capped weights, and the stream re-skins them.
    assert vb.operators.cli.main([*_chain("limit,bake,export", one), "--json", str(lines), files[0]]) == 0
    baked = vb.vblend_addon.frames.load_frames(str(one / "a.npz"))
    assert np.abs(_reskin(baked) - baked.positions).max() < 1e-5


# --- 9. what moves the vertices before the armature ------------------------------------------------


def _displace(obj) -> None:
    displace = obj.modifiers.new("Displace", "DISPLACE")
    displace.strength = 0.15  # no texture: every vertex 0.075 along its normal
    bpy.ops.object.modifier_move_to_index(modifier="Displace", index=0)


def _user_key(obj) -> None:
    obj.shape_key_add(name="Basis", from_mix=False)
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    points = np.empty(len(smile.points) * 3, np.float32)
    smile.points.foreach_get("co", points)
    points = points.reshape(-1, 3)
    points[:, 0] += 0.18  # at 0.7: 0.126 units
    smile.points.foreach_set("co", points.ravel())
    smile.value = 0.7


@pytest.mark.parametrize("mover, named", [(_displace, "modifier 'Displace'"), (_user_key, "shape key 'Smile'")])
def test_npz_rest_is_the_armature_input_the_frames_were_skinned_from(vb, empty_scene, tmp_path, mover, named):
    obj, _arm = _tube(vb, empty_scene, max_influences=2)
    make_active(obj)
    mover(obj)
    frames = list(range(1, 25, 4))
    blender = _blender_frames(vb, obj, frames)
    report = tmp_path / "limit.json"
    # Two influences already: the stream holds the full weights, so it re-skins exactly.
    assert bpy.ops.vblend.limit_influences(max_influences=2, report_path=str(report)) == {"FINISHED"}
    assert [item["source"] for item in json.loads(report.read_text())["not_in_stream"]] == [named]
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    baked = _export_npz(vb, obj, tmp_path / "moved.npz")
    assert list(baked.provenance["rest_moved_by"]) == [named]
    assert np.abs(baked.positions - blender).max() < 1e-5
    assert np.abs(_reskin(baked) - blender).max() < 1e-5


def test_npz_names_what_moves_the_armature_input_differently_per_frame(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene, max_influences=2)
    _user_key(obj)
    smile = obj.data.shape_keys.key_blocks["Smile"]
    for frame, value in ((1, 0.0), (24, 1.0)):
        smile.value = value
        smile.keyframe_insert("value", frame=frame)
    report = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=2, report_path=str(report)) == {"FINISHED"}
    assert [item["setting"] for item in json.loads(report.read_text())["not_in_stream"]] == ["shape_key"]
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    baked = _export_npz(vb, obj, tmp_path / "varies.npz")
    assert list(baked.provenance["rest_varies_by"]) == ["shape key 'Smile'"]
    assert "rest_moved_by" not in baked.provenance
    basis = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    np.testing.assert_array_equal(baked.rest_positions, basis)
    # The command line's export entry names it too.
    blend = tmp_path / "varies.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    lines = tmp_path / "lines.jsonl"
    code = vb.operators.cli.main(["export", "--output", str(tmp_path / "{stem}_cli.npz"), "--json", str(lines), str(blend)])
    assert code == 0
    (line,) = read_lines(lines)
    (entry,) = line["steps"][0]["objects"]
    assert entry["rest_varies_by"] == ["shape key 'Smile'"] and entry["rest_moved_by"] == []


# --- 10. a second Armature modifier, turned off -----------------------------------------------------


def test_npz_carries_the_stream_with_a_second_armature_modifier_turned_off(vb, empty_scene, tmp_path):
    obj, arm = _tube(vb, empty_scene)
    # A second armature, its modifier turned off as Limit's refusal says ("disable all but one in the viewport").
    other = vb.operators.verbs.demo.add_chain_armature("OtherRig", empty_scene, 2, 4.0)
    spare = obj.modifiers.new("Spare", "ARMATURE")
    spare.object = other
    spare.show_viewport = False
    spare.show_render = False  # in the render too: Turn Off Armature refuses a modifier shown in only one of them
    frames = list(range(1, 25, 4))
    assert bpy.ops.vblend.limit_influences(max_influences=3, method="OPTIMAL") == {"FINISHED"}
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    blender = _blender_frames(vb, obj, frames)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4, disable_modifier=True) == {"FINISHED"}
    baked = _export_npz(vb, obj, tmp_path / "spare.npz")
    assert {"blend_indices", "blend_weights", "palette", "face_subsets"} <= set(baked.optional)
    assert baked.bone_names == tuple(f"{arm.name}/{b.name}" for b in arm.data.bones)
    assert np.abs(_reskin(baked) - blender).max() < 1e-5


# --- 11. a Mirror after the armature ---------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["GLB", "NPZ"])
def test_export_refuses_a_modifier_after_the_armature_that_changes_the_vertices(vb, empty_scene, tmp_path, fmt):
    obj, _arm = _tube(vb, empty_scene)
    mirror = obj.modifiers.new("Mirror", "MIRROR")
    mirror.use_axis = (True, False, False)
    mirror.use_mirror_merge = False
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=8) == {"FINISHED"}
    shown = len(obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.vertices)
    assert shown == 2 * len(obj.data.vertices) == 576  # the premise: Blender shows the mirrored half too
    path = tmp_path / f"tube.{fmt.lower()}"
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(path), format=fmt)
    message = refusal_of(caught.value)
    assert "modifier 'Mirror' (MIRROR) after the Armature modifier" in message and "576" in message, message
    assert "apply it before baking" in message
    assert not path.exists()
    # Turned off, the export holds what Blender shows.
    mirror.show_viewport = False
    make_active(obj)
    assert bpy.ops.vblend.export_frames(filepath=str(path), format=fmt) == {"FINISHED"}


# --- 12. negative frames ---------------------------------------------------------------------------


def _played_targets(path) -> list[int]:
    """The morph targets of the GLB that some key of its weights animation sets to 1."""
    document, binary = read_glb(path)
    (animation,) = document["animations"]
    (channel,) = animation["channels"]
    sampler = animation["samplers"][channel["sampler"]]
    times = accessor(document, binary, sampler["input"])[:, 0]
    weights = accessor(document, binary, sampler["output"]).reshape(len(times), -1)
    return sorted(int(t) for t in np.flatnonzero((weights == 1).any(axis=0)))


def test_glb_of_negative_frames_is_refused_and_every_exported_target_plays(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=-5, frame_end=5) == {"FINISHED"}
    path = tmp_path / "negative.glb"
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(path), format="GLB")
    message = refusal_of(caught.value)
    assert "baked frames -5 to -1 come before frame 0" in message and "export NPZ" in message, message
    assert not path.exists()
    # The NPZ keeps them.
    baked = _export_npz(vb, obj, tmp_path / "negative.npz")
    assert list(baked.frames) == list(range(-5, 6))
    # From frame 0 on, every baked frame's target plays in the GLB.
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=0, frame_end=10) == {"FINISHED"}
    make_active(obj)
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="GLB") == {"FINISHED"}
    assert _played_targets(path) == list(range(11))


def test_a_bake_record_edited_by_hand_is_refused_by_name(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    obj.data.shape_keys["vblend_baked_weights"] = ["a", "b"]
    path = tmp_path / "edited.npz"
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ")
    assert "'vblend_baked_weights'" in refusal_of(caught.value) and "bake again" in refusal_of(caught.value)
    assert not path.exists()
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ") == {"FINISHED"}
