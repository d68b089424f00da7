"""Built-in demo rigs: made from code, no files, no network.

`render_pictures` renders a demo mesh's capping-error heatmap and palette
subsets (``vblend demo --render DIR``, the README's pictures).

`build_tube_rig` makes the D3D tutorial's case (a tube bent by two matrices)
or a longer chain of bones, with smooth weights spread over neighbouring
bones and a keyframed bend, so every vblend operator has something real to
work on.
"""

from __future__ import annotations

import math
import os

import bpy
import numpy as np

from ...vblend_addon.errors import InvalidRigError, OutputPathError
from ...vblend_addon.palette import subset_colors
from ...vblend_addon.reports import unstamped
from .. import bridge, files, vertex_groups
from ..common import restored_frame
from ..names import CAPPING_HEATMAP, PICTURE_DATABLOCK, SUBSET_ATTRIBUTE, SUBSET_COLOR_ATTRIBUTE
from ..scene.discovery import resolve_frames
from ..scene.refusals import require_mesh

__all__ = ["build_tube_rig", "tube_arrays", "chain_weights", "add_chain_armature", "render_pictures", "picture_paths"]


def tube_arrays(rings: int, sides: int, length: float, radius: float):
    """A capless tube along +Z.

    returns positions (rings*sides, 3) float32, face_sizes (F,) int32, corner_verts (4F,) int32
    """
    z = np.linspace(0.0, length, rings, dtype=np.float64)
    angle = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring_z, ring_angle = np.meshgrid(z, angle, indexing="ij")
    positions = np.stack(
        [radius * np.cos(ring_angle), radius * np.sin(ring_angle), ring_z], axis=-1
    ).reshape(-1, 3)
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(sides), indexing="ij")
    a = r * sides + s
    b = r * sides + (s + 1) % sides
    corners = np.stack([a, b, b + sides, a + sides], axis=-1).reshape(-1)
    face_sizes = np.full(corners.size // 4, 4, np.int32)
    return positions.astype(np.float32), face_sizes, corners.astype(np.int32)


def chain_weights(z: np.ndarray, bone_count: int, length: float, max_influences: int, falloff: float):
    """(V, B) float32 smooth weights of each vertex to the bones of a chain along Z.

    z : (V,) float, each vertex's height. Weights fall off with the distance to
    each bone's segment; each vertex keeps its ``max_influences`` largest,
    and they sum to 1. Only a window of neighbouring bones is evaluated, so
    the temporaries stay (V, window) even for hundreds of bones.
    """
    bone_length = length / bone_count
    window = min(bone_count, max_influences + 2)
    home = np.clip(np.floor(z / bone_length).astype(np.int64), 0, bone_count - 1)
    first = np.clip(home - window // 2, 0, bone_count - window)
    bones = first[:, None] + np.arange(window)[None, :]
    starts = bones * bone_length
    # Distance from each vertex height to each candidate bone's [start, end] segment.
    below = np.clip(starts - z[:, None], 0, None)
    above = np.clip(z[:, None] - (starts + bone_length), 0, None)
    weights = np.exp(-((((below + above) / bone_length) / falloff) ** 2))
    if max_influences < window:
        cut = np.sort(weights, axis=1)[:, -max_influences][:, None]
        weights = np.where(weights >= cut, weights, 0.0)
    weights /= weights.sum(axis=1, keepdims=True)
    dense = np.zeros((len(z), bone_count), np.float32)
    np.put_along_axis(dense, bones, weights.astype(np.float32), axis=1)
    return dense


def add_chain_armature(name: str, scene, bone_count: int, length: float) -> bpy.types.Object:
    """An armature whose bones form a chain along +Z."""
    data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, data)
    scene.collection.objects.link(arm)
    bone_length = length / bone_count
    view_layer = bpy.context.view_layer
    previous_active = view_layer.objects.active
    view_layer.objects.active = arm
    try:
        bpy.ops.object.mode_set(mode="EDIT")
        parent = None
        for i in range(bone_count):
            bone = data.edit_bones.new(f"Bone.{i:03d}")
            bone.head = (0.0, 0.0, i * bone_length)
            bone.tail = (0.0, 0.0, (i + 1) * bone_length)
            if parent is not None:
                bone.parent = parent
                bone.use_connect = True
            parent = bone
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous_active
    return arm


def _keyframe_bend(arm: bpy.types.Object, frame_start: int, frame_end: int, bend: float) -> None:
    """Bend every bone about X and twist it about Z, keyed at three frames."""
    middle = (frame_start + frame_end) // 2
    for i, pose_bone in enumerate(arm.pose.bones):
        pose_bone.rotation_mode = "XYZ"
        phase = 1.0 + 0.25 * i
        for frame, amount in ((frame_start, 0.0), (middle, 1.0), (frame_end, -0.6)):
            pose_bone.rotation_euler = (bend * amount * phase, 0.0, 0.3 * amount)
            pose_bone.keyframe_insert("rotation_euler", frame=frame)


def build_tube_rig(
    scene,
    name: str = "Tube",
    bone_count: int = 2,
    max_influences: int = 2,
    rings: int = 24,
    sides: int = 12,
    length: float = 4.0,
    frames: tuple[int, int] = (1, 24),
    falloff: float = 0.35,
) -> tuple[bpy.types.Object, bpy.types.Object]:
    """A tube mesh skinned to a keyframed bone chain; returns (mesh object, armature object)."""
    positions, face_sizes, corners = tube_arrays(rings, sides, length, 0.3)
    mesh = bridge.new_mesh(name, positions, face_sizes, corners)
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    arm = add_chain_armature(f"{name}Rig", scene, bone_count, length)
    weights = chain_weights(positions[:, 2].astype(np.float64), bone_count, length, max_influences, falloff)
    vertex_groups.write_vertex_groups(obj, weights, [b.name for b in arm.data.bones])
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm
    obj.parent = arm
    _keyframe_bend(arm, frames[0], frames[1], 0.6)
    scene.frame_start, scene.frame_end = frames
    return obj, arm


# --- Pictures (vblend demo --render DIR) -------------------------------------------------------------

# Square: the demo tubes bend a third into their action.
PICTURE_SIZE = (480, 480)
# Where the camera looks from, relative to the mesh's centre: the bend (about X) is seen side on.
_VIEW_DIRECTION = np.array([1.0, -0.35, 0.3])
_BACKGROUND = (0.06, 0.06, 0.07)
# The pictures of one mesh: (file name suffix, the colour attribute shown).
PICTURES = (("capping_error", CAPPING_HEATMAP), ("palette", SUBSET_COLOR_ATTRIBUTE))


def picture_paths(folder: str, name: str) -> list[str]:
    """The PNG files `render_pictures` writes for a mesh object named ``name``."""
    stem = bpy.path.clean_name(name)
    return [os.path.join(folder, f"{stem}_{suffix}.png") for suffix, _attribute in PICTURES]


def _picture_colors(obj: bpy.types.Object, attribute: str) -> tuple[str, str, np.ndarray]:
    """(domain, data_type, values) of the colours a picture shows, read from what Limit and Build Palette wrote."""
    mesh = obj.data
    if attribute == SUBSET_COLOR_ATTRIBUTE and attribute not in mesh.attributes:
        if SUBSET_ATTRIBUTE not in mesh.attributes:
            raise InvalidRigError(f"Mesh '{obj.name}' has no palette subsets ('{SUBSET_ATTRIBUTE}'): run Build Palette first.")
        face_starts, _corners = bridge.read_face_corners(mesh)
        _domain, _type, face_subset = bridge.read_attribute(mesh, SUBSET_ATTRIBUTE)
        return "CORNER", "BYTE_COLOR", subset_colors(face_subset, face_starts)
    if attribute not in mesh.attributes:
        raise InvalidRigError(
            f"Mesh '{obj.name}' has no capping-error heatmap ('{attribute}'): run Limit Influences with Error Heatmap first."
        )
    return bridge.read_attribute(mesh, attribute)


def _deformed_positions(obj: bpy.types.Object, scene: bpy.types.Scene, frame: int) -> np.ndarray:
    """(V, 3) float32 world-space positions of the mesh as Blender deforms it at ``frame`` (the scene's frame is kept).

    When a modifier after the armature changes the vertex count, the rest shape.
    """
    with restored_frame(scene):
        scene.frame_set(frame)
        local = bridge.read_evaluated_positions(obj, bpy.context.evaluated_depsgraph_get())
    if len(local) != len(obj.data.vertices):
        local = bridge.read_positions(obj.data)
    matrix = np.asarray(obj.matrix_world, np.float64)
    return (local.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]).astype(np.float32)


def _framing(world: np.ndarray):
    """(camera location, rotation, orthographic scale) that frame (V, 3) world positions in the picture."""
    from mathutils import Matrix, Vector

    world = world.astype(np.float64)
    centre = (world.min(axis=0) + world.max(axis=0)) / 2
    direction = _VIEW_DIRECTION / np.linalg.norm(_VIEW_DIRECTION)
    extent = float(np.linalg.norm(world.max(axis=0) - world.min(axis=0))) or 1.0
    location = Vector(centre + direction * extent * 2)
    rotation = (Vector(centre) - location).to_track_quat("-Z", "Y").to_euler()
    # The mesh's extent across and up the picture, in camera space.
    to_camera = np.asarray(Matrix.LocRotScale(location, rotation, None).inverted(), np.float64)
    seen = world @ to_camera[:3, :3].T
    width, height = np.ptp(seen[:, 0]), np.ptp(seen[:, 1])
    # An orthographic camera's scale spans the picture's longer side.
    aspect = PICTURE_SIZE[0] / PICTURE_SIZE[1]
    return location, rotation, 1.15 * (max(width, height * aspect) if aspect >= 1 else max(height, width / aspect))


def _emission_material(attribute: str) -> bpy.types.Material:
    """For Cycles: the colour attribute as emitted light, so the picture shows the colours themselves."""
    material = bpy.data.materials.new(PICTURE_DATABLOCK)
    if material.node_tree is None:  # 5.0 gives every new material its node tree
        material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    colour = nodes.new("ShaderNodeVertexColor")
    colour.layer_name = attribute
    emission = nodes.new("ShaderNodeEmission")
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(colour.outputs["Color"], emission.inputs["Color"])
    material.node_tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return material


def render_pictures(
    obj: bpy.types.Object, scene: bpy.types.Scene, folder: str, engine: str = "BLENDER_WORKBENCH"
) -> list[str]:
    """Render PNGs of ``obj`` a third into its action: its capping-error heatmap and its palette subsets.

    Blender's own renderer on the CPU, headless: Workbench with flat light (the
    colours as they are), or Cycles on the CPU with 4 samples (an emission
    shader). What is rendered is a plain mesh of the frame's deformed shape
    with the colours, in a scene of its own, all removed afterwards: the file
    is as before. Each PNG is written atomically and never over an existing
    file (OutputPathError, before anything is rendered). Returns the paths.
    """
    require_mesh(obj)
    if not os.path.isdir(folder):
        raise OutputPathError(f"Picture folder '{folder}' does not exist.")
    existing = [path for path in picture_paths(folder, obj.name) if os.path.lexists(path)]
    if existing:
        raise OutputPathError(f"'{existing[0]}' already exists: vblend renders no picture over a file.")
    frames = resolve_frames(obj, scene, True, scene.frame_start, scene.frame_end, 1, "Render")
    world = _deformed_positions(obj, scene, frames[len(frames) // 3])
    location, rotation, ortho_scale = _framing(world)
    colours = [(suffix, attribute, _picture_colors(obj, attribute)) for suffix, attribute in PICTURES]
    face_starts, corner_verts = bridge.read_face_corners(obj.data)
    created: list = []  # (bpy.data collection, datablock) to remove afterwards
    images = set(bpy.data.images)
    try:
        stage = bpy.data.scenes.new(PICTURE_DATABLOCK)
        created.append((bpy.data.scenes, stage))
        # The frame's shape as a plain mesh: nothing to evaluate, the user's mesh untouched.
        shape = bridge.new_mesh(PICTURE_DATABLOCK, world, np.diff(face_starts), corner_verts)
        created.append((bpy.data.meshes, shape))
        copy = bpy.data.objects.new(PICTURE_DATABLOCK, shape)
        created.append((bpy.data.objects, copy))
        stage.collection.objects.link(copy)
        camera = bpy.data.objects.new(PICTURE_DATABLOCK, bpy.data.cameras.new(PICTURE_DATABLOCK))
        created += [(bpy.data.objects, camera), (bpy.data.cameras, camera.data)]
        camera.data.type = "ORTHO"
        camera.data.ortho_scale = ortho_scale
        camera.location, camera.rotation_euler = location, rotation
        stage.collection.objects.link(camera)
        stage.camera = camera
        stage.world = bpy.data.worlds.new(PICTURE_DATABLOCK)
        created.append((bpy.data.worlds, stage.world))
        stage.world.color = _BACKGROUND
        render = stage.render
        render.engine = engine
        render.resolution_x, render.resolution_y = PICTURE_SIZE
        render.resolution_percentage = 100
        render.image_settings.file_format = "PNG"
        render.image_settings.compression = 90
        render.use_file_extension = False
        if engine == "CYCLES":
            stage.cycles.device = "CPU"
            stage.cycles.samples = 4
        else:
            stage.display.shading.light = "FLAT"
            stage.display.shading.color_type = "VERTEX"  # "Attribute" in the UI
        paths = []
        for (_suffix, attribute, (domain, data_type, values)), path in zip(colours, picture_paths(folder, obj.name), strict=True):
            bridge.write_attribute(shape, attribute, domain, data_type, values)
            shape.color_attributes.active_color_name = attribute
            if engine == "CYCLES":
                material = _emission_material(attribute)
                created.append((bpy.data.materials, material))
                shape.materials.clear()
                shape.materials.append(material)

            def produce(temp: str, stage=stage) -> None:
                stage.render.filepath = temp
                bpy.ops.render.render(write_still=True, scene=stage.name)

            paths.append(files.write_via(path, produce, suffix=".png", overwrite=False))
        return paths
    finally:
        # Objects first, so that no datablock is removed while an object still uses it.
        for collection, datablock in sorted(created, key=lambda item: item[0] != bpy.data.objects):
            collection.remove(datablock)
        for image in [i for i in bpy.data.images if i not in images and i.type == "RENDER_RESULT"]:
            bpy.data.images.remove(image)  # the render's "Render Result", if this made it


# --- The demo pipeline (vblend demo) ---------------------------------------------------------------

# The demo rigs: the D3D tutorial's tube bent by two matrices (2 influences),
# and a 6-bone chain whose wide falloff gives vertices 5 influences, so that
# capping to 4 and fitting faces to 4 matrices have real work to do.
DEMO_RIGS = (("Tube2", 2, 2, 0.35), ("Tube6", 6, 5, 1.0))
DEMO_PROFILE = "D3D8_NONINDEXED_4"
# The chain the demo runs on each rig: (label, verb idname, the values it runs with); each export's path is
# filled in per rig. Run by the command line's runner, one verb on one mesh at a time (`Command`'s ``io.run_verb``).
DEMO_CHAIN = (
    ("verify", "verify", {}),
    ("limit", "limit_influences", {"max_influences": 4, "method": "OPTIMAL"}),
    ("verify after limit", "verify", {}),
    ("palette", "build_palette", {"profile": DEMO_PROFILE, "fit_faces": True}),
    ("bake", "bake_shape_keys", {}),
)
# The formats the demo exports each rig to, after the chain (one file each, named after the rig).
DEMO_FORMATS = ("GLB", "NPZ")


def _export_path(folder: str, name: str, fmt: str) -> str:
    from . import formats

    return os.path.join(folder, bpy.path.clean_name(name) + formats.get(fmt).suffix)


def demo_export_names() -> list[str]:
    """The files the demo writes into its folder."""
    return [os.path.basename(_export_path("", name, fmt)) for name, *_rig in DEMO_RIGS for fmt in DEMO_FORMATS]


def _demo_steps(obj, scene, folder: str, run_verb) -> list[dict]:
    """The pipeline on one demo mesh, each verb through the runner (``run_verb``); each step's entry with ``step``."""
    from . import registry as verbs

    steps = []
    chain = [*DEMO_CHAIN]
    chain += [
        (f"export {fmt}", "export_frames", {"filepath": _export_path(folder, obj.name, fmt), "format": fmt, "overwrite": False})
        for fmt in DEMO_FORMATS
    ]
    for label, idname, given in chain:
        verb = verbs.VERBS[idname]
        entry = run_verb(verb, obj, scene, verbs.operator_values(verb, **given), f"  {label}: ")
        # The report with its step's label in place of the object (the rig's entry names it) and of the stamp.
        steps.append({"step": label, **{key: value for key, value in unstamped(entry).items() if key != "object"}})
    return steps


def demo_lines(folder: str, say, run_verb, pictures: str | None = None) -> list[dict]:
    """One entry per demo rig after running every step on it: (name, [(mesh name, steps, PNG paths)], error or None).

    say      : ``say(text, error=False)`` prints a human line. A VBlendError of
               a step ends that rig; the error is returned for its line.
    run_verb : ``run_verb(verb, obj, scene, values, prefix) -> entry``, the command line's runner for one verb on
               one mesh (its summary line after ``prefix``)
    pictures : a folder for each mesh's pictures (`render_pictures`), or None
               (no pictures; the paths are then None)
    """
    from ...vblend_addon.errors import VBlendError
    from ..scene.discovery import deformed_meshes

    results = []
    for name, bones, influences, falloff in DEMO_RIGS:
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        build_tube_rig(scene, name=name, bone_count=bones, max_influences=influences, falloff=falloff)
        objects, error = [], None
        try:
            for obj in deformed_meshes(scene):
                say(f"'{obj.name}': {bones} bones, up to {influences} influences per vertex")
                steps = _demo_steps(obj, scene, folder, run_verb)
                rendered = None
                if pictures is not None:
                    rendered = render_pictures(obj, scene, pictures)
                    say(f"  pictures: {', '.join(rendered)}")
                objects.append((obj.name, steps, rendered))
        except VBlendError as failure:
            say(f"vblend: {failure}", error=True)
            error = str(failure)
        results.append((name, objects, error))
    return results


# --- vblend demo: the command (operators/verbs/registry.py `Command`) ----------------------------------------

_EXIT_PASSED, _EXIT_FAILED, _EXIT_BAD_INPUT = 0, 1, 2


def _arguments(parser) -> None:
    parser.add_argument("--json", metavar="PATH", help="append the JSON report lines here ('-' for stdout)")
    parser.add_argument(
        "--output", metavar="DIR", help="folder for the exported GLB and NPZ files (default: a new temporary folder)"
    )
    parser.add_argument(
        "--render", metavar="DIR", help="also render each rig's capping-error heatmap and palette subsets as PNGs here"
    )


def _refused(text: str) -> int:
    import sys

    print(f"vblend demo: {text}", file=sys.stderr)
    return _EXIT_BAD_INPUT


def run_demo(args, io) -> int:
    """vblend demo: the demo rigs through the whole pipeline; one JSON line per rig. ``io``: see `verbs.Command`."""
    import tempfile

    folder = args.output
    if folder is None:
        folder = tempfile.mkdtemp(prefix="vblend-demo-")
    elif not os.path.isdir(folder):
        return _refused(f"--output folder '{folder}' does not exist")
    else:
        # The user's folder: the demo replaces nothing in it (it has no --overwrite).
        names = demo_export_names()
        existing = [name for name in names if os.path.lexists(os.path.join(folder, name))]
        if existing:
            return _refused(
                f"--output folder '{folder}' already has {', '.join(existing)}; the demo writes "
                f"{', '.join(names)} and replaces nothing: give a new or empty folder"
            )
    pictures = args.render
    if pictures is not None:
        if not os.path.isdir(pictures):
            return _refused(f"--render folder '{pictures}' does not exist")
        existing = [p for name, *_rig in DEMO_RIGS for p in picture_paths(pictures, name) if os.path.lexists(p)]
        if existing:
            return _refused(f"--render: {', '.join(existing)} already exist; the demo replaces nothing")
    io.say(f"vblend demo: exports go to {folder}")
    with io.quiet():
        results = demo_lines(folder, io.say, io.run_verb, pictures)
    worst = _EXIT_PASSED
    for name, objects, error in results:
        entries = []
        for mesh, steps, rendered in objects:
            entries.append({"object": mesh, "passed": all(s["passed"] for s in steps), "steps": steps})
            if rendered is not None:
                entries[-1]["pictures"] = rendered
        passed = error is None and all(entry["passed"] for entry in entries)
        code = _EXIT_BAD_INPUT if error is not None else (_EXIT_PASSED if passed else _EXIT_FAILED)
        line = io.new_line(f"demo:{name}")
        line.update(exit_code=code, passed=passed, saved=False, saved_as=None, error=error, objects=entries)
        line["steps"] = _steps_by_label(entries)
        io.write(line)
        worst = max(worst, code)
    return worst


def _steps_by_label(entries: list[dict]) -> list[dict]:
    """The demo's steps as a chain's: one entry per step, with each mesh's report."""
    steps: dict[str, dict] = {}
    for entry in entries:
        for step in entry["steps"]:
            label = step["step"]
            merged = steps.setdefault(label, {"verb": label, "status": "passed", "exit_code": 0, "objects": [], "error": None})
            report = {key: value for key, value in step.items() if key != "step"}
            merged["objects"].append({"object": entry["object"], **report})
            if not step["passed"]:
                merged.update(status="failed", exit_code=_EXIT_FAILED)
    return list(steps.values())


def _declare() -> None:
    from . import registry as verbs

    verbs.declare_command(
        verbs.Command("demo", "build the demo rigs and run the whole pipeline on them", _arguments, run_demo)
    )


_declare()
