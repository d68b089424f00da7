"""Issue 30: the GLB's morph targets written by vblend into the file Blender's exporter wrote for the mesh once.

Checked on the demo tube (with a user shape key beside the baked ones) and the
shared rigs (../shared/rigs): the file equals what Blender's exporter wrote
before (every key a morph target, run here with the old options): the mesh
(positions, normals, UVs, indices, materials), the target names, the weights
animation, every POSITION target exactly and every NORMAL target within the
exporter's 4-decimal rounding; each target equals its shape key minus the base
at every triangle corner (the exporter writes Blender's loop triangles in
order: the map needs nothing from vblend); the Khronos validator reports 0 errors. ``--quantize-morphs SHORT``:
the validator reports 0 errors, KHR_mesh_quantization is required, each target
decodes (value x its weight's scale) within the reported error, itself within
half a step of the target's range and 1e-5 of the diagonal, the budget counts
the stored bytes; the CLI gives the same lines with --jobs 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import validate_cli_line
from gltf_validator import error_messages, read_glb, validate
from report_schemas import validate_report
from scene_tools import import_rig, make_active, subprocess_env, vblend_command

_RIGS = (
    "khronos_simpleskin/SimpleSkin.gltf",
    "khronos_riggedfigure/RiggedFigure.glb",
    "threejs_robotexpressive/RobotExpressive.glb",
    "quaternius_male_casual_fbx/Male_Casual.fbx",
)
_TYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_NORMAL_ROUNDING = 1e-4 + 1e-6  # io_scene_gltf2 rounds normals to 4 decimals: one step apart at most


def decoded(document: dict, binary: bytes, index: int) -> np.ndarray:
    """(count, width) float64 of a dense accessor: strided elements, normalized integers as glTF decodes them."""
    acc = document["accessors"][index]
    dtype = np.dtype(_TYPES[acc["componentType"]]).newbyteorder("<")
    width, count = _WIDTH[acc["type"]], acc["count"]
    view = document["bufferViews"][acc["bufferView"]]
    stride = view.get("byteStride", dtype.itemsize * width)
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = np.frombuffer(binary, np.uint8, stride * count, start).reshape(count, stride)[:, : dtype.itemsize * width]
    values = np.ascontiguousarray(rows).view(dtype).reshape(count, width).astype(np.float64)
    if acc.get("normalized"):
        values = np.maximum(values / float(np.iinfo(dtype).max), -1.0)
    return values


def y_up(vectors: np.ndarray) -> np.ndarray:
    return np.stack([vectors[:, 0], vectors[:, 2], -vectors[:, 1]], axis=1)


def export(vb, obj, path, **options) -> dict:
    registry = vb.operators.verbs.registry
    verb = registry.VERBS["export_frames"]
    _plan, report = verb.run(obj, bpy.context.scene, registry.operator_values(verb, filepath=str(path), format="GLB", **options))
    validate_report(vb.vblend_addon.reports.stamped_report("export", {"object": obj.name, "passed": True, **report}))
    return report


def old_route(vb, obj, path) -> None:
    """Blender's exporter writing every key as a morph target: export.py's options before issue 30."""
    options = vb.operators.compat.gltf_export_options(
        filepath=str(path), export_format="GLB", use_selection=True, export_apply=False, export_skins=False,
        export_morph=True, export_morph_normal=True, export_animations=True, export_morph_animation=True,
        export_animation_mode="ACTIONS", export_frame_range=False, export_anim_slide_to_zero=False,
        export_negative_frame="CROP", export_force_sampling=True, export_optimize_animation_size=False,
        export_optimize_disable_viewport=True, export_sampling_interpolation_fallback="STEP",
    )
    with vb.operators.verbs.export_skinned.only_these_selected(bpy.context, [obj]):
        assert bpy.ops.export_scene.gltf(**options) == {"FINISHED"}


def triangle_corners(obj, document, binary) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per primitive, (glTF vertex, Blender vertex) of each triangle corner: the exporter writes each material's
    loop triangles in Blender's order (io_scene_gltf2 primitive_extract), so this map needs nothing from vblend."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    loops = np.empty(len(mesh.loop_triangles) * 3, np.int64)
    mesh.loop_triangles.foreach_get("loops", loops)
    materials = np.empty(len(mesh.loop_triangles), np.int64)
    mesh.loop_triangles.foreach_get("material_index", materials)
    corner_vertex = np.empty(len(mesh.loops), np.int64)
    mesh.loops.foreach_get("vertex_index", corner_vertex)
    loops = loops.reshape(-1, 3)
    out = []
    (gltf_mesh,) = document["meshes"]
    for primitive, material in zip(gltf_mesh["primitives"], np.unique(materials), strict=True):
        indices = decoded(document, binary, primitive["indices"])[:, 0].astype(np.int64)
        out.append((indices, corner_vertex[loops[materials == material].ravel()]))
    return out


def check_against_keys(vb, obj, document, binary) -> None:
    """Each target equals its shape key minus the base (Y-up) at every triangle corner (`triangle_corners`)."""
    (mesh,) = document["meshes"]
    blocks = vb.operators.verbs.export_morphs.exported_blocks(obj)
    assert mesh["extras"]["targetNames"] == [b.name for b in blocks]
    bridge = vb.operators.bridge
    base = bridge.read_shape_key_positions(blocks[0].relative_key)
    scales = mesh["extras"].get("vblend_target_scales", [1.0] * len(blocks))
    for primitive, (indices, vertices) in zip(mesh["primitives"], triangle_corners(obj, document, binary), strict=True):
        assert not [a for a in primitive["attributes"] if a.startswith("_")]
        # The map holds: the base POSITION at each corner is its Blender vertex's.
        np.testing.assert_array_equal(
            decoded(document, binary, primitive["attributes"]["POSITION"])[indices], y_up(base[vertices].astype(np.float64))
        )
        for block, target, scale in zip(blocks, primitive["targets"], scales, strict=True):
            exact = y_up((bridge.read_shape_key_positions(block) - base)[vertices].astype(np.float64))
            got = decoded(document, binary, target["POSITION"])[indices] * scale
            accessor = document["accessors"][target["POSITION"]]
            if accessor["componentType"] == 5126:
                # float32 rounding only: the key minus the base as Blender's exporter subtracts them (float32).
                np.testing.assert_allclose(got, exact, rtol=0, atol=np.spacing(np.float32(np.abs(exact).max(initial=1))))
            else:
                assert np.abs(got - exact).max(initial=0) <= scale / 65534 * (1 + 1e-6) + 1e-12


def check_against_old_route(document, binary, old_document, old_binary) -> None:
    """The same file as Blender's exporter wrote with every key a morph target: the same glTF vertices (splits)
    and, at every triangle corner, the same attributes and targets (NORMAL within its rounding)."""
    (mesh,), (old,) = document["meshes"], old_document["meshes"]
    assert (mesh["name"], mesh["extras"], mesh.get("weights")) == (old["name"], old["extras"], old.get("weights"))
    assert [n.get("name") for n in document["nodes"]] == [n.get("name") for n in old_document["nodes"]]
    assert len(document.get("materials", [])) == len(old_document.get("materials", []))
    for primitive, old_primitive in zip(mesh["primitives"], old["primitives"], strict=True):
        assert sorted(primitive["attributes"]) == sorted(old_primitive["attributes"])
        assert primitive.get("material") == old_primitive.get("material")
        count = document["accessors"][primitive["attributes"]["POSITION"]]["count"]
        assert count == old_document["accessors"][old_primitive["attributes"]["POSITION"]]["count"]
        at = decoded(document, binary, primitive["indices"])[:, 0].astype(np.int64)
        old_at = decoded(old_document, old_binary, old_primitive["indices"])[:, 0].astype(np.int64)
        for name, index in primitive["attributes"].items():
            np.testing.assert_array_equal(
                decoded(document, binary, index)[at], old_values(old_document, old_binary, old_primitive["attributes"][name])[old_at]
            )
        for target, old_target in zip(primitive["targets"], old_primitive["targets"], strict=True):
            assert sorted(target) == sorted(old_target)
            np.testing.assert_array_equal(
                decoded(document, binary, target["POSITION"])[at], old_values(old_document, old_binary, old_target["POSITION"])[old_at]
            )
            difference = (
                decoded(document, binary, target["NORMAL"])[at] - old_values(old_document, old_binary, old_target["NORMAL"])[old_at]
            )
            assert np.abs(difference).max(initial=0) <= _NORMAL_ROUNDING
    assert len(document.get("animations", [])) == len(old_document.get("animations", []))
    for animation, old_animation in zip(document.get("animations", []), old_document.get("animations", []), strict=True):
        assert animation.get("name") == old_animation.get("name")
        (sampler,), (old_sampler,) = animation["samplers"], old_animation["samplers"]
        assert sampler["interpolation"] == old_sampler["interpolation"]
        np.testing.assert_array_equal(decoded(document, binary, sampler["output"]), old_values(old_document, old_binary, old_sampler["output"]))
        # The times: Blender's frame / fps as the float32 just below it, not the nearest (key_times_below_frames).
        times, old_times = decoded(document, binary, sampler["input"]), old_values(old_document, old_binary, old_sampler["input"])
        one_below = np.nextafter(old_times.astype(np.float32), np.float32(-np.inf))
        assert np.all((times == old_times) | (times == one_below))


def old_values(document, binary, index) -> np.ndarray:
    """An accessor of the old route's file: dense, or sparse (its all-zero targets)."""
    acc = document["accessors"][index]
    if "sparse" not in acc and "bufferView" in acc:
        return decoded(document, binary, index)
    from gltf_validator import accessor

    return accessor(document, binary, index).astype(np.float64)


def bake(obj, first: int, count: int) -> None:
    make_active(obj)
    assert bpy.ops.vblend.bake_shape_keys(frame_start=first, frame_end=first + count - 1, frame_step=1) == {"FINISHED"}


def demo_tube(vb, scene):
    """The demo tube baked on frames 1..6, with a user shape key (exported as a target too) beside the baked keys."""
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, bone_count=3, max_influences=2, rings=12, sides=8, frames=(1, 24))
    obj.shape_key_add(name="Basis")
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    positions = vb.operators.bridge.read_shape_key_positions(smile)
    positions[:, 0] *= 1.2
    vb.operators.bridge.write_shape_key_positions(smile, positions)
    bake(obj, 1, 6)
    return [obj]


def rig_meshes(vb, rigs_dir, rig):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    frames = vb.operators.scene.discovery.action_frames(meshes[0], 1, "test") or [bpy.context.scene.frame_current]
    first = max(frames[0], 0)
    for obj in meshes:
        bake(obj, first + 1, 6)
    return meshes


def meshes_for(vb, scene, request, which):
    if which == "demo":
        return demo_tube(vb, scene)
    return rig_meshes(vb, request.getfixturevalue("rigs_dir"), which)


@pytest.mark.parametrize("which", ["demo", *_RIGS])
def test_targets_equal_the_baked_keys_and_the_old_exporter_file(vb, empty_scene, tmp_path, request, which):
    for n, obj in enumerate(meshes_for(vb, empty_scene, request, which)):
        path = tmp_path / f"fast{n}.glb"
        report = export(vb, obj, path)
        assert report["morphs"] == {"quantize": "NONE"}
        checked = validate(path)
        assert checked["issues"]["numErrors"] == 0, error_messages(checked)
        document, binary = read_glb(path)
        check_against_keys(vb, obj, document, binary)
        old_route(vb, obj, tmp_path / f"old{n}.glb")
        check_against_old_route(document, binary, *read_glb(tmp_path / f"old{n}.glb"))
        assert report["bytes"] == path.stat().st_size


@pytest.mark.parametrize("which", ["demo", *_RIGS])
def test_quantized_morphs_validate_and_decode_within_their_bound(vb, empty_scene, tmp_path, request, which):
    for n, obj in enumerate(meshes_for(vb, empty_scene, request, which)):
        path = tmp_path / f"short{n}.glb"
        report = export(vb, obj, path, quantize_morphs="SHORT")
        morphs = report["morphs"]
        checked = validate(path)
        assert checked["issues"]["numErrors"] == 0, error_messages(checked)
        document, binary = read_glb(path)
        (mesh,) = document["meshes"]
        scales = mesh["extras"]["vblend_target_scales"]
        quantized = [
            name for name, target in zip(mesh["extras"]["targetNames"], mesh["primitives"][0]["targets"], strict=True)
            if document["accessors"][target["POSITION"]]["componentType"] == 5122
        ]
        assert sorted(quantized + morphs["float_targets"]) == sorted(mesh["extras"]["targetNames"])
        if quantized:
            assert "KHR_mesh_quantization" in document["extensionsUsed"]
            assert "KHR_mesh_quantization" in document["extensionsRequired"]
        check_against_keys(vb, obj, document, binary)
        # The decode error as a reader gets it (the file's int16 and float32 scale) against the report.
        blocks = {b.name: b for b in vb.operators.verbs.export_morphs.exported_blocks(obj)}
        bridge = vb.operators.bridge
        base_block = next(iter(blocks.values())).relative_key
        base = bridge.read_shape_key_positions(base_block)
        worst = 0.0
        for primitive, (at, vertices) in zip(mesh["primitives"], triangle_corners(obj, document, binary), strict=True):
            for name, target, scale in zip(mesh["extras"]["targetNames"], primitive["targets"], scales, strict=True):
                if name not in quantized:
                    assert scale == 1.0
                    continue
                exact = y_up((bridge.read_shape_key_positions(blocks[name]) - base)[vertices].astype(np.float64))
                got = decoded(document, binary, target["POSITION"])[at] * scale
                worst = max(worst, float(np.abs(got - exact).max()))
        diagonal = vb.vblend_addon.metrics.bounding_diagonal(base)
        assert worst <= morphs["max_half_step"] * (1 + 1e-6) + 1e-12
        assert worst == pytest.approx(morphs["max_error"], rel=1e-3, abs=1e-9)
        assert morphs["max_half_step"] <= 1e-5 * diagonal
        if quantized:
            assert morphs["max_error_relative"] == pytest.approx(morphs["max_error"] / diagonal)
        # The weights carry the scales: the unquantized export's weights times each target's scale.
        export(vb, obj, tmp_path / f"plain{n}.glb")
        plain_document, plain_binary = read_glb(tmp_path / f"plain{n}.glb")
        for animation, plain in zip(document.get("animations", []), plain_document.get("animations", []), strict=True):
            weights = decoded(document, binary, animation["samplers"][0]["output"]).reshape(-1, len(scales))
            plain_weights = decoded(plain_document, plain_binary, plain["samplers"][0]["output"]).reshape(-1, len(scales))
            np.testing.assert_allclose(weights, plain_weights * np.float32(scales), rtol=1e-6)
        # The budget counts the bytes stored: 8 per SHORT VEC3 (stride 8), 12 per FLOAT one.
        for row, primitive in zip(report["budget"]["primitives"], mesh["primitives"], strict=True):
            stored = sum(
                document["bufferViews"][document["accessors"][i]["bufferView"]]["byteLength"]
                for target in primitive["targets"] for i in target.values()
            )
            assert row["morph_bytes"] == stored
        assert report["bytes"] < (tmp_path / f"plain{n}.glb").stat().st_size or not quantized


def test_a_target_whose_step_would_pass_the_bound_stays_float_and_is_named(vb, empty_scene, tmp_path):
    """A key moved far beyond the mesh (1e5 diagonals): its half step would be over 1e-5 of the diagonal."""
    (obj,) = demo_tube(vb, empty_scene)
    far = obj.data.shape_keys.key_blocks["Smile"]
    positions = vb.operators.bridge.read_shape_key_positions(far)
    positions[0] += 1e5
    vb.operators.bridge.write_shape_key_positions(far, positions)
    report = export(vb, obj, tmp_path / "far.glb", quantize_morphs="SHORT")
    assert "Smile" in report["morphs"]["float_targets"]
    checked = validate(tmp_path / "far.glb")
    assert checked["issues"]["numErrors"] == 0, error_messages(checked)


def _saved_tube(vb, path: Path, name: str) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, name=name, bone_count=2, rings=6, sides=6, frames=(1, 24))
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)


def _lines(tmp_path, *argv) -> tuple[int, list[dict], str]:
    import subprocess

    result = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, env=subprocess_env(), cwd=tmp_path, timeout=900,
        check=False,
    )
    stderr = result.stderr.decode("utf-8", "replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    return result.returncode, [validate_cli_line(json.loads(r)) for r in result.stdout.decode().splitlines() if r.strip()], stderr


def _without_times(value):
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if "seconds" not in k and k != "output"}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def test_cli_quantize_morphs_gives_the_same_lines_with_jobs_2(vb, tmp_path):
    _saved_tube(vb, tmp_path / "in" / "a.blend", "A")
    _saved_tube(vb, tmp_path / "in" / "b.blend", "B")
    for out in ("one", "two"):
        (tmp_path / out).mkdir()
    runs = []
    for out, jobs in (("one", "1"), ("two", "2")):
        code, lines, stderr = _lines(
            tmp_path, "bake,export", "--frames", "1:8", "--quantize-morphs", "SHORT", "--output", f"{out}/{{stem}}.glb",
            "--jobs", jobs, "in",
        )
        assert code == 0, stderr[-3000:]
        runs.append(lines)
        for line in lines:
            (entry,) = line["steps"][1]["objects"]
            assert entry["morphs"]["quantize"] == "SHORT"
            checked = validate(Path(entry["output"]))
            assert checked["issues"]["numErrors"] == 0, error_messages(checked)
    assert _without_times(runs[0]) == _without_times(runs[1])
    for name in ("a.glb", "b.glb"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()


def test_the_export_leaves_the_file_as_it_was(vb, empty_scene, tmp_path):
    """No temporary object, mesh or Key is left (a Key without owner made a later save report it invalid), and
    the selection, the mesh's hide flags and the frame are put back."""
    (obj,) = demo_tube(vb, empty_scene)
    obj.hide_viewport = True
    obj.hide_select = True
    empty_scene.frame_set(3)
    before = {name: sorted(i.name for i in getattr(bpy.data, name)) for name in ("objects", "meshes", "shape_keys", "actions")}
    selected = [o.name for o in bpy.context.view_layer.objects if o.select_get()]
    export(vb, obj, tmp_path / "a.glb", quantize_morphs="SHORT")
    after = {name: sorted(i.name for i in getattr(bpy.data, name)) for name in ("objects", "meshes", "shape_keys", "actions")}
    assert after == before
    assert all(key.user is not None for key in bpy.data.shape_keys)
    assert [o.name for o in bpy.context.view_layer.objects if o.select_get()] == selected
    assert (obj.hide_viewport, obj.hide_select, empty_scene.frame_current) == (True, True, 3)


def test_a_signal_is_held_through_the_backup_rotation_after_blender_ran_threads(
    vb, empty_scene, tmp_path, monkeypatch, request
):
    """The GLB route's normal computations start Blender's native worker threads (TBB), which stay; a thread mask
    on the main thread alone then held nothing (a worker took the SIGINT), and Ctrl-C between the new file and
    its backup lost the previous version (tests/blender/cli/test_review_cli_files.py failed after an export)."""
    from held_signals import ctrl_c_raises_until_the_end_of, interrupt_now

    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=2, rings=400, sides=250, frames=(1, 24))
    bridge = vb.operators.bridge
    for _ in range(3):  # Blender's multithreaded normals: its worker threads start
        bridge.write_positions(obj.data, bridge.read_positions(obj.data) * 1.01)
        bridge.read_corner_normals(obj.data)
    files = vb.operators.files
    target = tmp_path / "hero.blend"
    target.write_bytes(b"previous")
    (tmp_path / "hero.blend1").write_bytes(b"older")
    real_rotate = files._rotate_backups

    def interrupted_rotate(private, versions):
        interrupt_now()  # inside the held block, whichever thread the kernel hands it to (held_signals.py)
        real_rotate(private, versions)

    monkeypatch.setattr(files, "_rotate_backups", interrupted_rotate)
    ctrl_c_raises_until_the_end_of(request)
    for _ in range(20):  # the kernel picks the thread: often enough a worker
        target.write_bytes(b"previous")
        (tmp_path / "hero.blend1").write_bytes(b"older")
        with pytest.raises(KeyboardInterrupt):
            files.write_via(str(target), lambda temp: Path(temp).write_bytes(b"new"), backup=1)
        assert target.read_bytes() == b"new"
        assert (tmp_path / "hero.blend1").read_bytes() == b"previous"
