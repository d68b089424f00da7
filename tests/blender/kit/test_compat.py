"""operators/compat.py: what differs between the Blender versions, detected on the running one."""

import bpy


def test_gltf_options_keep_what_the_exporter_has_and_name_the_rest(vb, capsys):
    known = bpy.ops.export_scene.gltf.get_rna_type().properties
    options = vb.operators.compat.gltf_export_options(
        export_format="GLB", export_morph=True, export_vblend_no_such_option=3
    )
    assert options == {"export_format": "GLB", "export_morph": True}
    assert options.missing == ("export_vblend_no_such_option",)
    assert all(name in known for name in options)
    assert "export_vblend_no_such_option" in capsys.readouterr().err


def test_gltf_options_say_nothing_when_all_exist(vb, capsys):
    options = vb.operators.compat.gltf_export_options(export_format="GLB")
    assert options == {"export_format": "GLB"} and options.missing == ()
    assert capsys.readouterr().err == ""


def test_fcurves_owner_is_where_keyframe_insert_puts_the_curve(vb):
    # Blender's own keyframe_insert decides where a Key's F-Curves live on this version;
    # compat must find the same container (the channelbag on 4.4+, the action on 4.2, 4.3).
    bpy.ops.mesh.primitive_cube_add()
    obj = bpy.context.active_object
    obj.shape_key_add(name="Basis", from_mix=False)
    block = obj.shape_key_add(name="Bend", from_mix=False)
    block.keyframe_insert("value", frame=3)
    owner = vb.operators.compat.assigned_fcurves_owner(obj.data.shape_keys.animation_data)
    assert [fc.data_path for fc in owner.fcurves] == ['key_blocks["Bend"].value']
    assert vb.operators.compat.assigned_fcurves_owner(None) is None


def test_a_removed_color_attribute_is_no_longer_the_active_or_render_color(vb):
    # 5.2 keeps the removed attribute's name as the active and render color; 4.2 to 5.0 clear them.
    bpy.ops.mesh.primitive_cube_add()
    mesh = bpy.context.active_object.data
    colors = mesh.color_attributes
    kept = colors.new("Kept", "BYTE_COLOR", "CORNER")
    heat = colors.new("Heat", "BYTE_COLOR", "CORNER")
    colors.active_color = heat
    colors.default_color_name = "Heat"
    vb.operators.compat.remove_attribute(mesh, heat)
    assert "Heat" not in colors and colors.active_color_name in ("", "Kept")
    assert colors.default_color_name in ("", "Kept")
    colors.active_color = kept
    vb.operators.compat.remove_attribute(mesh, mesh.attributes["Kept"])
    assert (colors.active_color_name, colors.default_color_name) == ("", "")
