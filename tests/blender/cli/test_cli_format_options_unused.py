"""A format's setting given while no --output is of that format is a usage error (exit 2), not ignored.

``--npz-precision INT16 --output a.glb`` wrote a float GLB and passed: the setting belongs to the
NPZ format (operators/verbs/formats/npz.py) and no file of the run was an NPZ. Each format declares
its own options, so the export verb knows which format a setting is for.
"""

import bpy
import numpy as np
import pytest
from cli_lines import run_vblend

CHAIN = ("bake,export", "--frames", "1:3")


@pytest.fixture
def hero(tube, tmp_path):
    path = tmp_path / "hero.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    (tmp_path / "out").mkdir()
    return path


@pytest.mark.parametrize(
    ("setting", "output", "owner", "written"),
    [
        (("--npz-precision", "INT16"), "out/{stem}.glb", "NPZ", "GLB"),
        (("--quantize-morphs", "SHORT"), "out/{stem}.npz", "GLB", "NPZ"),
        (("--clip-frames", "2"), "out/{stem}.npz", "GLB", "NPZ"),
        (("--vat-max-size", "1024"), "out/{stem}.glb", "VAT", "GLB"),
        (("--vat-precision", "FLOAT16"), "out/{stem}.npz", "VAT", "NPZ"),
    ],
)
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_setting_of_a_format_no_output_uses_is_refused(hero, tmp_path, setting, output, owner, written, jobs):
    code, lines, err = run_vblend(tmp_path, *CHAIN, *setting, "--output", output, "--jobs", jobs, hero.name)
    assert code == 2 and lines == [], err[-2000:]
    assert f"{setting[0]} is a setting of the {owner} format, and no --output here is {owner} ({written})" in err
    assert list((tmp_path / "out").iterdir()) == []


def test_a_setting_is_taken_when_one_output_is_of_its_format(hero, tmp_path):
    code, lines, err = run_vblend(
        tmp_path, *CHAIN, "--npz-precision", "INT16", "--output", "out/{stem}.glb", "--output", "out/{stem}.npz",
        hero.name,
    )
    assert code == 0 and len(lines) == 1, err[-2000:]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["hero.glb", "hero.npz"]
    with np.load(tmp_path / "out" / "hero.npz") as archive:
        assert archive["positions"].dtype == np.int16  # the NPZ got its setting


def test_a_setting_given_at_its_default_is_not_refused(hero, tmp_path):
    code, _lines, err = run_vblend(tmp_path, *CHAIN, "--npz-precision", "FLOAT32", "--output", "out/{stem}.glb", hero.name)
    assert code == 0, err[-2000:]
