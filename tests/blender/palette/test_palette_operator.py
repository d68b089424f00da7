"""vblend.build_palette on real Blender data: what it writes, what it refuses, and that failures change nothing."""

import importlib
import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
from scene_tools import import_rig, make_active, snapshot

REAL_RIGS = [
    "khronos_simpleskin/SimpleSkin.gltf",
    "khronos_riggedfigure/RiggedFigure.glb",
    "threejs_robotexpressive/RobotExpressive.glb",
    "quaternius_male_casual_fbx/Male_Casual.fbx",
]
PROFILE_IDS = [
    "D3D8_NONINDEXED_2",
    "D3D8_NONINDEXED_3",
    "D3D8_NONINDEXED_4",
    "D3D_INDEXED_58",
    "D3D_INDEXED_SOFTWARE_256",
    "VS_1_1",
    "VS_2_0",
    "GLES2_WEBGL1",
    "CUSTOM",
]
CUSTOM_SIZE = 12
REPO = Path(__file__).resolve().parents[3]


def engine(vb, name):
    return importlib.import_module(f"{vb.__name__}.vblend_addon.{name}")


def run_palette(obj, tmp_path, **options) -> dict:
    make_active(obj)
    path = tmp_path / f"palette_{obj.name}.json"
    if path.exists():
        path.unlink()
    result = bpy.ops.vblend.build_palette(report_path=str(path), **options)
    assert result == {"FINISHED"}
    return json.loads(path.read_text())


def full_state(vb, obj) -> dict:
    """snapshot() plus the values of vblend's attributes and the mesh's custom properties."""
    state = snapshot(vb, obj)
    mesh = obj.data
    state["custom"] = {k: (v.to_dict() if hasattr(v, "to_dict") else v) for k, v in mesh.items()}
    for name in ("vblend_subset", "vblend_subset_color"):
        if name in mesh.attributes:
            domain, data_type, values = vb.operators.bridge.read_attribute(mesh, name)
            state[name] = (domain, data_type, values.tobytes())
    state["active_color"] = mesh.color_attributes.active_color_name
    return state


def cap_to_four(vb, obj) -> None:
    """Cap the mesh's deforming groups at 4 (largest kept, renormalized), as Limit Influences would."""
    capping = engine(vb, "capping")
    scene = bpy.context.scene
    names = [g.name for g in obj.vertex_groups]
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        mod = rig.stack.modifiers[0]
        if mod.influences.counts().max(initial=0) <= 4:
            return
        capped = capping.cap_influences(mod.influences, 4, "DROP_LOWEST").influences
        with vb.operators.vertex_groups.DeformInputReader(obj, scene) as reader:
            dense = reader.read_weights(names)
        columns = [names.index(n) for n in mod.bone_names]
        dense[:, columns] = capped.to_dense(len(mod.bone_names))
    vb.operators.vertex_groups.write_vertex_groups(obj, dense, names)


def profile_options(profile_id):
    return {"profile": profile_id, "palette_size": CUSTOM_SIZE if profile_id == "CUSTOM" else 0}


def folded_matrices(rig, depsgraph) -> np.ndarray:
    """(B, 4, 4) float64 deform matrices of the one modifier, in mesh space."""
    pose = rig.poses(depsgraph)[0]
    post = np.asarray(pose.postmat, np.float64)
    return post @ np.asarray(pose.deform_matrices, np.float64) @ np.linalg.inv(post)


def check_written(vb, obj, report, frame):
    """The attribute, the table and the per-subset evaluation, all read back from Blender."""
    bridge = vb.operators.bridge
    skinning, palette_mod, metrics = engine(vb, "skinning"), engine(vb, "palette"), engine(vb, "metrics")
    mesh = obj.data
    domain, data_type, face_subset = bridge.read_attribute(mesh, "vblend_subset")
    assert (domain, data_type) == ("FACE", "INT")
    s = report["subset_count"]
    assert face_subset.shape == (len(mesh.polygons),)
    assert len(mesh.polygons) == 0 or (face_subset.min() >= 0 and face_subset.max() < s)
    palettes = [list(p) for p in mesh["vblend_palettes"]]
    assert palettes == [sub["palette"] for sub in report["subsets"]]
    size = report["palette_size"]
    assert mesh["vblend_palette_size"] == size and mesh["vblend_palette_profile"] == report["profile"]["id"]
    assert all(len(p) <= size and len(set(p)) == len(p) for p in palettes)
    for sub in report["subsets"]:
        assert sub["remap"] == {name: slot for slot, name in enumerate(sub["palette"])}
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    scene = bpy.context.scene
    with vb.operators.scene.reading.read_rig(obj, scene) as rig:
        mod = rig.stack.modifiers[0]
        names = list(mod.bone_names)
        infl = vb.vblend_addon.influences.Influences(
            *vb.vblend_addon.influences.sort_slots(mod.influences.bone_indices, mod.influences.weights)
        )
        # The engine, run again with the stored settings, gives the stored subsets.
        part = palette_mod.partition_palette(
            face_starts,
            corner_verts,
            infl,
            size,
            bone_count=len(names),
            fit_faces=bool(mesh["vblend_palette_fit_faces"]),
        )
        np.testing.assert_array_equal(part.face_subset, face_subset)
        assert part.fitted_faces.size == report["fitting"]["fitted_faces"]
        # Each subset's bones, from the groups Blender stores, are in its palette.
        corner_face = np.repeat(np.arange(face_subset.size), np.diff(face_starts))
        fitted = np.zeros(face_subset.size, bool)
        fitted[part.fitted_faces] = True
        name_to_id = {n: i for i, n in enumerate(names)}
        for k, pal in enumerate(palettes):
            in_pal = np.zeros(len(names) + 1, bool)
            in_pal[[name_to_id[n] for n in pal]] = True
            corners = (face_subset[corner_face] == k) & ~fitted[corner_face]
            idx = infl.bone_indices[corner_verts[corners]]
            used = infl.weights[corner_verts[corners]] != 0
            assert in_pal[idx[used]].all(), f"subset {k} uses bones outside its palette"
        bpy.context.scene.frame_set(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        positions = rig.input_positions(depsgraph)
        mats = folded_matrices(rig, depsgraph)
        whole = rig.evaluate(depsgraph)
        blender = bridge.read_evaluated_positions(obj, depsgraph)
    diagonal = metrics.bounding_diagonal(bridge.read_positions(mesh))
    tol = 1e-5 * diagonal
    # Per subset with palette-local indices, as the hardware would: the engine's skin_by_subset ...
    by_subset = palette_mod.skin_by_subset(positions, infl, mats, part)
    # ... and an independent evaluation from the stored table and groups (unfitted faces).
    for k, pal in enumerate(palettes):
        faces = (face_subset == k) & ~fitted
        verts = np.unique(corner_verts[faces[corner_face]])
        slot = np.full(len(names), -1, np.int32)
        slot[[name_to_id[n] for n in pal]] = np.arange(len(pal), dtype=np.int32)
        idx = infl.bone_indices[verts]
        local = type(infl)(np.where(idx >= 0, slot[np.maximum(idx, 0)], -1).astype(np.int32), infl.weights[verts])
        pal_mats = mats[[name_to_id[n] for n in pal]] if pal else np.zeros((0, 4, 4))
        ours = skinning.skin_linear(positions[verts], local, pal_mats) if verts.size else np.zeros((0, 3))
        assert np.abs(ours - whole[verts]).max(initial=0) <= tol
        assert np.abs(ours - blender[verts]).max(initial=0) <= tol
    if part.fitted_faces.size == 0:
        assert np.abs(by_subset - whole[part.subset_vertices]).max(initial=0) <= tol
        assert np.abs(by_subset - blender[part.subset_vertices]).max(initial=0) <= tol
        assert report["fitting"]["max_error"] == 0
    else:
        # Fitting costs what the report says, and no more at this frame.
        err = np.linalg.norm(by_subset.astype(np.float64) - whole[part.subset_vertices], axis=1).max()
        assert 0 < report["fitting"]["max_error"] and np.isfinite(report["fitting"]["max_error"])
        assert err <= report["fitting"]["max_error"] + tol
        assert report["fitting"]["max_error_relative"] == pytest.approx(report["fitting"]["max_error"] / diagonal)


def action_middle(obj) -> int:
    arm = obj.modifiers[0].object
    if arm.animation_data is None or arm.animation_data.action is None:
        return bpy.context.scene.frame_current
    start, end = arm.animation_data.action.frame_range
    return int(round((start + end) / 2))


def exercise_profile(vb, obj, tmp_path, profile_id):
    """Run the profile without then with Fit Faces; check what is written, or that a refusal changes nothing."""
    profile = engine(vb, "profiles").get_profile(profile_id)
    before = full_state(vb, obj)
    make_active(obj)
    try:
        report = run_palette(obj, tmp_path, **profile_options(profile_id))
    except RuntimeError as error:
        assert "PaletteFitError" not in str(error)  # a clean report, not a traceback
        message = str(error)
        face_over = "needs" in message and "bones (" in message and "Enable face fitting" in message
        vertex_over = "bone influences (" in message and "vblend.limit_influences" in message
        assert face_over or (vertex_over and not profile.indexed), message
        assert full_state(vb, obj) == before
        report = None
    if report is not None:
        check_written(vb, obj, report, action_middle(obj))
        assert report["fitting"]["fitted_faces"] == 0
    try:
        fitted = run_palette(obj, tmp_path, fit_faces=True, **profile_options(profile_id))
    except RuntimeError as error:
        # Only a palette smaller than a triangle's (or polygon's) strongest bones can refuse.
        assert profile.palette_size is not None and profile.palette_size < 4, error
        assert "cannot be fitted" in str(error) and "strongest bones (" in str(error)
        return report, None
    check_written(vb, obj, fitted, action_middle(obj))
    assert fitted["fitting"]["frames"], "the fitting error covers the action frames"
    return report, fitted


@pytest.mark.parametrize("rig", REAL_RIGS)
def test_real_rigs_every_profile(vb, rigs_dir, tmp_path, rig):
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    for obj in meshes:
        cap_to_four(vb, obj)
        for profile_id in PROFILE_IDS:
            _, fitted = exercise_profile(vb, obj, tmp_path, profile_id)
            if profile_id == "D3D8_NONINDEXED_4":
                # Every rig fits the 4-matrix non-indexed profile once faces are fitted.
                assert fitted is not None and fitted["max_fill"] <= 4
                assert fitted["subset_count"] >= 1


def test_large_procedural_mesh_every_profile(vb, empty_scene, tmp_path):
    obj, _ = vb.operators.verbs.demo.build_tube_rig(
        empty_scene, name="BigTube", bone_count=64, max_influences=4, rings=400, sides=250, falloff=0.6
    )
    assert len(obj.data.vertices) == 100_000
    for profile_id in PROFILE_IDS:
        exercise_profile(vb, obj, tmp_path, profile_id)
    report = run_palette(obj, tmp_path, profile="CUSTOM", palette_size=8)
    assert report["subset_count"] > 1 and report["duplicated_vertices"] > 0


TUBE_RIG = {"bone_count": 6, "max_influences": 4, "falloff": 0.6}


@pytest.fixture
def tube_mesh(tube):
    return tube[0]


def test_profiles_are_listed_with_their_numbers():
    items = {i.identifier: i.name for i in bpy.ops.vblend.build_palette.get_rna_type().properties["profile"].enum_items}
    assert set(items) == set(PROFILE_IDS)
    assert "58 bones, halved with normals, 4 per vertex" in items["D3D_INDEXED_58"]
    assert "29 bones" in items["VS_1_1"] and "2 bones" in items["D3D8_NONINDEXED_2"]


def test_report_layout(vb, tube_mesh, tmp_path):
    report = run_palette(tube_mesh, tmp_path, profile="CUSTOM", palette_size=3, fit_faces=True, show_colors=True)
    for key in (
        "subset_count",
        "duplicated_vertices",
        "exported_vertices",
        "max_fill",
        "mean_fill",
        "subsets",
        "fitting",
        "bones",
        "palette_size",
    ):
        assert key in report
    sub = report["subsets"][0]
    assert set(sub) >= {"palette", "remap", "palette_bone_ids", "faces", "vertices", "fill"}
    assert [report["bones"][b] for b in sub["palette_bone_ids"]] == sub["palette"]
    assert report["fitting"]["fitted_faces"] > 0 and report["fitting"]["max_error"] > 0
    assert sum(s["faces"] for s in report["subsets"]) == len(tube_mesh.data.polygons)
    # The colours: one per subset, flat per face, the active colour attribute.
    mesh = tube_mesh.data
    assert mesh.color_attributes.active_color_name == "vblend_subset_color"
    domain, data_type, colors = vb.operators.bridge.read_attribute(mesh, "vblend_subset_color")
    assert (domain, data_type) == ("CORNER", "BYTE_COLOR")
    _, _, subset = vb.operators.bridge.read_attribute(mesh, "vblend_subset")
    face_starts, _ = vb.operators.bridge.read_face_corners(mesh)
    corner_subset = np.repeat(subset, np.diff(face_starts))
    for k in range(report["subset_count"]):
        assert np.unique(colors[corner_subset == k], axis=0).shape[0] == 1


def test_blend_normals_halves_the_indexed_palette(tube_mesh, tmp_path):
    assert run_palette(tube_mesh, tmp_path, profile="D3D_INDEXED_58", blend_normals=True)["palette_size"] == 29
    assert tube_mesh.data["vblend_palette_size"] == 29
    assert run_palette(tube_mesh, tmp_path, profile="VS_2_0", blend_normals=True)["palette_size"] == 82


def test_face_over_the_palette_without_fitting_names_face_and_bones(vb, empty_scene, tmp_path):
    # Two influences per vertex fit the profile; faces across a joint touch three bones.
    tube_mesh, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=2, falloff=0.6)
    make_active(tube_mesh)
    before = full_state(vb, tube_mesh)
    with pytest.raises(
        RuntimeError,
        match=r"Mesh 'Tube': face \d+ needs \d+ bones \((Bone\.\d{3}, )+Bone\.\d{3}\) "
        r"but the palette holds 2; \d+ faces exceed it",
    ):
        bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_2", report_path=str(tmp_path / "r.json"))
    assert full_state(vb, tube_mesh) == before
    assert not (tmp_path / "r.json").exists()


def _selection(mesh, collection, size) -> np.ndarray:
    out = np.empty(size, bool)
    collection.foreach_get("select", out)
    return out


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_select_over_palette_selects_the_faces_build_palette_refuses(vb, empty_scene, tmp_path, mode):
    tube_mesh, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=2, falloff=0.6)
    make_active(tube_mesh)
    mesh = tube_mesh.data
    # Expected from Blender's own stored groups: a face's bones are its vertices' non-zero groups.
    names = [g.name for g in tube_mesh.vertex_groups]
    with vb.operators.vertex_groups.DeformInputReader(tube_mesh, empty_scene) as reader:
        weighted = reader.read_weights(names) != 0  # (V, G)
    corner_verts = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corner_verts)
    totals = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    face_of_corner = np.repeat(np.arange(len(mesh.polygons)), totals)
    face_groups = np.zeros((len(mesh.polygons), len(names)), bool)
    np.logical_or.at(face_groups, face_of_corner, weighted[corner_verts])
    expected = face_groups.sum(axis=1) > 2
    assert expected.any() and not expected.all()
    with pytest.raises(RuntimeError, match=rf"{int(expected.sum())} faces exceed it"):
        bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_2")

    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.vblend.select_over_palette(profile="D3D8_NONINDEXED_2") == {"FINISHED"}
    assert tube_mesh.mode == mode
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_selection(mesh, mesh.polygons, len(mesh.polygons)), expected)
    vertices = np.zeros(len(mesh.vertices), bool)
    vertices[corner_verts[np.repeat(expected, totals)]] = True
    np.testing.assert_array_equal(_selection(mesh, mesh.vertices, len(mesh.vertices)), vertices)
    corner_edges = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("edge_index", corner_edges)
    edges = np.zeros(len(mesh.edges), bool)
    edges[corner_edges[np.repeat(expected, totals)]] = True
    np.testing.assert_array_equal(_selection(mesh, mesh.edges, len(mesh.edges)), edges)
    # A palette that holds every face selects none.
    assert bpy.ops.vblend.select_over_palette(profile="D3D_INDEXED_58") == {"FINISHED"}
    assert not _selection(mesh, mesh.polygons, len(mesh.polygons)).any()


def test_too_many_influences_per_vertex_is_refused(vb, empty_scene, tmp_path):
    obj, _ = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=6, max_influences=6, falloff=2.0)
    make_active(obj)
    before = full_state(vb, obj)
    with pytest.raises(
        RuntimeError,
        match=r"vertex \d+ has [56] bone influences \(Bone.*\) but profile "
        r"D3D_INDEXED_58 blends at most 4 per vertex \(\d+ vertices in all\); cap them first with "
        r"Limit Influences \(vblend\.limit_influences\)\.$",
    ):
        bpy.ops.vblend.build_palette(profile="D3D_INDEXED_58")
    assert full_state(vb, obj) == before
    # Non-indexed with Fit Faces: fitting reduces them inside each face.
    report = run_palette(obj, tmp_path, profile="D3D8_NONINDEXED_4", fit_faces=True)
    assert report["fitting"]["fitted_faces"] > 0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"profile": "CUSTOM"}, r"Profile CUSTOM needs a palette size"),
        ({"profile": "VS_1_1", "palette_size": 20}, r"fixed palette of 29; use CUSTOM"),
        ({"profile": "VS_1_1", "max_influences": 2}, r"blends 4 influences per vertex; use CUSTOM for 2"),
    ],
)
def test_bad_settings_are_refused(vb, tube_mesh, options, message):
    before = full_state(vb, tube_mesh)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.vblend.build_palette(**options)
    assert full_state(vb, tube_mesh) == before


def test_custom_influences(tube_mesh, tmp_path):
    with pytest.raises(RuntimeError, match=r"blends at most 2 per vertex"):
        bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=8, max_influences=2)
    assert run_palette(tube_mesh, tmp_path, profile="CUSTOM", palette_size=8)["profile"]["max_influences"] == 4


def test_two_armatures_are_refused(vb, tube_mesh):
    second = tube_mesh.modifiers.new("Second", "ARMATURE")
    second.object = tube_mesh.modifiers[0].object
    before = full_state(vb, tube_mesh)
    with pytest.raises(RuntimeError, match=r"deformed by 2 armatures .* a palette indexes one skeleton"):
        bpy.ops.vblend.build_palette(profile="D3D_INDEXED_58")
    assert full_state(vb, tube_mesh) == before


def test_rerun_replaces_attribute_table_and_colors(vb, tube_mesh, tmp_path):
    first = run_palette(tube_mesh, tmp_path, profile="CUSTOM", palette_size=3, fit_faces=True, show_colors=True)
    assert first["subset_count"] > 1
    second = run_palette(tube_mesh, tmp_path, profile="D3D_INDEXED_58")
    mesh = tube_mesh.data
    assert second["subset_count"] == 1
    assert [a.name for a in mesh.attributes].count("vblend_subset") == 1
    _, _, subset = vb.operators.bridge.read_attribute(mesh, "vblend_subset")
    assert (subset == 0).all()
    assert len(mesh["vblend_palettes"]) == 1 and mesh["vblend_palette_profile"] == "D3D_INDEXED_58"
    assert not mesh["vblend_palette_fit_faces"]
    # Stale colours are removed rather than left showing the old subsets.
    assert "vblend_subset_color" not in mesh.attributes
    check_written(vb, tube_mesh, second, 12)


@pytest.mark.parametrize("fail_on", ["vblend_subset", "vblend_subset_color"])
def test_failure_while_writing_changes_nothing(vb, tube_mesh, tmp_path, monkeypatch, fail_on):
    run_palette(tube_mesh, tmp_path, profile="CUSTOM", palette_size=3, fit_faces=True, show_colors=True)
    before = full_state(vb, tube_mesh)
    bridge = vb.operators.bridge
    real = bridge.write_attribute
    calls = {"n": 0}

    def faulty(mesh, name, *args, **kwargs):
        calls["n"] += 1
        if name == fail_on and calls["n"] == 1 + (fail_on == "vblend_subset_color"):
            raise MemoryError("injected fault")
        return real(mesh, name, *args, **kwargs)

    monkeypatch.setattr(bridge, "write_attribute", faulty)
    with pytest.raises(Exception, match="injected fault"):
        bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=5, show_colors=True)
    assert calls["n"] >= 2  # the fault struck mid-write and the restore wrote back
    assert full_state(vb, tube_mesh) == before


def test_fresh_mesh_failure_leaves_no_trace(vb, tube_mesh, tmp_path, monkeypatch):
    before = full_state(vb, tube_mesh)
    report = tmp_path / "fresh.json"

    def faulty(*args, **kwargs):
        raise MemoryError("injected fault")

    monkeypatch.setattr(vb.operators.bridge, "write_attribute", faulty)
    with pytest.raises(Exception, match="injected fault"):
        bpy.ops.vblend.build_palette(profile="D3D_INDEXED_58", report_path=str(report))
    assert full_state(vb, tube_mesh) == before
    assert not report.exists()


# Assimp's SplitByBoneCount ------------------------------------------------------------------------


def _assimp_available() -> str | None:
    if shutil.which("g++") is None:
        return "g++ is not installed"
    done = subprocess.run(["dpkg", "-s", "libassimp-dev"], capture_output=True, check=False)
    return None if done.returncode == 0 else "libassimp-dev is not installed (apt-get install libassimp-dev)"


def _bench_module():
    spec = importlib.util.spec_from_file_location("assimp_split_run", REPO / "bench" / "assimp_split" / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_beats_assimp(ours: dict, theirs: dict, limit: int) -> None:
    """Subsets at most Assimp's; added vertices at most a tenth of its SplitByBoneCount step's, and never
    more than its re-welded output's (ReadFile with JoinIdenticalVertices after the split)."""
    context = (limit, ours, theirs)
    assert ours["error"] is None, context
    assert ours["subsets"] <= theirs["submeshes"], context
    assert 10 * ours["added"] <= theirs["split_step_added"], context
    assert ours["added"] <= theirs["joined_added"], context


@pytest.mark.parametrize(
    ("writer", "shape"),
    [("write_grid_gltf", (100, 8)), ("write_grid_gltf", (200, 12)), ("write_limb_gltf", (465, 24, 93))],
    ids=["grid_64_bones", "grid_144_bones", "limb_11k_93_bones"],
)
def test_procedural_meshes_against_assimp(tmp_path, writer, shape):
    missing = _assimp_available()
    if missing:
        pytest.skip(missing)
    bench = _bench_module()
    exe = bench.build(tmp_path / "build")
    path = tmp_path / "procedural.gltf"
    getattr(bench, writer)(path, *shape)
    for limit in (58, 26, 12, 8):
        dump = tmp_path / f"dump_{limit}.json"
        theirs = bench.run_assimp(exe, path, limit, dump)
        assert theirs is not None, f"Assimp timed out at limit {limit}"
        # Each mesh has more bones than every limit, so Assimp always splits.
        assert theirs["split_step_added"] > 0
        assert_beats_assimp(bench.run_vblend(dump, limit), theirs, limit)


@pytest.mark.parametrize("rig", REAL_RIGS)
def test_never_more_subsets_than_assimp(vb, rigs_dir, tmp_path, rig):
    missing = _assimp_available()
    if missing:
        pytest.skip(missing)
    bench = _bench_module()
    exe = bench.build(tmp_path / "build")
    meshes = import_rig(rigs_dir / rig)
    for obj in meshes:
        cap_to_four(vb, obj)
    compared = 0
    for limit in (58, 26, 12, 8):
        dump = tmp_path / f"dump_{limit}.json"
        theirs = bench.run_assimp(exe, rigs_dir / rig, limit, dump)
        if theirs is None:
            continue  # Assimp looped (assimp#3037)
        # The very meshes Assimp split, partitioned by the engine.
        ours = bench.run_vblend(dump, limit)
        assert_beats_assimp(ours, theirs, limit)
        # The operator on Blender's import of the same file, at the same limit.
        op_subsets = sum(
            run_palette(obj, tmp_path, profile="CUSTOM", palette_size=limit)["subset_count"] for obj in meshes
        )
        assert op_subsets <= theirs["submeshes"], (limit, op_subsets, theirs)
        compared += 1
    assert compared, "Assimp timed out at every limit"
