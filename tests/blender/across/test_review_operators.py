"""Review R2 of the operators (issues 26 and 27): what an adversarial rerun found, each against Blender's own behaviour."""

from __future__ import annotations

import os
import sys

import bmesh
import bpy
import numpy as np
import pytest
from scene_tools import make_active, refusal_of


def _tube(vb, scene, name="Tube", **rig):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, **({"bone_count": 6, "max_influences": 3, "falloff": 1.0} | rig))
    make_active(obj)
    return obj, arm


def _selection(mesh) -> dict[str, np.ndarray]:
    """Each domain's selection as Blender's element API reads it."""
    out = {}
    for key, collection in (("vertices", mesh.vertices), ("edges", mesh.edges), ("faces", mesh.polygons)):
        flags = np.zeros(len(collection), bool)
        collection.foreach_get("select", flags)
        out[key] = flags
    return out


def _hide_one_face(obj, face: int) -> None:
    """Hide one face in Edit Mode's face select mode, as an artist does (H): its shared vertices stay shown."""
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_mode(type="FACE")
    bpy.ops.mesh.select_all(action="DESELECT")
    edit = bmesh.from_edit_mesh(obj.data)
    edit.faces.ensure_lookup_table()
    edit.faces[face].select = True
    bmesh.update_edit_mesh(obj.data)
    bpy.ops.mesh.hide(unselected=False)
    bpy.ops.mesh.select_mode(type="VERT")
    bpy.ops.object.mode_set(mode="OBJECT")


def test_select_over_limit_leaves_a_hidden_face_with_shown_vertices_unselected(vb, empty_scene):
    obj, _arm = _tube(vb, empty_scene)
    _hide_one_face(obj, 30)
    hidden_faces = np.zeros(len(obj.data.polygons), bool)
    obj.data.polygons.foreach_get("hide", hidden_faces)
    hidden_vertices = np.zeros(len(obj.data.vertices), bool)
    obj.data.vertices.foreach_get("hide", hidden_vertices)
    assert hidden_faces.sum() == 1 and not hidden_vertices.any()  # the probe's setup: one face hidden alone
    # Every vertex has 3 influences: over a limit of 1, all selected, so every shown face would be.
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    selected = _selection(obj.data)
    assert selected["vertices"].all()
    assert not (selected["faces"] & hidden_faces).any(), "a hidden face was selected"
    assert selected["faces"][~hidden_faces].all()
    # What Blender itself selects from those vertices: Edit Mode's flush never selects a hidden face.
    bpy.ops.object.mode_set(mode="EDIT")
    edit = bmesh.from_edit_mesh(obj.data)
    edit.select_flush_mode()
    shown = np.array([f.select for f in edit.faces])
    bpy.ops.object.mode_set(mode="OBJECT")
    assert np.array_equal(shown, selected["faces"])


def test_export_refusal_of_a_triangulate_after_the_armature_says_what_it_changes(vb, empty_scene, tmp_path):
    """It keeps the vertex count: the refusal said '288 where the mesh and its baked frames have 288'."""
    obj, _arm = _tube(vb, empty_scene)
    obj.modifiers.new("Triangulate", "TRIANGULATE")
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    assert len(evaluated.vertices) == len(obj.data.vertices) and len(evaluated.polygons) == 2 * len(obj.data.polygons)
    for fmt in ("GLB", "NPZ"):
        path = tmp_path / f"t.{fmt.lower()}"
        with pytest.raises(RuntimeError) as caught:
            bpy.ops.vblend.export_frames(filepath=str(path), format=fmt)
        message = refusal_of(caught.value)
        assert "'Triangulate' (TRIANGULATE)" in message, message
        assert f"{len(obj.data.vertices)} where the mesh" not in message, message
        assert f"{len(evaluated.polygons)} faces shown, the mesh has {len(obj.data.polygons)} faces" in message, message
        assert not path.exists()


def _live_counts(vb, obj):
    panels = vb.operators.ui.panels
    counts, not_live = panels.shown_weight_counts(obj)
    assert not_live is None and isinstance(counts, panels.LiveCounts), (counts, not_live)
    return counts


def test_live_counts_follow_a_deleted_vertex_group(vb, empty_scene):
    """Deleting a group changes the weights: the panel recounts (it showed nothing until the next stroke)."""
    obj, _arm = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    assert _live_counts(vb, obj).max_influences == 2
    obj.vertex_groups.remove(obj.vertex_groups[1])
    bpy.context.view_layer.update()
    counts = _live_counts(vb, obj)
    assert counts.group_names == tuple(g.name for g in obj.vertex_groups)
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    facts = vb.operators.ui.panels.cached_facts(obj)
    assert (counts.influence_histogram, counts.unnormalized) == (facts.influence_histogram, facts.unnormalized)


def test_live_counts_of_a_deleted_object_are_not_shown_for_another_given_its_name(vb, empty_scene):
    obj, arm = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    other, _other_arm = _tube(vb, empty_scene, name="Other", bone_count=3, max_influences=2)
    for group in other.vertex_groups:
        group.name = obj.vertex_groups[group.index].name  # the same group names: only the weights tell them apart
    other.vertex_groups[0].add(list(range(len(other.data.vertices))), 0.5, "REPLACE")  # 3 influences on each vertex
    make_active(obj)
    bpy.context.view_layer.update()
    assert _live_counts(vb, obj).max_influences == 2
    bpy.data.objects.remove(obj)
    other.name = "Tube"
    make_active(other)
    bpy.context.view_layer.update()
    assert _live_counts(vb, other).max_influences == 3


def test_a_long_glb_export_says_how_far_it_is_headless(vb, empty_scene, tmp_path, monkeypatch):
    """Blender's glTF exporter, which vblend cannot step into, took over 10 minutes on 3000 baked frames, silent.

    The line must reach stderr while the exporter runs, not when it returns (vblend holds back what
    the exporter prints until then): stderr is a file here, read from a frame-change handler that the
    exporter's sampling runs. The progress interval is lowered from 10 s so that a short export shows it.
    """
    obj, _arm = _tube(vb, empty_scene, bone_count=3, max_influences=2, rings=4, sides=4)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=200) == {"FINISHED"}
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.02)
    export = vb.operators.verbs.export
    exporter, inside = export._gltf_export, []

    def exporting(filepath, clip=False):
        inside.append(True)
        try:
            return exporter(filepath, clip)
        finally:
            inside.clear()

    monkeypatch.setattr(export, "_gltf_export", exporting)
    log = tmp_path / "stderr.txt"
    during: list[str] = []

    def read_stderr(*_args):
        if inside:  # the exporter's own frame changes
            during.extend(line for line in log.read_text().splitlines() if line.startswith("vblend: "))

    sys.stderr.flush()
    saved = os.dup(2)
    saved_stderr = sys.stderr  # pytest's capture: another file than descriptor 2
    with open(log, "w") as stderr_file:
        os.dup2(stderr_file.fileno(), 2)
        sys.stderr = stderr_file  # as in a CLI run, sys.stderr is descriptor 2's file
        bpy.app.handlers.frame_change_post.append(read_stderr)
        try:
            assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "a.glb"), format="GLB") == {"FINISHED"}
        finally:
            bpy.app.handlers.frame_change_post.remove(read_stderr)
            sys.stderr.flush()
            sys.stderr = saved_stderr
            os.dup2(saved, 2)
            os.close(saved)
    assert any(line.startswith("vblend: Export Frames 'Tube': ") and "; Blender's glTF exporter" in line for line in during), (during, log.read_text()[-2000:])


def test_npz_of_frames_baked_before_the_pose_changed_is_refused_until_rebaked(vb, empty_scene, tmp_path):
    """The bake record held the weights and the Basis, not the bones: a pose keyed after the bake gave an NPZ
    whose bone matrices re-skinned its own stream 0.52 units off its frames, exported without a word."""
    obj, arm = _tube(vb, empty_scene, bone_count=4, max_influences=2)
    assert bpy.ops.vblend.limit_influences(max_influences=2, method="DROP_LOWEST") == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    bone = arm.pose.bones[1]
    bone.rotation_mode = "XYZ"
    bone.rotation_euler = (0.9, 0.0, 0.0)
    bone.keyframe_insert("rotation_euler", frame=10)
    make_active(obj)
    path = tmp_path / "stale_pose.npz"
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ")
    message = refusal_of(caught.value)
    assert "Mesh 'Tube'" in message and "'TubeRig'" in message and "bake again" in message, message
    assert not path.exists()
    # Rebaked with that pose, the stream and the NPZ's bones re-skin to its frames, which are Blender's.
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24, frame_step=4) == {"FINISHED"}
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ") == {"FINISHED"}
    baked = vb.vblend_addon.frames.load_frames(str(path))
    idx, explicit = baked.optional["blend_indices"], baked.optional["blend_weights"]
    weights = np.concatenate([explicit, 1.0 - explicit.sum(axis=1, keepdims=True)], axis=1).astype(np.float64)
    rest = np.concatenate([baked.rest_positions, np.ones((len(idx), 1))], axis=1)
    for f in range(baked.frame_count):
        skinned = np.einsum("vk,vkij,vj->vi", weights, baked.bone_matrices[f].astype(np.float64)[idx], rest)[:, :3]
        assert np.abs(skinned - baked.positions[f]).max() < 1e-5


def test_npz_of_a_bake_with_a_baked_key_deleted_by_hand_still_exports(vb, empty_scene, tmp_path):
    """The bones are recorded per frame: the frames left are checked, and pass."""
    obj, _arm = _tube(vb, empty_scene, bone_count=4, max_influences=2)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=8) == {"FINISHED"}
    obj.shape_key_remove(obj.data.shape_keys.key_blocks["vblend_0004"])
    path = tmp_path / "seven.npz"
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="NPZ") == {"FINISHED"}
    assert list(vb.vblend_addon.frames.load_frames(str(path)).frames) == [1, 2, 3, 5, 6, 7, 8]


def test_export_of_a_bake_that_another_mesh_was_joined_into_is_refused(vb, empty_scene, tmp_path):
    """The joined vertices have their Basis position in every baked key: the GLB held them still while Blender
    deforms them, and the NPZ refusal blamed Limit Influences."""
    obj, _arm = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    other, _other_arm = _tube(vb, empty_scene, name="Other", bone_count=3, max_influences=2)
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    baked_count = len(obj.data.vertices)
    for each in bpy.context.view_layer.objects:
        each.select_set(each in (obj, other))
    assert bpy.ops.object.join() == {"FINISHED"}
    assert len(obj.data.vertices) == 2 * baked_count
    for fmt in ("GLB", "NPZ"):
        path = tmp_path / f"joined.{fmt.lower()}"
        with pytest.raises(RuntimeError) as caught:
            bpy.ops.vblend.export_frames(filepath=str(path), format=fmt)
        message = refusal_of(caught.value)
        assert f"Mesh 'Tube' has {2 * baked_count} vertices, {baked_count} more than when its frames were baked" in message
        assert not path.exists()


def test_export_of_a_bake_with_vertices_deleted_after_it_still_exports_the_glb(vb, empty_scene, tmp_path):
    obj, _arm = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    edit = bmesh.new()
    edit.from_mesh(obj.data)
    edit.verts.ensure_lookup_table()
    bmesh.ops.delete(edit, geom=[edit.verts[0]], context="VERTS")
    edit.to_mesh(obj.data)
    edit.free()
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "fewer.glb"), format="GLB") == {"FINISHED"}
