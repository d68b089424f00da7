"""vblend.export_frames in real Blender: GLB through the glTF exporter (validated), NPZ round trip, paths."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest
from gltf_validator import accessor, error_messages, read_glb, validate
from scene_tools import make_active


@pytest.fixture
def baked_tube(vb, empty_scene):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=2) == {"FINISHED"}
    return obj, arm


def export(obj, path, **options):
    make_active(obj)
    return bpy.ops.vblend.export_frames(filepath=str(path), **options)


def test_glb_validates_with_one_morph_target_per_frame(vb, baked_tube, tmp_path):
    obj, _arm = baked_tube
    frames = [f for f, _ in vb.operators.scene.baked.baked_keys(obj)]
    selected_before = [o.name for o in bpy.context.view_layer.objects if o.select_get()]
    path = tmp_path / "tube.glb"
    assert export(obj, path) == {"FINISHED"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tube.glb"]  # nothing else written
    assert [o.name for o in bpy.context.view_layer.objects if o.select_get()] == selected_before

    report = validate(path)
    assert report["issues"]["numErrors"] == 0, error_messages(report)

    document, binary = read_glb(path)
    (mesh,) = document["meshes"]
    (primitive,) = mesh["primitives"]
    assert len(primitive["targets"]) == len(frames)
    assert "skins" not in document
    # Morph target i is frame i's delta from Basis. glTF is Y up, (x, y, z) -> (x, z, -y), and the
    # exporter may split vertices: match each glTF vertex to the Blender vertex at its position.
    to_gltf = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)
    basis = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    by_position = {tuple(p): i for i, p in enumerate(np.round(basis @ to_gltf.T, 4).tolist())}
    base = accessor(document, binary, primitive["attributes"]["POSITION"])
    source = np.array([by_position[tuple(p)] for p in np.round(base, 4).tolist()])
    for i, (_frame, block) in enumerate(vb.operators.scene.baked.baked_keys(obj)):
        delta = accessor(document, binary, primitive["targets"][i]["POSITION"])
        expected = (vb.operators.bridge.read_shape_key_positions(block) - basis) @ to_gltf.T
        np.testing.assert_allclose(delta, expected[source], atol=1e-5)

    # The weights animation plays one target at each baked frame.
    (animation,) = document["animations"]
    (channel,) = animation["channels"]
    assert channel["target"]["path"] == "weights"
    sampler = animation["samplers"][channel["sampler"]]
    # 4.2's exporter lacks export_sampling_interpolation_fallback and samples LINEAR (exact at each frame, below).
    fallback = vb.operators.compat.gltf_export_options(export_sampling_interpolation_fallback="STEP")
    assert sampler["interpolation"] == ("STEP" if fallback else "LINEAR")
    times = accessor(document, binary, sampler["input"])[:, 0]
    weights = accessor(document, binary, sampler["output"]).reshape(len(times), len(frames))
    fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
    for i, frame in enumerate(frames):
        row = int(np.argmin(np.abs(times - frame / fps)))
        assert abs(times[row] - frame / fps) < 1e-4
        np.testing.assert_array_equal(weights[row], np.eye(len(frames), dtype=np.float32)[i])


def test_npz_round_trip(vb, baked_tube, tmp_path):
    obj, arm = baked_tube
    frames_module = vb.vblend_addon.frames
    path = tmp_path / "tube.npz"
    bpy.context.scene.frame_set(3)
    # The keys' value curves are muted while the frames' bones are read (fast), then put back as they were.
    curves = vb.operators.compat.assigned_fcurves_owner(obj.data.shape_keys.animation_data).fcurves
    curves[1].mute = True  # the user's own
    mutes = [fc.mute for fc in curves]
    assert len(mutes) == 12 and mutes.count(True) == 1
    assert export(obj, path, format="NPZ") == {"FINISHED"}
    assert bpy.context.scene.frame_current == 3
    assert [fc.mute for fc in curves] == mutes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tube.npz"]

    baked = frames_module.load_frames(path)
    keys = vb.operators.scene.baked.baked_keys(obj)
    np.testing.assert_array_equal(baked.frames, np.array([f for f, _ in keys], np.int32))
    assert baked.positions.dtype == np.float32 and baked.positions.shape == (len(keys), len(obj.data.vertices), 3)
    for i, (_frame, block) in enumerate(keys):
        np.testing.assert_array_equal(baked.positions[i], vb.operators.bridge.read_shape_key_positions(block))
    rest = vb.operators.bridge.read_positions(obj.data)
    np.testing.assert_array_equal(baked.rest_positions, rest)
    assert baked.bone_names == tuple(f"{arm.name}/{b.name}" for b in arm.data.bones)
    assert baked.optional == {}

    # The bone matrices reproduce the frames by linear blending of the demo's weights.
    weights = vb.operators.verbs.demo.chain_weights(rest[:, 2].astype(np.float64), 3, 4.0, 3, 0.35)
    homogeneous = np.concatenate([rest, np.ones((len(rest), 1), np.float32)], axis=1).astype(np.float64)
    for i in range(baked.frame_count):
        per_bone = np.einsum("bij,vj->vbi", baked.bone_matrices[i].astype(np.float64), homogeneous)[..., :3]
        blended = np.einsum("vb,vbi->vi", weights, per_bone)
        assert np.abs(blended - baked.positions[i]).max() < 1e-5


def test_overwrite_is_refused_unless_asked(baked_tube, tmp_path):
    obj, _arm = baked_tube
    for fmt, name in (("GLB", "a.glb"), ("NPZ", "a.npz")):
        path = tmp_path / name
        path.write_bytes(b"precious")
        with pytest.raises(RuntimeError, match="already exists: turn on Overwrite"):
            export(obj, path, format=fmt)
        assert path.read_bytes() == b"precious"
        assert export(obj, path, format=fmt, overwrite=True) == {"FINISHED"}
        assert path.read_bytes() != b"precious"


def test_bad_paths_and_missing_bake(vb, baked_tube, tmp_path, empty_scene):
    obj, _arm = baked_tube
    with pytest.raises(RuntimeError, match=r"does not end in \.npz"):
        export(obj, tmp_path / "frames.glb", format="NPZ")
    with pytest.raises(RuntimeError, match="does not exist"):
        export(obj, tmp_path / "missing" / "frames.glb")
    with pytest.raises(RuntimeError, match="is a folder"):
        (tmp_path / "dir.glb").mkdir()
        export(obj, tmp_path / "dir.glb", overwrite=True)
    with pytest.raises(RuntimeError, match="No file path"):
        export(obj, "")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.glb"]

    fresh, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, name="Unbaked")
    for fmt in ("GLB", "NPZ"):
        with pytest.raises(RuntimeError, match="'Unbaked' has no baked frames"):
            export(fresh, tmp_path / f"u.{fmt.lower()}", format=fmt)


def test_unwritable_paths(baked_tube, tmp_path):
    import os

    obj, _arm = baked_tube
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        if not os.access(locked, os.W_OK):
            with pytest.raises(RuntimeError, match="permission denied"):
                export(obj, locked / "a.npz", format="NPZ")
    finally:
        locked.chmod(0o755)
    # The operating system refuses the name (also as root): the error says so and nothing is left behind.
    too_long = tmp_path / ("x" * 300 + ".npz")
    with pytest.raises(RuntimeError, match="Cannot write .*File name too long"):
        export(obj, too_long, format="NPZ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["locked"]


def test_npz_carries_the_capped_stream_and_palette(vb, empty_scene, tmp_path):
    # After limit_influences and build_palette, the NPZ's stream re-skins every
    # baked frame from its own bone matrices, and its palette table is the mesh's.
    obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=5, falloff=1.0)
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=3, method="OPTIMAL") == {"FINISHED"}
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=True) == {"FINISHED"}
    path = tmp_path / "stream.npz"
    export(obj, path, format="NPZ")
    baked = vb.vblend_addon.frames.load_frames(str(path))
    opt = baked.optional
    assert {"blend_indices", "blend_weights", "packed_indices", "palette", "subset_remaps", "face_subsets"} <= set(opt)
    idx, explicit = opt["blend_indices"], opt["blend_weights"]
    assert idx.shape == (len(obj.data.vertices), 3) and explicit.shape == (len(obj.data.vertices), 2)
    weights = np.concatenate([explicit, 1.0 - explicit.sum(axis=1, keepdims=True)], axis=1)
    for f in range(len(baked.frames)):
        m = baked.bone_matrices[f].astype(np.float64)[idx]  # (V, 3, 4, 4)
        p = np.concatenate([baked.rest_positions, np.ones((len(idx), 1), np.float32)], axis=1)
        moved = np.einsum("vk,vkij,vj->vi", weights, m, p)[:, :3]
        assert np.abs(moved - baked.positions[f]).max() <= 1e-5 * 4.2
    unpacked = vb.vblend_addon.capping.unpack_d3dcolor_indices(opt["packed_indices"])
    assert np.array_equal(unpacked[:, :3], idx)
    stored = [list(s) for s in obj.data["vblend_palettes"]]
    names = list(baked.bone_names)
    for s, subset in enumerate(stored):
        slots = opt["palette"][s][opt["palette"][s] >= 0]
        assert [names[i].split("/", 1)[1] for i in slots] == subset
        assert np.array_equal(opt["subset_remaps"][s][slots], np.arange(len(slots)))
    faces = np.empty(len(obj.data.polygons), np.int32)
    obj.data.attributes["vblend_subset"].data.foreach_get("value", faces)
    assert np.array_equal(opt["face_subsets"], faces)


def _half_mask(obj) -> None:
    group = obj.vertex_groups.new(name="Half")
    group.add(range(len(obj.data.vertices)), 0.5, "REPLACE")
    obj.modifiers["Armature"].vertex_group = "Half"


def _preserve_volume(obj) -> None:
    obj.modifiers["Armature"].use_deform_preserve_volume = True


@pytest.mark.parametrize(
    "setting, make, named",
    [("vertex_group", _half_mask, "vertex group 'Half'"), ("use_deform_preserve_volume", _preserve_volume, "Preserve Volume")],
)
def test_limit_names_what_the_stream_cannot_hold_and_the_stream_really_differs(vb, empty_scene, tmp_path, capfd, setting, make, named):
    obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=5, falloff=1.0)
    make(obj)
    make_active(obj)
    report_path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=3, report_path=str(report_path)) == {"FINISHED"}
    report = json.loads(report_path.read_text())
    assert [item["setting"] for item in report["not_in_stream"]] == [setting]
    assert f"the blend stream leaves out {named} of modifier 'Armature'" in capfd.readouterr().out
    # The premise: Blender's own frames are not what the stream gives.
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=True) == {"FINISHED"}
    export(obj, tmp_path / "stream.npz", format="NPZ")
    baked = vb.vblend_addon.frames.load_frames(str(tmp_path / "stream.npz"))
    idx, explicit = baked.optional["blend_indices"], baked.optional["blend_weights"]
    weights = np.concatenate([explicit, 1.0 - explicit.sum(axis=1, keepdims=True)], axis=1)
    p = np.concatenate([baked.rest_positions, np.ones((len(idx), 1), np.float32)], axis=1)
    worst = max(
        np.abs(np.einsum("vk,vkij,vj->vi", weights, baked.bone_matrices[f].astype(np.float64)[idx], p)[:, :3] - baked.positions[f]).max()
        for f in range(len(baked.frames))
    )
    assert worst > 1e-3


def _delete_first_face(obj) -> None:
    import bmesh

    editable = bmesh.new()
    editable.from_mesh(obj.data)
    editable.faces.ensure_lookup_table()
    bmesh.ops.delete(editable, geom=[editable.faces[0]], context="FACES_ONLY")
    editable.to_mesh(obj.data)
    editable.free()


def _stale_message(what: str, operator: str, remedy: str) -> str:
    return (
        f"Error: Mesh 'Tube': its vertex groups or faces changed after {operator} wrote the {what}, "
        f"so the NPZ would not match the mesh; {remedy} before exporting."
    )


@pytest.mark.parametrize("change", ["repaint", "delete_face"])
def test_npz_refuses_a_stream_or_palette_the_mesh_no_longer_matches(vb, empty_scene, tmp_path, change):
    obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=5, falloff=1.0)
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=3, method="OPTIMAL") == {"FINISHED"}
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=True) == {"FINISHED"}
    if change == "repaint":
        obj.vertex_groups["Bone.002"].add([0], 0.5, "REPLACE")  # an artist's stroke on one vertex
    else:
        _delete_first_face(obj)
    path = tmp_path / "stale.npz"
    with pytest.raises(RuntimeError) as caught:
        export(obj, path, format="NPZ")
    assert str(caught.value).strip() == _stale_message(
        "blend stream", "Limit Influences", "run Limit Influences again (or Restore Influences to remove the stream)"
    )
    assert bpy.ops.vblend.limit_influences(max_influences=3, method="OPTIMAL") == {"FINISHED"}
    with pytest.raises(RuntimeError) as caught:
        export(obj, path, format="NPZ")
    assert str(caught.value).strip() == _stale_message("palettes", "Build Palette", "run Build Palette again")
    assert not path.exists()
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    # The frames were baked from the weights before the change (issue 26, item 8).
    with pytest.raises(RuntimeError, match="rebake after Limit"):
        export(obj, path, format="NPZ")
    assert not path.exists()
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=True) == {"FINISHED"}
    assert export(obj, path, format="NPZ") == {"FINISHED"}
    # GLB carries neither, so it never needed them current.
    assert export(obj, tmp_path / "frames.glb") == {"FINISHED"}


def test_glb_of_a_mesh_without_faces_is_refused(vb, empty_scene, tmp_path):
    # The glTF exporter silently leaves such a mesh out: the file would hold no morph target.
    import bmesh

    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=3)
    editable = bmesh.new()
    editable.from_mesh(obj.data)
    bmesh.ops.delete(editable, geom=list(editable.faces), context="FACES_ONLY")
    editable.to_mesh(obj.data)
    editable.free()
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    with pytest.raises(RuntimeError) as caught:
        export(obj, tmp_path / "points.glb")
    assert str(caught.value).strip() == (
        "Error: Mesh 'Tube' has no faces: Blender's glTF exporter leaves out a mesh without faces, "
        "so the GLB would hold no morph targets; export NPZ instead."
    )
    assert not any(tmp_path.iterdir())
    assert export(obj, tmp_path / "points.npz", format="NPZ") == {"FINISHED"}


@pytest.mark.parametrize("how", ["hidden", "disabled_in_viewports", "unselectable"])
def test_glb_of_a_hidden_or_unselectable_mesh_still_holds_its_frames(vb, baked_tube, tmp_path, how):
    # The glTF exporter silently writes no mesh for these; the export lifts the flag and puts it back.
    obj, _arm = baked_tube
    if how == "hidden":
        obj.hide_set(True)
    elif how == "disabled_in_viewports":
        obj.hide_viewport = True
    else:
        obj.hide_select = True
    flags = (obj.hide_get(), obj.hide_viewport, obj.hide_select)
    path = tmp_path / "tube.glb"
    with bpy.context.temp_override(object=obj, active_object=obj):
        assert bpy.ops.vblend.export_frames(filepath=str(path)) == {"FINISHED"}
    document, _binary = read_glb(path)
    (mesh,) = document["meshes"]
    assert [len(p["targets"]) for p in mesh["primitives"]] == [len(vb.operators.scene.baked.baked_keys(obj))]
    assert (obj.hide_get(), obj.hide_viewport, obj.hide_select) == flags
