"""Helpers for Blender tests: raw weight edits, snapshots of everything an operator could change, rig import."""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from pathlib import Path

import bpy
import numpy as np


def set_raw_weight(obj, group: str, vertex: int, value: float) -> None:
    """Write one vertex-group weight as Geometry Nodes would: unclamped (NaN, negative, > 1).

    The Python API clamps weights to [0, 1]; importers and Geometry Nodes do
    not, so tests write bad weights through a Store Named Attribute, applied.
    The mesh must have no shape keys (modifier_apply refuses them).
    """
    tree = bpy.data.node_groups.new("raw_weight", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, group_out = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    index = tree.nodes.new("GeometryNodeInputIndex")
    equal = tree.nodes.new("FunctionNodeCompare")
    equal.data_type, equal.operation = "INT", "EQUAL"
    # The INT sockets A and B: 4.2 to 5.0 list hidden sockets of every type first, 5.2 only these two.
    a, b = [socket for socket in equal.inputs if socket.enabled and socket.type == "INT"]
    tree.links.new(index.outputs[0], a)
    b.default_value = vertex
    current = tree.nodes.new("GeometryNodeInputNamedAttribute")
    current.data_type = "FLOAT"
    current.inputs["Name"].default_value = group
    switch = tree.nodes.new("GeometryNodeSwitch")
    switch.input_type = "FLOAT"
    tree.links.new(equal.outputs[0], switch.inputs[0])
    tree.links.new(current.outputs["Attribute"], switch.inputs[1])
    switch.inputs[2].default_value = value
    store = tree.nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type, store.domain = "FLOAT", "POINT"
    store.inputs["Name"].default_value = group
    tree.links.new(group_in.outputs[0], store.inputs["Geometry"])
    tree.links.new(switch.outputs[0], store.inputs["Value"])
    tree.links.new(store.outputs[0], group_out.inputs[0])
    modifier = obj.modifiers.new("raw_weight", "NODES")
    modifier.node_group = tree
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.modifier_move_to_index(modifier=modifier.name, index=0)
        bpy.ops.object.modifier_apply(modifier=modifier.name)
    bpy.data.node_groups.remove(tree)


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def snapshot(vb, obj) -> dict:
    """Everything about a mesh object that a vblend operator might touch, as comparable values."""
    bridge = vb.operators.bridge
    vertex_groups = vb.operators.vertex_groups
    mesh = obj.data
    state = {
        "objects": sorted(o.name for o in bpy.data.objects),
        "meshes": sorted(m.name for m in bpy.data.meshes),
        "node_groups": sorted(n.name for n in bpy.data.node_groups),
        "frame": bpy.context.scene.frame_current,
        "positions": _digest(bridge.read_positions(mesh)),
        "groups": [(g.name, g.lock_weight) for g in obj.vertex_groups],
        "attributes": sorted((a.name, a.domain, a.data_type) for a in mesh.attributes),
        "modifiers": [(m.name, m.type, m.show_viewport, m.show_render) for m in obj.modifiers],
        "actions": sorted(a.name for a in bpy.data.actions),
    }
    names = [g.name for g in obj.vertex_groups]
    if names and len(mesh.vertices):
        with vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
            state["weights"] = _digest(reader.read_weights(names))
    keys = mesh.shape_keys
    if keys is not None:
        state["shape_keys"] = []
        for block in keys.key_blocks:
            co = np.empty(len(block.points) * 3, np.float32)
            block.points.foreach_get("co", co)
            state["shape_keys"].append((block.name, block.value, block.mute, block.relative_key.name, _digest(co)))
        anim = keys.animation_data
        action = anim.action if anim is not None else None
        state["shape_key_fcurves"] = (
            sorted((fc.data_path, tuple(p.co[:] for p in fc.keyframe_points)) for fc in _action_fcurves(action))
            if action is not None
            else None
        )
    return state


def _action_fcurves(action) -> list:
    """Every F-Curve of an action: in its channelbags (4.4+; 5.0 has no Action.fcurves), else Action.fcurves."""
    if hasattr(action, "layers"):
        return [fc for layer in action.layers for strip in layer.strips for bag in strip.channelbags for fc in bag.fcurves]
    return list(action.fcurves)


def import_rig(path) -> list:
    """Import a glTF or FBX rig into the current (empty) file; returns the meshes an armature deforms."""
    path = str(path)
    if path.lower().endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    return [
        o for o in bpy.context.scene.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)
    ]


def run_verify(obj, tmp_path, **options) -> dict:
    """The JSON report of vblend.verify on ``obj``, which must finish."""
    make_active(obj)
    path = tmp_path / f"verify_{obj.name}.json"
    assert bpy.ops.vblend.verify(report_path=str(path), **options) == {"FINISHED"}
    return json.loads(path.read_text())


def assert_passes(report: dict) -> None:
    """A verify report that compared frames, passed, and stayed within 1e-5 of the diagonal."""
    assert report["frames"], "no frames were compared"
    worst = max(report["frames"], key=lambda f: f["max_error"])
    assert report["passed"], f"frame {worst['frame']} vertex {worst['worst_vertex']}: {worst['max_error']}"
    assert report["max_error_relative"] <= 1e-5


def make_active(obj) -> None:
    bpy.context.view_layer.objects.active = obj


def link_tube_from_a_library(path):
    """Save the file as ``path``, start a new one and link the tube and its rig from it; returns the linked tube."""
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(path), link=True) as (_src, dst):
        dst.objects = ["Tube", "TubeRig"]
    for linked_object in dst.objects:
        bpy.context.scene.collection.objects.link(linked_object)
    tube = bpy.data.objects["Tube", str(path)]
    make_active(tube)
    return tube


REPO_ROOT = Path(__file__).resolve().parents[2]


def subprocess_env() -> dict:
    """This environment for a child CLI run: its own Blender profile, and the checkout linked when the tests link it."""
    env = dict(os.environ)
    env.pop("BLENDER_USER_RESOURCES", None)
    if os.environ.get("VBLEND_TEST_LINKED") == "1":
        env["VBLEND_LINKED"] = "1"
    return env


def vblend_command(*argv) -> list[str]:
    """The command line under the bpy module (tools/vblend.py) with ``argv``."""
    return [sys.executable, str(REPO_ROOT / "tools" / "vblend.py"), *argv]


def refusal_of(error: RuntimeError) -> str:
    """The message of a refused operator call: an ERROR report ('Error: ...') or its poll's message.

    A poll that refuses (the button is grey, with the message under it) makes
    bpy.ops raise 'Operator bpy.ops.vblend.<verb>.poll() <message>'.
    """
    text = str(error).strip()
    assert "Traceback" not in text, text
    poll = re.match(r"Operator bpy\.ops\.vblend\.[a-z_]+\.poll\(\) (.*)", text, re.S)
    if poll is not None:
        return poll.group(1)
    assert text.startswith("Error: "), text
    return text[len("Error: ") :]
