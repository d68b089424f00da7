"""`vblend demo --render DIR`: Blender's own renderer, on the CPU, headless, draws the heatmap and the palette.

Each picture is read back with bpy.data.images.load and checked with numpy:
it exists, has the size asked for, and is not blank (the mesh covers part of
it, in more than one colour).
"""

import json

import bpy
import numpy as np
import pytest
from scene_tools import make_active, snapshot

TUBE_RIG = {"bone_count": 6, "max_influences": 5, "falloff": 1.0}


def pixels_of(path) -> np.ndarray:
    """(H, W, 4) float32 RGBA of a PNG, read by Blender; the image is removed again."""
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        width, height = image.size
        values = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(values)
    finally:
        bpy.data.images.remove(image)
    return values.reshape(height, width, 4)


def assert_not_blank(vb, path, min_colours: int) -> np.ndarray:
    pixels = pixels_of(path)
    assert pixels.shape[:2] == tuple(reversed(vb.operators.verbs.demo.PICTURE_SIZE))
    rgb = pixels[..., :3]
    background = np.asarray(rgb[0, 0])
    mesh = np.abs(rgb - background).max(axis=-1) > 0.02
    assert 0.03 < mesh.mean() < 0.9, mesh.mean()  # the mesh is in the picture, and not all of it
    colours = np.unique(np.round(rgb[mesh] * 8).astype(np.int32), axis=0)
    assert len(colours) >= min_colours, colours
    return rgb[mesh]


@pytest.fixture
def prepared(vb, tube):
    obj, _arm = tube
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=4) == {"FINISHED"}  # writes the heatmap
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
    assert len(obj.data["vblend_palettes"]) >= 2
    return obj


@pytest.mark.parametrize("engine", ["BLENDER_WORKBENCH", "CYCLES"])
def test_render_draws_the_heatmap_and_the_subsets_and_leaves_the_file_as_it_was(vb, prepared, tmp_path, engine):
    obj = prepared
    scene = bpy.context.scene
    scene.frame_set(3)
    before = snapshot(vb, obj)
    counts = {kind: len(getattr(bpy.data, kind)) for kind in ("scenes", "objects", "meshes", "cameras", "worlds", "materials", "images")}
    paths = vb.operators.verbs.demo.render_pictures(obj, scene, str(tmp_path), engine=engine)
    assert paths == [str(tmp_path / "Tube_capping_error.png"), str(tmp_path / "Tube_palette.png")]
    heat = assert_not_blank(vb, paths[0], min_colours=3)
    # The heatmap runs blue (no error) to red: most of the tube is blue, some of it is not.
    assert (heat[:, 2] > heat[:, 0]).mean() > 0.5 and (heat[:, 0] > heat[:, 2]).any()
    assert_not_blank(vb, paths[1], min_colours=len(obj.data["vblend_palettes"]))
    assert snapshot(vb, obj) == before and bpy.context.scene == scene
    assert {kind: len(getattr(bpy.data, kind)) for kind in counts} == counts
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Tube_capping_error.png", "Tube_palette.png"]


def test_render_replaces_no_file_and_needs_what_it_shows(vb, prepared, tmp_path):
    obj = prepared
    errors = vb.vblend_addon.errors
    target = tmp_path / "Tube_capping_error.png"
    target.write_bytes(b"mine")
    with pytest.raises(errors.OutputPathError, match="already exists"):
        vb.operators.verbs.demo.render_pictures(obj, bpy.context.scene, str(tmp_path))
    assert target.read_bytes() == b"mine"
    with pytest.raises(errors.OutputPathError, match="does not exist"):
        vb.operators.verbs.demo.render_pictures(obj, bpy.context.scene, str(tmp_path / "missing"))
    vb.operators.bridge.remove_attribute(obj.data, "vblend_capping_error")
    (tmp_path / "new").mkdir()
    with pytest.raises(errors.InvalidRigError, match="has no capping-error heatmap .*run Limit Influences"):
        vb.operators.verbs.demo.render_pictures(obj, bpy.context.scene, str(tmp_path / "new"))
    assert list((tmp_path / "new").iterdir()) == []


def test_demo_render_writes_every_rig_s_pictures(vb, tmp_path):
    pictures, exports = tmp_path / "pictures", tmp_path / "exports"
    pictures.mkdir()
    exports.mkdir()
    lines = tmp_path / "lines.jsonl"
    code = vb.operators.cli.main(["demo", "--render", str(pictures), "--output", str(exports), "--json", str(lines)])
    assert code == 0
    written = [p for line in map(json.loads, lines.read_text().splitlines()) for o in line["objects"] for p in o["pictures"]]
    rigs = [name for name, *_rig in vb.operators.verbs.demo.DEMO_RIGS]
    assert sorted(written) == sorted(str(pictures / f"{r}_{kind}.png") for r in rigs for kind in ("capping_error", "palette"))
    for path in written:
        assert_not_blank(vb, path, min_colours=2)
    # A second run replaces nothing: refused before any rig runs.
    assert vb.operators.cli.main(["demo", "--render", str(pictures), "--json", str(tmp_path / "again.jsonl")]) == 2
