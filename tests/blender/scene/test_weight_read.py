"""The bridge's weight read (issue 17): the .blend-file route against Blender's own ``vertex.groups``.

Every case compares `DeformInputReader` (all three layouts it returns) with a
Python walk of ``mesh.vertices[i].groups``, which is what Blender itself
reports, on meshes whose group lists are deliberately untidy.
"""

import os
import tempfile

import bpy
import numpy as np
import pytest
from scene_tools import link_tube_from_a_library


def _walk(obj, names):
    """(V, G) float32 from Blender's own per-vertex lists: the reference."""
    index = {obj.vertex_groups[n].index: c for c, n in enumerate(names) if n in obj.vertex_groups}
    out = np.zeros((len(obj.data.vertices), len(names)), np.float32)
    for v in obj.data.vertices:
        for g in v.groups:
            if g.group in index:
                out[v.index, index[g.group]] = g.weight
    return out


def _grid_object(scene, name="grid", size=24):
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=size, y_subdivisions=size)
    obj = bpy.context.active_object
    obj.name = name
    return obj


def _untidy_groups(obj, group_count=40, seed=5):
    """Groups added in a shuffled order, members in random order, some weights 0, some vertices in none."""
    rng = np.random.default_rng(seed)
    vertex_count = len(obj.data.vertices)
    groups = [obj.vertex_groups.new(name=f"g{i:02d}") for i in range(group_count)]
    obj.vertex_groups.new(name="empty")  # a group with no members
    obj.vertex_groups.new(name="position")  # shadowed by a builtin attribute in Geometry Nodes
    for g in rng.permutation(group_count):
        members = rng.choice(vertex_count, size=vertex_count // 6, replace=False)
        for v in members:
            weight = 0.0 if rng.random() < 0.1 else float(rng.random())
            groups[g].add([int(v)], weight, "REPLACE")
    obj.vertex_groups["position"].add([0, 3, 5], 0.75, "REPLACE")
    # Vertex 1 in no group at all.
    for group in obj.vertex_groups:
        group.remove([1])


def _read_all(vb, obj, names):
    vertex_groups = vb.operators.vertex_groups
    with vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        dense = reader.read_weights(names)
        by_group = reader.read_group_weights(names)
        blocks = np.concatenate(list(reader.group_weight_blocks(names)), axis=0)
    return dense, by_group, blocks


def test_file_route_reads_what_blender_lists(vb, empty_scene):
    obj = _grid_object(empty_scene)
    _untidy_groups(obj)
    # Asked in another order than the mesh's, plus a name no group has.
    names = [g.name for g in obj.vertex_groups][::-1] + ["missing"]
    found = vb.operators.vertex_groups.read_weights_from_blend_file(obj)
    assert found is not None, "the .blend route must apply to a plain local mesh"
    assert found.vertex_count == len(obj.data.vertices)
    # Per weight, in Blender's own dvert order, zero weights included.
    for v in (0, 2, 7, len(obj.data.vertices) - 1):
        lo, hi = int(found.counts[:v].sum()), int(found.counts[: v + 1].sum())
        listed = [(g.group, g.weight) for g in obj.data.vertices[v].groups]
        assert list(zip(found.groups[lo:hi].tolist(), found.weights[lo:hi].tolist(), strict=True)) == listed
    assert found.counts[1] == 0
    expected = _walk(obj, names)
    dense, by_group, blocks = _read_all(vb, obj, names)
    np.testing.assert_array_equal(dense, expected)
    np.testing.assert_array_equal(by_group, expected.T)
    np.testing.assert_array_equal(blocks, expected.T)
    assert dense.dtype == by_group.dtype == np.float32 and dense.flags.c_contiguous and by_group.flags.c_contiguous


def test_file_route_with_shape_keys_and_many_groups(vb, empty_scene):
    """More groups than one block of the fallback (32), and shape keys on the mesh: same values."""
    obj = _grid_object(empty_scene, size=16)
    _untidy_groups(obj, group_count=70, seed=9)
    obj.shape_key_add(name="Basis")
    obj.shape_key_add(name="Key 1").data[0].co.z += 1.0
    names = [g.name for g in obj.vertex_groups]
    assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is not None
    dense, by_group, blocks = _read_all(vb, obj, names)
    expected = _walk(obj, names)
    np.testing.assert_array_equal(dense, expected)
    np.testing.assert_array_equal(by_group, expected.T)
    np.testing.assert_array_equal(blocks, expected.T)


def test_file_route_leaves_no_file_and_changes_nothing(vb, empty_scene, tmp_path, monkeypatch):
    obj = _grid_object(empty_scene, size=8)
    _untidy_groups(obj, group_count=5)
    # A temporary folder of its own: other vblend processes (a parallel test run) use the shared one with the same names.
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    before_ids = {(type(i).__name__, i.name) for c in (bpy.data.meshes, bpy.data.objects, bpy.data.libraries) for i in c}
    assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is not None
    assert os.listdir(tmp_path) == []
    assert {(type(i).__name__, i.name) for c in (bpy.data.meshes, bpy.data.objects, bpy.data.libraries) for i in c} == before_ids


def test_edit_mode_is_not_read_from_a_file(vb, empty_scene):
    """The edit mesh is not what a file write holds: the file route declines (the reader falls back)."""
    obj = _grid_object(empty_scene, size=6)
    _untidy_groups(obj, group_count=4)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is None
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is not None


def test_linked_mesh_is_not_read_from_a_file(vb, tube, tmp_path):
    """A linked mesh would be written as a reference: the file route declines and Geometry Nodes reads it."""
    obj = link_tube_from_a_library(tmp_path / "library.blend")
    assert obj.data.library is not None
    assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is None
    names = [g.name for g in obj.vertex_groups]
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        np.testing.assert_array_equal(reader.read_weights(names), _walk(obj, names))


@pytest.mark.parametrize("vertex_count", [1])
def test_single_vertex_and_no_groups(vb, empty_scene, vertex_count):
    mesh = bpy.data.meshes.new("one")
    mesh.from_pydata([(0.0, 0.0, 0.0)], [], [])
    obj = bpy.data.objects.new("one", mesh)
    empty_scene.collection.objects.link(obj)
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        assert reader.read_weights([]).shape == (vertex_count, 0)
    group = obj.vertex_groups.new(name="a")
    group.add([0], 0.5, "REPLACE")
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        np.testing.assert_array_equal(reader.read_weights(["a"]), [[0.5]])


def _decoy_by_texture_space(target, decoy):
    target.data.texco_mesh = decoy.data


def _decoy_by_shape_key_driver(target, decoy):
    target.shape_key_add(name="Basis")
    key = target.shape_key_add(name="Key 1")
    fcurve = key.driver_add("value")
    variable = fcurve.driver.variables.new()
    variable.targets[0].id = decoy
    variable.targets[0].data_path = "location.x"
    fcurve.driver.expression = variable.name


@pytest.mark.parametrize("link", [_decoy_by_texture_space, _decoy_by_shape_key_driver])
def test_file_route_reads_the_mesh_not_another_the_file_holds(vb, empty_scene, link):
    """The write also holds what the mesh uses (a texture-space mesh, a driver's object and its mesh):
    another mesh with as many vertices and weights of its own, written first (its name sorts first), is not read."""
    target = _grid_object(empty_scene, name="Z target", size=10)
    target.data.name = "Z target"
    target.vertex_groups.new(name="a").add([1, 2, 3], 0.25, "REPLACE")
    decoy = _grid_object(empty_scene, name="A decoy", size=10)
    decoy.data.name = "A decoy"
    decoy.vertex_groups.new(name="a").add(list(range(40)), 0.875, "REPLACE")
    link(target, decoy)
    found = vb.operators.vertex_groups.read_weights_from_blend_file(target)
    assert found is not None
    assert found.counts.tolist() == [1 if v in (1, 2, 3) else 0 for v in range(len(target.data.vertices))]
    dense, by_group, blocks = _read_all(vb, target, ["a"])
    np.testing.assert_array_equal(dense, _walk(target, ["a"]))
    np.testing.assert_array_equal(blocks, _walk(target, ["a"]).T)


@pytest.mark.parametrize("folder", ["removed", "not a folder"])
def test_an_unusable_temporary_folder_falls_back_to_geometry_nodes(vb, empty_scene, tmp_path, monkeypatch, folder):
    """The temporary folder gone (cleaned away mid-session) or not a folder: the file route declines, the read does not fail."""
    obj = _grid_object(empty_scene, size=8)
    _untidy_groups(obj, group_count=5)
    target = tmp_path / folder
    if folder == "not a folder":
        target.write_text("")
    monkeypatch.setattr(tempfile, "tempdir", str(target))
    assert vb.operators.vertex_groups.read_weights_from_blend_file(obj) is None
    names = [g.name for g in obj.vertex_groups]
    dense, by_group, blocks = _read_all(vb, obj, names)
    np.testing.assert_array_equal(dense, _walk(obj, names))
    np.testing.assert_array_equal(blocks, _walk(obj, names).T)


def test_the_rig_reads_the_same_from_weight_entries_as_from_dense_weights(vb, empty_scene, monkeypatch):
    """read_rig's per-weight route (the .blend's entries) against its dense route, on an untidy rig.

    Untidy: join orders unlike group order (Preserve Volume adds in join order), members with weight 0
    and vertices in no group (Bone Envelopes count membership), a bone with Deform off, an inverted
    mask group. Both routes must give the same influences, join order, mask and envelope vertices.
    """
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=4)
    rng = np.random.default_rng(3)
    vertex_count = len(obj.data.vertices)
    groups = list(obj.vertex_groups)
    for v in rng.choice(vertex_count, 40, replace=False).tolist():
        member = [g for g in groups if any(e.group == g.index for e in obj.data.vertices[v].groups)]
        if member:  # leave and re-join: now last in this vertex's list
            weight = member[0].weight(v)
            member[0].remove([v])
            member[0].add([v], weight, "REPLACE")
    groups[2].add(rng.choice(vertex_count, 30, replace=False).tolist(), 0.0, "ADD")  # zero-weight members
    for group in groups:
        group.remove(list(range(15)))  # in no group: envelopes move them
    groups[2].add(list(range(10, 15)), 0.0, "REPLACE")  # only a weight of 0: members, envelopes leave them
    mask = obj.vertex_groups.new(name="mask")
    for v in range(0, vertex_count, 3):
        mask.add([v], float(rng.random()), "REPLACE")
    arm.data.bones[groups[4].name].use_deform = False
    mod = obj.modifiers["Armature"]
    mod.vertex_group, mod.invert_vertex_group = "mask", True
    mod.use_bone_envelopes, mod.use_deform_preserve_volume = True, True

    def read():
        with vb.operators.scene.reading.read_rig(obj, empty_scene) as rig:
            return rig.stack.modifiers[0], rig.ignored_groups

    (by_entry, ignored), reader = read(), vb.operators.vertex_groups.DeformInputReader
    monkeypatch.setattr(reader, "read_weight_entries", lambda self, names: None)
    dense, dense_ignored = read()
    assert by_entry.weight_order == dense.weight_order == "JOINED"
    assert by_entry.bone_names == dense.bone_names and ignored == dense_ignored
    np.testing.assert_array_equal(by_entry.influences.bone_indices, dense.influences.bone_indices)
    np.testing.assert_array_equal(by_entry.influences.weights, dense.influences.weights)
    np.testing.assert_array_equal(by_entry.mask, dense.mask)
    assert by_entry.envelopes is not None and dense.envelopes is not None
    np.testing.assert_array_equal(by_entry.envelopes.by_envelope, dense.envelopes.by_envelope)
    assert by_entry.envelopes.by_envelope[:10].all() and not by_entry.envelopes.by_envelope[10:15].any()
