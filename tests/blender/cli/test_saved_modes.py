"""Files saved in the middle of work: every mode a .blend can carry, from the command line and the UI (issue 27).

The usual weight-painting setup (the armature in Pose Mode, the mesh active)
failed every verb with "Cannot switch 'Armature' to Object Mode.": mode_set
under temp_override(active_object=...) left the armature in its mode. Each
file here is built the way an artist leaves it, saved, and run through
tools/vblend.py, through the handler ``blender -b --command vblend`` calls
(cli.main, registered with register_cli_command) in one process and with
--jobs 2, and through the operators with the modes as the file has them.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import read_lines, validate_cli_line
from scene_tools import make_active, subprocess_env, vblend_command


def _rig(vb, name: str = "Tube"):
    return vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=3, max_influences=2)


def _mode(obj, mode: str) -> None:
    make_active(obj)
    bpy.ops.object.mode_set(mode=mode)


def _collection(name: str, obj):
    """Move ``obj`` into a new child collection of the scene's; its layer collection."""
    collection = bpy.data.collections.new(name)
    bpy.context.scene.collection.children.link(collection)
    collection.objects.link(obj)
    bpy.context.scene.collection.objects.unlink(obj)
    return collection, bpy.context.view_layer.layer_collection.children[name]


def pose_mesh_active(vb, folder):
    """The issue's file: the armature stays in Pose Mode when the mesh is made active."""
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)


def pose_weight_paint(vb, folder):
    """Weight painting as Blender's manual sets it up: the rig in Pose Mode, the mesh in Weight Paint."""
    obj, arm = _rig(vb)
    arm.select_set(True)
    _mode(arm, "POSE")
    obj.select_set(True)
    _mode(obj, "WEIGHT_PAINT")


def weight_paint(vb, folder):
    obj, _arm = _rig(vb)
    _mode(obj, "WEIGHT_PAINT")


def vertex_paint(vb, folder):
    obj, _arm = _rig(vb)
    _mode(obj, "VERTEX_PAINT")


def texture_paint(vb, folder):
    obj, _arm = _rig(vb)
    _mode(obj, "TEXTURE_PAINT")


def sculpt(vb, folder):
    obj, _arm = _rig(vb)
    _mode(obj, "SCULPT")


def sculpt_dyntopo(vb, folder):
    """Dynamic Topology keeps the geometry in a BMesh; leaving Sculpt Mode writes it back."""
    obj, _arm = _rig(vb)
    _mode(obj, "SCULPT")
    bpy.ops.sculpt.dynamic_topology_toggle()
    assert obj.use_dynamic_topology_sculpting


def particle_edit(vb, folder):
    obj, _arm = _rig(vb)
    obj.modifiers.new("Hair", "PARTICLE_SYSTEM").particle_system.settings.type = "HAIR"
    _mode(obj, "PARTICLE_EDIT")


def pose_and_another_mesh_in_edit(vb, folder):
    """Two modes at once: one rig posed, the other character's mesh in Edit Mode (two calls of mode_set)."""
    _first, first_rig = _rig(vb, "First")
    second, _second_rig = _rig(vb, "Second")
    _mode(first_rig, "POSE")
    _mode(second, "EDIT")


def edit_several_meshes(vb, folder):
    """Multi-object editing: both meshes selected, one active, Tab."""
    first, _ = _rig(vb, "First")
    second, _ = _rig(vb, "Second")
    for obj in bpy.data.objects:
        obj.select_set(obj.type == "MESH")
    _mode(first, "EDIT")
    assert second.mode == "EDIT"


def armature_edit(vb, folder):
    _obj, arm = _rig(vb)
    _mode(arm, "EDIT")


def two_armatures_in_pose(vb, folder):
    first, first_rig = _rig(vb, "First")
    _second, second_rig = _rig(vb, "Second")
    for obj in (first_rig, second_rig):
        obj.select_set(True)
    _mode(first_rig, "POSE")
    assert second_rig.mode == "POSE"
    make_active(first)


def pose_rig_hidden(vb, folder):
    """H on the rig after posing it (Hide in Viewport, the view layer's flag)."""
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)
    arm.hide_set(True)


def pose_rig_disabled(vb, folder):
    """The rig's Disable in Viewports (the monitor icon): mode_set refuses it ("Cannot edit hidden object")."""
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)
    arm.hide_viewport = True


def pose_rig_collection_hidden(vb, folder):
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)
    _unused, layer = _collection("Rigs", arm)
    layer.hide_viewport = True


def pose_rig_collection_disabled(vb, folder):
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)
    collection, _layer = _collection("Rigs", arm)
    collection.hide_viewport = True


def pose_rig_excluded(vb, folder):
    """The rig's collection excluded from the view layer: the rig still deforms the mesh."""
    obj, arm = _rig(vb)
    _mode(arm, "POSE")
    make_active(obj)
    _unused, layer = _collection("Rigs", arm)
    layer.exclude = True


def pose_rig_in_another_scene(vb, folder):
    """The rig only in a second scene, posed there: this view layer cannot reach it."""
    obj, arm = _rig(vb)
    first = bpy.context.scene
    other = bpy.data.scenes.new("Posing")
    other.collection.objects.link(arm)
    first.collection.objects.unlink(arm)
    bpy.context.window.scene = other
    _mode(arm, "POSE")
    bpy.context.window.scene = first
    make_active(obj)


def edit_mesh_hidden(vb, folder):
    obj, _arm = _rig(vb)
    _mode(obj, "EDIT")
    obj.hide_set(True)


def linked_rig_in_pose(vb, folder):
    """A rig linked from a library file saved in Pose Mode (Blender opens it in Object Mode: linked data has no mode)."""
    _rig(vb)
    _mode(bpy.data.objects["TubeRig"], "POSE")
    library = folder / "library" / "rig_library.blend"
    library.parent.mkdir(exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.objects = ["Tube", "TubeRig"]
    for obj in dst.objects:
        bpy.context.scene.collection.objects.link(obj)
    make_active(bpy.data.objects["Tube", str(library)])


# name -> (builder, the objects switched to Object Mode, the objects left in Pose Mode)
FILES = {
    "pose_mesh_active": (pose_mesh_active, ["TubeRig"], []),
    "pose_weight_paint": (pose_weight_paint, ["Tube", "TubeRig"], []),
    "weight_paint": (weight_paint, ["Tube"], []),
    "vertex_paint": (vertex_paint, ["Tube"], []),
    "texture_paint": (texture_paint, ["Tube"], []),
    "sculpt": (sculpt, ["Tube"], []),
    "sculpt_dyntopo": (sculpt_dyntopo, ["Tube"], []),
    "particle_edit": (particle_edit, ["Tube"], []),
    "pose_and_another_mesh_in_edit": (pose_and_another_mesh_in_edit, ["FirstRig", "Second"], []),
    "edit_several_meshes": (edit_several_meshes, ["First", "Second"], []),
    "armature_edit": (armature_edit, ["TubeRig"], []),
    "two_armatures_in_pose": (two_armatures_in_pose, ["FirstRig", "SecondRig"], []),
    "pose_rig_hidden": (pose_rig_hidden, ["TubeRig"], []),
    "pose_rig_disabled": (pose_rig_disabled, ["TubeRig"], []),
    "pose_rig_collection_hidden": (pose_rig_collection_hidden, ["TubeRig"], []),
    "pose_rig_collection_disabled": (pose_rig_collection_disabled, ["TubeRig"], []),
    "pose_rig_excluded": (pose_rig_excluded, [], ["TubeRig"]),
    "pose_rig_in_another_scene": (pose_rig_in_another_scene, [], ["TubeRig"]),
    "edit_mesh_hidden": (edit_mesh_hidden, ["Tube"], []),
    "linked_rig_in_pose": (linked_rig_in_pose, [], []),
}


def _save(vb, folder: Path, name: str) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    FILES[name][0](vb, folder)
    path = folder / f"{name}.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


@pytest.fixture(scope="module")
def saved(vb, tmp_path_factory):
    """Every file of FILES, saved in one folder: {name: path}."""
    folder = tmp_path_factory.mktemp("modes")
    paths = {name: _save(vb, folder, name) for name in FILES}
    bpy.ops.wm.read_homefile(use_empty=True)
    return paths


def _open(path: Path) -> None:
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)


def _state() -> dict:
    """What leaving the modes must not change: the active object, selection, visibility, the poses and bones."""
    layer = bpy.context.view_layer
    state = {
        "active": layer.objects.active.name if layer.objects.active else None,
        "selected": sorted(o.name for o in layer.objects if o.select_get()),
        "hidden": sorted(o.name for o in layer.objects if o.hide_get()),
        "disabled": sorted(o.name for o in bpy.data.objects if o.hide_viewport),
        "frame": bpy.context.scene.frame_current,
        "objects": sorted(o.name for o in bpy.data.objects),
        "vertices": {o.name: len(o.data.vertices) for o in bpy.data.objects if o.type == "MESH"},
    }
    for arm in (o for o in bpy.data.objects if o.type == "ARMATURE"):
        state[arm.name] = {
            "pose_position": arm.data.pose_position,
            "matrix_basis": [np.array(b.matrix_basis).tolist() for b in arm.pose.bones],
            "bones": [b.name for b in arm.data.bones],
            "active_bone": arm.data.bones.active.name if arm.data.bones.active else None,
            # Bone.select before 5.0, PoseBone.select from 5.0
            "selected_bones": [b.name for b in arm.pose.bones if getattr(b, "select", None) or getattr(b.bone, "select", False)],
        }
    return state


def _bones_rest(arm) -> np.ndarray:
    return np.array([np.array(b.matrix_local) for b in arm.data.bones])


def _without_seconds(value):
    """A line (or lines) without its times: what one process and --jobs 2 must agree on."""
    if isinstance(value, dict):
        return {k: _without_seconds(v) for k, v in value.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(value, list):
        return [_without_seconds(v) for v in value]
    return value


def _lines_by_file(lines: list[dict]) -> dict[str, dict]:
    return {Path(line["file"]).stem: line for line in lines}


@pytest.mark.parametrize("name", list(FILES))
def test_leaving_the_saved_mode_changes_nothing_else(vb, saved, name):
    """Each object leaves its mode; the active object, selection, visibility, poses and rest bones stay."""
    _builder, switched, kept = FILES[name]
    _open(saved[name])
    before = _state()
    modes = {o.name: o.mode for o in bpy.data.objects}
    rest = {o.name: _bones_rest(o) for o in bpy.data.objects if o.type == "ARMATURE"}
    assert sorted(n for n, mode in modes.items() if mode != "OBJECT") == sorted(switched + kept), modes
    assert vb.operators.cli.inputs.leave_edit_mode() == switched
    assert {o.name: o.mode for o in bpy.data.objects} == {n: "POSE" if n in kept else "OBJECT" for n in modes}
    assert _state() == before
    for arm_name, matrices in rest.items():  # leaving an armature's Edit Mode rebuilds its bones
        np.testing.assert_allclose(_bones_rest(bpy.data.objects[arm_name]), matrices, atol=1e-6)


def test_every_saved_mode_is_verified_from_the_command_line(vb, saved, tmp_path, capsys):
    """tools/vblend.py, one process and --jobs 2, and the handler `blender --command vblend` runs: the same lines."""
    files = [str(saved[name]) for name in FILES]
    runs = {}
    for jobs in ("1", "2"):
        result = subprocess.run(
            vblend_command("verify", "--jobs", jobs, "--json", "-", *files),
            capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        runs[jobs] = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
        assert "Cannot switch" not in result.stderr and "Traceback" not in result.stderr
    assert vb.operators.cli._cli_handle is not None  # what `blender -b --command vblend` calls: cli.main
    target = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["verify", "--json", str(target), *files]) == 0
    out = capsys.readouterr().out
    runs["in-process"] = read_lines(target)
    for lines in runs.values():
        assert [line["file"] for line in lines] == files
        for stem, line in _lines_by_file(lines).items():
            assert line["exit_code"] == 0 and line["passed"] is True, (stem, line["error"])
            two = ("edit_several_meshes", "two_armatures_in_pose", "pose_and_another_mesh_in_edit")
            assert sorted(o["object"] for o in line["objects"]) == (["First", "Second"] if stem in two else ["Tube"]), stem
    for name, (_builder, switched, _kept) in FILES.items():
        if switched:
            assert f"switched {', '.join(repr(n) for n in switched)} to Object Mode" in out, name
    assert _without_seconds(runs["1"]) == _without_seconds(runs["2"])


@pytest.mark.parametrize("name", ["pose_mesh_active", "pose_weight_paint"])
def test_every_verb_runs_on_a_weight_painting_file_and_keeps_the_pose(vb, saved, tmp_path, name):
    """limit,palette,bake on the issue's files, --save-as: the saved rig has the same pose and action."""
    _open(saved[name])
    pose = [np.array(b.matrix_basis) for b in bpy.data.objects["TubeRig"].pose.bones]
    out = tmp_path / "out.blend"
    target = tmp_path / "lines.jsonl"
    argv = ["limit,palette,bake", "--frames", "1:3", "--max-influences", "1", "--save-as", str(out), "--json", str(target)]
    assert vb.operators.cli.main([*argv, str(saved[name])]) == 0, read_lines(target)
    _open(out)
    arm = bpy.data.objects["TubeRig"]
    assert arm.data.pose_position == "POSE" and arm.animation_data.action is not None
    np.testing.assert_array_equal([np.array(b.matrix_basis) for b in arm.pose.bones], pose)
    assert {o.name: o.mode for o in bpy.data.objects} == {"Tube": "OBJECT", "TubeRig": "OBJECT"}


# --- The operators, with the modes as the file has them ----------------------------------------------


def _verify(vb, obj):
    with bpy.context.temp_override(active_object=obj, object=obj):
        return bpy.ops.vblend.verify()


@pytest.mark.parametrize(
    "name",
    ["pose_mesh_active", "pose_weight_paint", "weight_paint", "vertex_paint", "texture_paint", "sculpt",
     "two_armatures_in_pose", "pose_rig_hidden", "pose_rig_disabled", "pose_rig_excluded", "pose_rig_in_another_scene"],
)
def test_the_operators_work_in_the_mode_the_file_has(vb, saved, name):
    """Pose Mode is how an artist checks a pose; Blender deforms the same in the paint modes and Sculpt."""
    _open(saved[name])
    modes = {o.name: o.mode for o in bpy.data.objects}
    obj = next(o for o in bpy.data.objects if o.type == "MESH")
    make_active(obj)
    assert _verify(vb, obj) == {"FINISHED"}
    with bpy.context.temp_override(active_object=obj, object=obj):
        assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
        assert bpy.ops.vblend.build_palette() == {"FINISHED"}
    assert {o.name: o.mode for o in bpy.data.objects} == modes  # the operators leave the modes as they were


@pytest.mark.parametrize(
    "name, refusal",
    [
        ("edit_several_meshes", "Mesh 'First' is in Edit Mode"),
        ("edit_mesh_hidden", "Mesh 'Tube' is in Edit Mode"),
        ("sculpt_dyntopo", "Mesh 'Tube' is in Sculpt Mode with Dynamic Topology"),
    ],
)
def test_the_operators_refuse_edit_mode_naming_it(vb, saved, name, refusal):
    _open(saved[name])
    obj = bpy.context.view_layer.objects.active
    with bpy.context.temp_override(active_object=obj, object=obj):
        for operator in (bpy.ops.vblend.verify, bpy.ops.vblend.limit_influences, bpy.ops.vblend.build_palette):
            assert not operator.poll()
            with pytest.raises(RuntimeError, match=refusal):
                operator()


def test_the_operators_refuse_an_armature_in_edit_mode_naming_it(vb, saved):
    """The file opens with the rig in Edit Mode; the artist clicks the mesh and presses Verify."""
    _open(saved["armature_edit"])
    obj = bpy.data.objects["Tube"]
    make_active(obj)
    assert bpy.data.objects["TubeRig"].mode == "EDIT"
    with bpy.context.temp_override(active_object=obj, object=obj):
        for operator in (bpy.ops.vblend.verify, bpy.ops.vblend.limit_influences, bpy.ops.vblend.build_palette):
            with pytest.raises(RuntimeError, match="Armature 'TubeRig' .* is in Edit Mode: leave it first"):
                operator()


def test_a_mode_outside_the_view_layer_that_is_not_pose_mode_is_refused_naming_it(vb):
    """Blender opens no file so (it resets such objects), but a script can leave one: excluded while in Edit Mode."""
    edit_several_meshes(vb, None)
    _unused, layer = _collection("Others", bpy.data.objects["Second"])
    layer.exclude = True
    make_active(bpy.data.objects["First"])
    assert bpy.data.objects["Second"].mode == "EDIT"
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="Object 'Second' is in Edit Mode outside view layer"):
        vb.operators.cli.inputs.leave_edit_mode()
    assert bpy.context.view_layer.objects.active.name == "First"
