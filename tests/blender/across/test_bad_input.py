"""Bad and tricky input for verify, limit_influences, restore_influences, select_over_limit and
build_palette: each case gets the exact message or the exact result, and a refusal changes nothing.

Cases already covered elsewhere (test_verify_bad_input.py, test_verify.py, test_influences.py,
test_palette_operator.py) are not repeated here.
"""

import ast
import json
import re
import socket
import tomllib
from pathlib import Path

import bpy
import numpy as np
import pytest
from scene_tools import link_tube_from_a_library, make_active, refusal_of, set_raw_weight, snapshot

REPO = Path(__file__).resolve().parents[3]


def build(vb, scene, **options):
    return vb.operators.verbs.demo.build_tube_rig(scene, **options)


TUBE_RIG = {"bone_count": 3, "max_influences": 2}


def state(vb, obj) -> dict:
    """snapshot() plus the mesh's custom properties and the values of vblend's attributes."""
    result = snapshot(vb, obj)
    mesh = obj.data
    result["custom"] = {k: (v.to_dict() if hasattr(v, "to_dict") else list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v) for k, v in mesh.items()}
    bridge = vb.operators.bridge
    for attribute in mesh.attributes:
        if attribute.name.startswith((".vblend", "vblend")):
            domain, data_type, values = bridge.read_attribute(mesh, attribute.name)
            result[attribute.name] = (domain, data_type, values.tobytes())
    result["active_color"] = mesh.color_attributes.active_color_name
    result["active_group"] = obj.vertex_groups.active_index
    return result


def refused(vb, obj, operator, message: str, **options) -> None:
    """The operator raises exactly this message (Blender prefixes 'Error: ') and changes nothing."""
    before = state(vb, obj)
    with pytest.raises(RuntimeError) as caught:
        operator(**options)
    assert refusal_of(caught.value) == message
    assert state(vb, obj) == before


def group_weights(vb, obj) -> np.ndarray:
    names = [g.name for g in obj.vertex_groups]
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        return reader.read_weights(names)


def deform_counts(vb, obj, arm) -> np.ndarray:
    names = [g.name for g in obj.vertex_groups]
    cols = [i for i, n in enumerate(names) if n in arm.data.bones and arm.data.bones[n].use_deform]
    return (group_weights(vb, obj)[:, cols] != 0).sum(axis=1)


def run_json(operator, path: Path, **options) -> dict:
    assert operator(report_path=str(path), **options) == {"FINISHED"}
    return json.loads(path.read_text())


def verify_passes(obj, tmp_path, **options) -> dict:
    make_active(obj)
    report = run_json(bpy.ops.vblend.verify, tmp_path / "verify.json", **options)
    assert report["passed"], report
    return report


def selected(obj) -> np.ndarray:
    out = np.empty(len(obj.data.vertices), bool)
    obj.data.vertices.foreach_get("select", out)
    return out


def rename_bone(arm, old: str, new: str) -> str:
    """Rename a bone in Edit Mode (Blender renames the child meshes' groups with it); returns the stored name."""
    make_active(arm)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bone = arm.data.edit_bones[old]
        bone.name = new
        return bone.name
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


# Bone names at Blender's limit -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("requested", "stored"),
    [("L" * 70, "L" * 63), ("é" * 40, "é" * 31)],  # 63 bytes of ASCII; 2-byte characters cut at 62 bytes
    ids=["ascii", "utf8"],
)
def test_bone_names_at_blenders_63_byte_limit(vb, tube, tmp_path, requested, stored):
    obj, arm = tube
    name = rename_bone(arm, "Bone.001", requested)
    # Blender cuts bone and group names at 63 bytes, on a character boundary, and keeps them matched.
    assert name == stored and len(name.encode()) <= 63
    assert obj.vertex_groups[1].name == stored
    # A group that differs only past the cut is a different name: ignored, and listed in full.
    near = stored[:-1] + "X"
    obj.vertex_groups.new(name=near).add([0], 0.5, "REPLACE")
    report = verify_passes(obj, tmp_path)
    assert report["ignored_groups"] == [{"group": near, "reason": "no bone of that name"}]

    limit = run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    assert limit["orphan_groups"] == report["ignored_groups"]
    assert list(obj.data["vblend_blend_bones"]) == ["Bone.000", stored, "Bone.002"]
    assert list(obj.data["vblend_backup_groups"]) == ["Bone.000", stored, "Bone.002"]  # the groups Limit changed
    verify_passes(obj, tmp_path)
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert [g.name for g in obj.vertex_groups] == ["Bone.000", stored, "Bone.002", near]

    # Messages carry the whole name.
    refused(
        vb,
        obj,
        bpy.ops.vblend.build_palette,
        f"Mesh 'Tube': face 0 needs 2 bones (Bone.000, {stored}) but the palette holds 1; "
        "276 faces exceed it. Enable face fitting or use a larger palette.",
        profile="CUSTOM",
        palette_size=1,
    )
    arm.data.bones[stored].bbone_segments = 2
    refused(
        vb,
        obj,
        bpy.ops.vblend.limit_influences,
        f"Bone '{stored}' of 'TubeRig' has B-Bone Segments = 2 and deforms 'Tube': vblend can cap influences "
        "only for plain bones (one matrix per bone); set its segments to 1.",
    )


# More than 4 and more than 8 influences ----------------------------------------------------------


@pytest.mark.parametrize("method", ["OPTIMAL", "DROP_LOWEST"])
def test_more_than_4_and_more_than_8_influences(vb, empty_scene, tmp_path, method):
    obj, arm = build(vb, empty_scene, bone_count=12, max_influences=12, falloff=3.0)
    counts = deform_counts(vb, obj, arm)
    assert counts.max() == 12 and (counts > 8).any()
    verify_passes(obj, tmp_path)
    # Select Over Limit counts every influence, not only the 8 OPTIMAL considers.
    assert bpy.ops.vblend.select_over_limit(max_influences=8) == {"FINISHED"}
    assert np.array_equal(selected(obj), counts > 8)

    report = run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=4, method=method)
    assert report["vertices_over_cap"] == int((counts > 4).sum())
    dropped = int(np.maximum(counts - 4, 0).sum())
    if method == "DROP_LOWEST":
        assert report["weights_dropped_total"] == dropped
    else:
        assert report["weights_dropped_total"] >= dropped
    after = deform_counts(vb, obj, arm)
    assert after.max() <= 4 and after.min() >= 1
    verify_passes(obj, tmp_path)
    assert bpy.ops.vblend.select_over_limit(max_influences=4) == {"FINISHED"}
    assert not selected(obj).any()


# More than 256 bones -----------------------------------------------------------------------------


def test_more_than_256_bones(vb, empty_scene, tmp_path):
    # Each read of 257 groups costs seconds (one Geometry Nodes pass per group), so few reads here.
    obj, arm = build(vb, empty_scene, bone_count=257, max_influences=3, rings=258, sides=3, length=25.7, falloff=0.6)
    make_active(obj)
    influences = vb.operators.verbs.influences
    plan = vb.operators.jobs.run_steps(influences.capping_steps(obj, empty_scene, 2, "DROP_LOWEST", "NONE", [1, 24]))
    assert len(plan.bone_names) == 257
    # The 8-bit packed stream cannot index 257 bones: skipped with a warning, everything else written.
    assert influences.apply_capping(plan, write_heatmap=True) == [
        "257 bones: the packed 8-bit index stream is not written (it needs 16-bit indices)"
    ]
    mesh = obj.data
    assert "vblend_blend_indices" not in mesh.attributes
    assert "vblend_blend_weights" in mesh.attributes and "vblend_capping_error" in mesh.attributes
    assert len(mesh["vblend_blend_bones"]) == 257 and mesh["vblend_blend_max_influences"] == 2

    report = run_json(bpy.ops.vblend.build_palette, tmp_path / "palette.json", profile="D3D_INDEXED_SOFTWARE_256")
    assert len(report["bones"]) == 257 and report["palette_size"] == 256
    assert report["subset_count"] == 2 and report["max_fill"] == 256
    assert sum(s["faces"] for s in report["subsets"]) == len(mesh.polygons)
    _, _, subset = vb.operators.bridge.read_attribute(mesh, "vblend_subset")
    assert np.array_equal(np.bincount(subset), [s["faces"] for s in report["subsets"]])
    report = verify_passes(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=23)
    assert report["max_error"] > 0 and len(report["frames"]) == 2


# Several armatures, Multi Modifier ---------------------------------------------------------------


@pytest.fixture
def two_armatures(vb, tube, empty_scene):
    obj, arm = tube
    _, other = build(vb, empty_scene, name="Other", bone_count=3, max_influences=2)
    second = obj.modifiers.new("Armature2", "ARMATURE")
    second.object = other
    make_active(obj)
    return obj, arm, second


@pytest.mark.parametrize("multi_modifier", [False, True])
def test_several_armatures_are_refused_by_name(vb, two_armatures, tmp_path, multi_modifier):
    obj, _, second = two_armatures
    second.use_multi_modifier = multi_modifier
    labels = "modifier 'Armature', modifier 'Armature2'"
    refused(
        vb,
        obj,
        bpy.ops.vblend.limit_influences,
        f"Mesh 'Tube' is deformed by 2 armatures ({labels}): vblend can cap influences for exactly one "
        "skeleton; disable all but one in the viewport.",
    )
    refused(
        vb,
        obj,
        bpy.ops.vblend.build_palette,
        f"Mesh 'Tube' is deformed by 2 armatures ({labels}): a palette indexes one skeleton; "
        "disable all but one in the viewport.",
    )
    # Select Over Limit counts each armature's influences: the most any one of them has.
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    assert selected(obj).all()
    # Verify reproduces the stack (test_verify covers the numbers).
    verify_passes(obj, tmp_path)
    # Disabled in the viewport, the second one does not count.
    second.show_viewport = False
    run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    verify_passes(obj, tmp_path)


def test_several_armatures_are_one_refusal_of_one_type(vb, two_armatures, empty_scene):
    """Limit and Build Palette refuse a second skeleton through one check: the same error type."""
    obj, _, _ = two_armatures
    errors = vb.vblend_addon.errors
    with pytest.raises(errors.UnsupportedFeatureError, match="vblend can cap influences for exactly one skeleton"):
        vb.operators.jobs.run_steps(vb.operators.verbs.influences.capping_steps(obj, empty_scene, 1, "OPTIMAL", "NONE", None))
    with pytest.raises(errors.UnsupportedFeatureError, match="a palette indexes one skeleton"):
        vb.operators.jobs.run_steps(vb.operators.verbs.palette.palette_steps(obj, empty_scene, vb.vblend_addon.profiles.PROFILES[0]))


def test_deforming_armatures_in_stack_order_with_or_without_disabled_modifiers(vb, two_armatures, empty_scene):
    obj, arm, second = two_armatures
    rig = vb.operators.scene.discovery
    obj.parent_type = "ARMATURE"
    empty = obj.modifiers.new("NoObject", "ARMATURE")
    second.show_viewport = False

    def listed(include_disabled):
        return [(d.armature and d.armature.name, d.modifier and d.modifier.name, d.label) for d in rig.deforming_armatures(obj, include_disabled)]

    first = obj.modifiers["Armature"]
    assert listed(False) == [
        (arm.name, None, f"armature parent '{arm.name}'"),
        (first.object.name, "Armature", "modifier 'Armature'"),
        (None, "NoObject", "modifier 'NoObject'"),
    ]
    assert listed(True) == [*listed(False)[:2], (second.object.name, "Armature2", "modifier 'Armature2'"), listed(False)[2]]
    # A mesh whose only Armature modifier is off (the bake's Turn Off Armature) is still a deformed mesh.
    obj.parent = None
    for mod in (first, empty):
        obj.modifiers.remove(mod)
    assert rig.deforming_armatures(obj) == []
    assert obj in rig.deformed_meshes(empty_scene)
    obj.modifiers.remove(second)
    assert obj not in rig.deformed_meshes(empty_scene)


def test_armature_parent_and_modifier_deform_twice_and_are_refused(vb, tube, tmp_path):
    obj, _ = tube
    obj.parent_type = "ARMATURE"
    verify_passes(obj, tmp_path)  # Blender deforms twice; vblend reproduces it
    refused(
        vb,
        obj,
        bpy.ops.vblend.limit_influences,
        "Mesh 'Tube' is deformed by 2 armatures (armature parent 'TubeRig', modifier 'Armature'): vblend can "
        "cap influences for exactly one skeleton; disable all but one in the viewport.",
    )


def test_multi_modifier_on_the_only_armature_modifier_is_handled(vb, empty_scene, tmp_path):
    # With no armature before it, Multi Modifier changes nothing in Blender: capped as usual.
    obj, arm = build(vb, empty_scene, bone_count=4, max_influences=3)
    obj.modifiers[0].use_multi_modifier = True
    verify_passes(obj, tmp_path)
    report = run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=2)
    assert report["vertices_over_cap"] > 0
    assert deform_counts(vb, obj, arm).max() == 2
    verify_passes(obj, tmp_path)


# B-Bones with Curved mapping ---------------------------------------------------------------------


def test_bbones_with_curved_mapping_are_verified_and_refused_for_hardware_by_name(vb, tube, tmp_path):
    # Reproduced by verify and bake (tests/blender/scene/test_bbones.py); Limit and Palette need one matrix per bone.
    obj, arm = tube
    bone = arm.data.bones["Bone.001"]
    bone.bbone_segments = 4
    bone.bbone_mapping_mode = "CURVED"
    verify_passes(obj, tmp_path)
    for operator, action in ((bpy.ops.vblend.limit_influences, "cap influences"), (bpy.ops.vblend.build_palette, "split into palettes")):
        refused(
            vb,
            obj,
            operator,
            f"Bone 'Bone.001' of 'TubeRig' has B-Bone Segments = 4 and deforms 'Tube': vblend can {action} "
            "only for plain bones (one matrix per bone); set its segments to 1.",
        )
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    # One segment: the mapping has nothing to map, the bone is a plain bone.
    bone.bbone_segments = 1
    verify_passes(obj, tmp_path)
    run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)


# A palette smaller than one face's bones ---------------------------------------------------------


def test_palette_smaller_than_a_face_names_the_face_and_its_bones(vb, empty_scene, tmp_path):
    obj, _ = build(vb, empty_scene, bone_count=4, max_influences=3, falloff=0.6)
    make_active(obj)
    refused(
        vb,
        obj,
        bpy.ops.vblend.build_palette,
        "Mesh 'Tube': face 0 needs 3 bones (Bone.000, Bone.001, Bone.002) but the palette holds 2; "
        "276 faces exceed it. Enable face fitting or use a larger palette.",
        profile="CUSTOM",
        palette_size=2,
        report_path=str(tmp_path / "never.json"),
    )
    assert not (tmp_path / "never.json").exists()
    # Fit Faces instead reduces those faces to the palette, and says what it cost.
    report = run_json(bpy.ops.vblend.build_palette, tmp_path / "fit.json", profile="CUSTOM", palette_size=2, fit_faces=True)
    assert report["fitting"]["fitted_faces"] == 276 and report["max_fill"] <= 2


# Linked library data -----------------------------------------------------------------------------


@pytest.fixture
def linked(vb, empty_scene, tmp_path):
    """The tube, capped once (so it has a backup to restore), linked from a library file."""
    obj, _ = build(vb, empty_scene, bone_count=3, max_influences=3)
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    path = tmp_path / "lib.blend"
    return link_tube_from_a_library(path), path


@pytest.mark.parametrize(
    "operator",
    ["limit_influences", "restore_influences", "select_over_limit", "select_over_palette", "build_palette"],
)
def test_linked_data_is_refused_by_every_writing_operator(vb, linked, operator):
    obj, path = linked
    assert obj.library is not None and obj.data.library is not None
    refused(
        vb,
        obj,
        getattr(bpy.ops.vblend, operator),
        f"Make 'Tube' local first: it is linked from '{path}', so edits would be lost on save.",
    )


def test_verify_reads_linked_data(vb, linked, tmp_path):
    obj, _ = linked
    before = state(vb, obj)
    verify_passes(obj, tmp_path)
    assert state(vb, obj) == before


# Armature hidden or disabled in the viewport -----------------------------------------------------


@pytest.mark.parametrize("how", ["hidden", "disabled_in_viewports", "not_in_the_scene"])
def test_hidden_armature_still_deforms_and_is_reproduced(vb, tube, tmp_path, how):
    # Blender evaluates an Armature modifier's object whatever its visibility: so does vblend.
    obj, arm = tube
    if how == "hidden":
        arm.hide_set(True)
    elif how == "disabled_in_viewports":
        arm.hide_viewport = True
    else:
        obj.parent = None
        bpy.context.scene.collection.objects.unlink(arm)
    make_active(obj)
    report = verify_passes(obj, tmp_path)
    assert report["max_error"] > 0  # it really moved: frames were compared, not two rest meshes
    run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    verify_passes(obj, tmp_path)


# Group names that are also attribute names -----------------------------------------------------------


@pytest.mark.parametrize("name", ["position", "material_index", "sharp_face", "UVMap", "Col", ".internal"])
def test_groups_named_like_mesh_attributes_are_read_as_groups(vb, tube, tmp_path, name):
    # Geometry Nodes' Named Attribute prefers builtin and corner attributes to a vertex group of
    # the same name, and cannot read '.' names: the reader must still get the group's weights.
    obj, arm = tube
    obj.data.uv_layers.new(name="UVMap")
    obj.data.color_attributes.new("Col", "FLOAT_COLOR", "CORNER")
    assert rename_bone(arm, "Bone.001", name) == name
    assert name in obj.vertex_groups
    before = state(vb, obj)
    report = verify_passes(obj, tmp_path, write_heatmap=False)
    assert report["max_error"] > 0  # frames were compared
    assert state(vb, obj) == before  # the group's temporary name is gone again
    run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    assert [g.name for g in obj.vertex_groups] == ["Bone.000", name, "Bone.002"]
    verify_passes(obj, tmp_path)


def test_verify_checks_linked_data_but_refuses_its_heatmap(vb, linked):
    # The heatmap is an attribute written into the mesh: on linked data it would be lost on save.
    obj, path = linked
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    refused(
        vb,
        obj,
        bpy.ops.vblend.verify,
        f"Make 'Tube' local first: it is linked from '{path}', so edits would be lost on save.",
        write_heatmap=True,
    )
    assert "vblend_verify_error" not in obj.data.attributes


def test_linked_group_named_like_an_attribute_is_refused_for_the_read(vb, empty_scene, tmp_path):
    # The reader renames such a group for the read; linked data cannot be renamed.
    obj, arm = build(vb, empty_scene, bone_count=3, max_influences=2)
    rename_bone(arm, "Bone.001", "position")
    tube = link_tube_from_a_library(tmp_path / "lib.blend")
    with pytest.raises(RuntimeError) as caught:  # linked data: nothing could have changed
        bpy.ops.vblend.verify()
    assert str(caught.value).strip() == (
        "Error: Vertex group 'position' of 'Tube' has the name of a mesh attribute, which Geometry Nodes would "
        "read instead, and linked data cannot be renamed for the read: make it local first."
    )
    assert [g.name for g in tube.vertex_groups] == ["Bone.000", "position", "Bone.002"]


@pytest.mark.parametrize(
    "operator, name, label",
    [
        ("limit_influences", "vblend_blend_weights", "Limit Influences"),
        ("limit_influences", "vblend_capping_error", "Limit Influences"),
        ("build_palette", "vblend_subset", "Build Palette"),
        ("verify", "vblend_verify_error", "Verify"),
    ],
)
def test_a_group_named_like_an_attribute_vblend_writes_is_refused(vb, tube, operator, name, label):
    obj, arm = tube
    rename_bone(arm, "Bone.001", name)
    make_active(obj)
    refused(
        vb,
        obj,
        getattr(bpy.ops.vblend, operator),
        f"Mesh 'Tube' has a vertex group named '{name}', the name of an attribute {label} writes, "
        "and Blender cannot hold both: rename the group.",
        **({"write_heatmap": True} if operator == "verify" else {}),
    )


# Locked groups --------------------------------------------------------------------------------------


def test_locked_groups_are_rewritten_as_blenders_limit_total_does_and_named(vb, tube, empty_scene, tmp_path):
    obj, _arm = tube
    twin, _twin_arm = build(vb, empty_scene, name="Twin", bone_count=3, max_influences=2)
    for mesh in (obj, twin):
        mesh.vertex_groups["Bone.001"].lock_weight = True
    locked = [g.name for g in obj.vertex_groups].index("Bone.001")
    # Blender's own Limit Total ignores the lock: the same weights change there.
    before = group_weights(vb, twin)
    make_active(twin)
    twin.select_set(True)  # the operator acts on selected objects only
    assert bpy.ops.object.vertex_group_limit_total(limit=1) == {"FINISHED"}
    assert not np.array_equal(group_weights(vb, twin)[:, locked], before[:, locked])

    make_active(obj)
    before = group_weights(vb, obj)
    report = run_json(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    assert report["locked_groups_changed"] == ["Bone.001"]
    assert not np.array_equal(group_weights(vb, obj)[:, locked], before[:, locked])
    assert obj.vertex_groups["Bone.001"].lock_weight  # the flag itself is kept


# Zero scale: Blender inverts a singular world matrix into meaningless coordinates --------------------


def _zero_scale_message(name: str, frame: int, scale: str) -> str:
    return (
        f"Object '{name}' has a zero scale at frame {frame} (world scale {scale}): its world matrix cannot be "
        "inverted, so the Armature modifier's result is meaningless; give it a non-zero scale on every axis."
    )


@pytest.mark.parametrize("operator", ["verify", "limit_influences", "bake_shape_keys", "build_palette"])
@pytest.mark.parametrize("which", ["mesh", "armature"])
def test_zero_scale_is_refused_by_name(vb, tube, operator, which):
    obj, arm = tube
    obj.parent = None  # the armature's scale alone, not inherited by the mesh
    target = obj if which == "mesh" else arm
    target.scale = (1.0, 0.0, 1.0)
    options = {"fit_faces": True, "profile": "D3D8_NONINDEXED_2"} if operator == "build_palette" else {}
    # The first frame evaluated is the action's first.
    refused(vb, obj, getattr(bpy.ops.vblend, operator), _zero_scale_message(target.name, 1, "1, 0, 1"), **options)


def test_a_scale_keyed_to_zero_stops_the_bake_at_that_frame(vb, tube):
    obj, _arm = tube
    for frame, value in ((1, 1.0), (12, 0.0), (13, 1.0)):
        obj.scale = (value, value, value)
        obj.keyframe_insert("scale", frame=frame)
    refused(vb, obj, bpy.ops.vblend.bake_shape_keys, _zero_scale_message("Tube", 12, "0, 0, 0"))


@pytest.mark.parametrize("how", ["hidden", "disabled_in_viewports", "excluded_collection", "not_in_the_scene"])
def test_verify_needs_the_mesh_evaluated_in_the_view_layer(vb, tube, tmp_path, how):
    # Hidden (the eye) Blender still deforms; disabled or outside the view layer there is nothing to compare with.
    obj, _arm = tube
    scene = bpy.context.scene
    if how == "hidden":
        obj.hide_set(True)
        verify_passes(obj, tmp_path)
        return
    if how == "disabled_in_viewports":
        obj.hide_viewport = True
        where = "is disabled in viewports (itself or its collection)"
    else:
        if how == "excluded_collection":
            collection = bpy.data.collections.new("Excluded")
            scene.collection.children.link(collection)
            collection.objects.link(obj)
            bpy.context.view_layer.layer_collection.children["Excluded"].exclude = True
        scene.collection.objects.unlink(obj)
        where = "is not in view layer 'ViewLayer' (not in the scene, or its collection is excluded)"
    with bpy.context.temp_override(object=obj, active_object=obj):
        refused(
            vb,
            obj,
            bpy.ops.vblend.verify,
            f"Mesh 'Tube' {where}, so Blender does not deform it here and there is nothing to compare with: "
            "enable it in the view layer to verify.",
        )


# Nothing deforms: an armature without bones, groups that match no bone ----------------------------


def _no_bones(vb, obj, arm):
    empty = bpy.data.objects.new("NoBones", bpy.data.armatures.new("NoBones"))
    bpy.context.scene.collection.objects.link(empty)
    obj.modifiers[0].object = empty
    obj.parent = None
    return (
        "Armature 'NoBones' (modifier 'Armature' of 'Tube') has no bones: nothing to {}.",
        ["Bone.000", "Bone.001", "Bone.002"],
    )


def _no_match(vb, obj, arm):
    for group in obj.vertex_groups:
        group.name = "X" + group.name
    return (
        "Mesh 'Tube': no vertex group names a deforming bone of 'TubeRig' (groups ignored: "
        "'XBone.000', 'XBone.001', 'XBone.002'): nothing to {}.",
        ["XBone.000", "XBone.001", "XBone.002"],
    )


def _no_weight(vb, obj, arm):
    for group in obj.vertex_groups:
        group.remove(list(range(len(obj.data.vertices))))
    return ("Mesh 'Tube': no vertex has a weight in the groups of the deforming bones of 'TubeRig': nothing to {}.", [])


@pytest.mark.parametrize("case", [_no_bones, _no_match, _no_weight], ids=["no_bones", "no_group_matches", "no_weights"])
def test_nothing_deforms(vb, tube, tmp_path, case):
    obj, arm = tube
    message, ignored = case(vb, obj, arm)
    make_active(obj)
    # Blender moves nothing, and vblend agrees: a pass that lists every ignored group.
    report = verify_passes(obj, tmp_path)
    assert report["max_error"] == 0.0
    assert report["ignored_groups"] == [{"group": g, "reason": "no bone of that name"} for g in ignored]
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    assert not selected(obj).any()
    # Writing a blend stream or palettes for no bone would only hide the mistake.
    refused(vb, obj, bpy.ops.vblend.limit_influences, message.format("cap influences"))
    refused(vb, obj, bpy.ops.vblend.build_palette, message.format("split into palettes"))


@pytest.mark.parametrize(
    ("weights", "vertex", "group"),
    [({"Bone.002": 3.4e38}, 28, "Bone.002"), ({"Bone.001": 3e38, "Bone.002": 3e38}, 27, "Bone.001")],
    ids=["near_float_max", "total_overflows"],
)
def test_huge_weights_are_refused_by_every_operator(vb, tube, weights, vertex, group):
    # Blender's own modifier gives NaN there (float32 weight x displacement, or an infinite total);
    # vblend once baked a finite shape Blender never shows, and capping dropped the vertex's weights.
    obj, _ = tube
    for name, value in weights.items():
        set_raw_weight(obj, name, vertex, value)
    make_active(obj)
    message = (
        f"Mesh 'Tube': vertex {vertex} has a too large weight ({weights[group]:.7g}) in group '{group}' (above 1e+32: "
        "Blender's float32 blend overflows near 3.4e38) (1 vertices in all)."
    )
    refused(vb, obj, bpy.ops.vblend.verify, message)
    refused(vb, obj, bpy.ops.vblend.limit_influences, message, max_influences=1)
    refused(vb, obj, bpy.ops.vblend.build_palette, message)
    refused(vb, obj, bpy.ops.vblend.bake_shape_keys, message, frame_start=1, frame_end=4)


# Faults in the write phase -----------------------------------------------------------------------


def _fail_once(monkeypatch, module, name, on_call: int, before=None):
    """Make module.name raise on its on_call-th call (rollbacks then use the real one)."""
    real = getattr(module, name)
    calls = {"n": 0}

    def faulty(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == on_call:
            if before is not None:
                before(*args, **kwargs)
            raise MemoryError(f"injected fault in {name}")
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, faulty)
    return calls


@pytest.mark.parametrize(
    ("step", "on_call", "partial"),
    [
        ("replace_vertex_groups", 1, True),  # groups already cleared when it fails
        ("remove_attribute", 1, False),  # the first attribute removal
        ("remove_attribute", 7, False),  # the last: the heatmap
    ],
)
def test_restore_fault_changes_nothing(vb, empty_scene, monkeypatch, step, on_call, partial):
    obj, _ = build(vb, empty_scene, bone_count=5, max_influences=4)
    make_active(obj)
    obj.vertex_groups["Bone.002"].lock_weight = True
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    before = state(vb, obj)
    weights = group_weights(vb, obj)
    module = vb.operators.vertex_groups if step == "replace_vertex_groups" else vb.operators.bridge

    def clear_groups(target, *args, **kwargs):
        target.vertex_groups.clear()

    calls = _fail_once(monkeypatch, module, step, on_call, clear_groups if partial else None)
    with pytest.raises(RuntimeError, match=f"injected fault in {step}"):
        bpy.ops.vblend.restore_influences()
    # The fault struck, then the rollback wrote back (groups through write_vertex_groups).
    assert calls["n"] > on_call or step == "replace_vertex_groups"
    monkeypatch.undo()
    assert state(vb, obj) == before
    assert np.array_equal(group_weights(vb, obj).view(np.uint32), weights.view(np.uint32))
    # And the backup is still whole: restore works afterwards.
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}


@pytest.mark.parametrize("step", ["set_active_names", "write_attribute"])
def test_palette_fault_at_the_last_step_changes_nothing(vb, tube, tmp_path, monkeypatch, step):
    obj, _ = tube
    assert bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=2, fit_faces=True, show_colors=True) == {
        "FINISHED"
    }
    before = state(vb, obj)
    module = vb.operators.verbs.palette if step == "set_active_names" else vb.operators.bridge
    # write_attribute: its second call is the colours, the last attribute written.
    _fail_once(monkeypatch, module, step, 1 if step == "set_active_names" else 2)
    report = tmp_path / "palette.json"
    with pytest.raises(RuntimeError, match="injected fault"):
        bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=3, show_colors=True, report_path=str(report))
    monkeypatch.undo()
    assert state(vb, obj) == before
    assert not report.exists()


# Security: no network, only the files the user names ---------------------------------------------

NETWORK_MODULES = {
    "socket", "ssl", "http", "urllib", "urllib3", "requests", "ftplib", "smtplib", "poplib", "imaplib",
    "telnetlib", "xmlrpc", "webbrowser", "asyncio", "socketserver", "selectors", "aiohttp", "httpx",
    "distributed", "dask", "tornado",
}
# The command line's --scheduler, which connects to the address the user names (cluster.py), and the task it
# ships to the workers, which asks Dask which worker it runs on (cluster_task.py).
NETWORK_ALLOWED = {"operators/cli/cluster.py": {"distributed"}, "operators/cli/cluster_task.py": {"distributed"}}


def _extension_sources() -> list[Path]:
    files = [REPO / "__init__.py"]
    for package in ("operators", "vblend_addon"):
        files += sorted((REPO / package).rglob("*.py"))
    return files


def test_extension_source_imports_no_network_module():
    offenders = []
    for path in _extension_sources():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "__import__",
                "import_module",
            ):
                names = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            allowed = NETWORK_ALLOWED.get(path.relative_to(REPO).as_posix(), set())
            offenders += [
                f"{path.relative_to(REPO)}:{node.lineno} {n}"
                for n in names
                if n.split(".")[0] in NETWORK_MODULES and n.split(".")[0] not in allowed
            ]
    assert offenders == []
    assert len(_extension_sources()) > 10


def _operator_modules() -> list[Path]:
    """The modules under operators/ in every layer folder, the command line (operators/cli/) aside."""
    return sorted(p for p in (REPO / "operators").rglob("*.py") if "cli" not in p.relative_to(REPO / "operators").parts)


def _docstrings(tree) -> set[int]:
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    return {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, kinds) and node.body and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }


def test_names_written_on_meshes_are_spelled_only_in_names_py():
    """operators/names.py owns every name vblend writes on a mesh or object (attributes, properties, keys)."""
    written = re.compile(r"(^|[^-\w])\.?vblend_|^Basis$")
    offenders = []
    for path in _operator_modules():
        if path.name == "names.py":
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        docstrings = _docstrings(tree)
        offenders += [
            f"{path.name}:{node.lineno} {node.value!r}"
            for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
            and written.search(node.value)
        ]
    assert offenders == []
    names = (REPO / "operators" / "names.py").read_text(encoding="utf-8")
    assert '"vblend_blend_indices"' in names and '".vblend_tmp"' in names


def test_one_transaction_mechanism_and_public_selection():
    """operators/transaction.py alone puts back what a failed write changed; only compat.py names the selection layers."""
    rollbacks, internal = [], []
    for path in _operator_modules():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and path.name != "transaction.py":
                rollbacks += [
                    f"{path.name}:{f.lineno} {node.name}.{f.name}"
                    for f in node.body
                    if isinstance(f, ast.FunctionDef) and f.name in ("rollback", "restore", "capture")
                ]
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith(".select_"):
                internal.append(f"{path.name}:{node.lineno} {node.value!r}")
    assert rollbacks == []
    # compat.py alone names the .select_* attributes the selection is written through (issue 27).
    assert internal and {entry.split(":")[0] for entry in internal} == {"compat.py"}


def test_bone_matrices_are_read_in_rig_py_alone():
    """The Limit pose set, Fit Faces' error and the NPZ export take their bone matrices from scene/reading.py's one helper."""
    readers = []
    for path in _operator_modules():
        if path.relative_to(REPO).as_posix() in ("operators/scene/reading.py", "operators/bridge.py"):
            continue
        text = path.read_text(encoding="utf-8")
        readers += [f"{path.name}: {what}" for what in ("read_matrices(", "postmat @", "pose.deform_matrices") if what in text]
    assert readers == []


def test_manifest_asks_for_files_and_for_network_for_the_scheduler_only():
    permissions = tomllib.loads((REPO / "blender_manifest.toml").read_text(encoding="utf-8"))["permissions"]
    assert sorted(permissions) == ["files", "network"]
    assert "--scheduler" in permissions["network"]  # the reason says which option connects
    assert all(not reason.endswith(".") for reason in permissions.values())  # Blender's rule for the reasons


def test_operators_open_no_connection_and_write_only_the_named_report(vb, tube, tmp_path, monkeypatch):
    obj, _ = tube
    attempts = []

    def no_network(*args, **kwargs):
        attempts.append(args)
        raise AssertionError("vblend opened a network connection")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket.socket, "connect_ex", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    monkeypatch.setattr(socket, "getaddrinfo", no_network)
    workdir = tmp_path / "cwd"
    reports = tmp_path / "reports"
    workdir.mkdir()
    reports.mkdir()
    (reports / "keep.txt").write_text("the user's own file")
    monkeypatch.chdir(workdir)
    listing = {}

    def files(folder):
        return sorted((p.name, p.stat().st_size if p.name == "keep.txt" else None) for p in folder.iterdir())

    for name, operator, options in [
        ("verify.json", bpy.ops.vblend.verify, {}),
        ("limit.json", bpy.ops.vblend.limit_influences, {"max_influences": 1}),
        ("palette.json", bpy.ops.vblend.build_palette, {}),
    ]:
        before = files(reports)
        assert operator(report_path=str(reports / name), **options) == {"FINISHED"}
        listing[name] = sorted(set(files(reports)) - set(before))
        assert listing[name] == [(name, None)], listing
        json.loads((reports / name).read_text())
    # Without a report path nothing is written anywhere we can see.
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    assert bpy.ops.vblend.select_over_limit(max_influences=1) == {"FINISHED"}
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}
    assert list(workdir.iterdir()) == []
    assert files(reports) == sorted([("keep.txt", 19), ("limit.json", None), ("palette.json", None), ("verify.json", None)])
    assert (reports / "keep.txt").read_text() == "the user's own file"
    assert attempts == []
