"""Odd scene states: missing libraries, modifiers the bake turned off, meshes shared by several
objects, reports that must describe what is on the mesh, and what Restore keeps of the user's later edits.

Each case asserts the exact message or the exact data on the mesh; a refusal changes nothing.
"""

import hashlib
import json
from pathlib import Path

import bpy
import numpy as np
import pytest
from scene_tools import link_tube_from_a_library, make_active, refusal_of, snapshot

ALL_OPERATORS = [
    ("verify", {}),
    ("limit_influences", {"max_influences": 1}),
    ("build_palette", {}),
    ("bake_shape_keys", {"frame_start": 1, "frame_end": 3}),
    ("select_over_limit", {"max_influences": 1}),
    ("select_over_palette", {}),
]


def build(vb, scene, **options):
    return vb.operators.verbs.demo.build_tube_rig(scene, **options)


TUBE_RIG = {"bone_count": 3, "max_influences": 3}


def group_weights(vb, obj, names=None) -> np.ndarray:
    names = [g.name for g in obj.vertex_groups] if names is None else names
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        return reader.read_weights(names)


def error_of(operator, **options) -> str:
    with pytest.raises(RuntimeError) as caught:
        operator(**options)
    return refusal_of(caught.value)


def run_cli(vb, tmp_path, *argv) -> tuple[int, list[dict]]:
    target = tmp_path / "lines.jsonl"
    if target.exists():
        target.unlink()
    verb, *rest = argv
    code = vb.operators.cli.main([verb, "--json", str(target), *rest])
    return code, [json.loads(line) for line in target.read_text().splitlines()]


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# A missing linked library ----------------------------------------------------------------------------


def _link_the_tube_from_a_library(vb, folder: Path) -> Path:
    """A new file that links Tube and TubeRig from folder/lib.blend (written here); returns lib.blend's path."""
    bpy.ops.wm.read_homefile(use_empty=True)
    build(vb, bpy.context.scene, bone_count=3, max_influences=3)
    library = folder / "lib.blend"
    link_tube_from_a_library(library)
    return library


def _library_with_the_rig(vb, folder: Path, *, bake_and_cap: bool) -> tuple[Path, Path]:
    """lib.blend holds the tube and its rig; main.blend links TubeRig and deforms a local copy with it.

    Then lib.blend is deleted: main.blend's TubeRig, and the linked Tube, are placeholders.
    """
    library = _link_the_tube_from_a_library(vb, folder)
    local, local_rig = build(vb, bpy.context.scene, name="Local", bone_count=3, max_influences=3)
    local.modifiers["Armature"].object = bpy.data.objects["TubeRig", str(library)]
    local.parent = None
    bpy.data.objects.remove(local_rig)
    make_active(local)
    if bake_and_cap:
        assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
        assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    main = folder / "main.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(main))
    bpy.ops.wm.read_homefile(use_empty=True)
    library.unlink()
    return main, library


def _missing(what: str, name: str, library: Path, needed_by: str = "") -> str:
    return (
        f"Put back the library file of {what.lower()} '{name}'{needed_by} (or relink it with File > External Data > "
        "Find Missing Files, or Relocate in the Outliner's Blender File view) and reopen the file: Blender keeps only "
        f"a placeholder without data for it. It is linked from library '//lib.blend' ('{library}'), which is missing."
    )


@pytest.mark.parametrize("operator, options", ALL_OPERATORS + [("export_frames", {"format": "NPZ"})])
def test_a_missing_library_is_named_by_every_operator(vb, tmp_path, operator, options):
    main, library = _library_with_the_rig(vb, tmp_path, bake_and_cap=True)
    bpy.ops.wm.open_mainfile(filepath=str(main))
    assert bpy.data.libraries[0].is_missing
    if operator == "export_frames":
        options = dict(options, filepath=str(tmp_path / "out.npz"))
    local = bpy.data.objects["Local"]
    make_active(local)
    before = snapshot(vb, local)
    needed_by = " (the object of Armature modifier 'Armature' on 'Local')"
    shown = vb.operators.common.ui_message  # the UI's report: its long library path shortened (issue 27)
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == shown(_missing("Object", "TubeRig", library, needed_by))
    assert snapshot(vb, local) == before
    # The linked mesh itself is a placeholder Empty: named with its library, not "of type EMPTY".
    placeholder = bpy.data.objects["Tube"]
    assert placeholder.type == "EMPTY" and placeholder.data is None
    make_active(placeholder)
    # Every poll lets a placeholder through, so that the operator names the missing library in full.
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == shown(_missing("Object", "Tube", library))
    assert not (tmp_path / "out.npz").exists()


def test_restore_needs_no_armature_and_works_with_the_library_missing(vb, tmp_path):
    main, _library = _library_with_the_rig(vb, tmp_path, bake_and_cap=True)
    bpy.ops.wm.open_mainfile(filepath=str(main))
    local = bpy.data.objects["Local"]
    make_active(local)
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert "vblend_backup_groups" not in local.data


@pytest.mark.parametrize("verb", ["verify", "limit", "palette", "bake", "export"])
def test_a_missing_library_is_named_by_every_cli_verb(vb, tmp_path, verb):
    main, library = _library_with_the_rig(vb, tmp_path, bake_and_cap=True)
    before = file_digest(main)
    extra = ["--output", str(tmp_path / "out.npz"), "--format", "NPZ"] if verb == "export" else []
    code, lines = run_cli(vb, tmp_path, verb, *extra, str(main))
    needed_by = " (the object of Armature modifier 'Armature' on 'Local')"
    assert code == 2
    assert lines[0]["error"] == _missing("Object", "TubeRig", library, needed_by)
    # Asked for the linked mesh by name: its placeholder is named.
    code, lines = run_cli(vb, tmp_path, verb, "--object", "Tube", *extra, str(main))
    assert code == 2 and lines[0]["error"] == _missing("Object", "Tube", library)
    assert file_digest(main) == before
    assert not (tmp_path / "out.npz").exists()


def test_cli_names_a_missing_library_when_it_finds_no_mesh(vb, tmp_path):
    # Only the linked tube deforms: with its library gone the file has no mesh, only placeholders.
    library = _link_the_tube_from_a_library(vb, tmp_path)
    main = tmp_path / "main.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(main))
    library.unlink()
    code, lines = run_cli(vb, tmp_path, "verify", str(main))
    assert code == 2
    assert lines[0]["error"] in (_missing("Object", "Tube", library), _missing("Object", "TubeRig", library))


# Armature modifiers disabled (by the bake, or by the user) ------------------------------------------


BAKED_OFF = (
    "Mesh 'Tube': Armature modifier 'Armature' is disabled in the viewport (vblend.bake_shape_keys with Turn Off "
    "Armature turns it off after baking, and the mesh has baked keys), so Blender does not deform the mesh with "
    "it: turn it back on (Show in Viewport) to verify, cap, split into palettes or bake it."
)
USER_OFF = (
    "Mesh 'Tube': Armature modifier 'Armature' is disabled in the viewport, so Blender does not deform the mesh "
    "with it: turn it back on (Show in Viewport) to verify, cap, split into palettes or bake it."
)


@pytest.mark.parametrize("operator, options", ALL_OPERATORS)
def test_after_the_bake_turned_the_modifier_off_every_operator_says_so(vb, tube, operator, options):
    obj, _arm = tube
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4, disable_modifier=True) == {"FINISHED"}
    before = snapshot(vb, obj)
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == BAKED_OFF
    assert snapshot(vb, obj) == before
    # Turned back on, it works again.
    obj.modifiers["Armature"].show_viewport = True
    assert getattr(bpy.ops.vblend, operator)(**options) == {"FINISHED"}


@pytest.mark.parametrize("operator, options", ALL_OPERATORS)
def test_a_modifier_the_user_turned_off_is_named(vb, tube, operator, options):
    obj, _arm = tube
    obj.modifiers["Armature"].show_viewport = False
    before = snapshot(vb, obj)
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == USER_OFF
    assert snapshot(vb, obj) == before


def test_the_cli_names_the_disabled_modifier(vb, tube, tmp_path):
    obj, _arm = tube
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4, disable_modifier=True) == {"FINISHED"}
    path = tmp_path / "baked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    for verb in ("verify", "limit", "bake"):
        code, lines = run_cli(vb, tmp_path, verb, str(path))
        assert (code, lines[0]["error"]) == (2, BAKED_OFF)


# Linked duplicates: two objects sharing one mesh ----------------------------------------------------


def state(vb, obj) -> dict:
    """snapshot() plus the mesh's custom properties, vblend's attribute values and the active group."""
    result = snapshot(vb, obj)
    mesh = obj.data
    result["custom"] = {
        k: (v.to_dict() if hasattr(v, "to_dict") else list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v)
        for k, v in mesh.items()
    }
    for attribute in mesh.attributes:
        if attribute.name.startswith((".vblend", "vblend")) and vb.operators.bridge.attribute_supported(attribute.data_type):
            domain, data_type, values = vb.operators.bridge.read_attribute(mesh, attribute.name)
            result[attribute.name] = (domain, data_type, values.tobytes())
    result["active_color"] = mesh.color_attributes.active_color_name
    result["active_group"] = obj.vertex_groups.active_index
    return result


def messages(capfd) -> list[str]:
    return [line for line in capfd.readouterr().out.splitlines() if line.startswith(("Info: ", "Warning: "))]


@pytest.fixture
def twin(tube, empty_scene):
    """The tube and a linked duplicate of it (Alt+D): another object on the same mesh."""
    obj, _arm = tube
    other = bpy.data.objects.new("Twin", obj.data)
    empty_scene.collection.objects.link(other)
    make_active(obj)
    return obj, other


def test_limit_on_a_shared_mesh_warns_and_names_the_other_objects(vb, twin, tmp_path, capfd):
    obj, other = twin
    capfd.readouterr()
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=1, report_path=str(path)) == {"FINISHED"}
    report = json.loads(path.read_text())
    assert report["shared_with"] == ["Twin"]
    (line,) = [m for m in messages(capfd) if "'Tube'" in m]
    assert line.startswith("Warning: ")
    assert "the mesh is shared: 'Twin' use the same weights and now have them capped too" in line
    assert other.data == obj.data  # not refused: the user may mean it

    path = tmp_path / "restore.json"
    assert bpy.ops.vblend.restore_influences(report_path=str(path)) == {"FINISHED"}
    assert json.loads(path.read_text())["shared_with"] == ["Twin"]
    assert any(m.startswith("Warning: ") and "the mesh is shared: 'Twin' change too" in m for m in messages(capfd))


def test_palette_and_bake_on_a_shared_mesh_warn(vb, twin, tmp_path, capfd):
    obj, _other = twin
    capfd.readouterr()
    path = tmp_path / "palette.json"
    assert bpy.ops.vblend.build_palette(report_path=str(path)) == {"FINISHED"}
    assert json.loads(path.read_text())["shared_with"] == ["Twin"]
    assert any(m.startswith("Warning: ") and "the mesh is shared: 'Twin' get the same subsets" in m for m in messages(capfd))
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    assert any(
        m.startswith("Warning: ") and "the mesh is shared: 'Twin' have the baked keys too" in m for m in messages(capfd)
    )


def test_a_mesh_of_its_own_gets_no_shared_warning(vb, tube, tmp_path, capfd):
    capfd.readouterr()
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(max_influences=2, report_path=str(path)) == {"FINISHED"}
    assert json.loads(path.read_text())["shared_with"] == []
    assert not any("shared" in m for m in messages(capfd))


def test_cli_bake_lists_the_other_users(vb, twin, tmp_path):
    path = tmp_path / "twin.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    code, lines = run_cli(vb, tmp_path, "bake", "--object", "Tube", str(path))
    assert code == 0 and lines[0]["objects"][0]["shared_with"] == ["Twin"]


# A report describes what is on the mesh, or is not written ------------------------------------------

EARLIER = b'{"an earlier report": true}\n'


def _fail_once(monkeypatch, module, name, on_call: int):
    """Make module.name raise on its on_call-th call (rollbacks then use the real one)."""
    real = getattr(module, name)
    calls = {"n": 0}

    def faulty(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == on_call:
            raise MemoryError(f"injected fault in {name}")
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, faulty)
    return calls


def _module(vb, dotted: str):
    """The operators module at ``dotted`` ('bridge', 'verbs.palette')."""
    module = vb.operators
    for part in dotted.split("."):
        module = getattr(module, part)
    return module


@pytest.mark.parametrize(
    "module, step, on_call",
    [
        ("vertex_groups", "replace_vertex_groups", 1),  # the first write: the capped groups
        ("bridge", "write_point_colors", 1),  # the last: the heatmap
    ],
)
def test_a_failed_limit_leaves_the_earlier_report_untouched(vb, tube, tmp_path, monkeypatch, module, step, on_call):
    obj, _arm = tube
    path = tmp_path / "limit.json"
    path.write_bytes(EARLIER)
    before = state(vb, obj)
    calls = _fail_once(monkeypatch, _module(vb, module), step, on_call)
    with pytest.raises(RuntimeError, match=f"injected fault in {step}"):
        bpy.ops.vblend.limit_influences(max_influences=1, report_path=str(path))
    assert calls["n"] >= on_call
    monkeypatch.undo()
    assert path.read_bytes() == EARLIER
    assert state(vb, obj) == before


@pytest.mark.parametrize(
    "module, step, on_call",
    [
        ("bridge", "write_attribute", 1),  # the first write: the subsets
        ("verbs.palette", "set_active_names", 1),  # the last
    ],
)
def test_a_failed_palette_leaves_the_earlier_report_untouched(vb, tube, tmp_path, monkeypatch, module, step, on_call):
    obj, _arm = tube
    path = tmp_path / "palette.json"
    assert bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=2, fit_faces=True, report_path=str(path)) == {
        "FINISHED"
    }
    earlier = path.read_bytes()
    before = state(vb, obj)
    _fail_once(monkeypatch, _module(vb, module), step, on_call)
    with pytest.raises(RuntimeError, match="injected fault"):
        bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=3, show_colors=True, report_path=str(path))
    monkeypatch.undo()
    assert path.read_bytes() == earlier
    assert state(vb, obj) == before


@pytest.mark.parametrize(
    ("module", "step", "on_call"), [("vertex_groups", "replace_vertex_groups", 1), ("bridge", "remove_attribute", 7)]
)
def test_a_failed_restore_leaves_the_earlier_report_untouched(vb, tube, tmp_path, monkeypatch, module, step, on_call):
    obj, _arm = tube
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    path = tmp_path / "restore.json"
    path.write_bytes(EARLIER)
    before = state(vb, obj)
    _fail_once(monkeypatch, _module(vb, module), step, on_call)
    with pytest.raises(RuntimeError, match=f"injected fault in {step}"):
        bpy.ops.vblend.restore_influences(report_path=str(path))
    monkeypatch.undo()
    assert path.read_bytes() == EARLIER
    assert state(vb, obj) == before


@pytest.mark.parametrize(
    "operator, options",
    [("limit_influences", {"max_influences": 1}), ("build_palette", {}), ("restore_influences", {})],
)
def test_a_report_that_cannot_be_written_puts_the_mesh_back(vb, tube, tmp_path, operator, options):
    # The report is written last; when it fails (here: its folder is gone) the mesh is put back,
    # so no operator leaves the mesh changed without the report it was asked for.
    obj, _arm = tube
    if operator == "restore_influences":
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    before = state(vb, obj)
    missing = tmp_path / "gone" / "report.json"
    with pytest.raises(RuntimeError, match="gone"):
        getattr(bpy.ops.vblend, operator)(report_path=str(missing), **options)
    assert state(vb, obj) == before
    assert not missing.parent.exists()


# Other odd scene states ---------------------------------------------------------------------------


@pytest.mark.parametrize("operator, options", ALL_OPERATORS)
def test_dynamic_topology_sculpting_is_refused(vb, tube, operator, options):
    # Measured before the refusal: Limit and the bake ran, and leaving Sculpt Mode wrote the BMesh
    # back over the mesh: the groups were the originals again, the stream and backup attributes
    # gone, the baked keys replaced by Basis.
    obj, _arm = tube
    assert bpy.ops.object.mode_set(mode="SCULPT") == {"FINISHED"}
    assert bpy.ops.sculpt.dynamic_topology_toggle() == {"FINISHED"}
    before = snapshot(vb, obj)
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == (
        "Mesh 'Tube' is in Sculpt Mode with Dynamic Topology, which keeps its geometry outside the mesh data: "
        "turn Dyntopo off or leave Sculpt Mode first."
    )
    assert snapshot(vb, obj) == before
    bpy.ops.sculpt.dynamic_topology_toggle()
    assert getattr(bpy.ops.vblend, operator)(**options) == {"FINISHED"}  # plain sculpting is fine


@pytest.mark.parametrize("how", ["excluded", "hidden"])
def test_writing_operators_run_on_a_mesh_in_an_excluded_or_hidden_collection(vb, tube, empty_scene, tmp_path, how):
    obj, _arm = tube
    original = group_weights(vb, obj)
    collection = bpy.data.collections.new("Props")
    empty_scene.collection.children.link(collection)
    empty_scene.collection.objects.unlink(obj)
    collection.objects.link(obj)
    if how == "excluded":
        bpy.context.view_layer.layer_collection.children["Props"].exclude = True
    else:
        collection.hide_viewport = True
    with bpy.context.temp_override(active_object=obj, object=obj):
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
        assert (np.count_nonzero(group_weights(vb, obj), axis=1) <= 1).all()
        assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
        assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original.view(np.uint32))
    assert [kb.name for kb in obj.data.shape_keys.key_blocks] == ["Basis", "vblend_0001", "vblend_0002", "vblend_0003"]


def test_restore_after_vertices_were_deleted_puts_back_the_remaining_ones(vb, tube, tmp_path):
    import bmesh

    obj, _arm = tube
    original = group_weights(vb, obj)
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    mesh = bmesh.new()
    mesh.from_mesh(obj.data)
    bmesh.ops.delete(mesh, geom=mesh.verts[:12], context="VERTS")
    mesh.to_mesh(obj.data)
    mesh.free()
    path = tmp_path / "restore.json"
    assert bpy.ops.vblend.restore_influences(report_path=str(path)) == {"FINISHED"}
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), original[12:].view(np.uint32))
    assert json.loads(path.read_text())["vertices_changed_since_limit"] is True


def test_a_local_object_whose_mesh_is_in_a_missing_library_is_named(vb, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    build(vb, bpy.context.scene, bone_count=3, max_influences=3)
    library = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.meshes = ["Tube"]
    local = bpy.data.objects.new("LocalObj", dst.meshes[0])
    bpy.context.scene.collection.objects.link(local)
    rig = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    bpy.context.scene.collection.objects.link(rig)
    local.modifiers.new("Armature", "ARMATURE").object = rig
    main = tmp_path / "main.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(main))
    library.unlink()
    bpy.ops.wm.open_mainfile(filepath=str(main))
    make_active(bpy.data.objects["LocalObj"])
    expected = vb.operators.common.ui_message(_missing("Mesh", "Tube", library, " (the data of 'LocalObj')"))
    for operator, options in ALL_OPERATORS:
        assert error_of(getattr(bpy.ops.vblend, operator), **options) == expected


def test_restore_refuses_when_the_saved_weights_are_gone(vb, tube):
    # Hidden attributes removed behind vblend's back: restoring "nothing" would zero the groups.
    obj, _arm = tube
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    for name in [a.name for a in obj.data.attributes if a.name.startswith(".vblend_backup")]:
        obj.data.attributes.remove(obj.data.attributes[name])
    before = state(vb, obj)
    assert error_of(bpy.ops.vblend.restore_influences) == (
        "Mesh 'Tube': the weights Limit Influences saved are gone (the hidden attributes '.vblend_backup_group_0' "
        "... are missing): nothing can be restored; Limit's groups are left as they are."
    )
    assert state(vb, obj) == before


def _set_group_index(mesh, index: int) -> None:
    mesh.attributes[".vblend_backup_group_0"].data[0].value = index


def _retype_attribute(mesh, name: str) -> None:
    mesh.attributes.remove(mesh.attributes[name])
    mesh.attributes.new(name, "FLOAT_VECTOR", "POINT")


@pytest.mark.parametrize(
    "key, damage, what",
    [
        ("vblend_backup_groups", "garbage", "it should be a list of group names"),
        ("vblend_backup_groups", ["Nope"], "it lists 1 groups, and the saved weights name group"),
        ("vblend_backup_groups", [1, 2], "it should be a list of group names"),
        ("vblend_backup_written", 3, "it should be a list of fingerprints"),
        ("vblend_backup_written", ["x"], "it has 1 entries for"),
        ("vblend_backup_edited", ["NotAGroup"], "it names 'NotAGroup', a group the backup lacks"),
        ("vblend_backup_vertex_count", "x", "it should be a vertex count"),
        ("vblend_backup_vertex_count", -4, "it should be a vertex count"),
        (".vblend_backup_weight_0", _retype_attribute, "it should be a FLOAT attribute on the points"),
        ("vblend_backup_groups", lambda mesh, key: _set_group_index(mesh, -5), "the saved weights name group -5"),
    ],
)
def test_damaged_backup_bookkeeping_is_refused_by_name(vb, tube, key, damage, what):
    # These show in Mesh > Custom Properties, so a user can edit them: a traceback before.
    obj, _arm = tube
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    if callable(damage):
        damage(obj.data, key)
    else:
        obj.data[key] = damage
    before = state(vb, obj)
    for operator, options in (("restore_influences", {}), ("limit_influences", {"max_influences": 1})):
        message = error_of(getattr(bpy.ops.vblend, operator), **options)
        kind = "hidden attribute" if key.startswith(".") else "custom property"
        assert message.startswith(f"Mesh 'Tube': the {kind} '{key}' that Limit Influences keeps") and what in message
        assert state(vb, obj) == before


@pytest.mark.parametrize(
    "name, data_type, domain, operator, options",
    [
        ("vblend_blend_weights", "QUATERNION", "POINT", "limit_influences", {"max_influences": 1}),
        ("vblend_capping_error", "INT8", "EDGE", "limit_influences", {"max_influences": 1}),
        ("vblend_verify_error", "STRING", "POINT", "verify", {"write_heatmap": True}),
    ],
)
def test_an_attribute_of_the_users_with_a_name_vblend_writes_is_refused(vb, tube, name, data_type, domain, operator, options):
    # A type vblend never writes is the user's own; it was a KeyError traceback before.
    obj, _arm = tube
    obj.data.attributes.new(name, data_type, domain)
    before = state(vb, obj)
    assert error_of(getattr(bpy.ops.vblend, operator), **options) == (
        f"Mesh 'Tube' has an attribute '{name}' of type {data_type}; vblend would replace it: rename it first."
    )
    assert state(vb, obj) == before


def test_a_reference_key_named_like_a_baked_frame_is_refused_not_replaced(vb, tube):
    # Before: the re-bake removed it as an earlier baked key, and the user's next key became the rest shape.
    obj, _arm = tube
    obj.shape_key_add(name="Basis").name = "vblend_0002"
    obj.shape_key_add(name="Smile")
    before = state(vb, obj)
    assert error_of(bpy.ops.vblend.bake_shape_keys, frame_start=1, frame_end=3) == (
        "The reference shape key of 'Tube' is named 'vblend_0002', the name vblend gives the key it bakes for that "
        "frame: rename it (Basis) before baking."
    )
    assert state(vb, obj) == before
    assert vb.operators.scene.baked.baked_keys(obj) == []  # nor is it exported as a frame


def test_a_failed_limit_writes_no_report_where_there_was_none(vb, tube, tmp_path, monkeypatch):
    # Before: the report was written first and said "vertices_changed: 288" about a mesh left unchanged.
    obj, _arm = tube
    path = tmp_path / "limit.json"
    before = state(vb, obj)
    _fail_once(monkeypatch, vb.operators.bridge, "write_point_colors", 1)
    with pytest.raises(RuntimeError, match="injected fault in write_point_colors"):
        bpy.ops.vblend.limit_influences(max_influences=1, report_path=str(path))
    monkeypatch.undo()
    assert not path.exists()
    assert state(vb, obj) == before


def _members(obj, group: str) -> list[tuple[int, float]]:
    index = obj.vertex_groups[group].index
    return [(v.index, g.weight) for v in obj.data.vertices for g in v.groups if g.group == index]


@pytest.mark.parametrize("operator", ["limit_influences", "restore_influences"])
def test_a_bad_report_path_leaves_the_other_groups_members_alone(vb, tube, tmp_path, operator):
    # The mesh is put back when the report fails: only the groups vblend rewrote are rewritten back,
    # so a group of the user's keeps even its members of weight 0.
    obj, _arm = tube
    if operator == "restore_influences":
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    mask = obj.vertex_groups.new(name="UserMask")
    mask.add(list(range(20)), 0.0, "REPLACE")
    mask.add(list(range(20, 30)), 0.5, "REPLACE")
    members = _members(obj, "UserMask")
    before = state(vb, obj)
    with pytest.raises(RuntimeError, match="gone"):
        options = {"max_influences": 1} if operator == "limit_influences" else {}
        getattr(bpy.ops.vblend, operator)(report_path=str(tmp_path / "gone" / "report.json"), **options)
    assert state(vb, obj) == before
    assert _members(obj, "UserMask") == members


# Writes on a shared mesh, Edit Mode on a linked duplicate, Verify's report after its heatmap ---------


@pytest.mark.parametrize(
    "operator, options, warning",
    [
        ("verify", {"write_heatmap": True}, "the mesh is shared: 'Twin' show the heatmap too"),
        ("select_over_limit", {"max_influences": 1}, "the mesh is shared: 'Twin' get the same selection"),
        ("select_over_palette", {}, "the mesh is shared: 'Twin' get the same selection"),
    ],
)
def test_heatmap_and_selection_on_a_shared_mesh_warn(vb, twin, capfd, operator, options, warning):
    capfd.readouterr()
    assert getattr(bpy.ops.vblend, operator)(**options) == {"FINISHED"}
    (line,) = [m for m in messages(capfd) if "'Tube'" in m or "Tube" in m]
    assert line.startswith("Warning: ") and line.endswith(warning), line


def test_verify_without_heatmap_on_a_shared_mesh_writes_nothing_and_does_not_warn(vb, twin, capfd):
    capfd.readouterr()
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    assert not any("shared" in m for m in messages(capfd))


@pytest.mark.parametrize("operator, options", ALL_OPERATORS + [("restore_influences", {})])
def test_edit_mode_on_a_linked_duplicate_names_the_object_in_edit_mode(vb, twin, operator, options):
    obj, other = twin
    if operator == "restore_influences":
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    make_active(other)
    bpy.ops.object.mode_set(mode="EDIT")
    make_active(obj)
    assert (obj.mode, other.mode, obj.data.is_editmode) == ("OBJECT", "EDIT", True)
    message = error_of(getattr(bpy.ops.vblend, operator), **options)
    assert message == (
        "Mesh 'Tube' shares its mesh data with 'Twin', which is in Edit Mode: "
        "leave Edit Mode on it first so its edits reach the mesh data."
    ), message
    assert other.mode == "EDIT"


@pytest.mark.parametrize("fail", ["heatmap", "report"])
def test_verify_writes_its_report_after_the_heatmap(vb, tube, tmp_path, monkeypatch, fail):
    obj, _arm = tube
    path = tmp_path / "verify.json"
    path.write_bytes(EARLIER)
    before = state(vb, obj)
    if fail == "heatmap":
        _fail_once(monkeypatch, vb.operators.bridge, "write_point_colors", 1)
        with pytest.raises(RuntimeError, match="injected fault in write_point_colors"):
            bpy.ops.vblend.verify(write_heatmap=True, report_path=str(path))
        monkeypatch.undo()
        assert path.read_bytes() == EARLIER
    else:
        _fail_once(monkeypatch, vb.operators.files, "write_json", 1)
        with pytest.raises(RuntimeError, match="injected fault in write_json"):
            bpy.ops.vblend.verify(write_heatmap=True, report_path=str(path))
        monkeypatch.undo()
        assert path.read_bytes() == EARLIER
    assert state(vb, obj) == before
    assert vb.operators.names.VERIFY_HEATMAP not in obj.data.attributes
    assert bpy.ops.vblend.verify(write_heatmap=True, report_path=str(path)) == {"FINISHED"}
    assert json.loads(path.read_text())["object"] == "Tube"
    assert vb.operators.names.VERIFY_HEATMAP in obj.data.attributes


def _fail_on_temporary_group(monkeypatch, vb, on_call: int):
    """Make replace_vertex_groups stop part way: its on_call-th temporary group attribute fails."""
    real = vb.operators.vertex_groups._set_point_attribute
    calls = {"n": 0}

    def faulty(mesh, name, values, data_type):
        if name == vb.operators.names.TEMP_PREFIX + "_group":
            calls["n"] += 1
            if calls["n"] == on_call:
                raise MemoryError("injected fault in replace_vertex_groups")
        return real(mesh, name, values, data_type)

    monkeypatch.setattr(vb.operators.vertex_groups, "_set_point_attribute", faulty)
    return calls


@pytest.mark.parametrize("operator", ["limit_influences", "restore_influences"])
@pytest.mark.parametrize("on_call", [1, 2, 3])
def test_a_write_that_stops_part_way_is_rolled_back_exactly(vb, tube, monkeypatch, operator, on_call):
    # Before: a stop inside the group rewrite left the groups out of order, and the rollback
    # rewrote every group, dropping the zero-weight members of the groups vblend never touched.
    obj, _arm = tube
    if operator == "restore_influences":
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    mask = obj.vertex_groups.new(name="UserMask")
    mask.add(list(range(20)), 0.0, "REPLACE")
    mask.add(list(range(20, 30)), 0.5, "REPLACE")
    obj.vertex_groups["Bone.001"].add([0, 1, 2], 0.0, "REPLACE")  # members at 0 of a group vblend rewrites
    obj.vertex_groups.active_index = 1
    members = {g.name: _members(obj, g.name) for g in obj.vertex_groups}
    before = state(vb, obj)
    calls = _fail_on_temporary_group(monkeypatch, vb, on_call)
    options = {"max_influences": 1} if operator == "limit_influences" else {}
    with pytest.raises(RuntimeError, match="injected fault in replace_vertex_groups"):
        getattr(bpy.ops.vblend, operator)(**options)
    assert calls["n"] >= on_call
    monkeypatch.undo()
    assert state(vb, obj) == before
    assert {g.name: _members(obj, g.name) for g in obj.vertex_groups} == members
    assert not [a.name for a in obj.data.attributes if a.name.startswith(".vblend_tmp")]


@pytest.mark.parametrize("active", [-1, 2])
def test_limit_and_restore_keep_the_active_group_or_none(vb, tube, active):
    # Before: with no active group, Limit left the first rewritten group active (converting an
    # attribute to a group makes it active) and Restore kept that.
    obj, _arm = tube
    obj.vertex_groups.active_index = active
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    assert obj.vertex_groups.active_index == active
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    assert obj.vertex_groups.active_index == active
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert obj.vertex_groups.active_index == active


def _hide_in_edit_mode(obj, vertices: np.ndarray) -> None:
    """Hide these vertices (and the edges and faces they touch) as H in Edit Mode does; stays in Edit Mode."""
    mask = np.zeros(len(obj.data.vertices), bool)
    mask[vertices] = True
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    obj.data.vertices.foreach_set("select", mask)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.hide(unselected=False)


def _flags(collection, name: str) -> np.ndarray:
    values = np.zeros(len(collection), bool)
    collection.foreach_get(name, values)
    return values


@pytest.mark.parametrize(
    "operator, options, elements",
    [
        ("select_over_limit", {"max_influences": 1}, "vertices"),
        ("select_over_palette", {"profile": "CUSTOM", "palette_size": 2}, "faces"),
    ],
)
def test_select_operators_leave_hidden_elements_unselected(vb, tube, capfd, operator, options, elements):
    # Before: hidden vertices (faces) were selected too, so Delete in Edit Mode removed geometry the user
    # had hidden and could not see.
    obj, _arm = tube
    _hide_in_edit_mode(obj, np.arange(100))
    capfd.readouterr()
    assert getattr(bpy.ops.vblend, operator)(**options) == {"FINISHED"}
    assert obj.mode == "EDIT"
    bpy.ops.object.mode_set(mode="OBJECT")
    mesh = obj.data
    collection = mesh.vertices if elements == "vertices" else mesh.polygons
    hidden, selected = _flags(collection, "hide"), _flags(collection, "select")
    assert hidden.any() and selected.any()
    assert not (hidden & selected).any()
    assert not (_flags(mesh.vertices, "hide") & _flags(mesh.vertices, "select")).any()
    if elements == "vertices":
        found = vb.operators.verbs.influences.over_limit_mask(obj, bpy.context.scene, 1)
    else:
        found = vb.operators.verbs.palette.over_palette_mask(obj, bpy.context.scene, 2)
    assert (found & hidden).any() and (found & ~hidden).any()
    assert np.array_equal(selected, found & ~hidden)
    (line,) = [m for m in messages(capfd) if "Tube" in m]
    assert line.startswith(f"Warning: {int(found.sum())} {elements} of 'Tube'")
    assert line.endswith(
        f"; {int((found & hidden).sum())} of those {elements} are hidden and not selected (Alt+H reveals them)"
    ), line


@pytest.mark.parametrize("active_key", ["Smile", "Basis"])
def test_bake_refuses_a_pinned_shape_key(vb, tube, active_key):
    # Before: with Shape Key Lock on, the bake silently baked 'Smile' in at full strength (its value 0),
    # 0.21 units off the frames the unpinned mesh shows, and said no user key was active.
    obj, _arm = tube
    obj.shape_key_add(name="Basis")
    smile = obj.shape_key_add(name="Smile")
    co = np.empty(len(smile.points) * 3, np.float32)
    smile.points.foreach_get("co", co)
    smile.points.foreach_set("co", co + 0.2)
    smile.value = 0.0 if active_key == "Smile" else 0.5
    obj.active_shape_key_index = obj.data.shape_keys.key_blocks.find(active_key)
    obj.show_only_shape_key = True
    before = state(vb, obj)
    message = error_of(bpy.ops.vblend.bake_shape_keys, frame_start=1, frame_end=3, use_action_range=False)
    assert message == (
        f"Mesh 'Tube' has Shape Key Lock on (pin in the Shape Keys panel): Blender then shows only '{active_key}' "
        "at full strength, and the baked frames would hold that instead of the shape-key mix; turn the pin off to bake."
    )
    assert state(vb, obj) == before
    obj.show_only_shape_key = False
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3, use_action_range=False) == {"FINISHED"}


def test_limit_refuses_an_armature_in_rest_position_for_action_poses(vb, tube):
    # Before: every action frame was the rest pose, so Limit reported "max error 0" for a cap that moves
    # vertices 0.15 units once posed, and OPTIMAL fitted the weights to no motion at all.
    obj, arm = tube
    arm.data.pose_position = "REST"
    before = state(vb, obj)
    message = error_of(bpy.ops.vblend.limit_influences, max_influences=1)
    assert message == (
        f"Armature '{arm.name}' is in Rest Position, so every frame is the rest pose: Limit Influences measures "
        "(and fits) the capped weights of 'Tube' on those frames; switch it to Pose Position."
    )
    assert state(vb, obj) == before
    # Without an action Limit samples rotations from the rest heads, not from the pose: that still works.
    arm.animation_data_clear()
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}


def test_verify_warns_that_an_armature_in_rest_position_deforms_nothing(vb, tube, capfd):
    obj, arm = tube
    arm.data.pose_position = "REST"
    capfd.readouterr()
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    (line,) = [m for m in messages(capfd) if "Tube" in m]
    assert line.startswith("Warning: verify passed on 'Tube'")
    assert line.endswith(f"; armature '{arm.name}' is in Rest Position: nothing deforms, only the rest shape was compared")
    arm.data.pose_position = "POSE"
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    assert [m for m in messages(capfd) if "Tube" in m][0].startswith("Info: ")


def test_limit_and_restore_keep_members_of_weight_zero(vb, tube):
    # Before: each group Limit rewrote lost its members of weight 0 (a weight read cannot tell them from
    # non-members), and Restore could not bring them back; weights 1e-7 and 1 - 1e-7 came back already.
    obj, _arm = tube
    group = obj.vertex_groups["Bone.000"]
    group.add([0, 1, 2], 0.0, "REPLACE")
    group.add([3, 4], 1e-7, "REPLACE")
    group.add([5, 6], 1 - 1e-7, "REPLACE")
    group.lock_weight = True  # locked groups are capped too (as Blender's Limit Total does)
    obj.vertex_groups.new(name="Empty")
    members = {g.name: _members(obj, g.name) for g in obj.vertex_groups}
    before = state(vb, obj)
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    assert "Bone.000" in list(obj.data["vblend_backup_groups"])
    capped = {name: dict(_members(obj, name)) for name in members}
    assert all(capped["Bone.000"].get(v) == 0.0 for v in (0, 1, 2))  # Limit did not change them: kept
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert {g.name: _members(obj, g.name) for g in obj.vertex_groups} == members
    assert state(vb, obj) == before


@pytest.mark.parametrize("what", ["vertex group", "attribute"])
@pytest.mark.parametrize("operator", ["limit_influences", "restore_influences"])
def test_a_name_with_vblends_temporary_prefix_is_refused(vb, tube, what, operator):
    # Before: a group named '.vblend_tmp_group' made Limit fail with an AttributeError traceback
    # (vblend's temporary group took the user's name), and such an attribute was replaced and removed.
    obj, _arm = tube
    if operator == "restore_influences":
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    if what == "vertex group":
        obj.vertex_groups.new(name=".vblend_tmp_group").add([1, 2], 0.5, "REPLACE")
    else:
        obj.data.attributes.new(".vblend_tmp_group", "FLOAT", "POINT").data.foreach_set(
            "value", np.full(len(obj.data.vertices), 0.25, np.float32)
        )
    before = state(vb, obj)
    message = error_of(getattr(bpy.ops.vblend, operator), **({"max_influences": 1} if operator == "limit_influences" else {}))
    assert message == (
        f"Mesh 'Tube' has a {what} named '.vblend_tmp_group': vblend uses names starting with '.vblend_tmp' for its "
        "temporary groups and attributes while it rewrites groups; rename it first."
    )
    assert state(vb, obj) == before
    if what == "attribute":
        values = np.empty(len(obj.data.vertices), np.float32)
        obj.data.attributes[".vblend_tmp_group"].data.foreach_get("value", values)
        assert (values == 0.25).all()


def test_bake_refuses_a_shape_key_action_other_meshes_play(vb, tube, empty_scene):
    # Before: the bake wrote its playback curves into the shared action (they animated the other mesh's
    # keys of the same names), and a bake of the other mesh left two F-Curves per data path in it.
    obj, _arm = tube
    obj.shape_key_add(name="Basis")
    obj.shape_key_add(name="Smile").keyframe_insert("value", frame=1)
    other = obj.copy()
    other.data = obj.data.copy()  # a mesh of its own, with a Key of its own
    other.name = "Other"
    empty_scene.collection.objects.link(other)
    anim, other_anim = obj.data.shape_keys.animation_data, other.data.shape_keys.animation_data
    other_anim.action = anim.action
    if vb.operators.compat.has_slotted_actions():  # 4.4+: the same slot too
        other_anim.action_slot = anim.action_slot
    before = state(vb, obj)
    message = error_of(bpy.ops.vblend.bake_shape_keys, frame_start=1, frame_end=3, use_action_range=False)
    assert message == (
        f"The shape keys of 'Tube' play action '{anim.action.name}' together with the shape keys of 'Other': the "
        "bake writes its playback curves into that action, so they would animate those keys too (and a bake of "
        "theirs would leave duplicate curves); give the shape keys of 'Tube' an action of their own first."
    )
    assert state(vb, obj) == before
    anim.action = anim.action.copy()
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3, use_action_range=False) == {"FINISHED"}


@pytest.mark.parametrize("disable_modifier", [False, True])
def test_bake_warns_that_an_armature_in_rest_position_bakes_the_rest_shape(vb, tube, capfd, disable_modifier):
    obj, arm = tube
    arm.data.pose_position = "REST"
    capfd.readouterr()
    options = {"frame_start": 1, "frame_end": 3, "use_action_range": False, "disable_modifier": disable_modifier}
    assert bpy.ops.vblend.bake_shape_keys(**options) == {"FINISHED"}
    (line,) = [m for m in messages(capfd) if "Tube" in m]
    assert line.startswith("Warning: Baked 3 frames")
    assert f"; armature '{arm.name}' is in Rest Position: every baked frame is the rest shape" in line, line
