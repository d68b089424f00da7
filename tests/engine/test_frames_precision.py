"""Issue 30: the NPZ's positions as FLOAT16 or INT16 (vblend_addon/frame_precision.py), decoded by load_frames.

Round trips under hypothesis: the decoded positions are float32, within the stated bound of the
baked ones, and the stated worst error is the archive's own; FLOAT32 stays byte for byte version 1.
"""

import io
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from vblend_addon.frame_precision import encode_positions
from vblend_addon.frames import SCHEMA, SCHEMA_ENCODED, BakedFrames, load_frames, save_frames


def make_frames(positions: np.ndarray) -> BakedFrames:
    n, v = positions.shape[:2]
    rng = np.random.default_rng(5)
    return BakedFrames(
        object_name="Tube",
        frames=np.arange(1, n + 1, dtype=np.int32),
        positions=positions.astype(np.float32),
        rest_positions=rng.normal(size=(v, 3)).astype(np.float32),
        bone_names=("Arm/Root",),
        bone_matrices=rng.normal(size=(n, 1, 4, 4)).astype(np.float32),
    )


def round_trip(baked: BakedFrames, precision: str):
    buffer = io.BytesIO()
    cost = save_frames(buffer, baked, precision)
    buffer.seek(0)
    return load_frames(io.BytesIO(buffer.getvalue())), cost, buffer.getvalue()


def members(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


positions_strategy = st.tuples(st.integers(1, 4), st.integers(1, 40)).flatmap(
    lambda shape: hnp.arrays(
        np.float32,
        (shape[0], shape[1], 3),
        elements=st.floats(-1000, 1000, width=32, allow_nan=False, allow_infinity=False),
    )
)


@settings(max_examples=150, deadline=None)
@given(positions=positions_strategy, precision=st.sampled_from(["FLOAT16", "INT16"]))
def test_encoded_positions_decode_within_their_bound(positions, precision):
    baked = make_frames(positions)
    loaded, cost, data = round_trip(baked, precision)
    assert loaded.precision == precision == cost.encoding
    assert loaded.positions.dtype == np.float32 and loaded.positions.shape == positions.shape
    error = np.abs(loaded.positions.astype(np.float64) - positions.astype(np.float64))
    # The stated worst error is the file's own, and within the stated bound.
    assert cost.worst_error == pytest.approx(float(error.max()), rel=0, abs=0)
    assert cost.worst_error <= cost.bound
    stored = members(data)
    assert str(stored["schema"]) == SCHEMA_ENCODED and str(stored["positions_encoding"]) == precision
    if precision == "INT16":
        assert stored["positions"].dtype == np.int16
        low, high = stored["positions_min"], stored["positions_max"]
        assert low.shape == high.shape == (positions.shape[0], 3) and low.dtype == np.float64
        np.testing.assert_array_equal(low, positions.min(axis=1))
        np.testing.assert_array_equal(high, positions.max(axis=1))
        # Half a step of the frame's own axis range (plus float32's rounding of the decoded value).
        half_step = (high - low)[:, None, :] / 131070 + np.abs(positions).astype(np.float64) * 2.0**-24 + 1e-30
        assert np.all(error <= half_step)
    else:
        assert stored["positions"].dtype == np.float16
        assert np.all(error <= np.maximum(np.abs(positions.astype(np.float64)) * 2.0**-11, 2.0**-25))
    # The other arrays are untouched.
    np.testing.assert_array_equal(loaded.rest_positions, baked.rest_positions)
    np.testing.assert_array_equal(loaded.bone_matrices, baked.bone_matrices)


@settings(max_examples=50, deadline=None)
@given(positions=positions_strategy)
def test_float32_is_exact_and_the_version_1_archive(positions):
    baked = make_frames(positions)
    loaded, cost, data = round_trip(baked, "FLOAT32")
    np.testing.assert_array_equal(loaded.positions, baked.positions)
    assert loaded.precision == "FLOAT32" and (cost.worst_error, cost.bound) == (0.0, 0.0)
    stored = members(data)
    assert str(stored["schema"]) == SCHEMA and "positions_encoding" not in stored
    # Byte for byte the default save (what every earlier version wrote).
    default = io.BytesIO()
    save_frames(default, baked)
    assert default.getvalue() == data


def test_int16_bounds_are_per_frame_so_a_walk_keeps_fine_steps():
    """A mesh 2 units long walking 1000 units: per-frame bounds keep the step of its own size."""
    rng = np.random.default_rng(1)
    shape = rng.uniform(-1, 1, size=(50, 3))
    walk = np.stack([shape + [x, 0, 0] for x in np.linspace(0, 1000, 20)]).astype(np.float32)
    loaded, cost, _data = round_trip(make_frames(walk), "INT16")
    assert cost.bound < 2 / 131070 + 1000 * 2.0**-24 + 1e-9
    assert np.abs(loaded.positions - walk).max() <= cost.bound
    assert cost.diagonal == pytest.approx(float(np.linalg.norm(walk.max(axis=(0, 1)) - walk.min(axis=(0, 1)))))
    report = cost.report()
    assert report["encoding"] == "INT16" and report["worst_error_relative"] == cost.worst_error / cost.diagonal


def test_flat_axes_and_a_single_vertex_decode_exactly():
    flat = np.zeros((3, 5, 3), np.float32)
    flat[:, :, 0] = np.arange(5)
    flat[1, :, 2] = 7.5  # one frame moved, every vertex the same on that axis
    loaded, cost, _data = round_trip(make_frames(flat), "INT16")
    np.testing.assert_array_equal(loaded.positions[:, :, 1:], flat[:, :, 1:])
    loaded, cost, _data = round_trip(make_frames(flat[:, :1]), "INT16")
    np.testing.assert_array_equal(loaded.positions, flat[:, :1])
    assert cost.worst_error == 0


def test_values_an_encoding_cannot_hold_are_refused_naming_the_mesh_and_frame():
    far = np.full((2, 3, 3), 70000.0, np.float32)
    with pytest.raises(UnsupportedFeatureError, match=r"Mesh 'Tube'.*70000.*float16's largest value 65504"):
        save_frames(io.BytesIO(), make_frames(far), "FLOAT16")
    round_trip(make_frames(far), "INT16")  # INT16's bounds hold it
    broken = np.zeros((3, 3, 3), np.float32)
    broken[1, 2, 0] = np.nan
    with pytest.raises(UnsupportedFeatureError, match=r"Mesh 'Tube': baked frame 2 has a position that is not a finite"):
        save_frames(io.BytesIO(), make_frames(broken), "INT16")
    with pytest.raises(ValueError, match="unknown NPZ precision 'INT8'"):
        encode_positions(broken, "INT8")


def _rewritten(data: bytes, changes: dict[str, np.ndarray | None]) -> io.BytesIO:
    arrays = members(data)
    for key, value in changes.items():
        if value is None:
            arrays.pop(key, None)
        else:
            arrays[key] = value
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for key, array in arrays.items():
            with archive.open(f"{key}.npy", "w") as member:
                np.lib.format.write_array(member, array, allow_pickle=False)
    out.seek(0)
    return out


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"positions_min": None}, "INT16 positions need positions_min"),
        ({"positions_max": np.zeros((1, 3))}, r"INT16 positions need positions_max \(2, 3\) float64"),
        ({"positions_min": np.full((2, 3), np.inf)}, "finite"),
        ({"positions_min": np.full((2, 3), 5.0)}, "positions_max is below positions_min"),
        ({"positions_encoding": np.array("INT8")}, "positions_encoding 'INT8' is none of"),
        ({"positions_encoding": None}, "needs positions_encoding"),
        ({"positions": np.zeros((2, 4, 3), np.float32)}, r"INT16 positions must be \(N, V, 3\) int16"),
    ],
)
def test_a_damaged_encoded_archive_is_refused_clearly(changes, message):
    _loaded, _cost, data = round_trip(make_frames(np.random.default_rng(2).normal(size=(2, 4, 3))), "INT16")
    with pytest.raises(InvalidRigError, match=message):
        load_frames(_rewritten(data, changes))


def test_a_version_1_archive_ignores_encoding_members_and_other_versions_are_refused():
    positions = np.random.default_rng(4).normal(size=(2, 4, 3)).astype(np.float32)
    _loaded, _cost, data = round_trip(make_frames(positions), "FLOAT32")
    # A version-1 archive with a stray member of that name is still float32 positions.
    loaded = load_frames(_rewritten(data, {"positions_encoding": np.array("INT16")}))
    assert loaded.precision == "FLOAT32"
    np.testing.assert_array_equal(loaded.positions, positions)
    with pytest.raises(UnsupportedFeatureError, match="unsupported schema 'vblend-frames/3'"):
        load_frames(_rewritten(data, {"schema": np.array("vblend-frames/3")}))
