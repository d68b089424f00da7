"""Matrix palette partition: invariants, per-subset skinning, errors, fitting."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vblend_addon.errors import InvalidRigError, PaletteFitError
from vblend_addon.influences import influences_from_dense
from vblend_addon.metrics import bounding_diagonal
from vblend_addon.palette import FittingErrorMeter, PaletteReport, partition_palette, skin_by_subset, subset_colors
from vblend_addon.profiles import get_profile
from vblend_addon.skinning import skin_linear


def face_bones(face_starts, corner_verts, influences):
    """Reference: each face's bone set, the slow obvious way."""
    idx, w = influences.bone_indices, influences.weights
    out = []
    for f in range(face_starts.size - 1):
        verts = corner_verts[face_starts[f] : face_starts[f + 1]]
        out.append({int(b) for v in verts for b, x in zip(idx[v], w[v], strict=True) if b >= 0 and x != 0})
    return out


def check_partition(part, face_starts, corner_verts, influences, palette_size, bone_count):
    face_count = face_starts.size - 1
    s = part.subset_count
    # Every face in exactly one subset.
    assert part.face_subset.shape == (face_count,) and part.face_subset.dtype == np.int32
    if face_count:
        assert part.face_subset.min() >= 0 and part.face_subset.max() < s
    # Palettes fit and the remap inverts them.
    assert part.remap.shape == (s, bone_count)
    for k, pal in enumerate(part.palettes):
        assert pal.dtype == np.int32 and pal.size <= palette_size
        assert np.all(np.diff(pal) > 0)
        np.testing.assert_array_equal(part.remap[k, pal], np.arange(pal.size))
        assert np.count_nonzero(part.remap[k] >= 0) == pal.size
    # Each face's bones are in its subset's palette (fitted faces: their reduced bones).
    fitted = set(part.fitted_faces.tolist())
    for f, bones in enumerate(face_bones(face_starts, corner_verts, influences)):
        if f not in fitted:
            assert bones <= set(part.palettes[part.face_subset[f]].tolist()), f
    # Export layout: corners point at exported copies of their vertex, in their face's subset.
    corner_face = np.repeat(np.arange(face_count), np.diff(face_starts))
    np.testing.assert_array_equal(part.subset_vertices[part.corner_subset_vertex], corner_verts)
    exported_subset = (
        np.searchsorted(part.subset_vertex_starts, np.arange(part.exported_vertex_count), side="right") - 1
    )
    np.testing.assert_array_equal(exported_subset[part.corner_subset_vertex], part.face_subset[corner_face])
    for k in range(s):
        local = part.local_influences(k)
        used = local.weights != 0
        assert np.all(local.bone_indices[used] >= 0)
        assert np.all(local.bone_indices < part.palettes[k].size)
    if not fitted:
        pairs = {(int(part.face_subset[f]), int(v)) for f, v in zip(corner_face, corner_verts, strict=True)}
        assert part.exported_vertex_count == len(pairs)
        assert part.duplicated_vertices == len(pairs) - np.unique(corner_verts).size


def assert_same_blend(actual, expected):
    """Equal up to float32 rounding: the kernel's summation order depends on the bone numbering."""
    expected = np.asarray(expected)
    scale = max(1.0, float(np.abs(expected).max(initial=0)))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=8 * float(np.finfo(np.float32).eps) * scale)


def random_matrices(rng, bone_count):
    m = np.tile(np.eye(4), (bone_count, 1, 1))
    m[:, :3, :] += rng.normal(0.0, 0.3, (bone_count, 3, 4))
    return m


def chain_strip(segments=40, bones=10):
    """A strip of quads along a chain of bones, weights falling off linearly."""
    x = np.repeat(np.linspace(0.0, bones, segments + 1), 2)
    positions = np.stack([x, np.tile([0.0, 1.0], segments + 1), np.zeros_like(x)], axis=1).astype(np.float32)
    dense = np.maximum(0.0, 1.0 - np.abs(x[:, None] - (np.arange(bones) + 0.5)) / 1.2).astype(np.float32)
    a = 2 * np.arange(segments)
    corner_verts = np.stack([a, a + 2, a + 3, a + 1], axis=1).ravel().astype(np.int32)
    face_starts = np.arange(0, corner_verts.size + 1, 4, dtype=np.int64)
    return positions, face_starts, corner_verts, influences_from_dense(dense), bones


@st.composite
def random_meshes(draw):
    vertex_count = draw(st.integers(3, 30))
    bone_count = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    face_count = draw(st.integers(0, 25))
    sizes = rng.integers(3, 6, face_count)
    sizes = np.minimum(sizes, vertex_count)
    corner_verts = (
        np.concatenate([rng.choice(vertex_count, n, replace=False) for n in sizes]).astype(np.int32)
        if face_count
        else np.zeros(0, np.int32)
    )
    face_starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    dense = rng.random((vertex_count, bone_count)).astype(np.float32)
    dense[rng.random(dense.shape) < draw(st.floats(0.3, 0.95))] = 0
    influences = influences_from_dense(dense)
    return face_starts, corner_verts, influences, bone_count, rng


@settings(max_examples=150, deadline=None)
@given(random_meshes(), st.integers(0, 12))
def test_random_meshes_partition_within_the_palette(mesh, extra):
    face_starts, corner_verts, influences, bone_count, rng = mesh
    need = max((len(b) for b in face_bones(face_starts, corner_verts, influences)), default=0)
    palette_size = max(need, 1) + extra % 4
    part = partition_palette(face_starts, corner_verts, influences, palette_size, bone_count=bone_count)
    check_partition(part, face_starts, corner_verts, influences, palette_size, bone_count)
    assert part.fitted_faces.size == 0
    positions = rng.normal(size=(influences.vertex_count, 3)).astype(np.float32)
    matrices = random_matrices(rng, bone_count)
    whole = skin_linear(positions, influences, matrices)
    assert_same_blend(skin_by_subset(positions, influences, matrices, part), whole[part.subset_vertices])


@settings(max_examples=150, deadline=None)
@given(random_meshes(), st.integers(3, 6))
def test_random_meshes_fit_faces(mesh, palette_size):
    face_starts, corner_verts, influences, bone_count, rng = mesh
    sizes = np.diff(face_starts)
    if sizes.size and sizes.max() > palette_size:
        # A face with more corners than the palette can fail to keep each vertex's strongest bone.
        face_starts = face_starts[: np.argmax(sizes > palette_size) + 1]
        corner_verts = corner_verts[: face_starts[-1]]
    part = partition_palette(face_starts, corner_verts, influences, palette_size, bone_count=bone_count, fit_faces=True)
    check_partition(part, face_starts, corner_verts, influences, palette_size, bone_count)
    bones = face_bones(face_starts, corner_verts, influences)
    np.testing.assert_array_equal(part.fitted_faces, [f for f, b in enumerate(bones) if len(b) > palette_size])
    vi = part.vertex_influences
    orig = influences.totals()[part.subset_vertices]
    # Rescaled to the vertex's original total; every exported vertex keeps a bone if it had one.
    np.testing.assert_allclose(vi.totals(), orig, rtol=1e-5, atol=1e-6)
    assert np.all((vi.counts() > 0) | (influences.counts()[part.subset_vertices] == 0))
    # Corners of faces that were not fitted skin as the whole mesh (to float32 rounding).
    positions = rng.normal(size=(influences.vertex_count, 3)).astype(np.float32)
    matrices = random_matrices(rng, bone_count)
    whole = skin_linear(positions, influences, matrices)
    split = skin_by_subset(positions, influences, matrices, part)
    corner_face = np.repeat(np.arange(face_starts.size - 1), np.diff(face_starts))
    plain = ~np.isin(corner_face, part.fitted_faces)
    assert_same_blend(split[part.corner_subset_vertex[plain]], whole[corner_verts[plain]])
    # Fitted corners use the reduced weights: same as skinning those weights directly.
    reduced = skin_linear(positions[part.subset_vertices], vi, matrices)
    np.testing.assert_allclose(split, reduced, atol=1e-5)




@settings(max_examples=150, deadline=None)
@given(random_meshes(), st.integers(0, 3))
def test_border_refinement_never_adds_copies_or_subsets(mesh, extra):
    face_starts, corner_verts, influences, bone_count, _ = mesh
    need = max((len(b) for b in face_bones(face_starts, corner_verts, influences)), default=0)
    palette_size = max(need, 1) + extra
    args = (face_starts, corner_verts, influences, palette_size)
    refined = partition_palette(*args, bone_count=bone_count)
    greedy = partition_palette(*args, bone_count=bone_count, refine_borders=False)
    check_partition(greedy, face_starts, corner_verts, influences, palette_size, bone_count)
    assert refined.subset_count <= greedy.subset_count
    assert refined.duplicated_vertices <= greedy.duplicated_vertices


def _procedural_grid_rig():
    path = Path(__file__).resolve().parents[2] / "bench" / "assimp_split" / "procedural.py"
    spec = importlib.util.spec_from_file_location("procedural", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.grid_rig


@pytest.mark.parametrize("palette_size", [26, 12, 8])
def test_border_refinement_removes_copies_on_the_procedural_grid(palette_size):
    # The greedy packing sees bones, not vertices: on the 100 x 100 grid some
    # sets end up across a border from most of their vertices' faces.
    _, face_starts, corner_verts, influences, bones = _procedural_grid_rig()(100, 8)
    args = (face_starts, corner_verts, influences, palette_size)
    refined = partition_palette(*args, bone_count=bones)
    greedy = partition_palette(*args, bone_count=bones, refine_borders=False)
    check_partition(refined, face_starts, corner_verts, influences, palette_size, bones)
    assert refined.subset_count <= greedy.subset_count
    assert refined.duplicated_vertices < greedy.duplicated_vertices

def test_chain_splits_into_overlapping_runs_of_bones():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    part = partition_palette(face_starts, corner_verts, influences, 4)
    check_partition(part, face_starts, corner_verts, influences, 4, bones)
    # Faces need 3 consecutive bones: 4 per palette cover the chain in 4 draw calls.
    assert [p.tolist() for p in part.palettes] == [[0, 1, 2, 3], [2, 3, 4, 5], [4, 5, 6, 7], [6, 7, 8, 9]]
    # One border (a pair of vertices) between consecutive subsets.
    assert part.duplicated_vertices == 6
    assert (part.max_fill, part.mean_fill) == (4, 4.0)


def test_per_subset_skin_equals_whole_mesh_skin():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    matrices = random_matrices(np.random.default_rng(3), bones)
    whole = skin_linear(positions, influences, matrices)
    for palette_size in (3, 4, 7, 10, 256):
        part = partition_palette(face_starts, corner_verts, influences, palette_size)
        split = skin_by_subset(positions, influences, matrices, part)
        assert_same_blend(split, whole[part.subset_vertices])
        assert_same_blend(split[part.corner_subset_vertex], whole[corner_verts])


def test_a_face_too_big_for_the_palette_is_named_with_its_bones():
    _, face_starts, corner_verts, influences, bones = chain_strip()
    with pytest.raises(PaletteFitError, match=r"face 5 needs 3 bones \(0, 1, 2\) but the palette holds 2; 16 faces"):
        partition_palette(face_starts, corner_verts, influences, 2)
    names = [f"bone.{b:03d}" for b in range(bones)]
    with pytest.raises(PaletteFitError, match=r"\(bone\.000, bone\.001, bone\.002\)"):
        partition_palette(face_starts, corner_verts, influences, 2, bone_names=names)


def test_fitting_reduces_big_faces_to_the_palette():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    part = partition_palette(face_starts, corner_verts, influences, 2, fit_faces=True)
    check_partition(part, face_starts, corner_verts, influences, 2, bones)
    assert part.fitted_faces.size == 16
    assert all(p.size <= 2 for p in part.palettes)


def test_fitting_refuses_a_face_whose_vertices_disagree_beyond_the_palette():
    # One quad, each corner fully on its own bone: a 2-bone palette would drop a vertex entirely.
    influences = influences_from_dense(np.eye(4, dtype=np.float32))
    with pytest.raises(
        PaletteFitError,
        match=r"face 0 cannot be fitted: its 4 vertices' strongest bones \(0, 1, 2, 3\) .* split it into triangles",
    ):
        partition_palette(np.array([0, 4]), np.arange(4), influences, 2, fit_faces=True)
    # A triangle cannot be split further: the hint is a larger palette, and the bones are named.
    tri = influences_from_dense(np.eye(3, dtype=np.float32))
    with pytest.raises(PaletteFitError, match=r"strongest bones \(a, b, c\) .*; use a larger palette\.$"):
        partition_palette(np.array([0, 3]), np.arange(3), tri, 2, fit_faces=True, bone_names=["a", "b", "c"])


def test_output_is_deterministic():
    rng = np.random.default_rng(7)
    dense = rng.random((200, 30)).astype(np.float32)
    dense[rng.random(dense.shape) < 0.9] = 0
    influences = influences_from_dense(dense)
    corner_verts = rng.integers(0, 200, 3 * 300).astype(np.int32)
    face_starts = np.arange(0, corner_verts.size + 1, 3)
    a = partition_palette(face_starts, corner_verts, influences, 16, fit_faces=True)
    b = partition_palette(face_starts, corner_verts, influences, 16, fit_faces=True)
    np.testing.assert_array_equal(a.face_subset, b.face_subset)
    np.testing.assert_array_equal(a.remap, b.remap)
    np.testing.assert_array_equal(a.corner_subset_vertex, b.corner_subset_vertex)
    np.testing.assert_array_equal(a.vertex_influences.weights, b.vertex_influences.weights)


def test_faces_without_bones_and_empty_meshes():
    influences = influences_from_dense(np.zeros((4, 3), np.float32))
    part = partition_palette(np.array([0, 3, 6]), np.array([0, 1, 2, 1, 2, 3]), influences, 4, bone_count=3)
    assert part.subset_count == 1 and part.palettes[0].size == 0
    np.testing.assert_array_equal(part.face_subset, [0, 0])
    empty = partition_palette(np.array([0]), np.zeros(0, np.int32), influences, 4, bone_count=3)
    assert empty.subset_count == 0 and empty.remap.shape == (0, 3) and empty.exported_vertex_count == 0


def test_invalid_input_is_refused():
    influences = influences_from_dense(np.eye(3, dtype=np.float32))
    with pytest.raises(InvalidRigError, match="palette size"):
        partition_palette(np.array([0, 3]), np.arange(3), influences, 0)
    with pytest.raises(InvalidRigError, match="run from 0"):
        partition_palette(np.array([0, 4]), np.arange(3), influences, 4)
    with pytest.raises(InvalidRigError, match="no corners"):
        partition_palette(np.array([0, 0, 3]), np.arange(3), influences, 4)
    with pytest.raises(InvalidRigError, match="names vertex 5"):
        partition_palette(np.array([0, 3]), np.array([0, 1, 5]), influences, 4)
    with pytest.raises(InvalidRigError, match="out of range"):
        partition_palette(np.array([0, 3]), np.arange(3), influences, 4, bone_count=2)


def test_fitting_error_is_the_worst_distance_between_fitted_and_unfitted_blends():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    part = partition_palette(face_starts, corner_verts, influences, 2, fit_faces=True)
    rng = np.random.default_rng(3)
    frames = {5: random_matrices(rng, bones), 9: random_matrices(rng, bones)}
    meter = FittingErrorMeter(influences, part, bounding_diagonal(positions))
    expected = (0.0, None, None)
    for frame, matrices in frames.items():
        meter.add(frame, positions, matrices, None)
        # The obvious way: every exported vertex, fitted against its mesh vertex's full weights.
        full = skin_linear(positions, influences, matrices)[part.subset_vertices]
        fitted = skin_linear(positions[part.subset_vertices], part.vertex_influences, matrices)
        d = np.linalg.norm(fitted.astype(np.float64) - full, axis=1)
        if d.max() > expected[0]:
            expected = (float(d.max()), frame, int(part.subset_vertices[np.argmax(d)]))
    report = meter.result(list(frames)).to_dict()
    assert report["fitted_faces"] == 16 and report["frames"] == [5, 9]
    assert report["changed_exported_vertices"] > 0
    assert report["max_error"] == pytest.approx(expected[0], rel=1e-5)
    assert (report["worst_frame"], report["worst_vertex"]) == expected[1:]
    assert report["max_error_relative"] == pytest.approx(expected[0] / bounding_diagonal(positions), rel=1e-5)


def test_fitting_error_on_nan_positions_is_not_finite_and_nothing_fitted_is_zero():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    matrices = random_matrices(np.random.default_rng(4), bones)
    part = partition_palette(face_starts, corner_verts, influences, 2, fit_faces=True)
    meter = FittingErrorMeter(influences, part, 1.0)
    meter.add(1, np.full_like(positions, np.nan), matrices, None)
    report = meter.result([1]).to_dict()
    assert report["max_error"] is None and report["max_error_relative"] is None
    assert report["relative_error_undefined"] == "the error is not finite (NaN or infinite positions)"
    unfitted = partition_palette(face_starts, corner_verts, influences, 8)
    meter = FittingErrorMeter(influences, unfitted, 1.0)
    meter.add(1, positions, matrices, None)
    report = meter.result([1]).to_dict()
    assert report["max_error"] == 0.0 and report["worst_frame"] is None and report["changed_exported_vertices"] == 0


def test_subset_colors_are_flat_per_face_and_distinct_per_subset():
    face_subset = np.array([0, 1, 2, 1], np.int32)
    face_starts = np.array([0, 3, 7, 10, 13], np.int64)
    colors = subset_colors(face_subset, face_starts)
    assert colors.shape == (13, 4) and colors.dtype == np.float32
    np.testing.assert_array_equal(colors[:, 3], 1.0)
    corner_subset = np.repeat(face_subset, np.diff(face_starts))
    per_subset = [np.unique(colors[corner_subset == s], axis=0) for s in range(3)]
    assert all(len(c) == 1 for c in per_subset)
    assert len(np.unique(np.concatenate(per_subset), axis=0)) == 3
    assert colors.min() >= 0.0 and colors.max() <= 1.0
    assert subset_colors(np.zeros(0, np.int32), np.zeros(1, np.int64)).shape == (0, 4)


def test_palette_report_lists_each_subset_with_its_remap():
    positions, face_starts, corner_verts, influences, bones = chain_strip()
    part = partition_palette(face_starts, corner_verts, influences, 4)
    names = tuple(f"bone{b}" for b in range(bones))
    meter = FittingErrorMeter(influences, part, bounding_diagonal(positions))
    report = PaletteReport(
        "Strip", "StripMesh", "Armature", "Rig", get_profile("D3D8_NONINDEXED_4"), False, 4, False, names, part,
        influences.vertex_count, meter.result([]), (), {"face_attribute": "vblend_subset"},
    ).to_dict()
    assert report["subset_count"] == part.subset_count == len(report["subsets"])
    assert sum(sub["faces"] for sub in report["subsets"]) == report["face_count"] == face_starts.size - 1
    for sub, pal in zip(report["subsets"], part.palettes, strict=True):
        assert sub["palette"] == [names[b] for b in pal]
        assert sub["remap"] == {name: slot for slot, name in enumerate(sub["palette"])}
    assert report["profile"]["id"] == "D3D8_NONINDEXED_4" and report["fitting"]["frames"] == []
