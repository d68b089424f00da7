"""Review S12 of the export formats (GLB fast route, NPZ precision, {action}, --clip-frames, VAT): inputs nobody listed.

- a NaN in a baked key: the GLB writer made it a zero delta (the vertex at rest on that frame), silently;
- a mesh's later file refused or failing (a full disk, a FLOAT16 NPZ past 65504) left its earlier files
  (other --output formats, --clip-frames parts, {action} files) on disk, named in no report;
- Blender's PNG writer reports no error on a full disk and leaves a truncated PNG.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend
from test_export_action_clips import nla_rig, saved


def _tube(vb, scene, name="Tube"):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, name=name, bone_count=3, rings=6, sides=6, frames=(1, 10))
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=10) == {"FINISHED"}
    return obj


def _set_coordinate(obj, key_name: str, value: float) -> None:
    """Vertex 0's x in the shape key ``key_name`` set to ``value`` (as a script or an importer might)."""
    block = obj.data.shape_keys.key_blocks[key_name]
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    block.data.foreach_get("co", co)
    co[0] = value
    block.data.foreach_set("co", co)


def _export(vb, obj, path, **options) -> dict:
    registry = vb.operators.verbs.registry
    verb = registry.VERBS["export_frames"]
    values = registry.operator_values(verb, filepath=str(path), **options)
    return verb.run(obj, bpy.context.scene, values)[1]


def _left(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("quantize", ["NONE", "SHORT"])
def test_glb_refuses_a_nan_baked_key_by_name(vb, empty_scene, tmp_path, quantize):
    obj = _tube(vb, empty_scene)
    _set_coordinate(obj, "vblend_0007", float("nan"))
    errors = vb.vblend_addon.errors
    with pytest.raises(errors.UnsupportedFeatureError, match=r"'Tube'.*'vblend_0007'.*vertex 0"):
        _export(vb, obj, tmp_path / "n.glb", format="GLB", quantize_morphs=quantize)
    assert _left(tmp_path) == []


@contextlib.contextmanager
def _full_disk(size: str):
    """A tmpfs of ``size`` (root only: skips otherwise), unmounted after."""
    folder = Path("/tmp") / f"vblend-full-{os.getpid()}"
    folder.mkdir(exist_ok=True)
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                                           capture_output=True, check=False).returncode != 0:
        folder.rmdir()
        pytest.skip("mounting a small tmpfs (a full disk) needs root")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)
        folder.rmdir()


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_later_output_refused_removes_the_meshs_earlier_files(vb, tmp_path, jobs):
    """The GLB is written, then the FLOAT16 NPZ is refused (70000 is past float16's 65504): neither is left."""

    def build(scene):
        _set_coordinate(_tube(vb, scene), "vblend_0010", 7e4)

    saved(vb, tmp_path / "in" / "a.blend", build)
    out = tmp_path / "out"
    out.mkdir()
    code, lines, stderr = run_vblend(
        tmp_path, "export", "--output", "out/{stem}.glb", "--output", "out/{stem}.npz", "--npz-precision", "FLOAT16",
        "--jobs", jobs, "in/a.blend",
    )
    assert code == 2, stderr[-2000:]
    (line,) = lines
    assert "70000" in line["error"] and f"removed: ['{out / 'a.glb'}']" in line["error"], line["error"]
    assert _left(out) == []


def test_clip_parts_on_a_full_disk_leave_no_part(vb, tmp_path):
    saved(vb, tmp_path / "a.blend", lambda scene: _tube(vb, scene))
    with _full_disk("60k") as full:
        code, lines, stderr = run_vblend(
            tmp_path, "export", "--clip-frames", "3", "--output", f"{full}/a{{clip}}.glb", "a.blend",
        )
        assert code == 2, stderr[-2000:]
        (line,) = lines
        assert "No space left on device" in line["error"] and "were removed" in line["error"], line["error"]
        assert _left(full) == []


def test_action_files_on_a_full_disk_leave_no_file(vb, tmp_path):
    def build(scene):
        obj, _arm = nla_rig(vb, scene)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=20) == {"FINISHED"}

    saved(vb, tmp_path / "nla.blend", build)
    with _full_disk("12k") as full:
        code, lines, stderr = run_vblend(tmp_path, "export", "--output", f"{full}/{{action}}.npz", "nla.blend")
        assert code == 2, stderr[-2000:]
        assert "Walk.npz" in lines[0]["error"] and "were removed" in lines[0]["error"], lines[0]["error"]
        assert _left(full) == []


@contextlib.contextmanager
def _file_size_limit(size: int):
    """This process's file-size limit (``ulimit -f``) at ``size`` bytes: a write past it fails with EFBIG
    (Python ignores SIGXFSZ); the previous limit put back after."""
    import resource

    previous = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, previous[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, previous)


def test_vat_texture_cut_by_a_file_size_limit_is_refused(vb, empty_scene, tmp_path):
    """300 frames of 36 vertices: the GLB (7 kB) and the metadata fit 16 kB, each 16-bit PNG (about 40 kB) does not.

    Blender's PNG writer said nothing and the set passed with two truncated textures.
    """
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, name="Tube", bone_count=3, rings=6, sides=6,
                                                       frames=(1, 300))
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=300) == {"FINISHED"}
    errors = vb.vblend_addon.errors
    with _file_size_limit(16384), pytest.raises(errors.OutputPathError, match=r"v\.vat-position\.png.*only in part"):
        _export(vb, obj, tmp_path / "v.glb", format="VAT")
    assert _left(tmp_path) == []
    report = _export(vb, obj, tmp_path / "v.glb", format="VAT")  # without the limit: the whole set
    assert report["vat"]["files"]["position"]["bytes"] > 16384


def test_npz_of_a_mesh_linked_from_the_file_that_baked_it(vb, empty_scene, tmp_path):
    """The bake's record names its armature 'TubeRig' as the library file saw it; linked, it is 'TubeRig [lib.blend]'.

    The NPZ was refused ("armature 'TubeRig' ... no longer deforms it"); it is the library's own NPZ.
    """
    _tube(vb, empty_scene)
    library = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    _export(vb, bpy.data.objects["Tube"], tmp_path / "own.npz", format="NPZ")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    with bpy.data.libraries.load(str(library), link=True) as (source, linked):
        linked.objects = list(source.objects)
    for obj in linked.objects:
        scene.collection.objects.link(obj)
    obj = bpy.data.objects["Tube", bpy.data.libraries[0].filepath]
    assert obj.library is not None and obj.data.shape_keys.library is not None
    _export(vb, obj, tmp_path / "linked.npz", format="NPZ")
    frames = vb.vblend_addon.frames
    own, from_link = frames.load_frames(str(tmp_path / "own.npz")), frames.load_frames(str(tmp_path / "linked.npz"))
    assert from_link.bone_names == own.bone_names
    for member in ("frames", "positions", "rest_positions", "bone_matrices"):
        assert np.array_equal(getattr(from_link, member), getattr(own, member)), member


def test_quantized_target_that_moves_nothing_has_no_half_step(vb, empty_scene, tmp_path):
    """A baked frame at rest (a zero delta) is stored with scale 1 and codes 0, exactly: on a mesh under 1.5 units its
    reported half step was 1/65534, over the 1e-5-of-the-diagonal bound the report states."""
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, name="Tube", bone_count=3, rings=6, sides=6,
                                                       length=0.5, frames=(1, 10))
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=10) == {"FINISHED"}
    bridge = vb.operators.bridge
    basis = bridge.read_shape_key_positions(obj.data.shape_keys.reference_key)
    obj.data.shape_keys.key_blocks["vblend_0001"].data.foreach_set("co", basis.ravel())
    morphs = _export(vb, obj, tmp_path / "q.glb", format="GLB", quantize_morphs="SHORT")["morphs"]
    diagonal = vb.vblend_addon.metrics.bounding_diagonal(basis)
    assert diagonal < 1.0 and "vblend_0001" not in morphs["float_targets"]
    assert morphs["max_error"] <= morphs["max_half_step"] <= morphs["bound_relative"] * diagonal


@pytest.mark.parametrize("clip", [None, (4, 10)])
def test_glb_plays_frames_at_blenders_rate_with_a_frame_rate_base(vb, empty_scene, tmp_path, clip):
    """24 fps with base 2 plays 12 frames a second in Blender: frame f at f * 2 / 24 s. Blender's exporter timed it at
    f / (24 * 2) s (four times too fast); the weights are the same as at base 1, each at twice the time."""
    from gltf_validator import accessor, read_glb

    obj = _tube(vb, empty_scene)
    registry = vb.operators.verbs.registry
    verb = registry.VERBS["export_frames"]
    found = {}
    for base in (1.0, 2.0):
        empty_scene.render.fps, empty_scene.render.fps_base = 24, base
        path = tmp_path / f"base{base:g}.glb"
        values = registry.operator_values(verb, filepath=str(path), format="GLB")
        if clip is not None:
            values.clip, values.clip_number = clip, 1
        verb.run(obj, empty_scene, values)
        document, binary = read_glb(path)
        (sampler,) = document["animations"][0]["samplers"]
        found[base] = (np.asarray(accessor(document, binary, sampler["input"])).ravel(),
                       np.asarray(accessor(document, binary, sampler["output"])))
    assert found[2.0][1].tobytes() == found[1.0][1].tobytes()
    assert found[1.0][0][-1] > 0
    np.testing.assert_allclose(found[2.0][0], found[1.0][0] * 2, rtol=1e-6)
