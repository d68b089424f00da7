"""vblend.limit_influences / restore_influences / select_over_limit against the data Blender stores."""

import json

import bmesh
import bpy
import numpy as np
import pytest
from scene_tools import import_rig, make_active, snapshot

FIVE_PLUS_RIGS = ["quaternius_male_casual_fbx/Male_Casual.fbx"]


def group_weights(vb, obj, names=None) -> np.ndarray:
    names = [g.name for g in obj.vertex_groups] if names is None else names
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        return reader.read_weights(names)


def deform_weights(vb, obj) -> np.ndarray:
    arm = obj.modifiers[0].object
    names = [g.name for g in obj.vertex_groups]
    cols = [i for i, n in enumerate(names) if n in arm.data.bones and arm.data.bones[n].use_deform]
    return group_weights(vb, obj)[:, cols]


def limit(obj, tmp_path, name="limit.json", **options) -> dict:
    make_active(obj)
    path = tmp_path / name
    assert bpy.ops.vblend.limit_influences(report_path=str(path), **options) == {"FINISHED"}
    return json.loads(path.read_text())


def verify(obj, tmp_path) -> dict:
    make_active(obj)
    path = tmp_path / "verify.json"
    assert bpy.ops.vblend.verify(report_path=str(path)) == {"FINISHED"}
    return json.loads(path.read_text())


@pytest.fixture
def chain(vb, empty_scene):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=8, max_influences=7, falloff=1.2)
    return obj, arm


@pytest.mark.parametrize("k", [1, 2, 3, 4])
@pytest.mark.parametrize("method", ["OPTIMAL", "DROP_LOWEST"])
def test_caps_hold_in_blenders_groups_and_verify_passes(vb, chain, tmp_path, k, method):
    obj, _ = chain
    report = limit(obj, tmp_path, max_influences=k, method=method)
    w = deform_weights(vb, obj)
    counts = (w != 0).sum(axis=1)
    assert counts.max() <= k
    sums = w.sum(axis=1, dtype=np.float64)
    assert np.all(np.abs(sums[counts > 0] - 1.0) <= 1e-6)
    assert report["vertices_over_cap"] > 0
    assert verify(obj, tmp_path)["passed"]


def test_stream_layout_matches_the_groups(vb, chain, tmp_path):
    obj, _ = chain
    limit(obj, tmp_path, max_influences=4, method="OPTIMAL")
    mesh = obj.data
    bridge = vb.operators.bridge
    packed = bridge.read_point_attribute(mesh, "vblend_blend_indices", np.int32).view(np.uint32)
    explicit = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.attributes["vblend_blend_weights"].data.foreach_get("vector", explicit)
    explicit = explicit.reshape(-1, 3)
    bones = list(mesh["vblend_blend_bones"])
    assert mesh["vblend_blend_max_influences"] == 4
    indices = np.stack([(packed >> (8 * i)) & 0xFF for i in range(4)], axis=1)
    weights4 = np.concatenate([explicit, 1.0 - explicit.sum(axis=1, keepdims=True)], axis=1)
    # Rebuild dense weights from the stream and compare with Blender's groups.
    dense = np.zeros((len(mesh.vertices), len(bones)))
    for slot in range(4):
        np.add.at(dense, (np.arange(len(dense)), indices[:, slot]), weights4[:, slot])
    names = [g.name for g in obj.vertex_groups]
    stored = group_weights(vb, obj)[:, [names.index(b) for b in bones]]
    assert np.abs(dense - stored).max() <= 2e-6


def test_unorm8_weights_are_exact_bytes(vb, chain, tmp_path):
    obj, _ = chain
    report = limit(obj, tmp_path, max_influences=4, quantize="UNORM8")
    w = deform_weights(vb, obj)
    as_bytes = np.rint(w.astype(np.float64) * 255)
    assert np.abs(w * 255 - as_bytes).max() < 1e-3
    assert np.all(as_bytes.sum(axis=1)[(w != 0).any(axis=1)] == 255)
    assert report["quantization_error"] is not None
    assert verify(obj, tmp_path)["passed"]


def test_restore_is_bit_exact_and_second_run_changes_nothing(vb, chain, tmp_path):
    obj, _ = chain
    original = group_weights(vb, obj)
    names = [g.name for g in obj.vertex_groups]
    limit(obj, tmp_path, max_influences=3)
    once = snapshot(vb, obj)
    limit(obj, tmp_path, max_influences=3)
    assert snapshot(vb, obj) == once
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert [g.name for g in obj.vertex_groups] == names
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))
    assert "vblend_blend_indices" not in obj.data.attributes
    assert not any(a.name.startswith(".vblend_backup") for a in obj.data.attributes)


def test_restore_without_backup_is_refused(vb, chain):
    obj, _ = chain
    make_active(obj)
    with pytest.raises(RuntimeError, match="no weights saved"):
        bpy.ops.vblend.restore_influences()


@pytest.mark.parametrize("rig", FIVE_PLUS_RIGS)
def test_optimal_beats_drop_lowest_on_real_rigs(vb, rigs_dir, tmp_path, rig):
    (obj,) = import_rig(rigs_dir / rig)
    report = limit(obj, tmp_path, max_influences=4, method="OPTIMAL", compare_methods=True)
    optimal = report["comparison"]["OPTIMAL"]["max_error"]
    drop = report["comparison"]["DROP_LOWEST"]["max_error"]
    assert drop > 0
    assert optimal <= 0.7 * drop, f"OPTIMAL {optimal} vs DROP_LOWEST {drop}"
    assert verify(obj, tmp_path)["passed"]


def test_select_over_limit(vb, chain):
    obj, _ = chain
    make_active(obj)
    w = deform_weights(vb, obj)
    expected = (w != 0).sum(axis=1) > 4
    assert bpy.ops.vblend.select_over_limit(max_influences=4) == {"FINISHED"}
    selected = np.empty(len(obj.data.vertices), bool)
    obj.data.vertices.foreach_get("select", selected)
    assert np.array_equal(selected, expected)
    assert expected.any()


def _edit_mode_selection(obj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, edges, faces) bool: what Edit Mode shows selected (bmesh), back in Object Mode after."""
    make_active(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bm = bmesh.from_edit_mesh(obj.data)
        picked = [np.array([e.select for e in seq], bool) for seq in (bm.verts, bm.edges, bm.faces)]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    return tuple(picked)


def _one_influence(obj, vertices) -> None:
    """Leave these vertices in the first vertex group alone, at weight 1."""
    for group in obj.vertex_groups:
        group.remove(list(vertices))
    obj.vertex_groups[0].add(list(vertices), 1.0, "REPLACE")


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_select_over_limit_is_what_edit_mode_shows(vb, tube, mode):
    # Selection goes through Blender's selection attributes on vertices, edges and faces: Edit Mode
    # and mesh.vertices[i].select agree, and an earlier selection of every face is gone.
    obj, _ = tube
    make_active(obj)
    mesh = obj.data
    _one_influence(obj, range(50))
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    counts = (deform_weights(vb, obj) != 0).sum(axis=1)
    cap = int(counts.max()) - 1
    expected = counts > cap
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.vblend.select_over_limit(max_influences=cap) == {"FINISHED"}
    assert obj.mode == mode
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="OBJECT")
    # Object Mode's data, as written, then what Edit Mode shows: the edges and faces whose vertices all are selected.
    written = [[e.select for e in seq] for seq in (mesh.vertices, mesh.edges, mesh.polygons)]
    vertices, edges, faces = _edit_mode_selection(obj)
    assert np.array_equal(vertices, expected) and expected.any() and not expected.all()
    assert np.array_equal(edges, np.array([expected[list(e.vertices)].all() for e in mesh.edges]))
    assert np.array_equal(faces, np.array([expected[list(f.vertices)].all() for f in mesh.polygons]))
    assert edges.any() and faces.any() and not faces.all()
    assert written == [vertices.tolist(), edges.tolist(), faces.tolist()]


def test_select_over_limit_on_a_mesh_made_by_from_pydata(vb, tube):
    # bpy 5.0.1 types such a mesh's edge selection INT32_2D and crashes on an edge selection write
    # through it (compat.edge_selection_writable); 4.2 to 5.2 all select the same.
    obj, arm = tube
    _one_influence(obj, range(50))
    source = obj.data
    corners = np.empty(len(source.loops), np.int32)
    source.loops.foreach_get("vertex_index", corners)
    totals = np.empty(len(source.polygons), np.int32)
    source.polygons.foreach_get("loop_total", totals)
    faces = np.split(corners, np.cumsum(totals)[:-1])
    mesh = bpy.data.meshes.new("Pydata")
    mesh.from_pydata([v.co[:] for v in source.vertices], [], [f.tolist() for f in faces])
    copy = bpy.data.objects.new("Pydata", mesh)
    bpy.context.scene.collection.objects.link(copy)
    for group in obj.vertex_groups:
        target = copy.vertex_groups.new(name=group.name)
        for v in source.vertices:
            for g in v.groups:
                if g.group == group.index:
                    target.add([v.index], g.weight, "REPLACE")
    copy.modifiers.new("Armature", "ARMATURE").object = arm
    make_active(copy)
    counts = (deform_weights(vb, copy) != 0).sum(axis=1)
    expected = counts > int(counts.max()) - 1
    assert bpy.ops.vblend.select_over_limit(max_influences=int(counts.max()) - 1) == {"FINISHED"}
    written = [e.select for e in mesh.edges]
    vertices, edges, _faces = _edit_mode_selection(copy)
    assert np.array_equal(vertices, expected) and expected.any() and not expected.all()
    assert np.array_equal(edges, np.array([expected[list(e.vertices)].all() for e in mesh.edges]))
    assert written == edges.tolist()


@pytest.mark.parametrize("step", ["write_point_attribute", "write_point_vectors", "write_point_colors"])
@pytest.mark.parametrize("second_run", [False, True])
def test_failure_in_write_phase_changes_nothing(vb, chain, tmp_path, monkeypatch, step, second_run):
    # Fail at the first, a middle and the last write step: groups, attributes and
    # properties must come back bit-identical, also over an earlier capping.
    obj, _ = chain
    if second_run:
        limit(obj, tmp_path, max_influences=3)
    before = snapshot(vb, obj)
    props_before = {k: (list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v) for k, v in obj.data.items()}
    bridge = vb.operators.bridge

    def explode(*args, **kwargs):
        raise vb.vblend_addon.errors.VBlendError("injected write failure")

    monkeypatch.setattr(bridge, step, explode)
    make_active(obj)
    with pytest.raises(RuntimeError, match="injected write failure"):
        bpy.ops.vblend.limit_influences(max_influences=2)
    monkeypatch.undo()
    after = snapshot(vb, obj)
    assert after == before
    props_after = {k: (list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v) for k, v in obj.data.items()}
    assert props_after == props_before


def test_linked_library_data_is_refused(vb, chain, tmp_path):
    obj, _ = chain
    path = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(path), link=True) as (src, dst):
        dst.objects = ["Tube"]
    linked = dst.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    make_active(linked)
    with pytest.raises(RuntimeError, match="local first: it is linked from"):
        bpy.ops.vblend.limit_influences()


def test_without_animation_the_pose_set_is_sampled_and_said(vb, chain, tmp_path):
    obj, arm = chain
    arm.animation_data_clear()
    report = limit(obj, tmp_path, max_influences=2)
    assert report["poses"] == "24 sampled rotations up to 60 degrees"
    assert report["pose_count"] == 24
    assert verify(obj, tmp_path)["passed"]


# Restore touches only what Limit changed (issue 12) ------------------------------------------------


def restore(tmp_path, capfd) -> tuple[dict, str]:
    """Run Restore with a report; (the report, the operator's message as Blender printed it)."""
    capfd.readouterr()
    path = tmp_path / "restore.json"
    assert bpy.ops.vblend.restore_influences(report_path=str(path)) == {"FINISHED"}
    out = capfd.readouterr().out
    message = next(line for line in out.splitlines() if line.startswith(("Info: ", "Warning: ")) and "restored" in line)
    return json.loads(path.read_text()), message


def memberships(obj, group: str) -> list[tuple[int, float]]:
    """(vertex, weight) of every member of one group, zero weights included (a small mesh: a loop is fine)."""
    index = obj.vertex_groups[group].index
    return [(v.index, g.weight) for v in obj.data.vertices for g in v.groups if g.group == index]


def test_restore_keeps_groups_added_after_limit(vb, chain, tmp_path, capfd):
    obj, _ = chain
    original = group_weights(vb, obj)
    names = [g.name for g in obj.vertex_groups]
    limit(obj, tmp_path, max_influences=2)
    mask = obj.vertex_groups.new(name="UserMask")
    mask.add(list(range(0, 40)), 0.25, "REPLACE")
    mask.add(list(range(40, 50)), 0.0, "REPLACE")  # members with weight 0 are members too
    mask.lock_weight = True
    obj.vertex_groups.active_index = mask.index
    mask_weights = group_weights(vb, obj, ["UserMask"])
    mask_members = memberships(obj, "UserMask")
    report, message = restore(tmp_path, capfd)
    assert [g.name for g in obj.vertex_groups] == names + ["UserMask"]
    assert obj.vertex_groups.active.name == "UserMask" and obj.vertex_groups["UserMask"].lock_weight
    assert np.array_equal(group_weights(vb, obj, ["UserMask"]).view(np.uint32), mask_weights.view(np.uint32))
    assert memberships(obj, "UserMask") == mask_members
    assert np.array_equal(group_weights(vb, obj, names).view(np.uint32), original.view(np.uint32))
    assert report["kept_groups"] == ["UserMask"] and report["edited_since_limit"] == []
    assert message.startswith("Info: ")


def test_restore_names_a_group_painted_since_limit_and_still_puts_it_back(vb, chain, tmp_path, capfd):
    obj, _ = chain
    original = group_weights(vb, obj)
    limit(obj, tmp_path, max_influences=2)
    obj.vertex_groups["Bone.003"].add(list(range(100, 120)), 0.9, "REPLACE")  # painted over
    report, message = restore(tmp_path, capfd)
    assert report["edited_since_limit"] == ["Bone.003"]
    assert "Warning: " in message and "put back although painted since Limit (those edits are undone): 'Bone.003'" in message
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))


def test_restore_names_a_group_painted_between_two_limits(vb, chain, tmp_path, capfd):
    obj, _ = chain
    original = group_weights(vb, obj)
    limit(obj, tmp_path, max_influences=3)
    obj.vertex_groups["Bone.002"].add(list(range(100, 120)), 0.9, "REPLACE")
    limit(obj, tmp_path, max_influences=2)  # rewrites Bone.002 again: the fingerprint alone would not tell
    report, _message = restore(tmp_path, capfd)
    assert "Bone.002" in report["edited_since_limit"]
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))


def test_restore_keeps_lock_flags_order_and_active_group_the_user_set(vb, chain, tmp_path, capfd):
    obj, _ = chain
    original = group_weights(vb, obj)
    names = [g.name for g in obj.vertex_groups]
    obj.vertex_groups["Bone.001"].lock_weight = True
    limit(obj, tmp_path, max_influences=2)
    obj.vertex_groups["Bone.001"].lock_weight = False
    obj.vertex_groups["Bone.005"].lock_weight = True
    obj.vertex_groups.active_index = obj.vertex_groups["Bone.004"].index
    restore(tmp_path, capfd)
    assert [(g.name, g.lock_weight) for g in obj.vertex_groups] == [(n, n == "Bone.005") for n in names]
    assert obj.vertex_groups.active.name == "Bone.004"
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))


def test_restore_leaves_a_group_deleted_since_limit_deleted_and_says_so(vb, chain, tmp_path, capfd):
    obj, _ = chain
    names = [g.name for g in obj.vertex_groups]
    original = group_weights(vb, obj)
    limit(obj, tmp_path, max_influences=2)
    obj.vertex_groups.remove(obj.vertex_groups["Bone.006"])
    report, message = restore(tmp_path, capfd)
    kept = [n for n in names if n != "Bone.006"]
    assert [g.name for g in obj.vertex_groups] == kept
    assert report["deleted_since_limit"] == ["Bone.006"]
    assert "deleted since Limit, left deleted: 'Bone.006'" in message
    assert np.array_equal(group_weights(vb, obj, kept).view(np.uint32), original[:, [names.index(n) for n in kept]].view(np.uint32))


def test_restore_finds_a_group_renamed_with_its_bone(vb, chain, tmp_path, capfd):
    obj, arm = chain
    original = group_weights(vb, obj)
    limit(obj, tmp_path, max_influences=2)
    arm.data.bones["Bone.002"].name = "Spine"  # Blender renames the vertex group with the bone
    assert "Spine" in obj.vertex_groups and "Bone.002" not in obj.vertex_groups
    report, message = restore(tmp_path, capfd)
    assert report["renamed_groups"] == {"Bone.002": "Spine"}
    assert "renamed since Limit, put back under the new name: 'Bone.002' as 'Spine'" in message
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))


def test_limit_rewrites_only_the_groups_it_changes(vb, chain, tmp_path):
    obj, _ = chain
    extra = obj.vertex_groups.new(name="UserMask")
    extra.add(list(range(0, 10)), 0.0, "REPLACE")
    members = memberships(obj, "UserMask")
    report = limit(obj, tmp_path, max_influences=2)
    assert "UserMask" not in report["groups_changed"] and report["groups_changed"]
    assert memberships(obj, "UserMask") == members  # zero-weight members would not survive a rewrite
    assert list(obj.data["vblend_backup_groups"]) == report["groups_changed"]


def test_restore_keeps_a_group_order_the_user_changed_since_limit(vb, chain, tmp_path, capfd):
    obj, _ = chain
    names = [g.name for g in obj.vertex_groups]
    original = group_weights(vb, obj, names)
    limit(obj, tmp_path, max_influences=2)
    with bpy.context.temp_override(object=obj, active_object=obj):
        obj.vertex_groups.active_index = obj.vertex_groups["Bone.007"].index
        assert bpy.ops.object.vertex_group_move(direction="UP") == {"FINISHED"}
    reordered = [g.name for g in obj.vertex_groups]
    assert reordered != names
    restore(tmp_path, capfd)
    assert [g.name for g in obj.vertex_groups] == reordered
    assert obj.vertex_groups.active.name == "Bone.007"
    assert np.array_equal(group_weights(vb, obj, names).view(np.uint32), original.view(np.uint32))
