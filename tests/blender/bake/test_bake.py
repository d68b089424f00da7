"""vblend.bake_shape_keys in real Blender: baked keys against Blender's own deformation, playback, re-bake, faults."""

from __future__ import annotations

import hashlib

import bpy
import numpy as np
import pytest
from scene_tools import import_rig, make_active, snapshot

TOLERANCE = 1e-5  # of the mesh's bounding-box diagonal

_ATTRIBUTE_LAYOUT = {  # data_type -> (field, width, dtype)
    "FLOAT": ("value", 1, np.float32),
    "INT": ("value", 1, np.int32),
    "INT8": ("value", 1, np.int32),
    "BOOLEAN": ("value", 1, bool),
    "FLOAT_VECTOR": ("vector", 3, np.float32),
    "FLOAT2": ("vector", 2, np.float32),
    "FLOAT_COLOR": ("color", 4, np.float32),
    "BYTE_COLOR": ("color", 4, np.float32),
    "QUATERNION": ("value", 4, np.float32),
}


def _digest(array) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def _bulk(collection, name: str, width: int, dtype=np.float32) -> str:
    buf = np.empty(len(collection) * width, dtype)
    if buf.size:
        collection.foreach_get(name, buf)
    return _digest(buf)


def _attribute_state(attribute) -> tuple:
    layout = _ATTRIBUTE_LAYOUT.get(attribute.data_type)
    data = _bulk(attribute.data, layout[0], layout[1], layout[2]) if layout else None
    return (attribute.name, attribute.domain, attribute.data_type, data)


def _fcurve_state(fc) -> tuple:
    points = fc.keyframe_points
    return (
        fc.data_path,
        fc.array_index,
        fc.mute,
        _bulk(points, "co", 2),
        _bulk(points, "handle_left", 2),
        _bulk(points, "handle_right", 2),
        _bulk(points, "interpolation", 1, np.int32),
    )


def _driver_state(fc) -> tuple:
    driver = fc.driver
    variables = tuple(
        (v.name, v.type, tuple((t.id.name if t.id else None, t.data_path) for t in v.targets)) for v in driver.variables
    )
    return (_fcurve_state(fc), driver.type, driver.expression, variables)


def _action_state(action) -> tuple:
    if not hasattr(action, "layers"):  # 4.2, 4.3: legacy actions hold the F-Curves themselves
        return (action.name, (), (("", "", tuple(_fcurve_state(fc) for fc in action.fcurves)),))
    bags = []
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                bags.append((layer.name, bag.slot.identifier, tuple(_fcurve_state(fc) for fc in bag.fcurves)))
    return (action.name, tuple(s.identifier for s in action.slots), tuple(bags))


def _anim_state(id_block) -> tuple | None:
    anim = id_block.animation_data
    if anim is None:
        return None
    return (
        anim.action.name if anim.action else None,
        anim.action_slot.identifier if getattr(anim, "action_slot", None) else None,  # no slots before 4.4
        tuple(_driver_state(fc) for fc in anim.drivers),
    )


def data_snapshot(obj) -> dict:
    """Shape keys, animation, attributes and modifiers of a mesh object, bit for bit."""
    mesh = obj.data
    state = {
        "frame": (bpy.context.scene.frame_current, bpy.context.scene.frame_subframe),
        "shape_key_datablocks": sorted(k.name for k in bpy.data.shape_keys),
        "actions": sorted(_action_state(a) for a in bpy.data.actions),
        "modifiers": [(m.name, m.type, m.show_viewport, m.show_render) for m in obj.modifiers],
        "active_shape_key_index": obj.active_shape_key_index,
        "attributes": sorted(_attribute_state(a) for a in mesh.attributes),
        "positions": _bulk(mesh.attributes["position"].data, "vector", 3),
    }
    keys = mesh.shape_keys
    if keys is not None:
        state["key"] = (keys.name, keys.use_relative, _anim_state(keys))
        state["key_blocks"] = [
            (
                b.name, b.value, b.mute, b.relative_key.name, b.slider_min, b.slider_max, b.vertex_group,
                b.interpolation, b.lock_shape, _bulk(b.points, "co", 3),
            )
            for b in keys.key_blocks
        ]
    return state


def user_part(snapshot: dict) -> dict:
    """The snapshot without anything that belongs to vblend's bake."""
    out = dict(snapshot)
    out["key_blocks"] = [b for b in snapshot.get("key_blocks", []) if not b[0].startswith("vblend_")]
    name, relative, anim = snapshot["key"]
    if anim is not None:
        anim = (anim[0], anim[1], tuple(d for d in anim[2] if "vblend_" not in d[0][0]))
    out["key"] = (name, relative, anim)
    out["actions"] = [
        (a[0], a[1], tuple((layer, slot, tuple(fc for fc in curves if "vblend_" not in fc[0])) for layer, slot, curves in a[2]))
        for a in snapshot["actions"]
    ]
    out.pop("active_shape_key_index")
    return out


def diagonal_of(positions: np.ndarray) -> float:
    """Bounding-box diagonal of (V, 3) positions."""
    return float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))


def blender_frames(vb, obj, frames) -> dict[int, np.ndarray]:
    """Blender's own evaluated positions (V, 3) float32 at each frame; the frame is put back."""
    scene = bpy.context.scene
    current = scene.frame_current
    out = {}
    for frame in frames:
        scene.frame_set(frame)
        out[frame] = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get()).copy()
    scene.frame_set(current)
    return out


def assert_keys_match(vb, obj, reference: dict[int, np.ndarray]) -> None:
    baked_keys = vb.operators.scene.baked.baked_keys
    keys = baked_keys(obj)
    assert [f for f, _ in keys] == sorted(reference)
    diagonal = diagonal_of(vb.operators.bridge.read_positions(obj.data))
    basis = obj.data.shape_keys.reference_key
    for frame, block in keys:
        assert block.name == f"vblend_{frame:04d}"
        assert block.relative_key == basis
        error = float(np.abs(vb.operators.bridge.read_shape_key_positions(block) - reference[frame]).max())
        assert error <= TOLERANCE * diagonal, f"frame {frame}: {error} > {TOLERANCE} * {diagonal}"


def bake(obj, **options):
    make_active(obj)
    return bpy.ops.vblend.bake_shape_keys(**options)


TUBE_RIG = {"bone_count": 4, "max_influences": 3}


def add_user_keys(obj):
    """Basis, an animated 'Bulge', a driven 'Pinch' and a static 'Lean' at 0.25."""
    obj.shape_key_add(name="Basis", from_mix=False)
    rest = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", rest)
    rest = rest.reshape(-1, 3)
    radial = rest * np.array([1, 1, 0], np.float32)
    shapes = {
        "Bulge": rest + 0.3 * radial * np.sin(rest[:, 2:3]),
        "Pinch": rest - 0.2 * radial,
        "Lean": rest + np.array([0.2, 0, 0], np.float32) * rest[:, 2:3],
    }
    blocks = {}
    for name, co in shapes.items():
        block = obj.shape_key_add(name=name, from_mix=False)
        block.points.foreach_set("co", co.astype(np.float32).ravel())
        block.value = 0.0
        blocks[name] = block
    blocks["Bulge"].value = 0.0
    blocks["Bulge"].keyframe_insert("value", frame=1)
    blocks["Bulge"].value = 1.0
    blocks["Bulge"].keyframe_insert("value", frame=24)
    driver = blocks["Pinch"].driver_add("value").driver
    driver.type = "SCRIPTED"
    driver.expression = "frame / 48"
    blocks["Lean"].value = 0.25
    obj.active_shape_key_index = obj.data.shape_keys.key_blocks.find("Pinch")
    return blocks


def test_demo_bake_matches_blender(vb, tube):
    obj, _arm = tube
    reference = blender_frames(vb, obj, range(1, 25))
    bpy.context.scene.frame_set(7)
    assert bake(obj, frame_start=1, frame_end=24) == {"FINISHED"}
    assert bpy.context.scene.frame_current == 7
    names = [b.name for b in obj.data.shape_keys.key_blocks]
    assert names == ["Basis"] + [f"vblend_{f:04d}" for f in range(1, 25)]
    assert_keys_match(vb, obj, reference)
    # Basis is the undeformed mesh, and the modifier stays on unless asked.
    basis = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    np.testing.assert_array_equal(basis, vb.operators.bridge.read_positions(obj.data))
    assert obj.modifiers["Armature"].show_viewport and obj.modifiers["Armature"].show_render



def test_after_a_bake_the_scene_evaluates_at_the_restored_frame(vb, tube):
    # The bake puts the frame back without evaluating; the next depsgraph
    # read must give Blender's evaluation at that frame, keys and modifier on.
    obj, arm = tube
    scene = bpy.context.scene
    expected = blender_frames(vb, obj, [7])[7]
    scene.frame_set(7)
    pose_at_7 = [tuple(map(tuple, b.matrix)) for b in arm.evaluated_get(bpy.context.evaluated_depsgraph_get()).pose.bones]
    assert bake(obj, frame_start=1, frame_end=24) == {"FINISHED"}
    depsgraph = bpy.context.evaluated_depsgraph_get()
    assert (scene.frame_current, scene.frame_subframe) == (7, 0.0)
    assert [tuple(map(tuple, b.matrix)) for b in arm.evaluated_get(depsgraph).pose.bones] == pose_at_7
    # Modifier on and the frame-7 key at 1: the mix of Basis and that key, deformed again by Blender.
    evaluated = vb.operators.bridge.read_evaluated_positions(obj, depsgraph)
    baked = vb.operators.bridge.read_shape_key_positions(obj.data.shape_keys.key_blocks["vblend_0007"])
    assert obj.data.shape_keys.key_blocks["vblend_0007"].value == 1.0
    obj.modifiers["Armature"].show_viewport = False
    unmodified = vb.operators.bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    np.testing.assert_allclose(unmodified, baked, atol=1e-6)
    np.testing.assert_allclose(baked, expected, atol=TOLERANCE * diagonal_of(expected))
    assert not np.allclose(evaluated, unmodified)  # the modifier deforms the baked frame once more

def test_playback_reproduces_the_bake(vb, tube):
    obj, _arm = tube
    frames = list(range(2, 23, 3))
    reference = blender_frames(vb, obj, frames)
    assert bake(obj, frame_start=2, frame_end=22, frame_step=3, disable_modifier=True) == {"FINISHED"}
    mod = obj.modifiers["Armature"]
    assert not mod.show_viewport and not mod.show_render
    key = obj.data.shape_keys
    anim = key.animation_data
    bag = vb.operators.compat.assigned_fcurves_owner(anim)  # the slot's channelbag, or (4.2, 4.3) the action
    for frame in frames:
        (fc,) = [c for c in bag.fcurves if c.data_path == f'key_blocks["vblend_{frame:04d}"].value']
        assert [tuple(p.co) for p in fc.keyframe_points] == [(frame - 3, 0.0), (frame, 1.0), (frame + 3, 0.0)]
        assert {p.interpolation for p in fc.keyframe_points} == {"CONSTANT"}
    rest = vb.operators.bridge.read_positions(obj.data)
    diagonal = diagonal_of(rest)
    played = blender_frames(vb, obj, range(-1, 27))
    for frame, positions in played.items():
        baked = [f for f in frames if f <= frame < f + 3]
        expected = reference[baked[0]] if baked else rest
        assert np.abs(positions - expected).max() <= TOLERANCE * diagonal, f"frame {frame}"


REAL_RIGS = [
    ("khronos_riggedfigure/RiggedFigure.glb", 2),
    ("quaternius_male_casual_fbx/Male_Casual.fbx", 3),
]


@pytest.mark.parametrize("rig,step", REAL_RIGS, ids=[r[0].split("/")[0] for r in REAL_RIGS])
def test_real_rigs_match_blender(vb, rigs_dir, rig, step):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    for obj in meshes:
        arm = obj.modifiers[0].object
        start, end = (int(round(x)) for x in arm.animation_data.action.frame_range)
        frames = list(range(start, end + 1, step))
        reference = blender_frames(vb, obj, frames)
        assert bake(obj, use_action_range=True, frame_step=step) == {"FINISHED"}
        assert_keys_match(vb, obj, reference)


def test_user_keys_honoured_and_rebake_keeps_them(vb, tube):
    obj, _arm = tube
    add_user_keys(obj)
    reference = blender_frames(vb, obj, range(1, 25))
    before = data_snapshot(obj)
    assert bake(obj, frame_start=1, frame_end=24) == {"FINISHED"}
    assert_keys_match(vb, obj, reference)  # the armature deformed the shape-key mix
    first = data_snapshot(obj)
    assert user_part(first) == user_part(before) | {"modifiers": first["modifiers"], "frame": first["frame"]}
    assert obj.active_shape_key.name == "Pinch"
    # The user's keys come first, in their order, then the bake.
    assert [b.name for b in obj.data.shape_keys.key_blocks][:4] == ["Basis", "Bulge", "Pinch", "Lean"]

    # Re-bake a different range: the earlier bake is replaced, the user's data is not touched.
    assert bake(obj, frame_start=5, frame_end=15, frame_step=2) == {"FINISHED"}
    assert user_part(data_snapshot(obj)) == user_part(before)
    assert_keys_match(vb, obj, {f: reference[f] for f in range(5, 16, 2)})
    assert obj.active_shape_key.name == "Pinch"
    anim = obj.data.shape_keys.animation_data
    bag = vb.operators.compat.assigned_fcurves_owner(anim)  # the slot's channelbag, or (4.2, 4.3) the action
    paths = sorted(fc.data_path for fc in bag.fcurves)
    assert paths == sorted(['key_blocks["Bulge"].value'] + [f'key_blocks["vblend_{f:04d}"].value' for f in range(5, 16, 2)])
    assert [d.data_path for d in anim.drivers] == ['key_blocks["Pinch"].value']


@pytest.mark.parametrize("when", ["before_any_bake", "after_a_bake", "in_a_file_baked_before_the_record"])
def test_a_users_key_named_like_a_baked_frame_is_never_replaced(vb, tube, when):
    # The bake replaces the keys it baked; a key of the user's with such a name was deleted and
    # reported as "replaced 1 earlier baked keys" (found by a review helper).
    obj, _arm = tube
    if when != "before_any_bake":
        assert bake(obj, frame_start=1, frame_end=4) == {"FINISHED"}
        assert vb.operators.scene.baked.baked_keys(obj)
    if when == "in_a_file_baked_before_the_record":
        del obj.data.shape_keys["vblend_baked_keys"]  # its keys count as baked: their values are keyed
        assert [f for f, _kb in vb.operators.scene.baked.baked_keys(obj)] == [1, 2, 3, 4]
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    own = obj.shape_key_add(name="vblend_0003" if when == "before_any_bake" else "vblend_0030", from_mix=False)
    own.data[0].co.z += 0.1
    moved = own.data[0].co.z
    before = data_snapshot(obj)
    with pytest.raises(RuntimeError) as refused:
        bake(obj, frame_start=1, frame_end=40)
    assert str(refused.value).strip() == (
        f"Error: Shape key '{own.name}' of 'Tube' has the name vblend gives a baked frame, but is not one of the keys "
        "vblend's last bake wrote (1 such key): a bake replaces only its own keys, so rename or delete it before baking."
    )
    assert data_snapshot(obj) == before
    assert own.name not in [kb.name for _f, kb in vb.operators.scene.baked.baked_keys(obj)]  # nor is it exported as a frame
    own.name = "Mine"
    assert bake(obj, frame_start=1, frame_end=4) == {"FINISHED"}
    assert obj.data.shape_keys.key_blocks["Mine"].data[0].co.z == moved


@pytest.mark.parametrize("damage", [5, "vblend_0001", [1, 2]])
def test_a_damaged_record_of_the_baked_keys_is_refused_by_name(vb, tube, damage):
    # A custom property of the Key, editable in the UI: a Python traceback before (found by a review helper).
    obj, _arm = tube
    assert bake(obj, frame_start=1, frame_end=4) == {"FINISHED"}
    obj.data.shape_keys["vblend_baked_keys"] = damage
    before = data_snapshot(obj)
    with pytest.raises(RuntimeError) as refused:
        bake(obj, frame_start=1, frame_end=4)
    assert str(refused.value).strip().startswith(
        "Error: The shape keys of 'Tube' have a custom property 'vblend_baked_keys' that is not a list of key names"
    )
    assert data_snapshot(obj) == before
    # Read elsewhere (the panel, export), a damaged record falls back on the keyed values: the 4 keys.
    assert [f for f, _kb in vb.operators.scene.baked.baked_keys(obj)] == [1, 2, 3, 4]


def test_rebake_is_idempotent(vb, tube):
    obj, _arm = tube
    add_user_keys(obj)
    assert bake(obj, frame_start=1, frame_end=12) == {"FINISHED"}
    first = data_snapshot(obj)
    assert bake(obj, frame_start=1, frame_end=12) == {"FINISHED"}
    assert data_snapshot(obj) == first


class Fault(Exception):
    pass


def _failing_after(original, calls: int):
    count = {"n": 0}

    def fail(*args, **kwargs):
        count["n"] += 1
        if count["n"] > calls:
            raise Fault("injected write fault")
        return original(*args, **kwargs)

    return fail


@pytest.mark.parametrize("chunk", [None, 5], ids=["one_chunk", "chunks_of_5"])
@pytest.mark.parametrize("function", ["write_shape_key_positions", "write_keyframes"])
@pytest.mark.parametrize("scenario", ["fresh", "rebake_with_user_keys"])
def test_write_fault_changes_nothing(vb, tube, monkeypatch, function, scenario, chunk):
    obj, _arm = tube
    if scenario != "fresh":
        add_user_keys(obj)
        assert bake(obj, frame_start=1, frame_end=24, frame_step=2) == {"FINISHED"}
    bpy.context.scene.frame_set(4)
    before = data_snapshot(obj)
    bridge = vb.operators.bridge
    monkeypatch.setattr(bridge, function, _failing_after(getattr(bridge, function), 5))
    with pytest.raises(Fault):
        vb.operators.verbs.bake.bake_shape_keys(
            obj, bpy.context.scene, list(range(1, 25)), disable_modifier=True, chunk=chunk
        )
    assert data_snapshot(obj) == before
    # The operator lets the bug through too, after the same rollback.
    make_active(obj)
    with pytest.raises(RuntimeError, match="injected write fault"):
        bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=24)
    assert data_snapshot(obj) == before


def test_bad_requests_change_nothing(vb, tube):
    obj, _arm = tube
    before = data_snapshot(obj)
    make_active(obj)
    with pytest.raises(RuntimeError, match="Frame range is backwards: start 10 is after end 5"):
        bpy.ops.vblend.bake_shape_keys(frame_start=10, frame_end=5)
    obj.shape_key_add(name="Basis", from_mix=False)
    obj.data.shape_keys.use_relative = False
    before = data_snapshot(obj)
    with pytest.raises(RuntimeError, match="absolute shape keys"):
        bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=5)
    assert data_snapshot(obj) == before


def test_rebake_after_turning_the_modifier_off_names_the_problem(vb, tube):
    obj, _arm = tube
    assert bake(obj, frame_start=1, frame_end=4, disable_modifier=True) == {"FINISHED"}
    before = data_snapshot(obj)
    with pytest.raises(RuntimeError, match=r"Armature modifier 'Armature' is disabled in the viewport \(vblend.bake"):
        bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=4)
    assert data_snapshot(obj) == before


def test_baked_key_names(vb):
    names = vb.operators.names
    for frame in (-12, -1, 0, 1, 250, 10000):
        assert names.baked_frame(names.baked_key_name(frame)) == frame
    assert names.baked_key_name(1) == "vblend_0001"
    for other in ("vblend_1", "vblend_0001.001", "Vblend_0001", "vblend_", "vblend_00001", "Basis"):
        assert names.baked_frame(other) is None


def test_evaluate_fault_restores_frame_mutes_and_modifiers(vb, tube, monkeypatch):
    obj, _arm = tube
    add_user_keys(obj)
    assert bake(obj, frame_start=1, frame_end=6) == {"FINISHED"}
    bpy.context.scene.frame_set(9)
    before = data_snapshot(obj)
    bake_module = vb.operators.verbs.bake
    original = bake_module._frame_inputs

    def failing(rig, rest):
        read, deform = original(rig, rest)
        calls = []

        def run(block, buffer):  # the kernel of a block of frames (9 frames: 2 blocks): the second one fails
            calls.append(1)
            if len(calls) == 2:
                raise Fault("injected evaluate fault")
            return deform(block, buffer)

        return read, run

    monkeypatch.setattr(bake_module, "_frame_inputs", failing)
    with pytest.raises(Fault):
        bake_module.bake_shape_keys(obj, bpy.context.scene, list(range(1, 10)))
    assert data_snapshot(obj) == before


# Cancel (the modal operator's path, stepped headless) and streaming -------------------------------

FRAMES = list(range(1, 13))  # 12 frames in chunks of 4: steps 1-4 evaluate, 5-8 stage, 9-12 evaluate, ...


def _cancel_scenario(vb, obj, scenario):
    if scenario == "rebake_with_user_keys":
        add_user_keys(obj)
        assert bake(obj, frame_start=2, frame_end=20, frame_step=3, disable_modifier=False) == {"FINISHED"}
    bpy.context.scene.frame_set(5, subframe=0.25)


@pytest.mark.parametrize("scenario", ["fresh", "rebake_with_user_keys"])
@pytest.mark.parametrize("steps", [0, 1, 3, 6, 8, 11, 24], ids=lambda n: f"after_{n}_steps")
def test_cancel_rolls_back_bit_for_bit(vb, tube, scenario, steps):
    obj, _arm = tube
    _cancel_scenario(vb, obj, scenario)
    before, before_scene = data_snapshot(obj), snapshot(vb, obj)
    job = vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES, disable_modifier=True, chunk=4)
    assert job.total == 2 * len(FRAMES)
    for _ in range(steps):
        assert not job.step()
    assert job.done == steps
    blocks = obj.data.shape_keys.key_blocks if obj.data.shape_keys is not None else []
    staged = [b.name for b in blocks if b.name.startswith(".vblend_staging_")]
    # Staged keys exist once the first chunk is written (step 5 on): the rollback has work to do.
    assert len(staged) == {0: 0, 1: 0, 3: 0, 6: 2, 8: 4, 11: 4, 24: 12}[steps]
    job.cancel()
    assert not job.finished
    assert data_snapshot(obj) == before
    assert snapshot(vb, obj) == before_scene
    job.cancel()  # a second cancel does nothing
    with pytest.raises(RuntimeError, match="cancelled"):
        job.step()
    assert data_snapshot(obj) == before
    # The same bake run to the end afterwards still works (Blender's reference without the earlier bake).
    earlier = [block for _frame, block in vb.operators.scene.baked.baked_keys(obj)]
    for block in earlier:
        block.mute = True
    reference = blender_frames(vb, obj, FRAMES)
    for block in earlier:
        block.mute = False
    vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES, chunk=4).run()
    assert_keys_match(vb, obj, reference)


def test_cancel_after_commit_changes_nothing(vb, tube):
    obj, _arm = tube
    job = vb.operators.verbs.bake.BakeJob(obj, bpy.context.scene, FRAMES, chunk=5)
    result = job.run()
    assert job.finished and job.done == job.total and result.frames == tuple(FRAMES)
    after = data_snapshot(obj)
    job.cancel()
    assert data_snapshot(obj) == after


@pytest.mark.parametrize("user_keys", [False, True], ids=["no_shape_keys", "user_shape_keys"])
def test_chunked_bake_equals_one_chunk(vb, tube, user_keys):
    obj, _arm = tube
    if user_keys:
        add_user_keys(obj)
    reference = blender_frames(vb, obj, range(1, 25))
    bake_module = vb.operators.verbs.bake
    bake_module.bake_shape_keys(obj, bpy.context.scene, list(range(1, 25)))
    assert_keys_match(vb, obj, reference)
    whole, whole_points = data_snapshot(obj), key_points(obj)
    for chunk in (1, 7):
        bake_module.bake_shape_keys(obj, bpy.context.scene, list(range(1, 25)), chunk=chunk)
        # Everything but the coordinates bit for bit; those blend FRAME_BLOCK frames per product,
        # so other chunks group other frames: the same within float32 rounding.
        assert without_key_points(data_snapshot(obj)) == without_key_points(whole), chunk
        points = key_points(obj)
        assert points.keys() == whole_points.keys()
        for name, co in points.items():
            scale = float(np.abs(whole_points[name]).max())
            np.testing.assert_allclose(co, whole_points[name], rtol=0, atol=8 * np.finfo(np.float32).eps * scale)


def key_points(obj) -> dict:
    """Each shape key's (V, 3) float32 coordinates, by name."""
    out = {}
    for block in obj.data.shape_keys.key_blocks:
        co = np.empty(len(block.points) * 3, np.float32)
        block.points.foreach_get("co", co)
        out[block.name] = co.reshape(-1, 3)
    return out


def without_key_points(snapshot: dict) -> dict:
    """A data_snapshot without the shape keys' coordinates (the last field of each key block)."""
    out = dict(snapshot)
    out["key_blocks"] = [block[:-1] for block in snapshot.get("key_blocks", [])]
    return out


def test_chunk_size_follows_memory(vb):
    chunk_frames = vb.operators.verbs.bake.chunk_frames
    assert chunk_frames(1_000, 50) == 50
    assert chunk_frames(2_000_000, 100) == 22  # 512 MB of (V, 3) float32 frames
    assert chunk_frames(500_000, 50) == 50
    assert chunk_frames(50_000_000, 100) == 1
    assert chunk_frames(1_000, 50, requested=4) == 4
    assert chunk_frames(1_000, 3, requested=4) == 3


def test_invoke_without_a_window_runs_synchronously(vb, tube):
    obj, _arm = tube
    reference = blender_frames(vb, obj, range(1, 7))
    make_active(obj)
    assert bpy.app.background  # no events, no timers: the modal path cannot run
    assert bpy.ops.vblend.bake_shape_keys("INVOKE_DEFAULT", frame_start=1, frame_end=6) == {"FINISHED"}
    assert_keys_match(vb, obj, reference)


def test_non_finite_deformation_is_refused_naming_the_frame(vb, empty_scene):
    obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene)
    positions = np.zeros((3, len(obj.data.vertices), 3), np.float32)
    vb.operators.verbs.bake._require_finite(obj, [4, 5, 6], positions)  # finite: silent
    positions[1, 7, 2] = np.nan
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="deformation at frame 5 is not finite"):
        vb.operators.verbs.bake._require_finite(obj, [4, 5, 6], positions)
    positions[1, 7, 2] = 3e38  # finite values whose sum overflows still pass
    positions[2] = 3e38
    vb.operators.verbs.bake._require_finite(obj, [4, 5, 6], positions)


def _give_key_an_action(obj, with_slot_and_strip: bool):
    """Assign the Key an empty user action; with_slot_and_strip adds a slot and an empty keyframe strip (4.4+)."""
    obj.shape_key_add(name="Basis", from_mix=False)
    key = obj.data.shape_keys
    action = bpy.data.actions.new("UserKeyAction")
    anim = key.animation_data_create()
    anim.action = action
    if with_slot_and_strip:
        anim.action_slot = action.slots.new(id_type="KEY", name=key.name)
        action.layers.new("UserLayer").strips.new(type="KEYFRAME")


@pytest.mark.parametrize("with_slot_and_strip", [False, True], ids=["empty_action", "slot_and_strip_no_channelbag"])
def test_bake_into_a_users_empty_action(vb, tube, monkeypatch, with_slot_and_strip):
    # The F-Curves go into the action the Key already plays; a failure leaves it exactly as it was.
    if with_slot_and_strip and not vb.operators.compat.has_slotted_actions():
        pytest.skip(f"Blender {bpy.app.version_string} has no action slots or strips (layered actions came in 4.4)")
    obj, _arm = tube
    _give_key_an_action(obj, with_slot_and_strip)
    before = data_snapshot(obj)
    actions = sorted(a.name for a in bpy.data.actions)
    bridge = vb.operators.bridge
    with monkeypatch.context() as patch:
        patch.setattr(bridge, "write_keyframes", _failing_after(bridge.write_keyframes, 2))
        with pytest.raises(Fault):
            vb.operators.verbs.bake.bake_shape_keys(obj, bpy.context.scene, list(range(1, 6)))
    assert data_snapshot(obj) == before
    assert bake(obj, frame_start=1, frame_end=5) == {"FINISHED"}
    anim = obj.data.shape_keys.animation_data
    assert anim.action.name == "UserKeyAction" and sorted(a.name for a in bpy.data.actions) == actions
    owner = vb.operators.compat.assigned_fcurves_owner(anim)
    assert sorted(fc.data_path for fc in owner.fcurves) == [f'key_blocks["vblend_{f:04d}"].value' for f in range(1, 6)]
    if with_slot_and_strip:
        assert [layer.name for layer in anim.action.layers] == ["UserLayer"]
        assert len(anim.action.layers[0].strips) == 1
