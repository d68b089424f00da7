"""The settings vblend reproduces, switched on in real rigs nobody here made.

Each rig from ../shared/rigs gets one setting at a time: a deforming modifier
before its Armature modifier (Smooth, Displace), Curved B-Bones on every
deforming bone, bone envelopes where they act (alone and multiplied). Verify
passes at 1e-5 of the diagonal, and the baked keys equal Blender's own
deformation, read before the bake.
"""

import bpy
import numpy as np
import pytest
from scene_tools import assert_passes, import_rig, make_active, run_verify
from test_verify import REAL_RIGS


def _first_in_stack(obj, mod) -> None:
    with bpy.context.temp_override(object=obj):
        bpy.ops.object.modifier_move_to_index(modifier=mod.name, index=0)


def _armature_modifiers(obj) -> list:
    return [m for m in obj.modifiers if m.type == "ARMATURE"]


# Each setting is made ready, then returns its switch: on(True) turns it on, on(False) off.


def smooth_before(obj, arm):
    mod = obj.modifiers.new("Smooth Before", "SMOOTH")
    mod.factor, mod.iterations = 0.8, 3
    _first_in_stack(obj, mod)
    return lambda on: setattr(mod, "show_viewport", on)


def displace_before(obj, arm):
    mod = obj.modifiers.new("Displace Before", "DISPLACE")
    mod.strength = 0.02 * max(obj.dimensions)  # no texture: along the normals
    _first_in_stack(obj, mod)
    return lambda on: setattr(mod, "show_viewport", on)


def curved_bbones(obj, arm):
    """B-Bones curved at rest, so that Curved mapping picks other segments than Straight."""
    bones = [b for b in arm.data.bones if b.use_deform]
    for bone in bones:
        bone.bbone_segments = 4
        bone.bbone_curveoutx, bone.bbone_curveinz = 0.4 * bone.length, -0.3 * bone.length
        # A pose curve unlike the rest one: the segments then move apart, and the mapping matters.
        pose_bone = arm.pose.bones[bone.name]
        pose_bone.bbone_curveinx, pose_bone.bbone_curveoutz = -0.5 * bone.length, 0.4 * bone.length
        pose_bone.bbone_easein = 1.2
    arm.data.update_tag()  # edits of data bones through the API do not tag the armature

    def on(curved: bool) -> None:
        for bone in bones:
            bone.bbone_mapping_mode = "CURVED" if curved else "STRAIGHT"
        arm.data.update_tag()

    return on


def _wide_envelopes(arm) -> None:
    """Envelopes that reach the skin, of other sizes bone by bone (so that multiplying changes the blend)."""
    for i, bone in enumerate(arm.data.bones):
        bone.envelope_distance = (1.0 if i % 2 else 0.3) * bone.length
        bone.head_radius = bone.tail_radius = (0.8 if i % 2 else 0.2) * bone.length
        bone.envelope_weight = 0.7
    arm.data.update_tag()


def _moving_vertices(obj, fraction: float) -> list[int]:
    """The vertices Blender moves most at the current frame (a fraction of them)."""
    import numpy as np

    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).data
    moved = np.array([(v.co - w.co).length for v, w in zip(mesh.vertices, obj.data.vertices, strict=True)])
    count = max(1, int(len(moved) * fraction))
    return np.argsort(-moved)[:count].tolist()


def envelopes(obj, arm):
    """The vertices that move most lose their groups: the envelopes alone move them."""
    _wide_envelopes(arm)
    loose = _moving_vertices(obj, 0.2)
    for group in obj.vertex_groups:
        group.remove(loose)
    return lambda on: [setattr(m, "use_bone_envelopes", on) for m in _armature_modifiers(obj)]


def envelopes_multiplied(obj, arm):
    _wide_envelopes(arm)

    def on(multiply: bool) -> None:
        for bone in arm.data.bones:
            bone.use_envelope_multiply = multiply
        arm.data.update_tag()

    return on


SETTINGS = {f.__name__: f for f in (smooth_before, displace_before, curved_bbones, envelopes, envelopes_multiplied)}


# Where these envelopes change nothing in Blender itself (measured: the loose vertices lie outside
# every envelope, or every bone's factor is 1), a vblend that ignored them would still pass: left out.
INERT = {
    ("khronos_simpleskin/SimpleSkin.gltf", "envelopes"),
    ("khronos_simpleskin/SimpleSkin.gltf", "envelopes_multiplied"),
    ("threejs_robotexpressive/RobotExpressive.glb", "envelopes"),
}
CASES = [(rig, setting) for rig in REAL_RIGS for setting in SETTINGS if (rig, setting) not in INERT]


@pytest.mark.parametrize(("rig", "setting"), CASES)
def test_verify_and_bake_match_blender_on_a_real_rig(vb, rigs_dir, tmp_path, rig, setting):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    obj = max(meshes, key=lambda o: len(o.data.vertices))
    arm = next(m.object for m in obj.modifiers if m.type == "ARMATURE")
    start, end = (int(f) for f in arm.animation_data.action.frame_range)
    frames = sorted({start, (start + end) // 2})
    scene = bpy.context.scene
    bridge = vb.operators.bridge
    diagonal = vb.vblend_addon.metrics.bounding_diagonal(bridge.read_positions(obj.data))

    def blender_at(frame):
        scene.frame_set(frame)
        return bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())

    scene.frame_set(frames[-1])
    switch = SETTINGS[setting](obj, arm)
    switch(False)
    without = blender_at(frames[-1])
    switch(True)
    # The setting changes Blender's result, so a vblend that ignored it would fail verify.
    assert np.abs(blender_at(frames[-1]) - without).max() > 1e-3 * diagonal
    assert_passes(run_verify(obj, tmp_path, frame_step=5))

    theirs = {}
    for frame in frames:
        theirs[frame] = blender_at(frame)
    make_active(obj)
    step = max(1, frames[-1] - frames[0])
    result = bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=frames[0], frame_end=frames[-1], frame_step=step)
    assert result == {"FINISHED"}
    for frame in frames:
        baked = bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks[f"vblend_{frame:04d}"])
        assert np.abs(baked - theirs[frame]).max() <= 1e-5 * diagonal, frame
