"""The NPZ's provenance members (issue 26, item 8): kept on a round trip, and an archive whose parts disagree is refused."""

import io
import zipfile

import numpy as np
import pytest

from vblend_addon.errors import InvalidRigError
from vblend_addon.frames import BakedFrames, load_frames, save_frames

V = 7


def make_frames(optional=None, provenance=None) -> BakedFrames:
    rng = np.random.default_rng(5)
    return BakedFrames(
        object_name="Tube",
        frames=np.array([1, 2], np.int32),
        positions=rng.normal(size=(2, V, 3)).astype(np.float32),
        rest_positions=rng.normal(size=(V, 3)).astype(np.float32),
        bone_names=("Arm/Root",),
        bone_matrices=rng.normal(size=(2, 1, 4, 4)).astype(np.float32),
        optional=optional or {},
        provenance=provenance or {},
    )


def _stream() -> dict:
    return {
        "blend_indices": np.zeros((V, 2), np.int32),
        "blend_weights": np.full((V, 1), 0.5, np.float32),
    }


def _saved(baked) -> io.BytesIO:
    buffer = io.BytesIO()
    save_frames(buffer, baked)
    buffer.seek(0)
    return buffer


def test_provenance_round_trips():
    baked = make_frames(optional=_stream(), provenance={
        "frames_source": np.array(["a" * 64]),
        "stream_source": np.array("a" * 64),
        "rest_moved_by": np.array(["modifier 'Displace'"]),
    })
    loaded = load_frames(_saved(baked))
    assert {k: v.tolist() for k, v in loaded.provenance.items()} == {
        "frames_source": ["a" * 64], "stream_source": "a" * 64, "rest_moved_by": ["modifier 'Displace'"],
    }


def test_an_archive_whose_stream_was_capped_from_other_weights_than_its_frames_is_refused():
    good = make_frames(optional=_stream(), provenance={"frames_source": np.array(["a" * 64]), "stream_source": np.array("a" * 64)})
    source = _saved(good)
    # Another writer's archive: the same members, the frames' fingerprint replaced.
    out = io.BytesIO()
    with zipfile.ZipFile(source) as archive, zipfile.ZipFile(out, "w") as target:
        for item in archive.infolist():
            if item.filename == "frames_source.npy":
                with target.open(item.filename, "w") as member:
                    np.lib.format.write_array(member, np.array(["b" * 64]))
            else:
                target.writestr(item, archive.read(item))
    out.seek(0)
    with pytest.raises(InvalidRigError, match="rebake after Limit"):
        load_frames(out)


def test_a_provenance_member_of_another_type_is_refused():
    baked = make_frames()
    buffer = _saved(baked)
    out = io.BytesIO()
    with zipfile.ZipFile(buffer) as archive, zipfile.ZipFile(out, "w") as target:
        for item in archive.infolist():
            target.writestr(item, archive.read(item))
        with target.open("frames_source.npy", "w") as member:
            np.lib.format.write_array(member, np.zeros(3, np.float32))
    out.seek(0)
    with pytest.raises(InvalidRigError, match="frames_source must be 1-D str"):
        load_frames(out)
