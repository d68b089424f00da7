"""The SKINNED export format (issue 29) in real Blender.

Each export is checked three ways: the Khronos glTF-Validator, the file's own
numbers (skins, JOINTS_0, WEIGHTS_0 read by the tests' GLB reader), and
Blender's bundled glTF importer as an independent reader: the imported parts,
evaluated by Blender, must deform as Blender deforms the capped mesh.
"""

from __future__ import annotations

from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from gltf_validator import accessor, error_messages, read_glb, validate
from report_schemas import validate_report
from scene_tools import import_rig, make_active, refusal_of

# Diagnostics the issue rules out about the stream: any severity.
_STREAM_CODES = ("JOINTS", "WEIGHTS", "SKIN")
_UNORM = {"UNORM8": (5121, 255), "UNORM16": (5123, 65535)}


def limit(obj, quantize="UNORM8", **options):
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=4, quantize=quantize, **options) == {"FINISHED"}


def palette(obj, profile, fit_faces=False, palette_size=0):
    make_active(obj)
    assert bpy.ops.vblend.build_palette(profile=profile, palette_size=palette_size, fit_faces=fit_faces) == {"FINISHED"}


def export_skinned(vb, obj, path, quantize="UNORM8", overwrite=False) -> dict:
    """The export through the verb's plan/apply (what the operator and the CLI run); its report, schema-checked."""
    values = SimpleNamespace(filepath=str(path), format="SKINNED", overwrite=overwrite, quantize=quantize)
    _plan, report = vb.operators.verbs.registry.VERBS["export_frames"].run(obj, bpy.context.scene, values)
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def tube(vb, scene, bones=6, influences=5, name="Tube"):
    obj, arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=bones, max_influences=influences, falloff=1.0)
    return obj, arm


def world_positions(obj, frames) -> dict[int, np.ndarray]:
    """Blender's deformation of ``obj`` at each frame, world space, (V, 3) float64."""
    out = {}
    scene = bpy.context.scene
    for frame in frames:
        scene.frame_set(frame)
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        co = np.array([v.co for v in evaluated.data.vertices], np.float64)
        m = np.array(evaluated.matrix_world)
        out[frame] = co @ m[:3, :3].T + m[:3, 3]
    return out


def stream_pairs(vb, obj) -> list[dict[str, int]]:
    """Each vertex's capped stream as {bone name: weight in 1/255}, the implicit last weight made explicit."""
    mesh = obj.data
    names = list(mesh["vblend_blend_bones"])
    k = int(mesh["vblend_blend_max_influences"])
    packed = vb.operators.bridge.read_point_attribute(mesh, "vblend_blend_indices", np.int32).view(np.uint32)
    indices = vb.vblend_addon.capping.unpack_d3dcolor_indices(packed)[:, :k]
    explicit = np.rint(vb.operators.bridge.read_attribute(mesh, "vblend_blend_weights")[2][:, : k - 1] * 255).astype(int)
    weights = np.concatenate([explicit, 255 - explicit.sum(axis=1, keepdims=True)], axis=1)
    return [{names[i]: int(w) for i, w in zip(row, wrow, strict=True) if w} for row, wrow in zip(indices, weights, strict=True)]


def check_file(vb, obj, path, report, palette_size, quantize="UNORM8", exact_stream=True) -> None:
    """What the issue's Done-when asks of one SKINNED file, except the re-import (`check_reimport`)."""
    validated = validate(path)
    assert validated["issues"]["numErrors"] == 0, error_messages(validated)
    assert validated["issues"]["numWarnings"] == 0, validated["issues"]["messages"]
    about_stream = [m for m in validated["issues"]["messages"] if any(c in m["code"] for c in _STREAM_CODES)]
    assert about_stream == []
    document, binary = read_glb(path)
    skins = document["skins"]
    assert report["draw_calls"] == len(skins) == len([n for n in document["nodes"] if "skin" in n])
    assert report["joints_per_skin"] == [len(s["joints"]) for s in skins]
    assert max(report["joints_per_skin"]) <= palette_size
    joint_sets = {tuple(sorted(s["joints"])) for s in skins}
    all_joints = set().union(*joint_sets)
    assert all(document["nodes"][j].get("name") for j in all_joints)  # the same joint nodes, shared
    pairs = stream_pairs(vb, obj) if exact_stream else None
    written = 0
    for node in (n for n in document["nodes"] if "skin" in n):
        joints = skins[node["skin"]]["joints"]
        for prim in document["meshes"][node["mesh"]]["primitives"]:
            attributes = prim["attributes"]
            assert "JOINTS_1" not in attributes and "WEIGHTS_1" not in attributes
            assert document["accessors"][attributes["JOINTS_0"]]["componentType"] == 5121
            slots = accessor(document, binary, attributes["JOINTS_0"]).astype(int)
            weights_acc = document["accessors"][attributes["WEIGHTS_0"]]
            weights = accessor(document, binary, attributes["WEIGHTS_0"])
            vertices = np.rint(accessor(document, binary, attributes["_VBLEND_VERTEX"])[:, 0]).astype(int)
            written += len(vertices)
            if quantize in _UNORM:
                component, levels = _UNORM[quantize]
                assert weights_acc["componentType"] == component and weights_acc["normalized"] is True
                assert (weights.astype(np.int64).sum(axis=1) == levels).all()
            else:
                assert weights_acc["componentType"] == 5126
                np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=4e-7)
            if pairs is not None:
                for v, srow, wrow in zip(vertices, slots, weights, strict=True):
                    got = {document["nodes"][joints[s]]["name"]: int(w) for s, w in zip(srow, wrow, strict=True) if w}
                    assert got == pairs[v], f"vertex {v}"
    assert written == report["vertices"]
    check = report["check"]
    assert check["max_error_relative"] <= check["tolerance"]
    assert check["tolerance"] == pytest.approx(1e-5 + (check["fitting_error_relative"] or 0.0))


def four_frames(frames: tuple[int, int]) -> list[int]:
    """Four frames spread over the range, avoiding its first (often the rest pose)."""
    first, last = frames
    return sorted({int(round(first + (last - first) * t)) for t in (0.2, 0.45, 0.7, 0.95)})


def _play(id_block, name: str) -> None:
    """Play the imported glTF animation ``name`` on ``id_block`` alone.

    Blender's importer puts each animation on an NLA track named after it (its action is named
    after it too in 5.0, ``<animation>_<object>`` in 4.2); that strip's action (and slot, 4.4+)
    becomes the active one, the tracks are muted.
    """
    anim = id_block.animation_data
    strips = [s for t in anim.nla_tracks if t.name.split(".")[0] == name.split(".")[0] for s in t.strips]
    assert strips, f"no imported animation '{name}' on {id_block.name}"
    for track in anim.nla_tracks:
        track.mute = True
    anim.action = strips[0].action
    slot = getattr(strips[0], "action_slot", None)
    if slot is not None:
        anim.action_slot = slot


def check_reimport(obj, path, frames, tolerance=1e-5, animations=None) -> float:
    """Import the GLB with Blender's importer; its parts, evaluated, match Blender's deformation of ``obj``.

    animations : the glTF animations to play (the export report's ``check.animations``: the armature's,
                 then the shape keys'); default: named after the original's actions
    Returns the worst error relative to the rest mesh's diagonal; the imported objects are removed again.
    """
    reference = world_positions(obj, frames)
    m = np.array(obj.matrix_world)
    rest = np.array([v.co for v in obj.data.vertices], np.float64) @ m[:3, :3].T + m[:3, 3]
    diagonal = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
    before = set(bpy.data.objects)
    collections = ("objects", "meshes", "armatures", "actions", "materials", "images", "collections", "shape_keys")
    datablocks = {name: set(getattr(bpy.data, name)) for name in collections}
    scene = bpy.context.scene
    saved_range = (scene.frame_start, scene.frame_end)
    assert bpy.ops.import_scene.gltf(filepath=str(path)) == {"FINISHED"}
    scene.frame_start, scene.frame_end = saved_range
    imported = set(bpy.data.objects) - before
    parts = [o for o in imported if o.type == "MESH" and "_VBLEND_VERTEX" in o.data.attributes]
    assert parts
    # The importer makes one action per glTF animation and plays the first; play the ones named after
    # the original's armature and shape-key actions.
    def action_name(original):
        anim = getattr(original, "animation_data", None)
        return None if anim is None or anim.action is None else anim.action.name

    armatures = [m.object for m in obj.modifiers if m.type == "ARMATURE"] + [obj.parent]
    arm_action = action_name(next(o for o in before if o.type == "ARMATURE" and o in armatures))
    key_action = action_name(obj.data.shape_keys)
    if animations is not None:
        arm_action = animations[0] if arm_action is not None else None
        key_action = animations[-1] if key_action is not None else None
    for armature in (o for o in imported if o.type == "ARMATURE"):
        if arm_action is not None:
            _play(armature, arm_action)
        else:  # no action assigned: the joint nodes' own pose
            armature.animation_data_clear()
            for bone in armature.pose.bones:
                bone.location, bone.rotation_quaternion, bone.scale = (0, 0, 0), (1, 0, 0, 0), (1, 1, 1)
    for part in parts:
        if key_action is not None and part.data.shape_keys is not None:
            _play(part.data.shape_keys, key_action)
    worst = 0.0
    for frame in frames:
        scene.frame_set(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        for part in parts:
            evaluated = part.evaluated_get(depsgraph)
            co = np.array([v.co for v in evaluated.data.vertices], np.float64)
            pm = np.array(evaluated.matrix_world)
            world = co @ pm[:3, :3].T + pm[:3, 3]
            ids = np.array([d.value for d in part.data.attributes["_VBLEND_VERTEX"].data]).round().astype(int)
            error = float(np.linalg.norm(world - reference[frame][ids], axis=1).max())
            worst = max(worst, error / diagonal)
    # Everything the importer made goes again: a later export must see the scene as it was.
    bpy.data.batch_remove([d for name in collections for d in set(getattr(bpy.data, name)) - datablocks[name]])
    assert worst <= tolerance, f"Blender's importer reads the file {worst:.3g} of the diagonal away"
    return worst


# The demo tube ----------------------------------------------------------------------------------------------


def test_palette_split_carries_the_stream_exactly(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "tube.glb"
    objects, meshes = len(bpy.data.objects), len(bpy.data.meshes)
    report = export_skinned(vb, obj, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tube.glb"]
    assert (len(bpy.data.objects), len(bpy.data.meshes)) == (objects, meshes)  # the exporter's copy is gone
    assert report["draw_calls"] == 2 and report["palette"] is True and report["fitted_faces"] == 0
    # The palette's own count of duplicated vertices.
    assert report["duplicated_vertices"] == 14
    check_file(vb, obj, path, report, 5)
    check_reimport(obj, path, four_frames((1, 24)))


def test_without_palette_one_draw_call_with_every_deform_bone(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    assert report["draw_calls"] == 1 and report["palette"] is False and report["duplicated_vertices"] == 0
    document, _binary = read_glb(path)
    (skin,) = document["skins"]
    assert [document["nodes"][j]["name"] for j in skin["joints"]] == [b.name for b in arm.data.bones if b.use_deform]
    check_file(vb, obj, path, report, len(arm.data.bones))
    check_reimport(obj, path, four_frames((1, 24)))


@pytest.mark.parametrize("quantize", ["NONE", "UNORM16"])
def test_other_weight_encodings(vb, empty_scene, tmp_path, quantize):
    obj, _arm = tube(vb, empty_scene)
    limit(obj, quantize=quantize)
    palette(obj, "CUSTOM", palette_size=5)
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path, quantize=quantize)
    assert report["quantize"] == quantize
    check_file(vb, obj, path, report, 5, quantize=quantize, exact_stream=False)
    check_reimport(obj, path, four_frames((1, 24)))


def test_fit_faces_writes_each_subsets_fitted_weights(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    palette(obj, "D3D8_NONINDEXED_4", fit_faces=True)
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    assert report["fitted_faces"] > 0
    check = report["check"]
    assert check["fitting_error_relative"] > 0
    check_file(vb, obj, path, report, 4, exact_stream=False)
    # Blender's importer reads what vblend measured: within the fitting error of the written weights.
    check_reimport(obj, path, four_frames((1, 24)), tolerance=check["tolerance"])


def test_fit_faces_on_a_rig_of_three_influences(vb, empty_scene, tmp_path):
    """Three weights per vertex at most (the influences' width is 3, not 4), fitted into palettes of 2."""
    obj, _arm = tube(vb, empty_scene, influences=3)
    limit(obj)
    palette(obj, "D3D8_NONINDEXED_2", fit_faces=True)
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    assert report["fitted_faces"] > 0 and max(report["joints_per_skin"]) <= 2
    check_file(vb, obj, path, report, 2, exact_stream=False)
    check_reimport(obj, path, four_frames((1, 24)), tolerance=report["check"]["tolerance"])


def test_more_than_256_bones_split_by_the_palette(vb, empty_scene, tmp_path):
    """Limit writes no 8-bit indices over 256 bones: the capped groups give the bones; one draw call is refused."""
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=300, max_influences=5, rings=60, falloff=1.0)
    limit(obj)
    assert "vblend_blend_indices" not in obj.data.attributes
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="300 deform bones, more than the 256"):
        export_skinned(vb, obj, tmp_path / "one.glb")
    palette(obj, "GLES2_WEBGL1")
    path = tmp_path / "split.glb"
    report = export_skinned(vb, obj, path)
    assert report["draw_calls"] > 1 and max(report["joints_per_skin"]) <= 39
    check_file(vb, obj, path, report, 39, exact_stream=False)


def test_shape_keys_stay_morph_targets_on_every_part(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    co = np.array([v.co for v in obj.data.vertices])
    bulge.points.foreach_set("co", (co * np.array([1.3, 1.3, 1.0])).astype(np.float32).ravel())
    bulge.value = 0.0
    bulge.keyframe_insert("value", frame=1)
    bulge.value = 1.0
    bulge.keyframe_insert("value", frame=24)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    # A bake leaves its vblend_#### keys: the SKINNED file leaves them out.
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=3) == {"FINISHED"}
    obj.modifiers["Armature"].show_viewport = True  # the bake may turn it off; the skin needs it on
    path = tmp_path / "tube.glb"
    keys = len(bpy.data.shape_keys)
    report = export_skinned(vb, obj, path)
    assert len(bpy.data.shape_keys) == keys  # the copy's Key went with it
    assert [k.name for k in obj.data.shape_keys.key_blocks][:2] == ["Basis", "Bulge"]
    assert report["draw_calls"] == 2
    document, _binary = read_glb(path)
    for node in (n for n in document["nodes"] if "skin" in n):
        mesh = document["meshes"][node["mesh"]]
        assert mesh["extras"]["targetNames"] == ["Bulge"]
        assert all(len(p["targets"]) == 1 for p in mesh["primitives"])
    check_file(vb, obj, path, report, 5)
    # Blender's deformation of the capped mesh: without the baked keys (the armature is still on).
    for block in obj.data.shape_keys.key_blocks:
        block.mute = block.name.startswith("vblend_")
    check_reimport(obj, path, four_frames((1, 24)))


def test_over_tolerance_nothing_is_written(vb, empty_scene, tmp_path):
    """An unweighted vertex: Blender leaves it in place, a glTF skin moves every vertex."""
    obj, _arm = tube(vb, empty_scene)
    for group in obj.vertex_groups:
        group.remove([0])
    limit(obj)
    path = tmp_path / "tube.glb"
    with pytest.raises(RuntimeError) as error:
        bpy.ops.vblend.export_frames(filepath=str(path), format="SKINNED", quantize="UNORM8")
    message = refusal_of(error.value)
    assert "vertex 0 at frame" in message and "nothing was written" in message
    assert list(tmp_path.iterdir()) == []


def test_every_action_is_an_animation_and_the_rig_is_left_as_it_was(vb, empty_scene, tmp_path):
    """The exporter assigns each action in turn; the armature's transform, action and pose come back."""
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    played = arm.animation_data.action
    # Another action, for the armature object and one bone, and a pose on a bone the actions do not key.
    arm.animation_data.action = bpy.data.actions.new("Other")
    arm.location = (0.5, 0.0, 0.0)
    arm.keyframe_insert("location", frame=1)
    arm.pose.bones[-1].location = (0.0, 0.3, 0.0)
    arm.pose.bones[-1].keyframe_insert("location", frame=1)
    arm.animation_data.action = played
    arm.location = (0.0, 0.0, 0.0)
    arm.pose.bones[-1].location = (0.0, 0.0, 0.0)
    # (Bones the action does not key, posed: RobotExpressive's hands, test_real_rigs_at_three_palettes.)
    pose = [tuple(b.matrix_basis.col[3]) + tuple(b.scale) for b in arm.pose.bones]
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    assert tuple(arm.location) == (0.0, 0.0, 0.0) and arm.animation_data.action == played
    assert [tuple(b.matrix_basis.col[3]) + tuple(b.scale) for b in arm.pose.bones] == pose
    document, _binary = read_glb(path)
    assert {a["name"] for a in document["animations"]} >= {played.name, "Other"}
    assert report["check"]["animations"] == [played.name]
    assert report["check"]["max_error_relative"] <= 1e-5
    # (No re-import here: Blender's importer leaves the armature where the last imported animation put
    # it, and "Other" moves the armature object itself.)


def test_transforms_materials_hidden_objects_and_no_leftovers(vb, empty_scene, tmp_path):
    """A mesh that is not parented and has its own transform, an armature moved and scaled, two materials,
    both objects hidden: the file deforms as Blender does, and the scene keeps nothing of the export."""
    obj, arm = tube(vb, empty_scene)
    obj.parent = None
    obj.location, obj.rotation_euler, obj.scale = (1.0, -2.0, 0.5), (0.3, 0.0, 0.7), (1.5, 1.5, 1.5)
    arm.location, arm.scale = (0.0, 3.0, 0.0), (2.0, 2.0, 2.0)
    for name in ("Red", "Blue"):
        obj.data.materials.append(bpy.data.materials.new(name))
    material_index = (np.arange(len(obj.data.polygons)) % 2).astype(np.int32)
    obj.data.polygons.foreach_set("material_index", material_index)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    obj.hide_set(True)
    arm.hide_viewport = True
    counts = {name: len(getattr(bpy.data, name)) for name in ("objects", "meshes", "shape_keys", "actions", "materials")}
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    assert {name: len(getattr(bpy.data, name)) for name in counts} == counts
    assert obj.hide_get() and arm.hide_viewport
    document, _binary = read_glb(path)
    assert all(len(document["meshes"][n["mesh"]]["primitives"]) == 2 for n in document["nodes"] if "skin" in n)
    check_file(vb, obj, path, report, 5)
    obj.hide_set(False)
    arm.hide_viewport = False
    check_reimport(obj, path, four_frames((1, 24)))


def test_an_armature_without_action_is_checked_in_its_rest_pose(vb, empty_scene, tmp_path):
    """No action assigned: the file's joint nodes hold the rest pose, so that is what is compared."""
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    arm.animation_data.action = None
    arm.pose.bones[1].rotation_mode = "XYZ"
    arm.pose.bones[1].rotation_euler = (0.6, 0.0, 0.2)
    empty_scene.frame_set(7)
    path = tmp_path / "still.glb"
    report = export_skinned(vb, obj, path)
    assert report["check"]["frames"] == [7, 7] and report["check"]["animations"] == []
    assert report["check"]["max_error_relative"] <= 1e-5
    assert arm.data.pose_position == "POSE" and empty_scene.frame_current == 7
    # (The file still holds the unassigned action as an animation: the exporter writes every action.)
    arm.data.pose_position = "REST"
    check_reimport(obj, path, [7])


def test_an_action_on_an_nla_track_too(vb, empty_scene, tmp_path):
    """An action that is also an NLA track's one strip: 5.0's exporter names the animation after the action,
    4.2's after the track (what its glTF importer leaves: the real-rig test on 4.2); the check plays it."""
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    track = arm.animation_data.nla_tracks.new()
    track.name = "Walk"
    track.strips.new("Walk", 1, arm.animation_data.action)
    track.mute = True
    path = tmp_path / "tube.glb"
    report = export_skinned(vb, obj, path)
    document, _binary = read_glb(path)
    (animation,) = document["animations"]
    assert animation["name"] in (arm.animation_data.action.name, "Walk")
    assert report["check"]["animations"] == [animation["name"]] and report["check"]["max_error_relative"] <= 1e-5


# Refusals ---------------------------------------------------------------------------------------------------


def _refused(obj, path) -> str:
    make_active(obj)
    with pytest.raises(RuntimeError) as error:
        bpy.ops.vblend.export_frames(filepath=str(path), format="SKINNED", quantize="UNORM8")
    assert not path.exists()
    return refusal_of(error.value)


def test_refuses_without_limit(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    # The button is grey, saying what the format needs; the verb (the command line's route) refuses too.
    assert "or Limit Influences, for the SKINNED format" in _refused(obj, tmp_path / "t.glb")
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="run Limit Influences first"):
        export_skinned(vb, obj, tmp_path / "t.glb")
    assert not (tmp_path / "t.glb").exists()


def test_refuses_preserve_volume(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    obj.modifiers["Armature"].use_deform_preserve_volume = True
    message = _refused(obj, tmp_path / "t.glb")
    assert "use_deform_preserve_volume" in message and "pre-skinned GLB" in message


def test_refuses_the_modifiers_vertex_group(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    mask = obj.vertex_groups.new(name="mask")
    mask.add(list(range(len(obj.data.vertices))), 0.5, "REPLACE")
    obj.modifiers["Armature"].vertex_group = "mask"
    message = _refused(obj, tmp_path / "t.glb")
    assert "(vertex_group)" in message and "pre-skinned GLB" in message


def test_refuses_curved_bbones(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    arm.data.bones[1].bbone_segments = 4
    arm.data.bones[1].bbone_mapping_mode = "CURVED"
    message = _refused(obj, tmp_path / "t.glb")
    assert "B-Bone Segments" in message and "pre-skinned GLB" in message


def test_refuses_envelopes(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    for group in obj.vertex_groups:
        group.remove([0])
    obj.modifiers["Armature"].use_bone_envelopes = True
    message = _refused(obj, tmp_path / "t.glb")
    assert "Bone Envelopes" in message and "pre-skinned GLB" in message


@pytest.mark.parametrize("where", ["before", "after"])
def test_refuses_other_modifiers(vb, empty_scene, tmp_path, where):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    displace = obj.modifiers.new("Displace", "DISPLACE")
    if where == "before":
        make_active(obj)
        bpy.ops.object.modifier_move_to_index(modifier="Displace", index=0)
    message = _refused(obj, tmp_path / "t.glb")
    assert f"'{displace.name}' come {where} the armature" in message and "pre-skinned GLB" in message


def test_refuses_a_stale_stream_and_palette(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    palette(obj, "CUSTOM", palette_size=5)
    group = obj.vertex_groups[0]
    group.add([5], 0.25, "REPLACE")
    message = _refused(obj, tmp_path / "t.glb")
    assert "after Limit Influences wrote the blend stream" in message
    limit(obj)  # a new stream: now the palette is the stale one
    message = _refused(obj, tmp_path / "t.glb")
    assert "after Build Palette wrote the palettes" in message


def test_refuses_weights_not_at_the_asked_levels(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj, quantize="NONE")
    message = _refused(obj, tmp_path / "t.glb")
    assert "not multiples of 1/255" in message and "Quantize UNORM8" in message


def test_refuses_frames_before_0_and_a_frame_rate_base(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    empty_scene.render.fps_base = 1.001
    message = _refused(obj, tmp_path / "t.glb")
    assert "frame rate Base of 1.001" in message
    empty_scene.render.fps_base = 1.0
    for fcurve in vb.operators.compat.assigned_fcurves_owner(arm.animation_data).fcurves:
        for key in fcurve.keyframe_points:
            key.co.x -= 10
            key.handle_left.x -= 10
            key.handle_right.x -= 10
    message = _refused(obj, tmp_path / "t.glb")
    assert f"The action of '{arm.name}' starts at frame -9" in message


def test_refuses_an_armature_in_rest_position(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    arm.data.pose_position = "REST"
    assert "is in Rest Position" in _refused(obj, tmp_path / "t.glb")


def test_refuses_an_armature_in_a_collection_disabled_in_viewports(vb, empty_scene, tmp_path):
    obj, arm = tube(vb, empty_scene)
    limit(obj)
    rigs = bpy.data.collections.new("Rigs")
    empty_scene.collection.children.link(rigs)
    rigs.objects.link(arm)
    empty_scene.collection.objects.unlink(arm)
    rigs.hide_viewport = True
    objects = len(bpy.data.objects)
    message = _refused(obj, tmp_path / "t.glb")
    assert f"Object '{arm.name}' is in a collection that is disabled in viewports ('Rigs')" in message
    assert len(bpy.data.objects) == objects and list(tmp_path.iterdir()) == []
    # Hidden in the view layer (the eye, not the screen): the exporter takes it.
    rigs.hide_viewport = False
    bpy.context.view_layer.layer_collection.children["Rigs"].hide_viewport = True
    assert export_skinned(vb, obj, tmp_path / "t.glb")["check"]["max_error_relative"] <= 1e-5


def test_never_over_an_existing_file_unless_asked(vb, empty_scene, tmp_path):
    obj, _arm = tube(vb, empty_scene)
    limit(obj)
    path = tmp_path / "t.glb"
    path.write_bytes(b"mine")
    make_active(obj)
    with pytest.raises(RuntimeError) as error:
        bpy.ops.vblend.export_frames(filepath=str(path), format="SKINNED", quantize="UNORM8")
    assert "already exists" in refusal_of(error.value)
    assert path.read_bytes() == b"mine"
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="SKINNED", quantize="UNORM8", overwrite=True) == {"FINISHED"}
    assert path.read_bytes()[:4] == b"glTF"


def test_poll_allows_a_limited_mesh_without_bake(vb, empty_scene):
    obj, _arm = tube(vb, empty_scene)
    make_active(obj)
    assert not bpy.ops.vblend.export_frames.poll()
    limit(obj)
    assert bpy.ops.vblend.export_frames.poll()


# Real rigs --------------------------------------------------------------------------------------------------


_RIGS = (
    "khronos_simpleskin/SimpleSkin.gltf",
    "khronos_riggedfigure/RiggedFigure.glb",
    "threejs_robotexpressive/RobotExpressive.glb",
    "quaternius_male_casual_fbx/Male_Casual.fbx",
)
_PROFILES = (("GLES2_WEBGL1", 39, False), ("CUSTOM", 58, False), ("D3D8_NONINDEXED_4", 4, True))


@pytest.mark.parametrize("rig", _RIGS)
def test_real_rigs_at_three_palettes(vb, empty_scene, tmp_path, rigs_dir, rig):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    checked = 0
    for obj in meshes:
        limit(obj)
        frames = vb.operators.scene.discovery.action_frames(obj, 1, "test") or [bpy.context.scene.frame_current]
        for profile, size, fit in _PROFILES:
            palette(obj, profile, fit_faces=fit, palette_size=size if profile == "CUSTOM" else 0)
            path = tmp_path / f"{bpy.path.clean_name(obj.name)}_{size}.glb"
            report = export_skinned(vb, obj, path)
            check_file(vb, obj, path, report, size, exact_stream=not fit)
            check = report["check"]
            check_reimport(obj, path, four_frames((frames[0], frames[-1])), check["tolerance"], check["animations"])
            checked += 1
    assert checked == 3 * len(meshes)


# The command line ---------------------------------------------------------------------------------------------


def _without_times(value):
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def _cli_inputs(vb, folder) -> list[str]:
    """Two demo tubes and one with Preserve Volume (refused by the SKINNED export), each saved as a .blend."""
    paths = []
    for name, preserve in (("Tube2", False), ("Tube6", False), ("Volume", True)):
        bpy.ops.wm.read_homefile(use_empty=True)
        obj, _arm = tube(vb, bpy.context.scene, name=name)
        obj.modifiers["Armature"].use_deform_preserve_volume = preserve
        path = folder / f"{name}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        paths.append(str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return paths


def test_cli_chain_and_jobs_2_give_the_same_lines(vb, tmp_path):
    import json
    import subprocess

    from cli_lines import read_lines, validate_cli_line
    from scene_tools import subprocess_env, vblend_command

    inputs = tmp_path / "inputs"
    inputs.mkdir()
    files = _cli_inputs(vb, inputs)

    def argv(out):
        return [
            "limit,palette,export", "--quantize", "UNORM8", "--profile", "GLES2_WEBGL1", "--format", "SKINNED",
            "--output", str(out / "{stem}_{object}.glb"),
        ]

    one = tmp_path / "one"
    one.mkdir()
    target = tmp_path / "lines.jsonl"
    code = vb.operators.cli.main([*argv(one), "--json", str(target), *files])
    lines = read_lines(target)
    assert code == 2  # one file refused
    assert [line["exit_code"] for line in lines] == [0, 0, 2]
    assert "use_deform_preserve_volume" in lines[2]["error"] and "pre-skinned GLB" in lines[2]["error"]
    assert sorted(p.name for p in one.iterdir()) == ["Tube2_Tube2.glb", "Tube6_Tube6.glb"]
    for line in lines[:2]:
        (entry,) = line["steps"][-1]["objects"]
        assert entry["format"] == "SKINNED" and entry["quantize"] == "UNORM8"
        assert max(entry["joints_per_skin"]) <= 39
        validated = validate(entry["output"])
        assert validated["issues"]["numErrors"] == 0, error_messages(validated)

    two = tmp_path / "two"
    two.mkdir()
    result = subprocess.run(
        vblend_command(*argv(two), "--jobs", "2", "--json", "-", *files),
        capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False,
    )
    assert result.returncode == 2, result.stderr[-3000:]
    parallel = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
    expected = json.loads(json.dumps(_without_times(lines)).replace(str(one), str(two)))
    assert _without_times(parallel) == expected
    for name in ("Tube2_Tube2.glb", "Tube6_Tube6.glb"):
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
