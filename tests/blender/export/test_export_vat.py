"""The VAT export format (issue 31) in real Blender, decoded by independent readers.

The textures are read with pypng (16-bit PNG, exactly) and the OpenEXR package, the GLB's
TEXCOORD_1 and _VBLEND_VERTEX with the tests' own GLB reader, the layout and bounds from the
JSON. At every baked frame each glTF vertex, decoded as a shader would (texelFetch at the
texel its TEXCOORD_1 addresses, k rows_per_frame below), must land at Blender's deformation
(the Armature modifier deforming, baked keys muted) within half a 16-bit step of each axis's
range plus a float32 floor, and its normal within 0.5 degrees of Blender's evaluated normal.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from gltf_validator import accessor, error_messages, read_glb, validate
from report_schemas import validate_report
from scene_tools import import_rig, link_tube_from_a_library, make_active, subprocess_env, vblend_command

png = pytest.importorskip("png", reason="pypng (tools/requirements.txt) reads 16-bit PNGs exactly")

RIGS = (
    "khronos_simpleskin/SimpleSkin.gltf",
    "khronos_riggedfigure/RiggedFigure.glb",
    "threejs_robotexpressive/RobotExpressive.glb",
    "quaternius_male_casual_fbx/Male_Casual.fbx",
)
MAX_FRAMES = 40  # frames baked per rig (a step over longer actions): every baked one is compared


def bake(obj, **options) -> None:
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(**options) == {"FINISHED"}


def bake_action(obj) -> None:
    """The armature's action range, at most MAX_FRAMES frames."""
    arm = next(m.object for m in obj.modifiers if m.type == "ARMATURE" and m.object is not None)
    action = arm.animation_data.action if arm.animation_data else None
    if action is None:
        bake(obj, frame_start=1, frame_end=1)
        return
    start, end = (int(round(x)) for x in action.frame_range)
    step = max(1, -(-(end - start + 1) // MAX_FRAMES))
    bake(obj, frame_start=max(start, 0), frame_end=end, frame_step=step)


def export_vat(vb, obj, path, overwrite=False, **options) -> dict:
    registry = vb.operators.verbs.registry
    export = registry.VERBS["export_frames"]
    values = registry.operator_values(export, filepath=str(path), format="VAT", overwrite=overwrite, **options)
    _plan, report = export.run(obj, bpy.context.scene, values)
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def read_png16(path) -> np.ndarray:
    """(H, W, 3) uint16 from pypng, rows from the top."""
    width, height, rows, info = png.Reader(filename=str(path)).read()
    assert info["bitdepth"] == 16 and info["planes"] == 3 and not info.get("palette"), info
    return np.vstack([np.asarray(row, np.uint16) for row in rows]).reshape(height, width, 3)


def read_texels(path) -> np.ndarray:
    """(H, W, 3) float64 texel values in [0, 1] as a GPU's texelFetch returns them (UNORM16 or half)."""
    if str(path).endswith(".png"):
        return read_png16(path) / 65535.0
    openexr = pytest.importorskip("OpenEXR")
    with openexr.File(str(path)) as handle:
        channels = handle.channels()
        rgb = channels["RGB"].pixels if "RGB" in channels else np.stack([channels[c].pixels for c in "RGB"], -1)
    assert rgb.dtype == np.float16
    return rgb.astype(np.float64)


def gltf_axes(v: np.ndarray) -> np.ndarray:
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


def blender_frames(obj, frames) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Blender's deformation (the Armature modifier on, baked keys muted): mesh-local positions and vertex
    normals in glTF axes, (V, 3) float64 each, per frame."""
    key = obj.data.shape_keys
    baked = [b for b in key.key_blocks if b.name.startswith("vblend_") and not b.mute]
    out = {}
    try:
        for block in baked:
            block.mute = True
        for frame in frames:
            bpy.context.scene.frame_set(frame)
            mesh = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
            co = np.empty(len(mesh.vertices) * 3, np.float32)
            normal = np.empty(len(mesh.vertices) * 3, np.float32)
            mesh.vertices.foreach_get("co", co)
            mesh.vertices.foreach_get("normal", normal)
            out[frame] = gltf_axes(co.reshape(-1, 3).astype(np.float64)), gltf_axes(normal.reshape(-1, 3).astype(np.float64))
    finally:
        for block in baked:
            block.mute = False
    return out


def node_matrix(document) -> np.ndarray:
    """(4, 4) float64: the matrix of the GLB's one mesh node (glTF's TRS or column-major matrix)."""
    nodes = [n for n in document["nodes"] if "mesh" in n]
    assert len(nodes) == 1 and not any(n.get("children") for n in document["nodes"])
    node = nodes[0]
    if "matrix" in node:
        return np.array(node["matrix"], np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0, 0, 0, 1))
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    out = np.eye(4)
    out[:3, :3] = rotation * np.array(node.get("scale", (1, 1, 1)))
    out[:3, 3] = node.get("translation", (0, 0, 0))
    return out


def decode_and_compare(obj, glb_path) -> dict:
    """Decode the set as an engine would and compare with Blender at every baked frame; the worst errors."""
    glb_path = Path(glb_path)
    meta = json.loads(glb_path.with_suffix(".vat.json").read_text())
    assert meta["schema"] == "vblend.vat/1"
    validate_report(meta)
    validated = validate(glb_path)
    assert validated["issues"]["numErrors"] == 0, error_messages(validated)
    document, binary = read_glb(glb_path)
    assert not document.get("skins") and not document.get("animations")
    width, height, rows_per_frame = meta["width"], meta["height"], meta["rows_per_frame"]
    assert height == rows_per_frame * meta["frame_count"] and meta["frame_count"] == len(meta["frames"])
    positions = read_texels(glb_path.parent / meta["position"]["file"])
    normals = read_texels(glb_path.parent / meta["normal"]["file"])
    assert positions.shape == normals.shape == (height, width, 3)
    lo, hi = np.array(meta["position"]["bounds_min"]), np.array(meta["position"]["bounds_max"])
    diagonal = float(np.linalg.norm(hi - lo))
    # Half a 16-bit step of each axis's range, plus a float32 floor (the bake's and a shader's float32 arithmetic).
    floor = 8 * np.finfo(np.float32).eps * float(np.abs([lo, hi]).max())
    step = 0.5 / 65535 if meta["position"]["encoding"] == "UNORM16" else 2.0**-12
    bound = float(np.linalg.norm((hi - lo) * step)) + floor
    texel_rows, texel_columns, vertex_ids = [], [], []
    for mesh in document["meshes"]:
        for primitive in mesh["primitives"]:
            attributes = primitive["attributes"]
            assert "TEXCOORD_1" in attributes and not primitive.get("targets")
            uv = accessor(document, binary, attributes["TEXCOORD_1"]).astype(np.float64)
            texel_columns.append(np.floor(uv[:, 0] * width).astype(int))
            texel_rows.append(np.floor(uv[:, 1] * height).astype(int))
            vertex_ids.append(accessor(document, binary, attributes["_VBLEND_VERTEX"])[:, 0].astype(int))
    columns, rows, vertices = np.concatenate(texel_columns), np.concatenate(texel_rows), np.concatenate(vertex_ids)
    assert set(vertices) == set(range(len(obj.data.vertices))), "a Blender vertex is missing from the GLB"
    assert (rows < rows_per_frame).all() and (columns < width).all()
    worst = {"position": 0.0, "position_relative": 0.0, "normal_degrees": 0.0, "bound_relative": bound / diagonal}
    node = node_matrix(document)  # what an engine places the decoded mesh-local positions with
    y_up = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    world = y_up @ np.array(obj.matrix_world) @ y_up.T  # Blender's object matrix in glTF axes
    assert np.allclose(node, world, atol=1e-5 * max(1.0, np.abs(world).max())), (node, world)
    for k, (frame, (blender, blender_normal)) in enumerate(blender_frames(obj, meta["frames"]).items()):
        texel = positions[rows + k * rows_per_frame, columns]
        decoded = lo + texel * (hi - lo)
        # Each axis within half a step of its own range plus the floor; the distance within their norm.
        off = np.abs(decoded - blender[vertices])
        over = np.argwhere(off > (hi - lo) * step + floor)
        assert over.size == 0, f"frame {frame} vertex {vertices[over[0][0]]} axis {over[0][1]}: {off[tuple(over[0])]}"
        distance = np.linalg.norm(decoded - blender[vertices], axis=1)
        g = int(np.argmax(distance))
        assert distance[g] <= bound, f"frame {frame} vertex {vertices[g]}: {distance[g]} > {bound}"
        f = normals[rows + k * rows_per_frame, columns, :2] * 2 - 1
        n = np.stack([f[:, 0], f[:, 1], 1 - np.abs(f[:, 0]) - np.abs(f[:, 1])], axis=1)
        s = np.maximum(-n[:, 2], 0)
        n[:, 0] -= np.where(n[:, 0] >= 0, s, -s)
        n[:, 1] -= np.where(n[:, 1] >= 0, s, -s)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        reference = blender_normal[vertices]
        length = np.linalg.norm(reference, axis=1)
        shown = length > 0.5
        angle = np.degrees(np.arccos(np.clip((n[shown] * reference[shown]).sum(1) / length[shown], -1, 1)))
        assert angle.max(initial=0) <= 0.5, f"frame {frame}: normal {angle.max()} degrees from Blender's"
        worst["position"] = max(worst["position"], float(distance[g]))
        worst["normal_degrees"] = max(worst["normal_degrees"], float(angle.max(initial=0)))
    worst["position_relative"] = worst["position"] / diagonal
    assert worst["position_relative"] <= 1e-4 or step != 0.5 / 65535
    return worst


def set_files(glb_path, suffix=".png") -> list[Path]:
    stem = str(glb_path)[: -len(".glb")]
    return [Path(glb_path), Path(stem + ".vat-position" + suffix), Path(stem + ".vat-normal" + suffix), Path(stem + ".vat.json")]


def tube(vb, scene, bones=6, influences=5, name="Tube"):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=bones, max_influences=influences, falloff=1.0)
    return obj


# --- Done when: every rig, decoded independently ------------------------------------------------------


@pytest.mark.parametrize("rig", RIGS)
def test_real_rig_decodes_to_blenders_deformation(vb, rigs_dir, tmp_path, rig, record_property):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    for i, obj in enumerate(meshes):
        bake_action(obj)
        path = tmp_path / f"mesh{i}.glb"
        report = export_vat(vb, obj, path)
        worst = decode_and_compare(obj, path)
        info = report["vat"]
        assert info["position_error_relative"] <= info["quantization_bound_relative"]
        print(f"VAT {rig} '{obj.name}' {len(obj.data.vertices)} v {report['frames']} f {info['width']}x{info['height']}: "
              f"position {worst['position_relative']:.3g} of the diagonal (bound {worst['bound_relative']:.3g}), "
              f"normal {worst['normal_degrees']:.4f} deg; report {info['position_error_relative']:.3g}, "
              f"{info['normal_error_degrees']:.4f} deg")


@pytest.mark.parametrize(("bones", "influences"), [(2, 2), (6, 5)])
def test_demo_rigs_decode_to_blenders_deformation(vb, empty_scene, tmp_path, bones, influences):
    obj = tube(vb, empty_scene, bones, influences)
    bake(obj, use_action_range=True)
    export_vat(vb, obj, tmp_path / "tube.glb")
    decode_and_compare(obj, tmp_path / "tube.glb")


@pytest.mark.parametrize("size", [0.02, 20.0])
def test_tight_bounds_small_and_large_objects(vb, empty_scene, tmp_path, size):
    """A 2 cm and a 20 m tube meet the same relative bound: the bounds are the frames' own, not rounded."""
    obj = tube(vb, empty_scene)
    arm = next(m.object for m in obj.modifiers if m.type == "ARMATURE")
    scale = size / max(obj.dimensions)
    arm.scale = (scale,) * 3
    bpy.context.view_layer.update()
    bake(obj, use_action_range=True)
    export_vat(vb, obj, tmp_path / "t.glb")
    worst = decode_and_compare(obj, tmp_path / "t.glb")
    assert worst["position_relative"] <= 1e-5
    meta = json.loads((tmp_path / "t.vat.json").read_text())
    positions = np.stack([vb.operators.bridge.read_shape_key_positions(b) for _f, b in vb.operators.verbs.bake.baked_keys(obj)])
    glt = np.stack([gltf_axes(p) for p in positions]).reshape(-1, 3)
    assert np.allclose(meta["position"]["bounds_min"], glt.min(0), rtol=0, atol=1e-7 * size)
    assert np.allclose(meta["position"]["bounds_max"], glt.max(0), rtol=0, atol=1e-7 * size)


def test_wrapping_onto_more_rows(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    count = len(obj.data.vertices)
    bake(obj, frame_start=1, frame_end=5)
    max_size = count // 3 + 1  # three rows per frame, the last one shorter
    report = export_vat(vb, obj, tmp_path / "w.glb", vat_max_size=max_size)
    info = report["vat"]
    assert info["rows_per_frame"] == 3 and info["width"] <= max_size and info["height"] == 15
    assert info["width"] * 3 >= count > info["width"] * 2
    decode_and_compare(obj, tmp_path / "w.glb")


def test_float16_exr_decodes(vb, empty_scene, tmp_path):
    pytest.importorskip("OpenEXR")
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    report = export_vat(vb, obj, tmp_path / "h.glb", vat_precision="FLOAT16")
    assert report["vat"]["precision"] == "FLOAT16"
    assert all(p.exists() for p in set_files(tmp_path / "h.glb", ".exr"))
    worst = decode_and_compare(obj, tmp_path / "h.glb")
    assert worst["position_relative"] <= report["vat"]["quantization_bound_relative"]


def test_two_uv_maps_and_seams_keep_texcoord_1(vb, empty_scene, tmp_path):
    """A mesh with two UV maps of its own, split at seams: TEXCOORD_1 is still vblend's, each split copy addressing its vertex."""
    obj = tube(vb, empty_scene)
    mesh = obj.data
    for name in ("First", "Second"):
        layer = mesh.uv_layers.new(name=name)
        uv = np.random.default_rng(len(name)).random(len(layer.data) * 2).astype(np.float32)  # a seam at every corner
        layer.data.foreach_set("uv", uv)
    bake(obj, use_action_range=True)
    export_vat(vb, obj, tmp_path / "uv.glb")
    worst = decode_and_compare(obj, tmp_path / "uv.glb")
    assert worst["position_relative"] <= 1e-5
    document, _binary = read_glb(tmp_path / "uv.glb")
    count = sum(document["accessors"][p["attributes"]["POSITION"]]["count"] for m in document["meshes"] for p in m["primitives"])
    assert count > len(mesh.vertices)  # the exporter split vertices
    assert [u.name for u in mesh.uv_layers] == ["First", "Second"]


# --- refusals and file safety ------------------------------------------------------------------------


def test_layout_that_does_not_fit_is_refused_before_writing(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=20)
    count = len(obj.data.vertices)
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError) as caught:
        export_vat(vb, obj, tmp_path / "big.glb", vat_max_size=8)  # ceil(count / 8) rows a frame, times 20 > 8
    message = str(caught.value)
    assert f"{count} vertices" in message and "20 baked frames" in message and "at most 8 x 8" in message
    assert list(tmp_path.iterdir()) == []


def test_existing_file_of_the_set_is_not_replaced_without_overwrite(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    path = tmp_path / "s.glb"
    normal = set_files(path)[2]
    normal.write_bytes(b"mine")
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="already exists"):
        export_vat(vb, obj, path)
    assert normal.read_bytes() == b"mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [normal.name]
    export_vat(vb, obj, path, overwrite=True)
    assert normal.read_bytes() != b"mine" and all(p.exists() for p in set_files(path))


@pytest.mark.parametrize("previous", [False, True])
def test_failure_on_the_last_file_leaves_none_of_the_set(vb, empty_scene, tmp_path, monkeypatch, previous):
    """The metadata file's rename fails after the others took their names: they are put back (removed, or the previous set)."""
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    path = tmp_path / "a.glb"
    if previous:
        export_vat(vb, obj, path)
        before = {p.name: p.read_bytes() for p in set_files(path)}
        obj.data.shape_keys.key_blocks[-1].data[0].co.x += 1.0  # another set
    files = vb.operators.files
    commit = files._Private.commit

    def failing(self, name, overwrite):
        if self.target.endswith(".vat.json"):
            raise OSError(28, "No space left on device")
        return commit(self, name, overwrite)

    monkeypatch.setattr(files._Private, "commit", failing)
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="No space left"):
        export_vat(vb, obj, path, overwrite=previous)
    if previous:
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    else:
        assert list(tmp_path.iterdir()) == []


def test_never_over_a_file_the_blend_reads(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    texture = tmp_path / "x.vat-position.png"
    image = bpy.data.images.new("tex", 4, 4)
    image.filepath_raw = str(texture)
    image.file_format = "PNG"
    image.save()
    before = texture.read_bytes()
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="open .blend reads"):
        export_vat(vb, obj, tmp_path / "x.glb", overwrite=True)
    assert texture.read_bytes() == before and not (tmp_path / "x.glb").exists()


# --- the command line ----------------------------------------------------------------------------------


def run_cli(vb, argv) -> int:
    """One process in-process; with --jobs through tools/vblend.py (workers need the real entry point)."""
    if "--jobs" not in argv:
        return vb.operators.cli.main(argv)
    return subprocess.run(vblend_command(*argv), env=subprocess_env(), capture_output=True, check=False).returncode


@pytest.mark.parametrize(
    "option", [["--vat-max-size", "0"], ["--vat-max-size", "abc"], ["--vat-max-size", "70000"], ["--vat-precision", "FLOAT32"]]
)
def test_bad_vat_options_are_usage_errors(vb, tmp_path, option, capsys):
    code = vb.operators.cli.main(["export", "--format", "VAT", "--output", str(tmp_path / "o.glb"), *option, "x.blend"])
    assert code == 2
    assert option[0] in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("jobs", [[], ["--jobs", "2"]])
def test_cli_bake_and_export_vat(vb, empty_scene, tmp_path, jobs):
    tube(vb, empty_scene)
    blend = tmp_path / "in.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    out.mkdir()
    lines = tmp_path / "lines.jsonl"
    argv = ["bake,export", "--json", str(lines), "--format", "VAT", "--vat-max-size", "128",
            "--output", str(out / "{stem}_{object}.glb"), *jobs, str(blend)]
    assert run_cli(vb, argv) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["in_Tube.glb", "in_Tube.vat-position.png", "in_Tube.vat-normal.png", "in_Tube.vat.json"]
    )
    meta = json.loads((out / "in_Tube.vat.json").read_text())
    assert meta["width"] <= 128 and meta["rows_per_frame"] == 3  # 288 vertices wrapped
    # Again without --overwrite: refused (exit 2), the set as it was.
    stamps = {p.name: os.stat(p).st_mtime_ns for p in out.iterdir()}
    assert run_cli(vb, argv) == 2
    assert {p.name: os.stat(p).st_mtime_ns for p in out.iterdir()} == stamps


def test_cli_layout_refusal_is_the_same_with_jobs(vb, empty_scene, tmp_path):
    """A layout that does not fit: exit 2, the message naming the counts and the limit, nothing written; --jobs 2 alike."""
    tube(vb, empty_scene)
    blend = tmp_path / "in.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    errors = []
    for jobs in ([], ["--jobs", "2"]):
        out = tmp_path / f"out{len(jobs)}"
        out.mkdir()
        lines = tmp_path / f"lines{len(jobs)}.jsonl"
        bpy.ops.wm.read_homefile(use_empty=True)
        argv = ["bake,export", "--json", str(lines), "--format", "VAT", "--vat-max-size", "64",
                "--output", str(out / "{object}.glb"), *jobs, str(blend)]
        assert run_cli(vb, argv) == 2
        assert list(out.iterdir()) == []
        steps = [json.loads(line)["steps"] for line in lines.read_text().splitlines()]
        export = [step for entry in steps for step in entry if step["verb"] == "export"]
        errors.append(export[0]["error"].replace(str(out), "OUT"))
    assert errors[0] == errors[1]
    assert "288 vertices by 24 baked frames" in errors[0] and "64 x 64" in errors[0]


def test_cli_never_writes_the_set_over_the_json_file(vb, empty_scene, tmp_path):
    """--json named like a file of the set (its metadata), with --overwrite: refused, the JSON lines kept."""
    tube(vb, empty_scene)
    blend = tmp_path / "in.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_homefile(use_empty=True)
    lines = tmp_path / "a.vat.json"
    argv = ["bake,export", "--json", str(lines), "--format", "VAT", "--overwrite", "--output", str(tmp_path / "a.glb"), str(blend)]
    assert vb.operators.cli.main(argv) == 2
    steps = [step for line in lines.read_text().splitlines() for step in json.loads(line)["steps"]]
    export = [step for step in steps if step["verb"] == "export"][0]
    assert "--json" in export["error"] and "a.vat.json" in export["error"]
    assert not (tmp_path / "a.glb").exists() and not (tmp_path / "a.vat-position.png").exists()


# --- the operator and File > Export ---------------------------------------------------------------------


def test_operator_writes_the_set_and_file_export_lists_vat(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    make_active(obj)
    path = tmp_path / "op.glb"
    assert bpy.ops.vblend.export_frames(filepath=str(path), format="VAT", vat_precision="FLOAT16", vat_max_size=100) == {"FINISHED"}
    assert all(p.exists() for p in set_files(path, ".exr"))
    assert json.loads((tmp_path / "op.vat.json").read_text())["rows_per_frame"] == 3
    with pytest.raises(RuntimeError, match="do not fit"):
        bpy.ops.vblend.export_frames(filepath=str(tmp_path / "no.glb"), format="VAT", vat_max_size=10)
    assert not (tmp_path / "no.glb").exists()

    class Layout:  # what the menu function asks of the menu's layout
        def __init__(self):
            self.entries = []

        def operator(self, idname, text):
            properties = SimpleNamespace()
            self.entries.append((idname, text, properties))
            return properties

    menu = SimpleNamespace(layout=Layout())
    vb.operators.verbs.export._export_menu_entry(menu, bpy.context)
    assert [(text, getattr(p, "format", None)) for _i, text, p in menu.layout.entries][-1] == (
        "Vertex Animation Textures (vblend)", "VAT")


# --- probes beyond the list -----------------------------------------------------------------------


def test_scene_is_left_as_it_was(vb, empty_scene, tmp_path):
    """No temporary object, mesh, image, scene or key left; frame, mute flags, selection and active object kept."""
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    empty_scene.frame_set(7)
    obj.data.shape_keys.key_blocks[3].mute = True
    obj.select_set(False)
    arm = next(m.object for m in obj.modifiers if m.type == "ARMATURE")
    arm.select_set(True)
    make_active(arm)

    def state():
        return (
            sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes),
            sorted(i.name for i in bpy.data.images), sorted(s.name for s in bpy.data.scenes),
            len(bpy.data.shape_keys), empty_scene.frame_current, [b.mute for b in obj.data.shape_keys.key_blocks],
            [o.name for o in bpy.context.view_layer.objects if o.select_get()], bpy.context.view_layer.objects.active.name,
            empty_scene.render.image_settings.file_format, empty_scene.render.image_settings.color_depth,
        )

    before = state()
    export_vat(vb, obj, tmp_path / "s.glb")
    assert state() == before


def test_armature_turned_off_for_playback_uses_the_keys_normals(vb, empty_scene, tmp_path):
    """Playing the baked keys with the Armature modifier off: Blender's evaluation is not the frame with the keys
    muted, so the normals are the baked key shape's own, and the report says so."""
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    modifier = next(m for m in obj.modifiers if m.type == "ARMATURE")
    modifier.show_viewport = False
    report = export_vat(vb, obj, tmp_path / "off.glb")
    # Every frame but the tube's rest (frame 1: the armature off gives the same positions there).
    assert report["frames"] - 1 <= report["vat"]["normals_from_keys"] < report["frames"]
    modifier.show_viewport = True
    decode_and_compare(obj, tmp_path / "off.glb")  # the tube has no custom normals: the key's are Blender's


def test_linked_mesh_exports(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    linked = link_tube_from_a_library(tmp_path / "lib.blend")
    export_vat(vb, linked, tmp_path / "linked.glb")
    decode_and_compare(linked, tmp_path / "linked.glb")
    assert linked.library is not None and len(bpy.data.objects) == 2


def test_symlinked_texture_to_another_file_is_refused(vb, empty_scene, tmp_path):
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    other = tmp_path / "notes.txt"
    other.write_text("mine")
    (tmp_path / "l.vat-normal.png").symlink_to(other)
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match="symlink"):
        export_vat(vb, obj, tmp_path / "l.glb", overwrite=True)
    assert other.read_text() == "mine" and not (tmp_path / "l.glb").exists()
