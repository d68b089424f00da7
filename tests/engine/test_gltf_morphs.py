"""The GLB morph writer's pure parts: the vertex splits by key normals, the exporter's normal preparation, SHORT bounds.

numpy only. The files themselves are compared with Blender's exporter in tests/blender/export/test_export_fast_glb.py.
"""

import numpy as np

from vblend_addon.gltf_morphs import _quantized, exporter_normals, hash_normals, normal_split_ids


def test_corners_split_where_some_key_gives_them_other_normals():
    corner_vertices = np.array([0, 0, 0, 1, 1, 2], np.int64)
    keys = [
        np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
        np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
    ]
    hashes = np.zeros(6, np.uint64)
    for normals in keys:
        hashes = hash_normals(hashes, exporter_normals(normals, base=False))
    splits = normal_split_ids(corner_vertices, hashes)
    # Vertex 0: corners 0 and 2 agree in every key, corner 1 differs in the second; vertices 1 and 2 stay whole.
    assert splits[0] == splits[2] != splits[1]
    assert splits[3] == splits[4] == 0 and splits[5] == 0
    assert set(splits[:3]) == {0, 1}


def test_minus_zero_is_zero_as_the_exporter_compares_normals():
    corner_vertices = np.array([0, 0], np.int64)
    normals = exporter_normals(np.array([[0, -1, -1e-6], [0, -1, 1e-6]], np.float32), base=False)
    assert np.signbit(normals[0, 2]) != np.signbit(normals[1, 2])  # -0.0 and 0.0 after the rounding
    assert list(normal_split_ids(corner_vertices, hash_normals(np.zeros(2, np.uint64), normals))) == [0, 0]


def test_exporter_normals_round_normalize_and_replace_zero():
    normals = exporter_normals(np.array([[0.123456, 0, 0], [0, 0, 0]], np.float32), base=True)
    np.testing.assert_array_equal(normals, np.array([[1, 0, 0], [0, 0, 1]], np.float32))
    key = exporter_normals(np.array([[0.123456, 0, 0]], np.float32), base=False)
    np.testing.assert_allclose(key, [[0.1235, 0, 0]], rtol=0, atol=1e-7)


def test_short_decode_stays_within_half_a_step_of_the_target_range():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(1000, 3)).astype(np.float32)
    scale = float(np.abs(values).max())
    codes, decoded = _quantized(values, scale)
    assert codes.dtype == np.int16 and np.abs(codes).max() == 32767
    assert np.abs(decoded - values).max() <= scale / 65534 * (1 + 1e-9)
