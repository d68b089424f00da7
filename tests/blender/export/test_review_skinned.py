"""Review R3 of the SKINNED export (issue 29): the cases its own tests did not list."""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from gltf_validator import read_glb, validate
from test_export_skinned import check_file, check_reimport, export_skinned, four_frames, limit, palette, tube


def _counts():
    names = ("objects", "meshes", "shape_keys", "actions", "materials", "armatures")
    return {name: len(getattr(bpy.data, name)) for name in names}


def test_two_meshes_on_one_armature_each_exported(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    other = obj.copy()
    other.data = obj.data.copy()
    other.name = "Other"
    empty_scene.collection.objects.link(other)
    limit(obj)
    limit(other)
    counts = _counts()
    action = arm.animation_data.action
    for o in (obj, other):
        path = tmp_path / f"{o.name}.glb"
        report = export_skinned(vb, o, path)
        assert report["draw_calls"] == 1
        check_file(vb, o, path, report, 6)
    assert _counts() == counts and arm.animation_data.action == action


def test_loose_vertices_no_uvs_limit_one_influence(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    mesh = obj.data
    mesh.vertices.add(2)  # loose: no face uses them
    for group in obj.vertex_groups:
        group.add([len(mesh.vertices) - 2, len(mesh.vertices) - 1], 0.5, "REPLACE")
    while mesh.uv_layers:
        mesh.uv_layers.remove(mesh.uv_layers[0])

    make_active = __import__("scene_tools").make_active
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=1, quantize="UNORM8") == {"FINISHED"}
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 6)
    check_reimport(obj, path, four_frames((1, 24)))
    palette(obj, "CUSTOM", palette_size=256)
    report = export_skinned(vb, obj, path, overwrite=True)
    assert report["draw_calls"] == 1
    check_file(vb, obj, path, report, 256)



def test_unorm8_stream_exported_as_unorm16(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path, quantize="UNORM16")
    check_file(vb, obj, path, report, 5, quantize="UNORM16", exact_stream=False)


def test_armature_parented_to_a_moved_empty_with_scaled_bones_and_non_deform(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    empty = bpy.data.objects.new("Root", None)
    empty_scene.collection.objects.link(empty)
    empty.location, empty.rotation_euler, empty.scale = (1, 2, 3), (0.2, 0.4, 0.1), (2, 2, 2)
    arm.parent = empty
    arm.pose.bones[0].scale = (1.5, 1.5, 1.5)
    make_active = __import__("scene_tools").make_active
    make_active(arm)
    bpy.ops.object.mode_set(mode="EDIT")
    extra = arm.data.edit_bones.new("Helper")
    extra.head, extra.tail, extra.use_deform = (0, 0, 0), (0, 0.5, 0), False
    bpy.ops.object.mode_set(mode="OBJECT")
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    counts = _counts()
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    assert _counts() == counts
    check_file(vb, obj, path, report, 5)
    check_reimport(obj, path, four_frames((1, 24)))


def test_user_shape_keys_with_baked_and_several_materials(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    co = np.array([v.co for v in obj.data.vertices])
    bulge.points.foreach_set("co", (co * np.array([1.3, 1.3, 1.0])).astype(np.float32).ravel())
    bulge.value = 0.0
    bulge.keyframe_insert("value", frame=1)
    bulge.value = 1.0
    bulge.keyframe_insert("value", frame=24)
    for name in ("Red", "Blue", "Green"):
        obj.data.materials.append(bpy.data.materials.new(name))
    obj.data.polygons.foreach_set("material_index", (np.arange(len(obj.data.polygons)) % 3).astype(np.int32))
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    obj.modifiers["Armature"].show_viewport = True
    counts = _counts()
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    assert _counts() == counts
    check_file(vb, obj, path, report, 5)
    for block in obj.data.shape_keys.key_blocks:
        block.mute = block.name.startswith("vblend_")
    check_reimport(obj, path, four_frames((1, 24)))


def test_a_failed_check_leaves_the_scene_as_it_was(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    for group in obj.vertex_groups:
        group.remove([0])
    limit(obj)
    empty_scene.frame_set(5)
    counts = _counts()
    action = arm.animation_data.action
    selected = [o.name for o in bpy.context.view_layer.objects if o.select_get()]
    active = bpy.context.view_layer.objects.active
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="nothing was written"):
        export_skinned(vb, obj, tmp_path / "t.glb")
    assert _counts() == counts and list(tmp_path.iterdir()) == []
    assert arm.animation_data.action == action and empty_scene.frame_current == 5
    assert [o.name for o in bpy.context.view_layer.objects if o.select_get()] == selected
    assert bpy.context.view_layer.objects.active == active
    assert not any(o.name.startswith(vb.operators.names.TEMP_PREFIX) for o in bpy.data.objects)


def test_an_action_starting_at_frame_0(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    for fcurve in vb.operators.compat.assigned_fcurves_owner(arm.animation_data).fcurves:
        for key in fcurve.keyframe_points:
            key.co.x -= 1
            key.handle_left.x -= 1
            key.handle_right.x -= 1
    empty_scene.frame_start = 0
    limit(obj)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    assert report["check"]["frames"][0] == 0
    check_file(vb, obj, path, report, 6)
    check_reimport(obj, path, [0, 5, 12, 23])


def test_a_user_underscore_attribute_and_a_disabled_trailing_modifier(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    vb.operators.bridge.write_attribute(obj.data, "_MINE", "POINT", "FLOAT", np.arange(len(obj.data.vertices), dtype=np.float32))
    modifier = obj.modifiers.new("Sub", "SUBSURF")
    modifier.show_viewport = modifier.show_render = False
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 5)
    document, _binary = read_glb(path)
    for node in (n for n in document["nodes"] if "skin" in n):
        for prim in document["meshes"][node["mesh"]]["primitives"]:
            assert "_MINE" in prim["attributes"]


def test_sheared_bone_hierarchy(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    arm.pose.bones[1].scale = (1.0, 1.8, 0.6)
    arm.pose.bones[2].rotation_mode = "XYZ"
    arm.pose.bones[2].rotation_euler = (0.0, 0.0, 0.7)
    limit(obj)
    path = tmp_path / "t.glb"
    try:
        report = export_skinned(vb, obj, path)
    except vb.vblend_addon.errors.VBlendError as error:
        pytest.fail(f"refused: {error}")
    check_file(vb, obj, path, report, 6)


def test_armature_object_animated_in_its_action(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    arm.location = (0, 0, 0)
    arm.keyframe_insert("location", frame=1)
    arm.location = (1, 0.5, 0)
    arm.keyframe_insert("location", frame=24)
    limit(obj)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 6)


def test_refuses_a_mesh_moving_against_its_armature(vb, empty_scene, tmp_path):
    """glTF ignores a skinned mesh node's transform: a mesh animated on its own is refused by name, not by a
    vertex's distance; nothing written."""
    obj, arm = tube(vb, empty_scene)
    obj.parent = None
    obj.location = (0, 0, 0)
    obj.keyframe_insert("location", frame=1)
    obj.location = (2, 0, 0)
    obj.keyframe_insert("location", frame=24)
    limit(obj)
    counts = _counts()
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match="Mesh 'Tube' moves against its armature 'TubeRig'"):
        export_skinned(vb, obj, tmp_path / "t.glb")
    assert list(tmp_path.iterdir()) == [] and _counts() == counts
    # The armature object animated, the mesh not parented to it: refused too (the old code: a vertex 1.1 off).
    obj.animation_data_clear()
    obj.location = (0, 0, 0)
    arm.location = (0, 0, 0)
    arm.keyframe_insert("location", frame=1)
    arm.location = (1, 0.5, 0)
    arm.keyframe_insert("location", frame=24)
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match="parent the mesh to the armature object"):
        export_skinned(vb, obj, tmp_path / "t.glb")
    # Moving with the armature (parented) is what a skin carries.
    obj.parent = arm
    path = tmp_path / "t.glb"
    check_file(vb, obj, path, export_skinned(vb, obj, path), 6)


def test_refuses_a_mesh_parented_to_a_bone(vb, empty_scene, tmp_path):
    """Blender's exporter writes a bone's child unskinned: refused by name before it runs, nothing written."""
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    obj.parent_type = "BONE"
    obj.parent_bone = arm.data.bones[0].name
    counts = _counts()
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match="parented to bone 'Bone.000'.*Parent Type Bone"):
        export_skinned(vb, obj, tmp_path / "t.glb")
    assert list(tmp_path.iterdir()) == [] and _counts() == counts
    obj.parent_type = "OBJECT"
    check_file(vb, obj, tmp_path / "t.glb", export_skinned(vb, obj, tmp_path / "t.glb"), 6)


def test_negative_scale_mesh(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    obj.parent = None
    obj.scale = (-1, 1, 1)
    limit(obj)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 6)
    check_reimport(obj, path, four_frames((1, 24)))


# Clips and budgets (issue 30) -------------------------------------------------------------------------------


def _glb(vb, obj, path, **options):
    from test_export_budgets import export_glb

    return export_glb(vb, obj, path, **options)


def _weights_rows(path):
    from test_export_budgets import animation_rows

    return animation_rows(*read_glb(path))


def test_a_clip_of_one_frame(vb, empty_scene, tmp_path):
    from test_export_budgets import small_tube

    obj = small_tube(vb, empty_scene, 6)
    path = tmp_path / "one.glb"
    report = _glb(vb, obj, path, clip=(5, 5), clip_number=5)
    assert report["clip"]["frames"] == [5] and report["budget"]["morph_targets"] == 1
    times, weights = _weights_rows(path)
    assert times[0] == 0 and (weights == 1).all()


def test_clips_of_frames_baked_at_a_step(vb, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=2, rings=4, sides=4, frames=(1, 24))
    from scene_tools import make_active

    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=10, frame_step=3) == {"FINISHED"}
    assert vb.operators.verbs.export.glb_clips(obj, 2) == [(1, 4), (7, 10)]
    fps = empty_scene.render.fps / empty_scene.render.fps_base
    for clip in ((1, 4), (7, 10)):
        path = tmp_path / f"c{clip[0]}.glb"
        report = _glb(vb, obj, path, clip=clip, clip_number=1)
        assert report["clip"]["frames"] == list(clip)
        times, weights = _weights_rows(path)
        assert times[0] == 0 and times[-1] == pytest.approx(3 / fps, abs=1e-4)
        np.testing.assert_array_equal(weights[0], [1, 0])
        np.testing.assert_array_equal(weights[-1], [0, 1])


def test_budget_with_the_users_own_shape_keys(vb, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=2, rings=4, sides=4, frames=(1, 24))
    obj.shape_key_add(name="Basis")
    for name in ("A", "B", "C"):
        key = obj.shape_key_add(name=name)
        key.value = 0.5
    from scene_tools import make_active

    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=5, frame_step=1) == {"FINISHED"}
    path = tmp_path / "t.glb"
    report = _glb(vb, obj, path)
    (row,) = report["budget"]["primitives"]
    document, _binary = read_glb(path)
    names = document["meshes"][0]["extras"]["targetNames"]
    assert row["targets"] == len(names) == 8
    weights = np.array(document["meshes"][0].get("weights", [0] * 8))
    times, animated = _weights_rows(path)
    (animation,) = document["animations"]
    interpolation = animation["samplers"][0].get("interpolation", "LINEAR")
    between = 0 if interpolation == "STEP" else 1  # LINEAR: two neighbouring keys blend
    worst = int(max(((animated[i] != 0) | (animated[max(i - between, 0)] != 0)).sum() for i in range(len(times))))
    assert worst == 4 if interpolation == "STEP" else 5
    assert row["active_targets"] == worst, (names, weights, animated)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_cli_a_second_clip_in_the_way(vb, tmp_path, jobs):
    """A file in the way of clip 2 (read-only, no --overwrite): refused before clip 1 is written."""
    import os

    from test_export_budgets import saved_tube, vblend

    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    out = tmp_path / "out"
    out.mkdir()
    (out / "a_2.glb").write_bytes(b"mine")
    os.chmod(out / "a_2.glb", 0o444)
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:10", "--clip-frames", "4", "--output", "out/{stem}_{clip}.glb",
        "--jobs", jobs, "in",
    )
    assert code == 2
    ((line,),) = [lines]
    assert line["steps"][1]["error"].endswith("a_2.glb' already exists: turn on Overwrite (--overwrite on the command line) to replace it.")
    assert line["steps"][1]["objects"] == []
    assert (out / "a_2.glb").read_bytes() == b"mine"
    assert sorted(p.name for p in out.iterdir()) == ["a_2.glb"], "a refused export writes nothing"


def _scene_digest(obj, arm) -> str:
    """A hash of what the SKINNED export must leave as it was: the mesh's data, groups, keys, the rig's pose."""
    import hashlib

    h = hashlib.sha256()
    mesh = obj.data
    h.update(np.array([v.co for v in mesh.vertices], np.float32).tobytes())
    for v in mesh.vertices:
        h.update(repr([(g.group, round(g.weight, 7)) for g in v.groups]).encode())
    h.update(repr(sorted((a.name, a.domain, a.data_type) for a in mesh.attributes)).encode())
    h.update(repr(sorted((k, repr(mesh[k])) for k in mesh.keys())).encode())
    if mesh.shape_keys is not None:
        h.update(repr([(b.name, b.mute, b.value) for b in mesh.shape_keys.key_blocks]).encode())
    h.update(repr([(o.name, tuple(o.matrix_world.col[3]), o.hide_get(), o.select_get()) for o in bpy.data.objects]).encode())
    h.update(repr([(b.name, [tuple(r) for r in b.matrix_basis]) for b in arm.pose.bones]).encode())
    h.update(repr((arm.animation_data.action.name, bpy.context.scene.frame_current, arm.data.pose_position)).encode())
    h.update(repr(sorted(bpy.data.actions.keys()) + sorted(bpy.data.meshes.keys()) + sorted(bpy.data.objects.keys())).encode())
    return h.hexdigest()


def test_the_export_leaves_the_file_as_it_was(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    obj.shape_key_add(name="Basis")
    obj.shape_key_add(name="Bulge").value = 0.0
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    obj.modifiers["Armature"].show_viewport = True
    empty_scene.frame_set(9)
    saved = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(saved))
    obj, arm = bpy.data.objects[obj.name], bpy.data.objects[arm.name]
    before = _scene_digest(obj, arm)
    export_skinned(vb, obj, tmp_path / "t.glb")
    assert _scene_digest(obj, arm) == before
    with pytest.raises(vb.vblend_addon.errors.OutputPathError):
        export_skinned(vb, obj, tmp_path / "t.glb")  # exists: refused
    assert _scene_digest(obj, arm) == before


def test_cli_two_meshes_on_one_armature_in_one_file(vb, tmp_path):
    from test_export_budgets import vblend

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    obj, arm = tube(vb, scene)
    other = obj.copy()
    other.data = obj.data.copy()
    other.name = "Other"
    scene.collection.objects.link(other)
    (tmp_path / "in").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "in" / "two.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)
    (tmp_path / "out").mkdir()
    code, lines, stderr = vblend(
        tmp_path, "limit,palette,export", "--quantize", "UNORM8", "--profile", "CUSTOM", "--palette-size", "5",
        "--format", "SKINNED", "--output", "out/{stem}_{object}.glb", "in/two.blend",
    )
    assert code == 0, stderr[-3000:]
    entries = lines[0]["steps"][-1]["objects"]
    assert sorted(e["object"] for e in entries) == ["Other", "Tube"]
    for entry in entries:
        assert entry["check"]["max_error_relative"] <= 1e-5
        validated = validate(entry["output"])
        assert validated["issues"]["numErrors"] == 0


def test_a_baked_mesh_without_shape_keys_of_its_own(vb, empty_scene, tmp_path):
    """A bake (for the GLB format) keys its vblend_#### keys in the shape keys' action; the SKINNED file leaves
    those keys out, so it has no morph targets and no animation for that action: nothing is missing."""
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    obj.modifiers["Armature"].show_viewport = True
    assert obj.data.shape_keys.animation_data.action is not None
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    assert len(report["check"]["animations"]) == 1
    check_file(vb, obj, path, report, 5)
    document, _binary = read_glb(path)
    assert all("targets" not in p for m in document["meshes"] for p in m["primitives"])
    for block in obj.data.shape_keys.key_blocks:
        block.mute = block.name.startswith("vblend_")
    obj.data.shape_keys.animation_data.action = None  # (the imported parts have no shape keys to play it on)
    check_reimport(obj, path, four_frames((1, 24)))


def test_bones_not_inheriting_rotation_or_scale(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    arm.data.bones[2].use_inherit_rotation = False
    arm.data.bones[3].inherit_scale = "NONE"
    arm.pose.bones[1].scale = (1.3, 1.3, 1.3)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 5)
    check_reimport(obj, path, four_frames((1, 24)))


def test_a_mirrored_armature(vb, empty_scene, tmp_path):
    """Scale -1 on the armature object: vblend's check (glTF's rule) matches Blender. (Not re-imported: Blender's
    glTF importer reads a negative scale wrongly, 1.41 of the diagonal away, for Blender's own unsplit export of
    this rig too, measured in 5.0; glTF-Blender-IO #257, #1305.)"""
    obj, arm = tube(vb, empty_scene)
    arm.scale = (-1.0, 1.0, 1.0)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path)
    check_file(vb, obj, path, report, 5)


def test_a_disabled_armature_modifier_before_the_one_that_deforms(vb, empty_scene, tmp_path):
    """The exporter must skin to the enabled modifier's armature, not an old rig's disabled modifier first in the stack."""
    from scene_tools import make_active

    obj, _arm = tube(vb, empty_scene)
    _old, old_arm = tube(vb, empty_scene, name="Old")
    old = obj.modifiers.new("OldRig", "ARMATURE")
    old.object = old_arm
    old.show_viewport = old.show_render = False
    make_active(obj)
    bpy.ops.object.modifier_move_to_index(modifier="OldRig", index=0)
    limit(obj)
    path = tmp_path / "t.glb"
    check_file(vb, obj, path, export_skinned(vb, obj, path), 6)


@pytest.mark.parametrize("quantize", ["UNORM16", "NONE"])
def test_fit_faces_with_shape_keys_and_materials(vb, empty_scene, tmp_path, quantize):
    obj, _arm = tube(vb, empty_scene)
    obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    co = np.array([v.co for v in obj.data.vertices])
    bulge.points.foreach_set("co", (co * np.array([1.2, 1.2, 1.0])).astype(np.float32).ravel())
    bulge.value = 0.7
    for name in ("Red", "Blue"):
        obj.data.materials.append(bpy.data.materials.new(name))
    obj.data.polygons.foreach_set("material_index", (np.arange(len(obj.data.polygons)) % 2).astype(np.int32))
    limit(obj, quantize=quantize)
    palette(obj, "D3D8_NONINDEXED_4", fit_faces=True)
    path = tmp_path / "t.glb"
    report = export_skinned(vb, obj, path, quantize=quantize)
    assert report["fitted_faces"] > 0
    check_file(vb, obj, path, report, 4, quantize=quantize, exact_stream=False)
    check_reimport(obj, path, four_frames((1, 24)), tolerance=report["check"]["tolerance"])


@pytest.mark.parametrize("failure", ["exporter_raises", "interrupted_after_the_exporter"])
def test_a_failure_or_ctrl_c_inside_the_export_leaves_nothing(vb, empty_scene, tmp_path, monkeypatch, failure):
    """No temporary copy, action, selection change or half file is left when the exporter fails or Ctrl-C
    arrives right after it (vblend's seam replaced, Blender's exporter real)."""
    skinned = vb.operators.verbs.export_skinned
    real = skinned._gltf_export_skinned

    def failing(filepath):
        if failure == "exporter_raises":
            with open(filepath, "wb") as handle:
                handle.write(b"glTF, part of it")
            raise RuntimeError("Error: Python: ValueError: the exporter's own bug")
        real(filepath)
        raise KeyboardInterrupt

    obj, arm = tube(vb, empty_scene)
    obj.shape_key_add(name="Basis")
    obj.shape_key_add(name="Bulge")
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    empty_scene.frame_set(7)
    target = tmp_path / "t.glb"
    target.write_bytes(b"the previous export")
    before = _scene_digest(obj, arm)
    counts = _counts()
    monkeypatch.setattr(skinned, "_gltf_export_skinned", failing)
    expected = vb.vblend_addon.errors.OutputPathError if failure == "exporter_raises" else KeyboardInterrupt
    with pytest.raises(expected):
        export_skinned(vb, obj, target, overwrite=True)
    assert _counts() == counts and _scene_digest(obj, arm) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.glb"] and target.read_bytes() == b"the previous export"


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_cli_clip_frames_1_and_larger_than_the_frames_and_an_npz_in_the_way(vb, tmp_path, jobs):
    from test_export_budgets import saved_tube, vblend

    saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    out = tmp_path / "out"
    out.mkdir()
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:3", "--clip-frames", "1", "--output", "out/one_{clip}.glb",
        "--output", "out/big_{clip}.glb", "--jobs", jobs, "in",
    )
    assert code == 0, stderr[-3000:]
    entries = lines[0]["steps"][1]["objects"]
    assert [e["clip"]["frames"] for e in entries] == [[1], [2], [3], [1], [2], [3]]
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:3", "--clip-frames", "50", "--output", "out/all_{clip}.glb", "--jobs", jobs, "in",
    )
    assert code == 0, stderr[-3000:]
    (entry,) = lines[0]["steps"][1]["objects"]
    assert entry["clip"]["frames"] == [1, 2, 3] and entry["output"].endswith("all_1.glb")
    # An NPZ output in the way: refused before any clip of the GLB output is written.
    (out / "x.npz").write_bytes(b"mine")
    before = sorted(p.name for p in out.iterdir())
    code, lines, stderr = vblend(
        tmp_path, "bake,export", "--frames", "1:3", "--clip-frames", "2", "--output", "out/x_{clip}.glb",
        "--output", "out/x.npz", "--jobs", jobs, "in",
    )
    assert code == 2 and "x.npz' already exists" in lines[0]["steps"][1]["error"]
    assert sorted(p.name for p in out.iterdir()) == before
