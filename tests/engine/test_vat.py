"""The VAT engine (vblend_addon/vat.py) alone: layout, wrapping, quantization bound, octahedral normals."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vblend_addon import vat
from vblend_addon.errors import InvalidRigError


def test_layout_wraps_and_refuses():
    layout = vat.plan_layout(10, 3, 9, "M")
    assert (layout.width, layout.rows_per_frame, layout.height) == (5, 2, 6)  # balanced: ceil(10 / 2), not 9 + 1
    with pytest.raises(InvalidRigError, match=r"'M': 10 vertices by 5 baked frames .* at most 9 x 9 .* at most 4 frames"):
        vat.plan_layout(10, 5, 9, "M")


@given(st.integers(1, 5000), st.integers(1, 40), st.integers(1, 300))
@settings(max_examples=200, deadline=None)
def test_texcoords_address_their_own_vertex(vertices, frames, max_size):
    try:
        layout = vat.plan_layout(vertices, frames, max_size, "M")
    except InvalidRigError:
        assert -(-vertices // max_size) * frames > max_size
        return
    uv = vat.texel_uv(layout).astype(np.float32)  # what the GLB holds
    assert np.array_equal(vat.vertex_of_uv(uv, layout), np.arange(vertices))
    assert layout.width <= max_size and layout.height <= max_size


@pytest.mark.parametrize("size", [0.02, 20.0, 1e4])
def test_positions_decode_within_the_bound(size):
    rng = np.random.default_rng(3)
    positions = (rng.random((5, 1000, 3)) * size + size * 3).astype(np.float32)
    positions[:, :, 2] = np.float32(size)  # a flat axis (min == max) decodes too
    lo, hi = vat.position_bounds(positions)
    for precision in vat.PRECISIONS:
        stored = vat.store(vat.encode_positions(positions, lo, hi), precision)
        decoded = vat.decode_positions(stored, lo, hi)
        bound = vat.quantization_bound(lo, hi, precision)
        assert np.linalg.norm(decoded - positions, axis=-1).max() <= bound
        normals = np.zeros_like(positions)
        normals[..., 2] = 1
        errors = vat.decode_errors(positions, normals, stored, vat.store(vat.encode_octahedral(normals), precision), lo, hi)
        worst = np.linalg.norm(decoded - positions, axis=-1)
        assert errors.position == pytest.approx(worst.max(), rel=1e-6)
        assert worst[errors.position_frame, errors.position_vertex] == worst.max()
        assert errors.normal_degrees < 0.01
    assert vat.quantization_bound(lo, hi, "UINT16") / np.linalg.norm(hi - lo) < 1e-5


def test_unorm16_store_is_exact_levels():
    t = np.linspace(0, 1, 70001)
    stored = vat.store(t, "UINT16").astype(np.float64) * 65535
    assert np.abs(stored - np.rint(stored)).max() < 1e-2 and np.abs(stored / 65535 - t).max() <= 0.5 / 65535 + 1e-7


def test_octahedral_normals_within_a_hundredth_degree():
    rng = np.random.default_rng(4)
    n = rng.normal(size=(20000, 3))
    n = np.concatenate([n, np.eye(3), -np.eye(3), [[1, 1, 0], [0, -1, -1]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for precision in vat.PRECISIONS:
        back = vat.decode_octahedral(vat.store(vat.encode_octahedral(n), precision))
        angle = np.degrees(np.arccos(np.clip((back * n).sum(1), -1, 1)))
        assert angle.max() < (0.01 if precision == "UINT16" else 0.2)
    assert np.allclose(vat.decode_octahedral(vat.encode_octahedral(np.zeros((1, 3)))), [[0, 0, 1]])


def test_texture_rows_put_frames_below_each_other():
    layout = vat.plan_layout(5, 2, 4, "M")  # width 3, 2 rows a frame
    values = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
    image = vat.texture_rows(values, layout)
    assert image.shape == (4, 3, 3)
    assert np.array_equal(vat.vertex_texels(image, layout, np.arange(5)), values)
    assert (image[1, 2] == 0).all() and (image[3, 2] == 0).all()  # past the last vertex
