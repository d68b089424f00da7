"""The panel's weight counts follow every weight change without Refresh (issue 27).

Weights change through Blender's own API and operators (``vertex_groups[...].add``,
Normalize All, Limit Total, undo); ``view_layer.update()`` lets the depsgraph
update, as the UI does after each stroke step; the numbers are read from what
the panel's draw shows (`panels.shown_weight_counts`, and the drawn labels
through test_panels' recording layout). Refresh's numbers are the reference.
"""

import json
import subprocess
import sys

import bpy
import numpy as np
import pytest
from scene_tools import REPO_ROOT, link_tube_from_a_library, make_active, subprocess_env
from test_panels import both_panels


@pytest.fixture
def panels(vb):
    return vb.operators.ui.panels


def _tube(vb, scene, **options):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, **options)
    make_active(obj)
    obj.select_set(True)  # Blender's vertex-group operators act on the selected objects
    return obj


def _live(panels, obj):
    """What the panel shows for obj, which must be the live counts."""
    counts, not_live = panels.shown_weight_counts(obj)
    assert not_live is None
    assert isinstance(counts, panels.LiveCounts), counts
    return counts


def _refreshed(panels, obj):
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    return panels.cached_facts(obj)


def _same_counts(live, facts) -> None:
    assert live.vertex_count == facts.vertex_count
    assert live.influence_histogram == facts.influence_histogram
    assert (live.unnormalized, live.undeformed, live.invalid) == (facts.unnormalized, facts.undeformed, facts.invalid)


def _weights(obj) -> np.ndarray:
    """(V, G) float32 from Blender's element API."""
    out = np.zeros((len(obj.data.vertices), len(obj.vertex_groups)), np.float32)
    for vertex in obj.data.vertices:
        for element in vertex.groups:
            out[vertex.index, element.group] = element.weight
    return out


def test_a_weight_change_is_counted_without_refresh(vb, panels, empty_scene):
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    before = _live(panels, obj)
    assert before.max_influences == 2 and before.over_cap(2) == 0
    # A third influence on two vertices, through Blender's API; nothing pressed.
    third = next(g for g in obj.vertex_groups if _weights(obj)[0, g.index] == 0)
    third.add([0, 1], 0.25, "ADD")
    bpy.context.view_layer.update()
    after = _live(panels, obj)
    assert after.max_influences == 3 and after.over_cap(2) == 2
    assert after.unnormalized == before.unnormalized + 2
    empty_scene.vblend.max_influences = 2
    labels = both_panels(panels, obj, empty_scene).labels()
    assert "Live counts (no Refresh needed)" in labels
    assert "Max influences found: 3" in labels
    assert f"Over the cap of 2: 2 of {after.vertex_count}" in labels
    assert f"Unnormalized: {after.unnormalized}" in labels
    _same_counts(_live(panels, obj), _refreshed(panels, obj))


def test_normalize_all_and_limit_total_are_counted(vb, panels, empty_scene):
    obj = _tube(vb, empty_scene, bone_count=4, max_influences=3)
    first = obj.vertex_groups[0]
    members = [v.index for v in obj.data.vertices if any(e.group == first.index for e in v.groups)]
    first.add(members, 0.9, "REPLACE")
    bpy.context.view_layer.update()
    assert _live(panels, obj).unnormalized > 0
    assert bpy.ops.object.vertex_group_normalize_all(lock_active=False) == {"FINISHED"}
    bpy.context.view_layer.update()
    assert _live(panels, obj).unnormalized == 0
    assert _live(panels, obj).over_cap(2) > 0
    assert bpy.ops.object.vertex_group_limit_total(limit=2) == {"FINISHED"}
    bpy.context.view_layer.update()
    live = _live(panels, obj)
    assert live.over_cap(2) == 0 and live.max_influences == 2
    assert live.over_cap(1) == int(((_weights(obj) != 0).sum(axis=1) > 1).sum())
    _same_counts(live, _refreshed(panels, obj))


def test_undo_is_counted(vb, panels, empty_scene):
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    before = _live(panels, obj)
    bpy.ops.ed.undo_push(message="before")
    next(g for g in obj.vertex_groups if _weights(obj)[0, g.index] == 0).add([0], 0.5, "ADD")
    bpy.ops.ed.undo_push(message="third influence")
    bpy.context.view_layer.update()
    assert _live(panels, obj).max_influences == 3
    name = obj.name
    # Headless, undo needs the window and its screen in the context (bpy 5.0.1).
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window, screen=window.screen):
        if not bpy.ops.ed.undo.poll():
            pytest.skip(f"no undo headless in Blender {bpy.app.version_string}")
        assert bpy.ops.ed.undo() == {"FINISHED"}
    obj = bpy.data.objects[name]  # undo reloads the data
    undone = _live(panels, obj)
    assert undone.influence_histogram == before.influence_histogram and undone.max_influences == 2
    with bpy.context.temp_override(window=window, screen=window.screen):
        assert bpy.ops.ed.redo() == {"FINISHED"}
    assert _live(panels, bpy.data.objects[name]).max_influences == 3


def test_counting_writes_nothing(vb, panels, empty_scene):
    # (bpy.data.is_dirty is always True headless, so the file's state cannot be asked here.)
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    ids = {kind: set(getattr(bpy.data, kind).keys()) for kind in ("objects", "meshes", "node_groups", "texts")}
    groups = [(g.name, g.index) for g in obj.vertex_groups]
    attributes = sorted((a.name, a.domain, a.data_type) for a in obj.data.attributes)
    weights = _weights(obj)
    properties = (list(obj.keys()), list(obj.data.keys()))
    panels._LIVE.clear()
    # The handler itself, as Blender calls it, on a real depsgraph.
    panels._recount_after_depsgraph_update(empty_scene, bpy.context.evaluated_depsgraph_get())
    assert isinstance(panels.live_counts(obj), panels.LiveCounts)
    assert {kind: set(getattr(bpy.data, kind).keys()) for kind in ids} == ids
    assert [(g.name, g.index) for g in obj.vertex_groups] == groups
    assert sorted((a.name, a.domain, a.data_type) for a in obj.data.attributes) == attributes
    assert (list(obj.keys()), list(obj.data.keys())) == properties
    np.testing.assert_array_equal(_weights(obj), weights)


def test_above_the_limit_the_panel_says_to_refresh(vb, panels, empty_scene, monkeypatch):
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    monkeypatch.setattr(panels, "LIVE_COUNT_MAX_VERTICES", len(obj.data.vertices) - 1)
    bpy.context.view_layer.update()
    counts, not_live = panels.shown_weight_counts(obj)
    assert counts is None and not_live.startswith(f"Live counts off above {len(obj.data.vertices) - 1} vertices")
    labels = both_panels(panels, obj, empty_scene).labels()
    assert not_live in labels and "Weights not counted yet" in labels
    facts = _refreshed(panels, obj)
    counts, not_live = panels.shown_weight_counts(obj)
    assert counts is facts and "press Refresh" in not_live
    assert "Max influences found: 2" in both_panels(panels, obj, empty_scene).labels()


def test_edit_mode_shows_refresh_facts_with_the_reason(vb, panels, empty_scene):
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.ops.object.mode_set(mode="EDIT")
    obj.data.update()
    bpy.context.view_layer.update()
    counts, not_live = panels.shown_weight_counts(obj)
    bpy.ops.object.mode_set(mode="OBJECT")
    assert not_live == "Live counts off in Edit Mode: press Refresh"
    bpy.context.view_layer.update()  # back in Object Mode the mesh was rewritten: counted again
    assert _live(panels, obj).max_influences == 2


def test_the_handlers_outlive_a_file_load(vb, panels, empty_scene, tmp_path):
    for name, handler in panels.HANDLERS:
        assert getattr(bpy.app.handlers, name).count(handler) == 1, name
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "tube.blend"))
    name = obj.name
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "tube.blend"), load_ui=False)
    obj = bpy.data.objects[name]
    assert panels.live_counts(obj) is None  # nothing carried over from before the load
    make_active(obj)
    obj.vertex_groups[0].add([0], 0.5, "REPLACE")
    bpy.context.view_layer.update()
    assert _live(panels, obj).vertex_count == len(obj.data.vertices)


DISABLED = """
import json, sys
sys.path.insert(0, sys.argv[1])
import vblend
vb = vblend.installed_vblend()
import bpy

def ours():
    return sorted(f"{kind}:{h.__name__}" for kind in ("depsgraph_update_post", "undo_post", "redo_post", "load_post")
                  for h in getattr(bpy.app.handlers, kind) if h.__module__ == vb.operators.ui.panels.__name__)

enabled = ours()
obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
bpy.context.view_layer.objects.active = obj
bpy.ops.preferences.addon_disable(module=vb.__name__)
disabled = ours()
obj.vertex_groups[0].add([0], 0.5, "REPLACE")
bpy.context.view_layer.update()  # nothing of vblend's may run now
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.preferences.addon_enable(module=vb.__name__)
print(json.dumps({"enabled": enabled, "disabled": disabled, "again": ours()}))
"""


def test_disabling_the_extension_removes_its_handlers(vb, tmp_path):
    script = tmp_path / "disabled.py"
    script.write_text(DISABLED)
    run = subprocess.run(
        [sys.executable, str(script), str(REPO_ROOT / "tools")],
        capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=300, check=False,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr, run.stderr[-2000:]
    found = json.loads(run.stdout.splitlines()[-1])
    assert found["disabled"] == []
    assert found["enabled"] == found["again"] and len(found["enabled"]) == 4


def test_with_a_ui_a_stroke_is_counted_once_after_it_settles(vb, panels, empty_scene, monkeypatch):
    # Headless no timer fires: the timer's function is called here as Blender's event loop would.
    obj = _tube(vb, empty_scene, bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    before = _live(panels, obj)
    third = next(g for g in obj.vertex_groups if _weights(obj)[0, g.index] == 0)
    try:
        for step in range(3):  # three steps of a stroke, each an update the handler sees
            third.add([step], 0.25, "ADD")
            panels._recount_soon(obj, empty_scene, bpy.context.view_layer, defer=True)
        assert bpy.app.timers.is_registered(panels._count_settled)
        assert _live(panels, obj) == before  # nothing counted during the stroke
        assert panels._count_settled() > 0  # the weights changed just now: it comes back later
        monkeypatch.setattr(panels, "_last_change", panels._last_change - panels.SETTLE_SECONDS)
        assert panels._count_settled() is None
        assert _live(panels, obj).over_cap(2) == 3 and panels._PENDING == {}
    finally:
        if bpy.app.timers.is_registered(panels._count_settled):
            bpy.app.timers.unregister(panels._count_settled)


def test_a_linked_mesh_says_why_it_has_no_live_counts(vb, panels, empty_scene, tmp_path):
    # The .blend route does not read linked data, and the Geometry Nodes one would add an object to the scene.
    _tube(vb, empty_scene, bone_count=3, max_influences=2)
    linked = link_tube_from_a_library(tmp_path / "library.blend")
    objects = set(bpy.data.objects.keys())
    bpy.context.view_layer.update()
    counts, not_live = panels.shown_weight_counts(linked)
    assert counts is None and not_live.startswith("Live counts off for this mesh (linked")
    assert set(bpy.data.objects.keys()) == objects
    assert not_live in both_panels(panels, linked, bpy.context.scene).labels()


def test_a_change_to_another_mesh_is_not_shown_stale(vb, panels, empty_scene):
    first = _tube(vb, empty_scene, name="First", bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    second = _tube(vb, empty_scene, name="Second", bone_count=3, max_influences=2)
    bpy.context.view_layer.update()
    assert _live(panels, first).max_influences == _live(panels, second).max_influences == 2
    # The first mesh changes while the second is active (as Limit Total on every selected object does).
    next(g for g in first.vertex_groups if _weights(first)[0, g.index] == 0).add([0], 0.5, "ADD")
    bpy.context.view_layer.update()
    counts, _not_live = panels.shown_weight_counts(first)
    assert counts is None  # not the stale live counts
    make_active(first)
    bpy.context.view_layer.update()
    assert _live(panels, first).max_influences == 3


def test_a_command_line_run_counts_nothing_live(vb, panels, empty_scene, tmp_path, monkeypatch):
    # The CLI has no panel to show live counts in: each verb's depsgraph updates re-read the weights for nothing.
    name = _tube(vb, empty_scene, bone_count=3, max_influences=3).name
    path = tmp_path / "tube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    counted = []
    recount = panels._recount
    monkeypatch.setattr(panels, "_recount", lambda *args: counted.append(args[0].name) or recount(*args))
    assert vb.operators.cli.main(["limit", "--max-influences", "2", "--save-as", str(tmp_path / "out.blend"), str(path)]) == 0
    assert counted == []
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects[name]
    make_active(obj)
    obj.vertex_groups[0].add([0], 0.5, "REPLACE")
    bpy.context.view_layer.update()
    assert counted == [obj.name]  # outside a command-line run the panel counts again
