"""The one .blend file header reader (`read_blend_header`): the CLI's version check and the weight reader's layout."""

import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vblend_addon.blend_file import BlendFileLayoutError, BlendHeader, _layout, read_blend_header

# The regex the CLI read a file's version with before this reader (operators/cli/inputs.py at b3963af).
_OLD_VERSION = re.compile(rb"BLENDER(?:[-_][vV]([0-9]{3})|[0-9]{2}-[0-9]{2}[vV]([0-9]{4}))")


@pytest.mark.parametrize(
    ("head", "expected"),
    [
        # As Blender writes them: up to 4.x the 12-byte form, from 5.0 the 17-byte one.
        (b"BLENDER-v402REND", BlendHeader(12, None, 8, True, 402)),
        (b"BLENDER17-01v0500", BlendHeader(17, 1, 8, True, 500)),
        (b"BLENDER17-01v0502", BlendHeader(17, 1, 8, True, 502)),
        # What older or other machines wrote: 4-byte pointers, big-endian.
        (b"BLENDER_v279", BlendHeader(12, None, 4, True, 279)),
        (b"BLENDER-V280", BlendHeader(12, None, 8, False, 280)),
        (b"BLENDER17-01V0500", BlendHeader(17, 1, 8, False, 500)),
    ],
)
def test_reads_both_forms(head, expected):
    assert read_blend_header(head + bytes(32)) == expected
    assert read_blend_header(np.frombuffer(head, np.uint8).tobytes()) == expected


@pytest.mark.parametrize(
    ("head", "message"),
    [
        (b"", "not an uncompressed .blend file"),
        (b"\x1f\x8b\x08\x00", "not an uncompressed .blend file"),  # gzip: the caller decompresses first
        (b"blender-v279", "not an uncompressed .blend file"),
        (b"BLENDER", "unknown file header"),
        (b"BLENDER-v27", "unknown file header"),  # cut short
        (b"BLENDER-x279", "unknown file header"),
        (b"BLENDER17_01v0500", "unknown file header"),  # the 17-byte form has only 8-byte pointers
        (b"BLENDER17-01v05x0", "unknown file header"),
    ],
)
def test_refuses_what_is_not_a_header(head, message):
    with pytest.raises(BlendFileLayoutError, match=message):
        read_blend_header(head)


def test_the_weight_reader_takes_little_endian_8_byte_files_only():
    assert _layout(np.frombuffer(b"BLENDER-v402" + bytes(8), np.uint8))[1] == 12
    assert _layout(np.frombuffer(b"BLENDER17-01v0500" + bytes(8), np.uint8))[1] == 17
    for head in (b"BLENDER_v279", b"BLENDER-V402", b"BLENDER17-01V0500"):
        with pytest.raises(BlendFileLayoutError, match="only little-endian files with 8-byte pointers"):
            _layout(np.frombuffer(head + bytes(8), np.uint8))
    # A block header format this reader does not know.
    with pytest.raises(BlendFileLayoutError, match="unknown file header"):
        _layout(np.frombuffer(b"BLENDER17-02v0500" + bytes(8), np.uint8))


_HEADER_PARTS = st.tuples(
    st.sampled_from([b"BLENDER", b"BLENDEX", b""]),
    st.sampled_from([b"-", b"_", b"17", b"18", b"1x"]),
    st.sampled_from([b"-", b"_", b""]),
    st.sampled_from([b"01", b"02", b"0", b""]),
    st.sampled_from([b"v", b"V", b"x"]),
    st.text("0123456789a", max_size=5).map(str.encode),
    st.binary(max_size=8),
)


@given(st.one_of(st.binary(max_size=40), _HEADER_PARTS.map(b"".join)))
def test_any_bytes_read_the_version_as_before_or_refuse(head):
    old = _OLD_VERSION.match(head[:32])
    try:
        header = read_blend_header(head)
    except BlendFileLayoutError:
        assert old is None
        return
    assert old is not None and header.version == int(old.group(1) or old.group(2))
    assert (header.block_format is None) == (head[7:8] in (b"-", b"_"))  # the legacy form
