"""The panels, menus and settings: draw code in every state, with a recording layout stand-in.

Headless there is no window, so ``draw()`` runs against `RecordingLayout`,
which checks each call as Blender's UILayout would: properties and operators
must exist, icons must be real, only real layout attributes may be set.
"""

import sys
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

ICONS = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())
LAYOUT_ATTRIBUTES = set(bpy.types.UILayout.bl_rna.properties.keys())


class RecordedOperator:
    """What ``layout.operator()`` returns: only the operator's own properties may be set."""

    def __init__(self, idname: str):
        module, verb = idname.split(".")
        known = set(getattr(getattr(bpy.ops, module), verb).get_rna_type().properties.keys())
        object.__setattr__(self, "idname", idname)
        object.__setattr__(self, "known", known)
        object.__setattr__(self, "values", {})

    def __setattr__(self, name, value):
        assert name in self.known, f"{self.idname} has no property '{name}'"
        self.values[name] = value


class RecordingLayout:
    """A UILayout stand-in that records every call (shared by all sub-layouts)."""

    def __init__(self, calls=None):
        object.__setattr__(self, "calls", [] if calls is None else calls)

    def __setattr__(self, name, value):
        assert name in LAYOUT_ATTRIBUTES, f"UILayout has no attribute '{name}'"
        self.calls.append(("set", name, value))

    def _sub(self, kind, **kwargs):
        self.calls.append((kind, kwargs))
        return RecordingLayout(self.calls)

    def row(self, **kwargs):
        return self._sub("row", **kwargs)

    def column(self, **kwargs):
        return self._sub("column", **kwargs)

    def box(self):
        return self._sub("box")

    def split(self, **kwargs):
        return self._sub("split", **kwargs)

    def menu(self, idname, **kwargs):
        assert hasattr(bpy.types, idname), f"menu {idname} is not registered"
        self.calls.append(("menu", idname))

    def separator(self, **kwargs):
        self.calls.append(("separator", kwargs))

    def label(self, *, text="", icon="NONE", **kwargs):
        assert icon in ICONS, f"unknown icon {icon}"
        self.calls.append(("label", text, icon))

    def prop(self, data, prop, **kwargs):
        assert prop in data.bl_rna.properties, f"{data} has no property '{prop}'"
        self.calls.append(("prop", prop))

    def operator(self, idname, *, text="", icon="NONE", **kwargs):
        module, verb = idname.split(".")
        assert hasattr(bpy.types, f"{module.upper()}_OT_{verb}"), f"{idname} is not registered"
        assert icon in ICONS, f"unknown icon {icon}"
        props = RecordedOperator(idname)
        self.calls.append(("operator", idname, props))
        return props

    # Queries on the record.
    def labels(self) -> list[str]:
        return [c[1] for c in self.calls if c[0] == "label"]

    def operators(self) -> dict:
        return {c[1]: c[2].values for c in self.calls if c[0] == "operator"}


@pytest.fixture
def panels(vb):
    return vb.operators.ui.panels


def draw(panel_class, obj, scene, mode="OBJECT") -> RecordingLayout:
    """The panel and every subpanel of it, as if all were open."""
    layout = RecordingLayout()
    context = SimpleNamespace(object=obj, active_object=obj, scene=scene, mode=mode)
    assert panel_class.poll(context)
    panel_class.draw(SimpleNamespace(layout=layout), context)
    for subpanel in sys.modules[panel_class.__module__].SUBPANELS[panel_class]:
        assert subpanel.poll(context)
        subpanel.draw(SimpleNamespace(layout=layout), context)
    return layout


def tube(vb, scene, **kwargs):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, **kwargs)
    bpy.context.view_layer.objects.active = obj
    return obj


def plain_mesh(vb, scene):
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    mesh = vb.operators.bridge.new_mesh("Plain", positions, np.array([3], np.int32), np.array([0, 1, 2], np.int32))
    obj = bpy.data.objects.new("Plain", mesh)
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def both_panels(panels, obj, scene):
    data = draw(panels.VBLEND_PT_mesh_data, obj, scene)
    sidebar = draw(panels.VBLEND_PT_weight_paint, obj, scene, mode="PAINT_WEIGHT")
    assert data.labels() == sidebar.labels()
    return data


def test_settings_are_one_pointer_on_the_scene_and_saved_with_the_file(vb, empty_scene, tmp_path):
    settings = empty_scene.vblend
    assert isinstance(settings, vb.operators.ui.properties.VBLEND_PG_settings)
    assert (settings.max_influences, settings.method, settings.quantize) == (4, "OPTIMAL", "NONE")
    settings.max_influences = 3
    settings.profile = "CUSTOM"
    settings.tolerance = 2e-5
    path = tmp_path / "settings.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.context.scene.vblend.max_influences == 4
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
    settings = bpy.context.scene.vblend
    assert (settings.max_influences, settings.profile) == (3, "CUSTOM")
    assert settings.tolerance == pytest.approx(2e-5)


def test_mesh_without_armature(vb, panels, empty_scene):
    obj = plain_mesh(vb, empty_scene)
    layout = both_panels(panels, obj, empty_scene)
    labels = layout.labels()
    assert "No armature deforms this mesh" in labels
    assert "Weights not counted yet" in labels
    assert "No shape keys" in labels and "Not verified yet" in labels
    assert "vblend.refresh_facts" in layout.operators() and "vblend.verify" in layout.operators()


def test_mesh_with_armature_before_and_after_refresh(vb, panels, empty_scene):
    obj = tube(vb, empty_scene, bone_count=3, max_influences=3)
    labels = both_panels(panels, obj, empty_scene).labels()
    assert "TubeRig (Armature)" in labels
    assert not any("(parent)" in text for text in labels), "an OBJECT-type parent does not deform"
    assert "Weights not counted yet" in labels

    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    facts = panels.cached_facts(obj)
    assert facts.vertex_count == len(obj.data.vertices) == sum(facts.influence_histogram)
    assert facts.max_influences == 3 and facts.deform_group_count == 3

    empty_scene.vblend.max_influences = 2
    layout = both_panels(panels, obj, empty_scene)
    labels = layout.labels()
    assert "Max influences found: 3" in labels
    assert f"Over the cap of 2: {facts.over_cap(2)} of {facts.vertex_count}" in labels and facts.over_cap(2) > 0
    alerts = [c for c in layout.calls if c[:2] == ("set", "alert")]
    assert ("set", "alert", True) in alerts
    # The buttons carry the scene's settings, within each operator's range.
    assert layout.operators()["vblend.verify"]["tolerance"] == pytest.approx(empty_scene.vblend.tolerance)
    empty_scene.vblend.max_influences = 8
    # One definition (properties.MAX_INFLUENCES): the setting holds only what Limit Influences takes.
    assert empty_scene.vblend.max_influences == 4
    buttons = both_panels(panels, obj, empty_scene).operators()
    for verb in ("limit_influences", "select_over_limit"):
        if f"vblend.{verb}" in buttons:
            hard_max = getattr(bpy.ops.vblend, verb).get_rna_type().properties["max_influences"].hard_max
            expected = min(empty_scene.vblend.max_influences, hard_max)
            assert buttons[f"vblend.{verb}"]["max_influences"] == expected
    empty_scene.vblend.max_influences = 2

    obj.vertex_groups.new(name="Extra")
    assert "Out of date: vertices or groups changed" in both_panels(panels, obj, empty_scene).labels()


def test_draw_never_reads_weights(vb, panels, empty_scene, monkeypatch):
    obj = tube(vb, empty_scene)
    bpy.ops.vblend.refresh_facts()

    def forbidden(*args, **kwargs):
        raise AssertionError("draw() must not read vertex weights")

    monkeypatch.setattr(vb.operators.vertex_groups, "DeformInputReader", forbidden)
    assert "Max influences found: 2" in both_panels(panels, obj, empty_scene).labels()


def test_verify_result_shows_pass(vb, panels, empty_scene):
    obj = tube(vb, empty_scene)
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    labels = both_panels(panels, obj, empty_scene).labels()
    assert any(text.startswith("Verify passed: ") for text in labels)


def test_verify_result_shows_failure(vb, panels, empty_scene, monkeypatch):
    import dataclasses

    obj = tube(vb, empty_scene)
    bpy.ops.vblend.verify()
    results = vb.operators.results.VERIFY_RESULTS
    failed = dataclasses.replace(results[obj.name_full], allowed_error=0.0)
    monkeypatch.setitem(results, obj.name_full, failed)
    layout = both_panels(panels, obj, empty_scene)
    assert any(text.startswith("Verify FAILED: ") for text in layout.labels())
    assert ("label", [t for t in layout.labels() if t.startswith("Verify FAILED")][0], "CANCEL") in layout.calls


def test_mesh_with_a_bake(vb, panels, empty_scene):
    obj = tube(vb, empty_scene)
    if hasattr(bpy.types, "VBLEND_OT_bake_shape_keys"):
        assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4) == {"FINISHED"}
    else:
        obj.shape_key_add(name="Basis")
        for frame in range(1, 5):
            obj.shape_key_add(name=f"vblend_{frame:04d}")
    obj.shape_key_add(name="Smile")
    labels = both_panels(panels, obj, empty_scene).labels()
    assert "Shape keys: 6, baked frames: 4" in labels


def test_custom_profile_shows_palette_size(vb, panels, empty_scene):
    obj = tube(vb, empty_scene)
    empty_scene.vblend.profile = "CUSTOM"
    empty_scene.vblend.palette_size = 12
    layout = both_panels(panels, obj, empty_scene)
    assert ("prop", "palette_size") in layout.calls
    if "vblend.build_palette" in layout.operators():
        assert layout.operators()["vblend.build_palette"]["palette_size"] == 12


def test_buttons_only_for_registered_operators(vb, panels, empty_scene):
    obj = tube(vb, empty_scene)
    drawn = set(both_panels(panels, obj, empty_scene).operators())
    for verb in vb.operators.verbs.registry.BUTTONS:
        assert (f"vblend.{verb}" in drawn) == hasattr(bpy.types, f"VBLEND_OT_{verb}")


def test_panel_polls(vb, panels, empty_scene):
    obj = plain_mesh(vb, empty_scene)
    context = SimpleNamespace(object=obj, scene=empty_scene, mode="OBJECT")
    assert panels.VBLEND_PT_mesh_data.poll(context)
    assert not panels.VBLEND_PT_weight_paint.poll(context)
    assert not panels.VBLEND_PT_mesh_data.poll(SimpleNamespace(object=None, scene=empty_scene, mode="OBJECT"))


def test_context_menu_entries(vb, panels, empty_scene):
    tube(vb, empty_scene)
    assert panels.draw_vertex_group_menu in bpy.types.MESH_MT_vertex_group_context_menu._dyn_ui_initialize()
    assert panels.draw_shape_key_menu in bpy.types.MESH_MT_shape_key_context_menu._dyn_ui_initialize()
    context = SimpleNamespace(scene=empty_scene)
    groups = RecordingLayout()
    panels.draw_vertex_group_menu(SimpleNamespace(layout=groups), context)
    assert {"vblend.refresh_facts", "vblend.verify"} <= set(groups.operators())
    keys = RecordingLayout()
    panels.draw_shape_key_menu(SimpleNamespace(layout=keys), context)
    assert "vblend.verify" in keys.operators()


def test_refresh_facts_poll_and_errors(vb, panels, empty_scene):
    with pytest.raises(RuntimeError, match="Select a mesh"):
        bpy.ops.vblend.refresh_facts()
    obj = bpy.data.objects.new("NoVerts", bpy.data.meshes.new("NoVerts"))
    empty_scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    assert panels.cached_facts(obj).influence_histogram == (0,)


def test_armature_parent_and_modifier_without_object(vb, panels, empty_scene):
    obj = tube(vb, empty_scene)
    arm = obj.modifiers["Armature"].object
    obj.parent_type = "ARMATURE"
    obj.modifiers["Armature"].object = None
    layout = both_panels(panels, obj, empty_scene)
    assert (f"{arm.name} (parent)" in layout.labels()) and ("label", "Armature: no armature object", "ERROR") in layout.calls


def test_draw_calls_for_the_chosen_profile(vb, panels, empty_scene):
    # The panel's subset count must be what build_palette then writes.
    obj = tube(vb, empty_scene, bone_count=6, max_influences=3)
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    facts = dict(panels.cached_facts(obj).subsets)
    empty_scene.vblend.profile = "D3D8_NONINDEXED_4"
    labels = both_panels(panels, obj, empty_scene).labels()
    assert f"Draw calls for D3D8_NONINDEXED_4: {facts['D3D8_NONINDEXED_4']}" in labels
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4") == {"FINISHED"}
    written = len(obj.data["vblend_palettes"])
    assert facts["D3D8_NONINDEXED_4"] == written
    assert facts["D3D_INDEXED_58"] == 1


def test_refresh_tells_whether_the_stream_and_palettes_still_match(vb, panels, empty_scene):
    obj = tube(vb, empty_scene, bone_count=6, max_influences=5, falloff=1.0)
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    assert not any("Blend stream" in t or "Palettes" in t for t in both_panels(panels, obj, empty_scene).labels())
    assert bpy.ops.vblend.limit_influences(max_influences=3) == {"FINISHED"}
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    labels = both_panels(panels, obj, empty_scene).labels()
    assert "Blend stream: matches the weights and faces" in labels
    assert "Palettes: matches the weights and faces" in labels

    obj.vertex_groups["Bone.002"].add([0], 0.5, "REPLACE")  # an artist's stroke
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    layout = both_panels(panels, obj, empty_scene)
    assert "Blend stream: stale, weights or faces changed since Limit Influences" in layout.labels()
    assert "Palettes: stale, weights or faces changed since Build Palette" in layout.labels()
    assert ("set", "alert", True) in layout.calls

    # The panel says what the NPZ export will: it refuses exactly what is stale.
    assert bpy.ops.vblend.limit_influences(max_influences=3) == {"FINISHED"}
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    labels = both_panels(panels, obj, empty_scene).labels()
    assert "Blend stream: matches the weights and faces" in labels
    assert "Palettes: stale, weights or faces changed since Build Palette" in labels


# Subpanels, scene settings, menus -----------------------------------------------------------------


def test_the_panel_has_its_subpanels_with_the_less_used_ones_closed(vb, panels):
    for parent in (panels.VBLEND_PT_mesh_data, panels.VBLEND_PT_weight_paint):
        assert parent.bl_label == "Vertex Blending"
        subpanels = panels.SUBPANELS[parent]
        assert [s.bl_label for s in subpanels] == ["Influences", "Palette", "Bake and Export", "Verify"]
        closed = {s.bl_label for s in subpanels if "DEFAULT_CLOSED" in s.bl_options}
        assert closed == {"Palette", "Bake and Export"}
        for subpanel in subpanels:
            registered = getattr(bpy.types, subpanel.__name__)  # registered with Blender
            assert registered.bl_parent_id == parent.__name__
            assert (registered.bl_space_type, registered.bl_region_type) == (parent.bl_space_type, parent.bl_region_type)


@pytest.mark.parametrize(
    ("section", "settings"),
    [
        ("main", ["use_action_range", "frame_start", "frame_end", "frame_step"]),
        ("influences", ["max_influences", "method", "quantize"]),
        ("palette", ["profile", "fit_faces"]),
        ("verify", ["tolerance"]),
    ],
)
def test_scene_settings_are_headed_as_the_scene_s(vb, panels, empty_scene, section, settings):
    obj = tube(vb, empty_scene)
    layout = RecordingLayout()
    getattr(panels, f"draw_{section}")(layout, obj, empty_scene)
    heading = ("label", f"Scene '{empty_scene.name}' settings", "SCENE_DATA")
    assert heading in layout.calls
    props = [c[1] for c in layout.calls if c[0] == "prop"]
    assert props == settings
    assert layout.calls.index(heading) < layout.calls.index(("prop", settings[0]))


def _menu_operators(draw_function, scene) -> set[str]:
    layout = RecordingLayout()
    draw_function(SimpleNamespace(layout=layout), SimpleNamespace(scene=scene))
    return set(layout.operators())


def test_every_operator_is_in_a_menu_so_f3_finds_it(vb, panels, empty_scene):
    tube(vb, empty_scene)
    every = {f"vblend.{name[len('VBLEND_OT_'):]}" for name in dir(bpy.types) if name.startswith("VBLEND_OT_")}
    assert {"vblend.build_palette", "vblend.select_over_palette"} <= every
    submenu = _menu_operators(panels.VBLEND_MT_vertex_blending.draw, empty_scene)
    assert submenu == every
    for menu in ("VIEW3D_MT_object", "VIEW3D_MT_paint_weight"):
        assert panels.draw_vertex_blending_menu in getattr(bpy.types, menu)._dyn_ui_initialize()
    layout = RecordingLayout()
    panels.draw_vertex_blending_menu(SimpleNamespace(layout=layout), None)
    assert ("menu", "VBLEND_MT_vertex_blending") in layout.calls
    assert bpy.types.VBLEND_MT_vertex_blending.bl_label == "Vertex Blending"
    assert panels.draw_select_menu in bpy.types.VIEW3D_MT_select_edit_mesh._dyn_ui_initialize()
    assert _menu_operators(panels.draw_select_menu, empty_scene) == {"vblend.select_over_limit", "vblend.select_over_palette"}
