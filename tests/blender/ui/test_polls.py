"""Buttons that say why they are grey: every operator's poll refuses what it cannot run, with a message.

The message is the one the operator would have raised (operators/scene/polls.py),
so a script calling bpy.ops gets it too: 'Operator bpy.ops.vblend.<verb>.poll() <message>'.
"""

import bpy
import pytest
from scene_tools import link_tube_from_a_library, make_active, refusal_of

TUBE_RIG = {"bone_count": 3, "max_influences": 3}

EVERY_OPERATOR = [
    "verify",
    "limit_influences",
    "restore_influences",
    "select_over_limit",
    "select_over_palette",
    "build_palette",
    "bake_shape_keys",
    "export_frames",
    "refresh_facts",
]
# Those that write on the mesh: linked and overridden data are refused.
WRITERS = ["limit_influences", "restore_influences", "select_over_limit", "select_over_palette", "build_palette", "bake_shape_keys"]
# Those that need an armature deforming the mesh.
NEED_ARMATURE = ["verify", "limit_influences", "select_over_limit", "select_over_palette", "build_palette", "bake_shape_keys"]
SELECTORS = ["select_over_limit", "select_over_palette"]


def poll_refusal(verb: str) -> str | None:
    """None when vblend.<verb> can run in the current context, else the message under its grey button."""
    operator = getattr(bpy.ops.vblend, verb)
    if operator.poll():
        return None
    with pytest.raises(RuntimeError) as caught:
        operator()
    message = refusal_of(caught.value)
    assert str(caught.value).startswith(f"Operator bpy.ops.vblend.{verb}.poll() "), caught.value
    assert message and len(message) < 200, message  # bpy.ops cuts a poll message at 200 characters
    return message


def capped_and_baked(obj):
    """Give every operator something to work on: a backup to restore, baked frames to export."""
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=2) == {"FINISHED"}


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_every_operator_runs_on_a_rigged_mesh(vb, tube, verb):
    capped_and_baked(tube[0])
    assert poll_refusal(verb) is None


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_no_active_object(vb, tube, verb):
    make_active(None)
    assert poll_refusal(verb) == "Select a mesh that an armature deforms: there is no active object."


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_a_non_mesh_is_refused_by_name(vb, tube, verb):
    make_active(tube[1])
    assert poll_refusal(verb) == "Object 'TubeRig' is of type ARMATURE, not a mesh."


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_edit_mode(vb, tube, verb):
    obj, _arm = tube
    capped_and_baked(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        if verb in SELECTORS:
            # They leave Edit Mode for the write and go back: the selection is what Edit Mode is for.
            assert poll_refusal(verb) is None
            assert getattr(bpy.ops.vblend, verb)() == {"FINISHED"}
            assert obj.mode == "EDIT"
        else:
            assert poll_refusal(verb) == "Mesh 'Tube' is in Edit Mode: leave it first so its edits reach the mesh data."
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_a_mesh_without_armature(vb, empty_scene, verb):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, **TUBE_RIG)
    capped_and_baked(obj)
    obj.modifiers.remove(obj.modifiers["Armature"])
    obj.parent = None
    make_active(obj)
    message = poll_refusal(verb)
    if verb in NEED_ARMATURE:
        assert message == "Mesh 'Tube' has no Armature modifier and no armature parent."
    else:
        assert message is None  # restore, export and the panel's refresh read the mesh alone


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_linked_library_data(vb, tube, tmp_path, verb):
    capped_and_baked(tube[0])
    path = tmp_path / "lib.blend"
    linked = link_tube_from_a_library(path)
    assert linked.library is not None and bpy.context.active_object == linked
    message = poll_refusal(verb)
    if verb in WRITERS:
        shown = vb.operators.common.ui_message  # a long temporary folder would be shortened
        assert message == shown(f"Make 'Tube' local first: it is linked from '{path}', so edits would be lost on save.", cut=True)
    else:
        assert message is None  # verify, export and refresh only read


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_a_library_override_of_the_mesh(vb, tube, tmp_path, verb):
    obj, arm = tube
    capped_and_baked(obj)
    collection = bpy.data.collections.new("Rig")
    bpy.context.scene.collection.children.link(collection)
    for o in (obj, arm):
        collection.objects.link(o)
        bpy.context.scene.collection.objects.unlink(o)
    path = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(path), link=True) as (_src, dst):
        dst.collections = ["Rig"]
    bpy.context.scene.collection.children.link(dst.collections[0])
    dst.collections[0].override_hierarchy_create(bpy.context.scene, bpy.context.view_layer)
    overridden = next(o for o in bpy.data.objects if o.name == "Tube" and o.override_library is not None)
    mesh = overridden.data.override_create(remap_local_usages=True)  # the mesh overridden too: not linked any more
    assert mesh.library is None and mesh.override_library is not None
    make_active(overridden)
    message = poll_refusal(verb)
    if verb in WRITERS:
        assert message == vb.operators.common.ui_message(
            f"Make mesh 'Tube' of 'Tube' local first: it is a library override of '{path}', "
            "so vblend's edits to it would be lost on reload.",
            cut=True,
        )
    else:
        assert message is None

