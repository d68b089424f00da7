"""The weights animation's key times: each whole frame's frame / fps as the float32 just below it (numpy only).

three.js playing the files at those times: tests/blender/export/test_three_playback.py.
"""

import numpy as np
import pytest

from vblend_addon.gltf_morphs import key_times_below_frames


@pytest.mark.parametrize("fps", [24.0, 25.0, 30.0, 60.0, 30 / 1.001])
def test_every_frame_time_is_the_largest_float32_below_it(fps):
    frames = np.arange(0, 2000, dtype=np.float64)
    exact = frames / fps
    nearest = exact.astype(np.float32)  # what Blender's exporter writes
    assert np.any(nearest[1:] > exact[1:])  # the case that showed three.js the frame before
    times = key_times_below_frames(nearest, fps)
    assert times.dtype == np.float32 and times[0] == 0
    assert np.all(times[1:] < exact[1:])
    assert np.all(np.nextafter(times[1:], np.float32(np.inf)) >= exact[1:])


def test_a_time_at_no_whole_frame_is_kept():
    times = np.array([0.0, 0.0101, 0.5 + 1 / 48], np.float32)  # 0.2424 and 12.5 frames at 24 fps
    np.testing.assert_array_equal(key_times_below_frames(times, 24.0), times)


@pytest.mark.parametrize(("fps", "base"), [(30.0, 1.001), (24.0, 2.0), (25.0, 0.5)])
def test_times_written_at_blenders_exporter_rate_come_out_at_blenders_playback_rate(fps, base):
    # Blender's exporter writes frame / (fps * base); Blender plays frame f at f * base / fps.
    frames = np.arange(0, 2000, dtype=np.float64)
    written = (frames / (fps * base)).astype(np.float32)
    exact = frames * base / fps
    times = key_times_below_frames(written, fps / base, fps * base)
    assert times[0] == 0 and np.all(times[1:] < exact[1:])
    assert np.all(np.nextafter(times[1:], np.float32(np.inf)) >= exact[1:])
    off_frame = np.array([0.5 / (fps * base)], np.float32)  # half a frame, as written
    np.testing.assert_allclose(key_times_below_frames(off_frame, fps / base, fps * base), [0.5 * base / fps], rtol=1e-6)
