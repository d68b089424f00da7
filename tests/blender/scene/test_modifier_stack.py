"""Modifiers before the Armature modifier: vblend takes their output from Blender's own evaluation.

Each case builds the modifier in bpy on the tube, then verify must pass at
1e-5 of the diagonal on every frame, the bake's keys must equal Blender's
deformation, and the modifier must really move the armature's input (else
the case tests nothing). Modifiers that change the topology are refused by
name, and the viewport flags come back exactly, also on an error.
"""


import bpy
import numpy as np
import pytest
from scene_tools import assert_passes, make_active, run_verify, snapshot

TUBE_RIG = {"bone_count": 3, "max_influences": 2}


def _first(obj, mod) -> None:
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.modifier_move_to_index(modifier=mod.name, index=0)


def _displace(obj):
    mod = obj.modifiers.new("Displace", "DISPLACE")
    mod.strength, mod.mid_level = 0.4, 0.2
    texture = bpy.data.textures.new("Clouds", "CLOUDS")
    texture.noise_scale = 0.6
    mod.texture = texture
    return mod


def _smooth(obj):
    mod = obj.modifiers.new("Smooth", "SMOOTH")
    mod.factor, mod.iterations = 1.2, 6
    return mod


def _laplacian_smooth(obj):
    mod = obj.modifiers.new("LaplacianSmooth", "LAPLACIANSMOOTH")
    mod.lambda_factor, mod.iterations = 2.0, 4
    return mod


def _cast(obj):
    mod = obj.modifiers.new("Cast", "CAST")
    mod.cast_type, mod.factor = "CYLINDER", 0.7
    return mod


def _wave(obj):
    # Time-dependent: a different input on every frame.
    mod = obj.modifiers.new("Wave", "WAVE")
    mod.height, mod.width, mod.speed = 0.3, 0.8, 0.3
    return mod


def _hook(obj):
    hook = bpy.data.objects.new("HookTarget", None)
    bpy.context.scene.collection.objects.link(hook)
    mod = obj.modifiers.new("Hook", "HOOK")
    mod.object = hook
    mod.vertex_indices_set(list(range(len(obj.data.vertices) - 24, len(obj.data.vertices))))
    mod.strength = 0.8
    for frame, x in ((1, 0.0), (12, 0.5), (24, -0.3)):  # an animated hook
        hook.location = (x, 0.2, 0.0)
        hook.keyframe_insert("location", frame=frame)
    return mod


def _lattice(obj):
    data = bpy.data.lattices.new("Cage")
    data.points_u, data.points_v, data.points_w = 2, 2, 3
    lattice = bpy.data.objects.new("Lattice", data)
    bpy.context.scene.collection.objects.link(lattice)
    lattice.location, lattice.scale = (0.0, 0.0, 2.0), (1.0, 1.0, 4.4)
    for i, point in enumerate(data.points):
        point.co_deform = (point.co.x + 0.15 * (i % 3) - 0.1, point.co.y + 0.1 * (i % 2), point.co.z)
    mod = obj.modifiers.new("Lattice", "LATTICE")
    mod.object = lattice
    return mod


def _cage(name, scale):
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.0, 0.0, 2.0))
    cage = bpy.context.active_object
    cage.name = name
    cage.scale = scale
    return cage


def _mesh_deform(obj):
    cage = _cage("DeformCage", (1.0, 1.0, 4.6))
    mod = obj.modifiers.new("MeshDeform", "MESH_DEFORM")
    mod.object, mod.precision = cage, 4
    make_active(obj)
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.meshdeform_bind(modifier=mod.name)
    cage.data.vertices[0].co.x -= 0.3  # bound, then the cage moves: the mesh follows
    cage.data.update()
    return mod


def _surface_deform(obj):
    target = _cage("SurfaceTarget", (0.8, 0.8, 4.4))
    mod = obj.modifiers.new("SurfaceDeform", "SURFACE_DEFORM")
    mod.target = target
    make_active(obj)
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.surfacedeform_bind(modifier=mod.name)
    for frame, x in ((1, 0.0), (24, 0.4)):
        target.data.vertices[1].co.x = -0.4 + x
        target.data.vertices[1].keyframe_insert("co", frame=frame)
    return mod


def _geometry_nodes(obj):
    """Set Position scaling the mesh by 1 + 0.02 * seconds: moves points, keeps them all, animated."""
    tree = bpy.data.node_groups.new("Grow", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    group_in, group_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    set_position = nodes.new("GeometryNodeSetPosition")
    position = nodes.new("GeometryNodeInputPosition")
    time = nodes.new("GeometryNodeInputSceneTime")
    factor = nodes.new("ShaderNodeMath")
    factor.operation = "MULTIPLY"
    factor.inputs[1].default_value = 0.05
    scale = nodes.new("ShaderNodeVectorMath")
    scale.operation = "SCALE"
    links.new(time.outputs["Seconds"], factor.inputs[0])
    links.new(position.outputs[0], scale.inputs[0])
    links.new(factor.outputs[0], scale.inputs["Scale"])
    links.new(group_in.outputs[0], set_position.inputs["Geometry"])
    links.new(scale.outputs["Vector"], set_position.inputs["Offset"])
    links.new(set_position.outputs[0], group_out.inputs[0])
    mod = obj.modifiers.new("Grow", "NODES")
    mod.node_group = tree
    return mod


KEEPING = {
    "displace": _displace,
    "smooth": _smooth,
    "laplacian_smooth": _laplacian_smooth,
    "cast": _cast,
    "wave": _wave,
    "hook": _hook,
    "lattice": _lattice,
    "mesh_deform": _mesh_deform,
    "surface_deform": _surface_deform,
    "geometry_nodes": _geometry_nodes,
}


def _input_moved(vb, obj, frame: int) -> float:
    """How far the modifiers before the armature move the armature's input at ``frame`` (largest distance)."""
    scene = bpy.context.scene
    scene.frame_set(frame)
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        moved = rig.input_positions(bpy.context.evaluated_depsgraph_get())
    return float(np.linalg.norm(moved - vb.operators.bridge.read_positions(obj.data), axis=1).max())


@pytest.mark.parametrize("preserve_volume", [False, True], ids=["linear", "preserve_volume"])
@pytest.mark.parametrize("kind", list(KEEPING))
def test_modifiers_before_the_armature_are_reproduced(vb, tube, tmp_path, kind, preserve_volume):
    obj, _ = tube
    obj.modifiers[0].use_deform_preserve_volume = preserve_volume
    _first(obj, KEEPING[kind](obj))
    assert _input_moved(vb, obj, 12) > 0.01  # the case has teeth
    before = snapshot(vb, obj)
    report = run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=3)
    assert_passes(report)
    assert snapshot(vb, obj) == before  # every viewport flag back


@pytest.mark.parametrize("kind", ["wave", "hook", "geometry_nodes", "displace"])
def test_bake_equals_blender_with_modifiers_before(vb, tube, kind):
    obj, _ = tube
    _first(obj, KEEPING[kind](obj))
    scene = bpy.context.scene
    frames = (4, 12, 20)
    theirs = {}
    for frame in frames:
        scene.frame_set(frame)
        theirs[frame] = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=4, frame_end=20, frame_step=8) == {
        "FINISHED"
    }
    diagonal = vb.vblend_addon.metrics.bounding_diagonal(vb.operators.bridge.read_positions(obj.data))
    for frame in frames:
        baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks[f"vblend_{frame:04d}"])
        assert np.abs(baked - theirs[frame]).max() <= 1e-5 * diagonal, frame


def test_bake_turn_off_armature_turns_off_the_modifiers_before(vb, tube):
    """The baked keys hold the Wave's effect: left on, it would move the played-back keys a second time."""
    obj, _ = tube
    wave = _wave(obj)
    _first(obj, wave)
    scene = bpy.context.scene
    scene.frame_set(12)
    theirs = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(
        use_action_range=False, frame_start=12, frame_end=12, disable_modifier=True
    ) == {"FINISHED"}
    assert not wave.show_viewport and not obj.modifiers["Armature"].show_viewport
    scene.frame_set(12)
    played = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    assert np.abs(played - theirs).max() < 1e-5 * 4.2


@pytest.mark.parametrize(
    ("kind", "make"),
    [
        ("MIRROR", lambda obj: obj.modifiers.new("Mirror", "MIRROR")),
        ("SUBSURF", lambda obj: obj.modifiers.new("Subdivision", "SUBSURF")),
        ("DECIMATE", lambda obj: obj.modifiers.new("Decimate", "DECIMATE")),
    ],
)
def test_topology_changing_modifiers_before_are_refused_by_name(vb, tube, kind, make):
    obj, _ = tube
    mod = make(obj)
    _first(obj, mod)
    make_active(obj)
    before = snapshot(vb, obj)
    message = (
        rf"Mesh 'Tube': modifier '{mod.name}' \({kind}\) comes before Armature modifier 'Armature' "
        r"and changes the topology \(it adds, removes or merges vertices\)"
    )
    for operator in (bpy.ops.vblend.verify, bpy.ops.vblend.bake_shape_keys, bpy.ops.vblend.limit_influences):
        with pytest.raises(RuntimeError, match=message):
            operator()
        assert snapshot(vb, obj) == before


def test_weight_modifiers_before_are_refused_by_name(vb, tube):
    obj, _ = tube
    mod = obj.modifiers.new("WeightEdit", "VERTEX_WEIGHT_EDIT")
    mod.vertex_group = "Bone.001"
    _first(obj, mod)
    make_active(obj)
    with pytest.raises(RuntimeError, match=r"'WeightEdit' \(VERTEX_WEIGHT_EDIT\) .* changes the vertex weights"):
        bpy.ops.vblend.verify()


def test_geometry_nodes_that_delete_vertices_on_a_frame_are_refused_and_flags_restored(vb, tube):
    """A Geometry Nodes modifier is checked on every frame: from frame 12 on it deletes every vertex."""
    obj, _ = tube
    tree = bpy.data.node_groups.new("Vanish", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, group_out = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    delete = tree.nodes.new("GeometryNodeDeleteGeometry")
    time = tree.nodes.new("GeometryNodeInputSceneTime")
    late = tree.nodes.new("ShaderNodeMath")
    late.operation = "GREATER_THAN"
    late.inputs[1].default_value = 11.5
    tree.links.new(time.outputs["Frame"], late.inputs[0])
    tree.links.new(late.outputs[0], delete.inputs["Selection"])
    tree.links.new(group_in.outputs[0], delete.inputs["Geometry"])
    tree.links.new(delete.outputs[0], group_out.inputs[0])
    mod = obj.modifiers.new("Vanish", "NODES")
    mod.node_group = tree
    _first(obj, mod)
    _first(obj, _smooth(obj))  # before it too, but keeps every vertex: not named
    obj.modifiers.new("Subdivision", "SUBSURF").show_viewport = False  # after the armature, off: stays off
    make_active(obj)
    before = snapshot(vb, obj)
    with pytest.raises(RuntimeError, match=r"modifiers before the Armature modifier \('Vanish'\) give 0 vertices at frame 12"):
        bpy.ops.vblend.verify(use_action_range=False, frame_start=1, frame_end=24, frame_step=1)
    assert snapshot(vb, obj) == before
    assert obj.modifiers["Armature"].show_viewport and not obj.modifiers["Subdivision"].show_viewport


def test_a_modifier_between_two_armatures_is_refused_by_name(vb, tube):
    obj, arm = tube
    smooth = _smooth(obj)
    second = obj.modifiers.new("Armature2", "ARMATURE")
    second.object = arm
    make_active(obj)
    with pytest.raises(
        RuntimeError, match=r"modifier 'Smooth' \(SMOOTH\) comes between modifier 'Armature' and Armature modifier 'Armature2'"
    ):
        bpy.ops.vblend.verify()
    smooth.show_viewport = False
    assert bpy.ops.vblend.verify() == {"FINISHED"}


def test_modifiers_before_two_armatures_with_multi_modifier(vb, tube, tmp_path):
    """The second Armature modifier (Multi Modifier) skins the same input as the first: the Displace's output."""
    obj, arm = tube
    _first(obj, _displace(obj))
    second = obj.modifiers.new("Armature2", "ARMATURE")
    second.object = arm
    second.use_multi_modifier = True
    mask = obj.vertex_groups.new(name="Mix")
    mask.add(list(range(100, 200)), 0.6, "REPLACE")
    second.vertex_group = "Mix"
    second.use_deform_preserve_volume = True
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=4))


def test_modifiers_before_bbones_with_preserve_volume(vb, tube, tmp_path):
    obj, arm = tube
    _first(obj, _wave(obj))
    for name in ("Bone.000", "Bone.001"):
        arm.data.bones[name].bbone_segments = 5
    arm.data.bones["Bone.001"].bbone_mapping_mode = "CURVED"
    arm.data.update_tag()
    obj.modifiers["Armature"].use_deform_preserve_volume = True
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=4))


def test_modifiers_before_on_top_of_animated_shape_keys(vb, tube, tmp_path):
    """Blender applies shape keys first, then the modifiers before the armature: both reach the input."""
    obj, _ = tube
    obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    positions = vb.operators.bridge.read_shape_key_positions(bulge)
    positions[:, :2] *= 1.3
    vb.operators.bridge.write_shape_key_positions(bulge, positions)
    for frame, value in ((1, 0.0), (24, 1.0)):
        bulge.value = value
        bulge.keyframe_insert("value", frame=frame)
    _first(obj, _smooth(obj))
    assert_passes(run_verify(obj, tmp_path, use_action_range=False, frame_start=1, frame_end=24, frame_step=3))


def test_geometry_nodes_that_reorder_vertices_are_refused(vb, tube):
    """Same vertex count, other order (Sort Elements): the face corners tell."""
    obj, _ = tube
    tree = bpy.data.node_groups.new("Shuffle", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, group_out = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    sort = tree.nodes.new("GeometryNodeSortElements")
    position = tree.nodes.new("GeometryNodeInputPosition")
    separate = tree.nodes.new("ShaderNodeSeparateXYZ")
    tree.links.new(position.outputs[0], separate.inputs[0])
    tree.links.new(separate.outputs["X"], sort.inputs["Sort Weight"])
    tree.links.new(group_in.outputs[0], sort.inputs["Geometry"])
    tree.links.new(sort.outputs[0], group_out.inputs[0])
    mod = obj.modifiers.new("Shuffle", "NODES")
    mod.node_group = tree
    _first(obj, mod)
    make_active(obj)
    before = snapshot(vb, obj)
    with pytest.raises(RuntimeError, match=r"\('Shuffle'\) give 288 vertices at frame 1 where the mesh has 288, connected differently"):
        bpy.ops.vblend.verify(use_action_range=False, frame_start=1, frame_end=2)
    assert snapshot(vb, obj) == before


def test_a_simulation_before_the_armature_is_refused_by_name(vb, tube):
    obj, _ = tube
    cloth = obj.modifiers.new("Cloth", "CLOTH")
    _first(obj, cloth)
    make_active(obj)
    with pytest.raises(RuntimeError, match=r"'Cloth' \(CLOTH\) comes before .* is not one whose output vblend takes"):
        bpy.ops.vblend.verify()


# --- Settings that change over time ---------------------------------------------------------------


def _key(datablock, setting: str, first, second) -> None:
    """``setting`` keyed at ``first`` on frame 1 and ``second`` on frame 12."""
    for frame, value in ((1, first), (12, second)):
        setattr(datablock, setting, value)
        datablock.keyframe_insert(setting, frame=frame)
    setattr(datablock, setting, first)


def _armature_setting(obj, arm):
    _key(obj.modifiers["Armature"], "use_deform_preserve_volume", False, True)
    return "Armature modifier 'Armature' has 'use_deform_preserve_volume'"


def _armature_visibility_driven(obj, arm):
    driver = obj.modifiers["Armature"].driver_add("show_viewport").driver
    driver.expression = "frame < 12"
    return "Armature modifier 'Armature' has 'show_viewport'"


def _disabled_armature_keyed_on(obj, arm):
    second = obj.modifiers.new("Later", "ARMATURE")
    second.object = arm
    second.use_multi_modifier = True
    _key(second, "show_viewport", False, True)
    return "Armature modifier 'Later' has 'show_viewport'"


def _modifier_before_keyed_on(obj, arm):
    mod = _displace(obj)
    _first(obj, mod)
    _key(mod, "show_viewport", False, True)
    return "modifier 'Displace' before the Armature modifier has 'show_viewport'"


def _bone_deform(obj, arm):
    _key(arm.data.bones["Bone.001"], "use_deform", True, False)
    return "Armature 'TubeRig': bone 'Bone.001' has 'use_deform'"


def _bone_segments(obj, arm):
    _key(arm.data.bones["Bone.001"], "bbone_segments", 1, 4)
    return "Armature 'TubeRig': bone 'Bone.001' has 'bbone_segments'"


def _pose_position_driven(obj, arm):
    arm.data.driver_add("pose_position").driver.expression = "frame > 12"
    return "Armature 'TubeRig' has 'pose_position' (Pose or Rest Position)"


def _modifier_after_keyed_off(obj, arm):
    _key(obj.modifiers.new("Subdivision", "SUBSURF"), "show_viewport", True, False)
    return "modifier 'Subdivision' after the Armature modifier has 'show_viewport'"


@pytest.mark.parametrize(
    "animate",
    [
        _armature_setting,
        _armature_visibility_driven,
        _disabled_armature_keyed_on,
        _modifier_before_keyed_on,
        _modifier_after_keyed_off,
        _bone_deform,
        _bone_segments,
        _pose_position_driven,
    ],
)
def test_deform_settings_that_change_over_time_are_refused_by_name(vb, tube, animate):
    # Read once, applied by Blender frame by frame: verify failed without naming them, the bake mismatched silently.
    obj, arm = tube
    make_active(obj)
    expected = animate(obj, arm)
    before = snapshot(vb, obj)
    for operator, options in (
        (bpy.ops.vblend.verify, {}),
        (bpy.ops.vblend.bake_shape_keys, {}),
        (bpy.ops.vblend.limit_influences, {"max_influences": 1}),
    ):
        with pytest.raises(RuntimeError) as refused:
            operator(**options)
        message = str(refused.value)
        assert expected in message and "animated (keyed or driven)" in message, message
        assert snapshot(vb, obj) == before


def test_settings_blender_evaluates_may_change_over_time(vb, tube, tmp_path):
    # A modifier before the armature with a keyed strength, one after with keyed levels: Blender's own evaluation.
    obj, _arm = tube
    before = _displace(obj)
    _first(obj, before)
    _key(before, "strength", 0.1, 0.6)
    _key(obj.modifiers.new("Subdivision", "SUBSURF"), "levels", 1, 2)
    # Settings the viewport evaluation does not read: render visibility, B-Bone display size.
    obj.modifiers["Armature"].driver_add("show_render").driver.expression = "frame > 12"
    _key(_arm.data.bones["Bone.001"], "bbone_x", 0.1, 0.3)
    # An armature setting keyed in an NLA strip of a track Blender does not play (the NLA is off).
    _key(obj.modifiers["Armature"], "use_deform_preserve_volume", False, True)
    anim = obj.animation_data
    track = anim.nla_tracks.new()
    track.strips.new("Later", 1, anim.action)
    anim.action = None
    anim.use_nla = False
    assert_passes(run_verify(obj, tmp_path))
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=12) == {"FINISHED"}
    anim.use_nla = True  # played now: refused
    with pytest.raises(RuntimeError, match="Armature modifier 'Armature' has 'use_deform_preserve_volume' animated"):
        run_verify(obj, tmp_path)
