"""The NPZ frames archive: round trip, optional arrays, validation."""

import io
import zipfile

import numpy as np
import pytest

from vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from vblend_addon.frames import OPTIONAL_KEYS, SCHEMA, BakedFrames, load_frames, save_frames


def make_frames(optional=None, frames=(1, 3, 5), vertices=7, bones=("Arm/Root", "Arm/Tip")) -> BakedFrames:
    rng = np.random.default_rng(3)
    n = len(frames)
    return BakedFrames(
        object_name="Tube",
        frames=np.array(frames, np.int32),
        positions=rng.normal(size=(n, vertices, 3)).astype(np.float32),
        rest_positions=rng.normal(size=(vertices, 3)).astype(np.float32),
        bone_names=tuple(bones),
        bone_matrices=rng.normal(size=(n, len(bones), 4, 4)).astype(np.float32),
        optional=optional or {},
    )


def round_trip(baked: BakedFrames) -> BakedFrames:
    buffer = io.BytesIO()
    save_frames(buffer, baked)
    buffer.seek(0)
    return load_frames(buffer)


def test_round_trip_is_exact():
    baked = make_frames()
    loaded = round_trip(baked)
    assert loaded.object_name == "Tube"
    assert loaded.bone_names == baked.bone_names
    for name in ("frames", "positions", "rest_positions", "bone_matrices"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(baked, name))
        assert getattr(loaded, name).dtype == getattr(baked, name).dtype
    assert loaded.optional == {}
    assert (loaded.frame_count, loaded.vertex_count) == (3, 7)


def test_optional_arrays_round_trip():
    v = 7
    optional = {
        "blend_indices": np.zeros((v, 4), np.int32),
        "blend_weights": np.full((v, 3), 0.25, np.float32),
        "packed_indices": np.arange(v, dtype=np.uint32),
        "palette": np.array([[0, 1, -1]], np.int32),
    }
    loaded = round_trip(make_frames(optional))
    assert sorted(loaded.optional) == sorted(optional)
    for key, value in optional.items():
        np.testing.assert_array_equal(loaded.optional[key], value)
    assert set(OPTIONAL_KEYS) >= set(optional)


def test_no_bones_and_no_pickle():
    loaded = round_trip(make_frames(bones=()))
    assert loaded.bone_names == ()
    assert loaded.bone_matrices.shape == (3, 0, 4, 4)
    buffer = io.BytesIO()
    save_frames(buffer, make_frames())
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as archive:  # every array loads without pickle
        assert str(archive["schema"]) == SCHEMA
        assert {archive[k].dtype.kind for k in archive.files} <= {"U", "i", "f", "u"}


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(frames=np.array([1, 3, 5], np.int64)), "frames must be"),
        (dict(frames=np.array([1, 5, 3], np.int32)), "ascending"),
        (dict(positions=np.zeros((3, 7, 3), np.float64)), "positions must be"),
        (dict(rest_positions=np.zeros((6, 3), np.float32)), "rest_positions must be"),
        (dict(bone_matrices=np.zeros((3, 1, 4, 4), np.float32)), "bone_matrices must be"),
        (dict(optional={"palete": np.zeros((1, 1), np.int32)}), "unknown optional array 'palete'"),
        (dict(optional={"palette": np.zeros((1, 1), np.int64)}), "palette must be"),
    ],
)
def test_invalid_arrays_are_named(change, message):
    base = make_frames()
    fields = {name: getattr(base, name) for name in (
        "object_name", "frames", "positions", "rest_positions", "bone_names", "bone_matrices", "optional")}
    fields.update(change)
    with pytest.raises(ValueError, match=message):
        BakedFrames(**fields)


def test_loader_names_what_is_missing_or_foreign():
    buffer = io.BytesIO()
    np.savez(buffer, frames=np.arange(3, dtype=np.int32))
    buffer.seek(0)
    # A file the user gives is refused with vblend's errors (VBlendError), not a ValueError.
    with pytest.raises(InvalidRigError, match="missing bone_matrices, bone_names, object_name, positions"):
        load_frames(buffer)
    buffer = io.BytesIO()
    save_frames(buffer, make_frames())
    buffer.seek(0)
    with np.load(buffer) as archive:
        arrays = dict(archive)
    arrays["schema"] = np.array("other/9")
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    with pytest.raises(UnsupportedFeatureError, match="unsupported schema 'other/9'"):
        load_frames(buffer)


def _archive_bytes(**changes) -> bytes:
    buffer = io.BytesIO()
    save_frames(buffer, make_frames())
    buffer.seek(0)
    with np.load(buffer) as archive:
        arrays = dict(archive)
    arrays.update(changes)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "data, message",
    [
        (lambda: _archive_bytes()[:200], "not a readable vblend frames archive"),
        (lambda: b"just some text\n", "not a readable vblend frames archive"),
        (lambda: _npy_bytes(), "a single .npy array, not an .npz archive"),
        (lambda: _archive_bytes(object_name=np.array([None], dtype=object)), "member 'object_name' cannot be read"),
        (lambda: _archive_bytes(frames=np.arange(7, dtype=np.int32)), "vblend frames archive: "),
    ],
    ids=["truncated", "text", "npy", "pickled_member", "wrong_frame_count"],
)
def test_a_damaged_archive_is_refused_by_the_loader_with_vblends_error(data, message):
    # Such files gave EOFError, BadZipFile, numpy's pickle message without the key, or a TypeError (found by a review helper).
    with pytest.raises(InvalidRigError, match=message):
        load_frames(io.BytesIO(data()))


def _npy_bytes() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.arange(3))
    return buffer.getvalue()


def test_the_same_frames_give_the_same_bytes():
    """--jobs 2 must write the NPZ --jobs 1 writes: no write time in the archive (zipfile.open gives members 1980-01-01)."""
    first, second = io.BytesIO(), io.BytesIO()
    save_frames(first, make_frames())
    save_frames(second, make_frames())
    assert first.getvalue() == second.getvalue()
    with zipfile.ZipFile(io.BytesIO(first.getvalue())) as archive:
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}
