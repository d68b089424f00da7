"""Review R2 of the VAT export (issue 31) and the NPZ precision / {action} clips (issue 30): inputs nobody listed."""

from __future__ import annotations

import json
import os

import bpy
import numpy as np
import pytest
from scene_tools import make_active
from test_export_vat import bake, decode_and_compare, export_vat, read_texels, set_files, tube


def _data_counts() -> dict[str, int]:
    names = ("objects", "meshes", "images", "scenes", "shape_keys", "actions", "materials", "collections", "textures")
    return {name: len(getattr(bpy.data, name)) for name in names}


def _plane(scene, name="Plane", size=2.0, subdivisions=3):
    """A flat 2 x 2 grid in Blender's XY (z == 0 everywhere: glTF's y axis has min == max), on a one-bone armature."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=subdivisions, y_subdivisions=subdivisions, size=size)
    obj = bpy.context.active_object
    obj.name = name
    arm_data = bpy.data.armatures.new(name + "Arm")
    arm = bpy.data.objects.new(name + "Arm", arm_data)
    scene.collection.objects.link(arm)
    make_active(arm)
    bpy.ops.object.mode_set(mode="EDIT")
    bone = arm_data.edit_bones.new("b")
    bone.head, bone.tail = (0, 0, 0), (0, 1, 0)
    bpy.ops.object.mode_set(mode="OBJECT")
    group = obj.vertex_groups.new(name="b")
    group.add(list(range(len(obj.data.vertices))), 1.0, "REPLACE")
    obj.modifiers.new("Armature", "ARMATURE").object = arm
    # Slides in x over frames 1..3: z stays 0.
    pose = arm.pose.bones["b"]
    for frame, x in ((1, 0.0), (3, 0.5)):
        pose.location = (x, 0, 0)
        pose.keyframe_insert("location", frame=frame)
    return obj


def test_flat_plane_degenerate_axis_decodes(vb, empty_scene, tmp_path):
    obj = _plane(empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    report = export_vat(vb, obj, tmp_path / "flat.glb")
    meta = json.loads((tmp_path / "flat.vat.json").read_text())
    assert meta["position"]["bounds_min"][1] == meta["position"]["bounds_max"][1]
    assert np.isfinite(report["vat"]["quantization_bound"])
    decode_and_compare(obj, tmp_path / "flat.glb")


def test_one_frame(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=4, frame_end=4)
    report = export_vat(vb, obj, tmp_path / "one.glb")
    assert report["vat"]["height"] == 1
    decode_and_compare(obj, tmp_path / "one.glb")


@pytest.mark.parametrize("delta", [0, -1])
def test_width_exactly_at_the_limit_and_one_past(vb, empty_scene, tmp_path, delta):
    obj = tube(vb, empty_scene)
    count = len(obj.data.vertices)
    bake(obj, frame_start=1, frame_end=3)
    report = export_vat(vb, obj, tmp_path / "w.glb", vat_max_size=count + delta)
    info = report["vat"]
    assert info["rows_per_frame"] == (1 if delta == 0 else 2)
    assert info["width"] == (count if delta == 0 else -(-count // 2))
    decode_and_compare(obj, tmp_path / "w.glb")


def test_max_size_one_and_65535(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="at most 1 x 1"):
        export_vat(vb, obj, tmp_path / "one.glb", vat_max_size=1)
    assert list(tmp_path.iterdir()) == []
    export_vat(vb, obj, tmp_path / "big.glb", vat_max_size=65535)
    decode_and_compare(obj, tmp_path / "big.glb")
    with pytest.raises(vb.operators.verbs.options.OptionValueError, match=r"65536 is outside 1\.\.65535"):
        export_vat(vb, obj, tmp_path / "bigger.glb", vat_max_size=65536)


def test_existing_position_texture_without_glb(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    path = tmp_path / "p.glb"
    position = set_files(path)[1]
    position.write_bytes(b"not vblend's")
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="already exists"):
        export_vat(vb, obj, path)
    assert position.read_bytes() == b"not vblend's" and sorted(p.name for p in tmp_path.iterdir()) == [position.name]


def test_read_only_folder(vb, empty_scene, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(vb.vblend_addon.errors.OutputPathError) as caught:
            export_vat(vb, obj, folder / "r.glb")
        assert "ro" in str(caught.value)
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o755)


def test_symlinked_target_folder_and_non_ascii(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene, name="Tübe_手")
    bake(obj, frame_start=1, frame_end=3)
    real = tmp_path / "réel"
    real.mkdir()
    link = tmp_path / "lien_ø"
    link.symlink_to(real, target_is_directory=True)
    path = link / "héros_手.glb"
    export_vat(vb, obj, path)
    assert sorted(p.name for p in real.iterdir()) == sorted(p.name for p in set_files(real / "héros_手.glb"))
    meta = json.loads((real / "héros_手.vat.json").read_text(encoding="utf-8"))
    assert meta["object"] == "Tübe_手" and meta["position"]["file"] == "héros_手.vat-position.png"
    decode_and_compare(obj, path)


def test_modifier_after_the_armature(vb, empty_scene, tmp_path):
    """A Displace after the armature: the textures hold the baked keys (the armature's result, as GLB and NPZ do),
    their normals the keys' own; a Subdivision after it is refused by name, nothing written."""
    obj = tube(vb, empty_scene)
    displace = obj.modifiers.new("Displace", "DISPLACE")
    displace.strength = 0.05
    bake(obj, frame_start=1, frame_end=3)
    report = export_vat(vb, obj, tmp_path / "m.glb")
    assert report["vat"]["normals_from_keys"] == 3
    _assert_decodes_to_the_keys(vb, obj, tmp_path / "m.glb", report)
    subdivision = obj.modifiers.new("Subsurf", "SUBSURF")
    subdivision.levels = 1
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match="'Subsurf'"):
        export_vat(vb, obj, tmp_path / "s.glb")
    assert not (tmp_path / "s.glb").exists() and not (tmp_path / "s.vat.json").exists()


def test_custom_split_normals(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    make_active(obj)
    obj.select_set(True)
    bpy.ops.mesh.customdata_custom_splitnormals_add()
    assert obj.data.has_custom_normals
    bake(obj, frame_start=1, frame_end=3)
    export_vat(vb, obj, tmp_path / "n.glb")
    decode_and_compare(obj, tmp_path / "n.glb")


def test_operator_leaves_no_data_behind_and_undo(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    make_active(obj)
    uv_before = [layer.name for layer in obj.data.uv_layers]
    attrs_before = sorted(a.name for a in obj.data.attributes)
    keys_before = [b.name for b in obj.data.shape_keys.key_blocks]
    counts = _data_counts()
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "u.glb"), format="VAT") == {"FINISHED"}
    assert _data_counts() == counts
    assert [layer.name for layer in obj.data.uv_layers] == uv_before
    assert sorted(a.name for a in obj.data.attributes) == attrs_before
    assert [b.name for b in obj.data.shape_keys.key_blocks] == keys_before
    # A refused export leaves nothing either.
    with pytest.raises(RuntimeError):
        bpy.ops.vblend.export_frames(filepath=str(tmp_path / "no.glb"), format="VAT", vat_max_size=2)
    assert _data_counts() == counts


def _decode_from_the_docs(glb_path):
    """A reader written from docs/vat.md alone: (frames, glTF vertex, 3) positions, (G,) the GLB's _VBLEND_VERTEX."""
    from gltf_validator import accessor, read_glb

    meta = json.loads(glb_path.with_suffix(".vat.json").read_text())
    document, binary = read_glb(glb_path)
    primitive = document["meshes"][0]["primitives"][0]
    uv = accessor(document, binary, primitive["attributes"]["TEXCOORD_1"]).astype(np.float32)
    vertex = accessor(document, binary, primitive["attributes"]["_VBLEND_VERTEX"])[:, 0].astype(int)
    t = read_texels(glb_path.parent / meta["position"]["file"]).astype(np.float32)
    height, width = t.shape[:2]  # textureSize
    texel = np.floor(uv * np.array([width, height], np.float32)).astype(int)
    lo = np.array(meta["position"]["bounds_min"], np.float32)
    hi = np.array(meta["position"]["bounds_max"], np.float32)
    out = []
    for k in range(len(meta["frames"])):
        out.append(lo + t[texel[:, 1] + k * meta["rows_per_frame"], texel[:, 0]] * (hi - lo))
    return np.stack(out), vertex, meta


@pytest.mark.parametrize("precision", ["UINT16", "FLOAT16"])
def test_a_reader_from_the_docs_alone_decodes_within_the_bound(vb, empty_scene, tmp_path, precision):
    if precision == "FLOAT16":
        pytest.importorskip("OpenEXR")
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=4)
    path = tmp_path / "d.glb"
    report = export_vat(vb, obj, path, vat_precision=precision, vat_max_size=100)
    _assert_decodes_to_the_keys(vb, obj, path, report)


def _assert_decodes_to_the_keys(vb, obj, path, report):
    decoded, vertex, _meta = _decode_from_the_docs(path)
    keys = vb.operators.verbs.bake.baked_keys(obj)
    for k, (_frame, block) in enumerate(keys):
        p = vb.operators.bridge.read_shape_key_positions(block).astype(np.float64)
        gltf = np.stack([p[:, 0], p[:, 2], -p[:, 1]], 1)[vertex]
        distance = np.linalg.norm(decoded[k] - gltf, axis=1)
        assert distance.max() <= report["vat"]["quantization_bound"], (k, distance.max())


# --- non-finite baked keys --------------------------------------------------------------------------------


def _poison(obj, value: float, key_index: int = 1) -> int:
    """Write ``value`` into vertex 0's x of the ``key_index``-th baked key; its Blender frame."""
    keys = bpy.data.objects[obj.name].data.shape_keys.key_blocks
    baked = [block for block in keys if block.name.startswith("vblend_")]
    baked[key_index].data[0].co.x = value
    return int(baked[key_index].name.split("_")[-1])


def test_vat_refuses_a_non_finite_baked_key_by_name(vb, empty_scene, tmp_path):
    """A NaN in a baked key: a clear refusal naming the mesh and frame, not a ValueError from the JSON writer.
    (Blender clamps an inf written to a key to float32's largest: finite, exported as it is.)"""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    frame = _poison(obj, float("nan"))
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError) as caught:
        export_vat(vb, obj, tmp_path / "nan.glb")
    assert "'Tube'" in str(caught.value) and f"frame {frame}" in str(caught.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("precision", ["FLOAT16", "INT16"])
def test_npz_refuses_a_non_finite_baked_key(vb, empty_scene, tmp_path, precision):
    from test_export_npz_precision import export_npz

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    frame = _poison(obj, float("nan"))
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match=f"baked frame {frame}"):
        export_npz(vb, obj, tmp_path / "nan.npz", precision)
    assert list(tmp_path.iterdir()) == []


def test_npz_int16_frame_with_all_vertices_at_one_point(vb, empty_scene, tmp_path):
    """A frame whose vertices all coincide (zero extent on every axis): decodes to that point exactly."""
    from test_export_npz_precision import export_npz

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    keys = [b for b in obj.data.shape_keys.key_blocks if b.name.startswith("vblend_")]
    point = np.tile(np.array([0.25, -1.5, 3.0], np.float32), len(obj.data.vertices))
    keys[1].data.foreach_set("co", point)
    report = export_npz(vb, obj, tmp_path / "z.npz", "INT16")
    baked = vb.vblend_addon.frames.load_frames(str(tmp_path / "z.npz"))
    assert np.array_equal(baked.positions[1], point.reshape(-1, 3))
    assert report["npz_precision"]["worst_error"] <= report["npz_precision"]["bound"]


def test_npz_float16_near_its_largest_value(vb, empty_scene, tmp_path):
    """Positions at 65504 (float16's largest) are held within the bound; one past it is refused by name."""
    from test_export_npz_precision import export_npz

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    keys = [b for b in obj.data.shape_keys.key_blocks if b.name.startswith("vblend_")]
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    keys[0].data.foreach_get("co", co)
    co[0], co[1] = 65504.0, -65500.0
    keys[0].data.foreach_set("co", co)
    report = export_npz(vb, obj, tmp_path / "h.npz", "FLOAT16")
    baked = vb.vblend_addon.frames.load_frames(str(tmp_path / "h.npz"))
    assert np.isfinite(baked.positions).all() and baked.positions[0, 0, 0] == 65504.0
    assert report["npz_precision"]["worst_error"] <= report["npz_precision"]["bound"]
    co[0] = 65520.0  # rounds to inf in float16
    keys[0].data.foreach_set("co", co)
    with pytest.raises(vb.vblend_addon.errors.UnsupportedFeatureError, match="65520"):
        export_npz(vb, obj, tmp_path / "inf.npz", "FLOAT16")
    assert not (tmp_path / "inf.npz").exists()


def test_old_v1_archive_still_loads(vb, empty_scene, tmp_path):
    from test_export_npz_precision import export_npz

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    export_npz(vb, obj, tmp_path / "v1.npz", "FLOAT32")
    with np.load(tmp_path / "v1.npz") as archive:
        assert str(archive["schema"]) == "vblend-frames/1" and "positions_encoding" not in archive.files
    baked = vb.vblend_addon.frames.load_frames(str(tmp_path / "v1.npz"))
    assert baked.precision == "FLOAT32" and baked.positions.dtype == np.float32


# --- {action} ------------------------------------------------------------------------------------------


def test_action_names_of_only_unsafe_or_non_ascii_characters(vb, empty_scene):
    """'...' names the file '___', '走る' keeps its letters (bpy.path.clean_name keeps those past 255); 'Café' and
    'Cafè' both come out 'Caf_' and are refused, naming both."""
    from test_export_action_clips import action_clips, nla_rig

    obj, _arm = nla_rig(vb, empty_scene, strips=(("...", 1), ("走る", 11)))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=20, frame_step=1) == {"FINISHED"}
    clips, _warnings = action_clips(vb, obj)
    assert [(c.action, c.file_name) for c in clips] == [("...", "___"), ("走る", "走る")]
    bpy.ops.wm.read_homefile(use_empty=True)
    obj, _arm = nla_rig(vb, bpy.context.scene, strips=(("Café", 1), ("Cafè", 11)))
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=20, frame_step=1) == {"FINISHED"}
    with pytest.raises(vb.vblend_addon.errors.OutputPathError) as refused:
        action_clips(vb, obj)
    assert "'Café'" in str(refused.value) and "'Cafè'" in str(refused.value) and "'Caf_'" in str(refused.value)


def test_vat_every_frame_at_one_point(vb, empty_scene, tmp_path):
    """Every baked vertex at one point (zero extent on every axis, a diagonal of 0): the textures decode to it
    and the report says the relative error is undefined rather than dividing by 0."""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    point = np.tile(np.array([0.5, 1.0, -2.0], np.float32), len(obj.data.vertices))
    for block in obj.data.shape_keys.key_blocks:
        if block.name.startswith("vblend_"):
            block.data.foreach_set("co", point)
    report = export_vat(vb, obj, tmp_path / "p.glb")
    info = report["vat"]
    assert info["diagonal"] == 0.0 and info["position_error"] == 0.0
    meta = json.loads((tmp_path / "p.vat.json").read_text())
    assert meta["position"]["bounds_min"] == meta["position"]["bounds_max"] == [0.5, -2.0, -1.0]
    _assert_decodes_to_the_keys(vb, obj, tmp_path / "p.glb", report)


@pytest.mark.parametrize("name", ["x", "x.npz", "x.png"])
def test_operator_vat_to_a_path_that_is_no_glb_is_refused(vb, empty_scene, tmp_path, name):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    make_active(obj)
    with pytest.raises(RuntimeError, match=r"\.glb"):
        bpy.ops.vblend.export_frames(filepath=str(tmp_path / name), format="VAT")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("hidden", ["hide_viewport", "hide_select", "hide_set", "hide_render"])
def test_vat_of_a_hidden_or_unselectable_mesh(vb, empty_scene, tmp_path, hidden):
    """The mesh hidden in the viewport, unselectable, hidden in the view layer or in renders: the set is written
    (the exporter's copy must be selectable), or refused by name; never an empty or partial set."""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)
    if hidden == "hide_set":
        obj.hide_set(True)
    else:
        setattr(obj, hidden, True)
    counts = _data_counts()
    report = export_vat(vb, obj, tmp_path / "h.glb")
    # (Blender does not evaluate a mesh hidden in the viewport: the keys are the reference then.)
    _assert_decodes_to_the_keys(vb, obj, tmp_path / "h.glb", report)
    if hidden != "hide_viewport":
        decode_and_compare(obj, tmp_path / "h.glb")
    assert _data_counts() == counts


def test_operator_then_undo_and_redo_leave_the_scene_as_it_was(vb, empty_scene, tmp_path):
    """Export Frames (VAT) from the UI, then Undo and Redo: no temporary copy, image, scene, UV map or key comes
    back (the export adds no undo step of its own and leaves nothing for one to hold)."""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    make_active(obj)
    name = obj.name

    def state():
        mesh = bpy.data.objects[name].data
        return (_data_counts(), sorted(o.name for o in bpy.data.objects), sorted(i.name for i in bpy.data.images),
                [layer.name for layer in mesh.uv_layers], sorted(a.name for a in mesh.attributes),
                [b.name for b in mesh.shape_keys.key_blocks])

    before = state()
    bpy.ops.ed.undo_push(message="before the export")
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "u.glb"), format="VAT") == {"FINISHED"}
    assert state() == before
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window, screen=window.screen):
        if not bpy.ops.ed.undo.poll():
            pytest.skip(f"no undo headless in Blender {bpy.app.version_string}")
        assert bpy.ops.ed.undo() == {"FINISHED"}
        assert state() == before
        bpy.ops.ed.redo()
    assert state() == before
    assert all(p.exists() for p in set_files(tmp_path / "u.glb"))


def test_npz_float32_with_a_non_finite_baked_key_reports_strict_json(vb, empty_scene, tmp_path):
    """FLOAT32 writes the keys as baked (a NaN included, as before version 2); its report stays strict JSON."""
    from test_export_npz_precision import export_npz

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    _poison(obj, float("nan"))
    report = export_npz(vb, obj, tmp_path / "nan.npz", "FLOAT32")
    json.dumps(report, allow_nan=False)


@pytest.mark.parametrize("quantize", ["NONE", "UNORM16"])
def test_glb_with_a_non_finite_baked_key(vb, empty_scene, tmp_path, quantize):
    """A NaN in a baked key, morph GLB (float, or --quantize UNORM16): refused by name, or a file the
    validator accepts; never a vblend error."""
    from gltf_validator import error_messages, validate

    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=3)
    frame = _poison(obj, float("nan"))
    registry = vb.operators.verbs.registry
    export = registry.VERBS["export_frames"]
    values = registry.operator_values(export, filepath=str(tmp_path / "g.glb"), format="GLB", quantize=quantize)
    try:
        _plan, report = export.run(obj, bpy.context.scene, values)
    except vb.vblend_addon.errors.VBlendError as error:
        assert "'Tube'" in str(error) and str(frame) in str(error), str(error)
        assert list(tmp_path.iterdir()) == []
        return
    json.dumps(report, allow_nan=False)
    validated = validate(tmp_path / "g.glb")
    assert validated["issues"]["numErrors"] == 0, error_messages(validated)


def test_vat_65536_vertices_wrap_past_the_largest_side(vb, empty_scene, tmp_path):
    """256 x 256 vertices, one more than the largest side (65535, what Blender 4.2's PNG writer still writes):
    they wrap onto two rows, decoded from the docs alone."""
    obj = _plane(empty_scene, subdivisions=255)
    assert len(obj.data.vertices) == 65536
    bake(obj, frame_start=1, frame_end=1)
    report = export_vat(vb, obj, tmp_path / "wrapped.glb", vat_max_size=65535)
    assert (report["vat"]["width"], report["vat"]["height"], report["vat"]["rows_per_frame"]) == (32768, 2, 2)
    _assert_decodes_to_the_keys(vb, obj, tmp_path / "wrapped.glb", report)


def test_a_texture_blender_cannot_write_is_a_refusal_and_leaves_no_file(vb, empty_scene, tmp_path, monkeypatch):
    """Blender's image writer failing (4.2 refused a 65536-texel PNG row: 'Could not write image') is an
    OutputPathError naming the size, not a traceback, and no file of the set is left."""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=2)

    def refusing(image, filepath, file_format):
        raise RuntimeError("Error: Could not write image: Invalid argument")

    monkeypatch.setattr(vb.operators.compat, "save_image_linear", refusing)
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match=r"could not write a \d+ x \d+ texture \(Could not"):
        export_vat(vb, obj, tmp_path / "t.glb")
    assert list(tmp_path.iterdir()) == []
