"""Degenerate and non-finite numbers: zero diagonals, NaN or infinite coordinates, NaN tolerances,
frames past Blender's limits. Every report parses as strict JSON; every refusal names what is wrong and changes nothing.
"""

import json
import math
import os
import re

import bpy
import numpy as np
import pytest
from report_schemas import validate_reports_in
from scene_tools import make_active, refusal_of, snapshot


def strict_json(text: str) -> dict:
    """RFC 8259: NaN, Infinity and -Infinity are refused; every report in it matches its schema."""
    document = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    validate_reports_in(document)
    return document


def report_of(operator, path, **options) -> dict:
    assert operator(report_path=str(path), **options) == {"FINISHED"}
    return strict_json(path.read_text())


def refused(vb, obj, operator, message: str, **options) -> None:
    """The operator raises exactly this message and changes nothing."""
    before = snapshot(vb, obj)
    with pytest.raises(RuntimeError) as caught:
        operator(**options)
    assert refusal_of(caught.value) == message
    assert snapshot(vb, obj) == before


TUBE_RIG = {"bone_count": 3, "max_influences": 2}


def set_positions(vb, obj, positions: np.ndarray) -> None:
    obj.data.attributes["position"].data.foreach_set("vector", np.ascontiguousarray(positions, np.float32).ravel())
    obj.data.update()


def to_one_point(vb, obj, vertices: int) -> None:
    """Replace the tube by ``vertices`` vertices at one point (a vertex in the middle, weighted by 2 bones)."""
    bridge = vb.operators.bridge
    vertex_groups = vb.operators.vertex_groups
    names = [g.name for g in obj.vertex_groups]
    with vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        weights = reader.read_weights(names)
    middle = len(weights) // 2
    point = bridge.read_positions(obj.data)[middle]
    mesh = bridge.new_mesh("Point", np.repeat(point[None], vertices, axis=0), np.zeros(0, np.int32), np.zeros(0, np.int32))
    old = obj.data
    obj.data = mesh
    bpy.data.meshes.remove(old)
    obj.vertex_groups.clear()
    vertex_groups.write_vertex_groups(obj, np.repeat(weights[middle][None], vertices, axis=0), names)


# 1. Zero diagonal --------------------------------------------------------------------------------


@pytest.mark.parametrize("vertices", [1, 40])
def test_zero_diagonal_verify_report_is_strict_and_judged_by_the_float32_floor(vb, tube, tmp_path, vertices):
    obj, _arm = tube
    to_one_point(vb, obj, vertices)
    report = report_of(bpy.ops.vblend.verify, tmp_path / "verify.json")
    assert report["vertex_count"] == vertices and report["diagonal"] == 0.0
    assert report["max_error_relative"] is None and report["relative_error_undefined"] == "bounding-box diagonal is 0"
    assert all(f["max_error_relative"] is None for f in report["frames"])
    assert report["allowed_error_basis"] == "float32 floor" and report["allowed_error"] > 0
    assert report["passed"] is (report["max_error"] <= report["allowed_error"])
    assert report["passed"], report  # the kernel agrees with Blender to a few ulps on a point too
    summary = vb.operators.verbs.verify.verify_object(obj, bpy.context.scene, list(range(1, 25))).summary()
    assert "inf" not in summary and "of the diagonal" not in summary
    assert re.fullmatch(
        r"verify passed on 'Tube': 24 frames, max error \S+ \(frame -?\d+, vertex \d+\); the bounding-box diagonal "
        r"is 0 \(one vertex, or all at one point\), so it is judged against the absolute float32 floor \S+ "
        r"\(16 float32 epsilons of the largest coordinate\)",
        summary,
    )


def test_zero_diagonal_verify_result_draws_in_the_panel(vb, tube):
    from test_panels import RecordingLayout

    obj, _arm = tube
    to_one_point(vb, obj, 3)
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    layout = RecordingLayout()
    vb.operators.ui.panels.draw_vblend(layout, obj, bpy.context.scene)  # old: "Verify passed: inf of the diagonal"
    result = vb.operators.results.VERIFY_RESULTS[obj.name_full]
    assert f"Verify passed: max error {result.max_error:.3g} (bounding-box diagonal is 0)" in layout.labels()


def test_coincident_vertices_limit_report_is_strict_and_names_the_undefined_error(vb, tube, tmp_path):
    obj, _arm = tube
    positions = vb.operators.bridge.read_positions(obj.data)
    set_positions(vb, obj, np.repeat(positions[100][None], len(positions), axis=0))  # faces kept, all at one point
    report = report_of(bpy.ops.vblend.limit_influences, tmp_path / "limit.json", max_influences=1)
    error = report["error"]
    assert report["diagonal"] == 0.0 and error["diagonal"] == 0.0
    assert error["max_error"] > 0 and error["max_error_relative"] is None
    assert error["relative_error_undefined"] == "bounding-box diagonal is 0"
    assert error["mean_error_relative"] is None and error["rms_error_relative"] is None


def test_coincident_vertices_palette_fitting_error_names_the_undefined_relative_error(vb, tube, tmp_path):
    obj, _arm = tube
    positions = vb.operators.bridge.read_positions(obj.data)
    set_positions(vb, obj, np.repeat(positions[100][None], len(positions), axis=0))
    options = {"profile": "D3D8_NONINDEXED_2", "fit_faces": True}
    fitting = report_of(bpy.ops.vblend.build_palette, tmp_path / "palette.json", **options)["fitting"]
    assert fitting["fitted_faces"] > 0 and fitting["max_error"] > 0  # old code: max_error_relative 0.0, a perfect fit
    assert fitting["max_error_relative"] is None and fitting["relative_error_undefined"] == "bounding-box diagonal is 0"
    profile = vb.vblend_addon.profiles.get_profile("D3D8_NONINDEXED_2")
    steps = vb.operators.verbs.palette.palette_steps(obj, bpy.context.scene, profile, fit_faces=True)
    summary = vb.operators.jobs.run_steps(steps).summary("Tube")
    assert summary.endswith(f"faces fitted (max error {fitting['max_error']:.3g}; bounding-box diagonal is 0)")


def _one_point_blend(vb, empty_scene, tmp_path):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, bone_count=3, max_influences=2)
    to_one_point(vb, obj, 5)
    path = tmp_path / "point.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


@pytest.mark.parametrize(("max_influences", "passed"), [(1, False), (2, True)])
def test_cli_limit_tolerance_on_a_zero_diagonal_uses_the_float32_floor(vb, empty_scene, tmp_path, max_influences, passed):
    path = _one_point_blend(vb, empty_scene, tmp_path)
    lines = tmp_path / "lines.jsonl"
    argv = ["limit", "--json", str(lines), "--max-influences", str(max_influences), "--tolerance", "0.5", str(path)]
    code = vb.operators.cli.main(argv)
    line = strict_json(lines.read_text())
    assert code == (0 if passed else 1), line
    entry = line["objects"][0]
    error = entry["error"]
    assert error["max_error_relative"] is None and error["relative_error_undefined"] == "bounding-box diagonal is 0"
    # Capping one point to 1 of its 2 bones moves it (0.5 x 0 allows nothing above the floor); to 2 changes nothing.
    assert (error["max_error"] > 0) is not passed
    assert entry["passed"] is passed and line["error"] is None


# 2. NaN and infinite coordinates -----------------------------------------------------------------

_NAN_MESSAGE = (
    "Mesh 'Tube': vertex 5 has a non-finite coordinate ({coordinate}){where} (3 vertices in all): NaN or infinite "
    "positions cannot be deformed or measured; fix or delete those vertices."
)


def _poison(vb, obj, value):
    positions = vb.operators.bridge.read_positions(obj.data)
    positions[5, 1] = value
    positions[9, 0] = value
    positions[200] = (-value, value, 0.0)
    set_positions(vb, obj, positions)
    return positions[5]


@pytest.mark.parametrize("value", [math.nan, math.inf], ids=["nan", "inf"])
@pytest.mark.parametrize(
    ("operator", "options"),
    [
        ("verify", {}),
        ("limit_influences", {"max_influences": 1}),
        ("build_palette", {}),
        ("build_palette", {"fit_faces": True, "profile": "D3D8_NONINDEXED_2"}),
        ("bake_shape_keys", {}),
        ("select_over_limit", {}),
        ("select_over_palette", {}),
        ("refresh_facts", {}),
    ],
    ids=["verify", "limit", "palette", "palette-fit-faces", "bake", "select-over-limit", "select-over-palette", "refresh"],
)
def test_non_finite_coordinates_are_refused_by_every_operator(vb, tube, operator, options, value):
    obj, _arm = tube
    vertex = _poison(vb, obj, value)
    coordinate = ", ".join(f"{c:g}" for c in vertex)
    refused(vb, obj, getattr(bpy.ops.vblend, operator), _NAN_MESSAGE.format(coordinate=coordinate, where=""), **options)


def test_non_finite_coordinates_in_a_shape_key_are_refused_naming_the_key(vb, tube):
    obj, _arm = tube
    obj.shape_key_add(name="Basis")
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    co = vb.operators.bridge.read_shape_key_positions(smile)
    co[5, 2], co[9, 0], co[200, 1] = math.nan, math.inf, -math.inf
    smile.points.foreach_set("co", co.ravel())
    smile.value = 0.0  # even unused: the key is broken
    message = _NAN_MESSAGE.format(coordinate=", ".join(f"{c:g}" for c in co[5]), where=" in shape key 'Smile'")
    for operator in ("verify", "limit_influences", "bake_shape_keys"):
        refused(vb, obj, getattr(bpy.ops.vblend, operator), message)


def test_restore_is_not_refused_for_non_finite_coordinates(vb, tube):
    obj, _arm = tube
    assert bpy.ops.vblend.limit_influences(max_influences=1) == {"FINISHED"}
    _poison(vb, obj, math.nan)
    assert bpy.ops.vblend.restore_influences() == {"FINISHED"}


def test_fitting_error_is_never_minus_one_nor_a_perfect_fit_on_nan_positions(vb, tube, tmp_path, monkeypatch):
    """Fit Faces' error on NaN deformed positions (past the coordinate check: a driver, a modifier input) is not finite."""
    obj, _arm = tube
    rig_module = vb.operators.scene.reading
    real = rig_module.MeshRig.input_positions

    def nan_input(self, depsgraph):
        positions = real(self, depsgraph).copy()
        positions[:] = np.nan
        return positions

    monkeypatch.setattr(rig_module.MeshRig, "input_positions", nan_input)
    profile = vb.vblend_addon.profiles.get_profile("D3D8_NONINDEXED_2")
    plan = vb.operators.jobs.run_steps(vb.operators.verbs.palette.palette_steps(obj, bpy.context.scene, profile, fit_faces=True))
    fitting = strict_json(json.dumps(plan.report, allow_nan=False))["fitting"]
    assert fitting["fitted_faces"] > 0
    assert fitting["max_error"] is None and fitting["max_error_relative"] is None  # old code: -1.0 and 0.0
    assert fitting["relative_error_undefined"] == "the error is not finite (NaN or infinite positions)"
    assert fitting["worst_frame"] == 1 and fitting["worst_vertex"] is not None
    assert "max error not finite" in plan.summary("Tube")


# 3. NaN tolerance --------------------------------------------------------------------------------


def test_verify_refuses_a_nan_tolerance_by_name(vb, tube):
    # (An infinite one reaches the operator as float32's largest number: Blender stores the property in float32.)
    obj, _arm = tube
    tolerance = math.nan
    refused(
        vb,
        obj,
        bpy.ops.vblend.verify,
        f"Verify: tolerance = {tolerance!r} is not a finite number >= 0; give the allowed error as a fraction of "
        "the bounding-box diagonal (default 1e-05).",
        tolerance=tolerance,
    )


@pytest.mark.parametrize("verb", ["verify", "limit"])
@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "1e400", "-1", "-1e-9"])
def test_cli_tolerance_must_be_finite_and_not_negative(vb, tmp_path, capsys, verb, value):
    lines = tmp_path / "lines.jsonl"
    missing = tmp_path / "never_loaded.blend"
    code = vb.operators.cli.main([verb, "--json", str(lines), f"--tolerance={value}", str(missing)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"argument --tolerance: must be a finite number >= 0 (a fraction of the diagonal), got '{value}'" in err
    assert not lines.exists() and "never_loaded" not in err  # refused before any file is opened


# 4. Frames past Blender's limits ------------------------------------------------------------------

_PAST_END = (
    "{operator}: frame range ({start}..{end}) ends at frame {end}, past Blender's last frame 1048574; Blender "
    "clamps frames there, so those frames would all be copies of that one."
)
_BEFORE_START = (
    "{operator}: frame range ({start}..{end}) starts at frame {start}, before Blender's first frame -1048574; Blender "
    "clamps frames there, so those frames would all be copies of that one."
)


@pytest.mark.parametrize(
    ("operator", "label"),
    [("verify", "Verify"), ("limit_influences", "Limit Influences"), ("bake_shape_keys", "Bake Shape Keys")],
)
@pytest.mark.parametrize(
    ("start", "end", "template"),
    [
        (1048573, 1048575, _PAST_END),
        (1, 2**31 - 1, _PAST_END),  # would build a list of 2 billion frames before the check
        (-1048575, 0, _BEFORE_START),
        (-(2**31), 1, _BEFORE_START),
    ],
)
def test_frame_ranges_outside_blenders_limits_are_refused(vb, tube, operator, label, start, end, template):
    obj, _arm = tube
    options = {"use_action_range": False, "frame_start": start, "frame_end": end}
    refused(vb, obj, getattr(bpy.ops.vblend, operator), template.format(operator=label, start=start, end=end), **options)


def test_blenders_own_last_frames_still_bake(vb, tube):
    obj, _arm = tube
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1048572, frame_end=1048574) == {"FINISHED"}
    names = [k.name for k in obj.data.shape_keys.key_blocks]
    assert names == ["Basis", "vblend_1048572", "vblend_1048573", "vblend_1048574"]
    assert bpy.ops.vblend.verify(use_action_range=False, frame_start=-1048574, frame_end=-1048573) == {"FINISHED"}


def test_a_bake_larger_than_memory_is_refused_before_it_starts(vb, empty_scene):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, rings=200, sides=100, bone_count=3)
    make_active(obj)
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    frames = 2 * 1048574 + 1
    need = frames * 20000 * 12
    assert need > total
    refused(
        vb,
        obj,
        bpy.ops.vblend.bake_shape_keys,
        f"Bake Shape Keys: {frames} frames of 20000 vertices as shape keys would need {need / 2**30:.1f} GiB, more "
        f"than this machine's {total / 2**30:.1f} GiB of memory: give a shorter frame range or a larger step.",
        frame_start=-1048574,
        frame_end=1048574,
    )


def test_a_limit_pose_set_larger_than_memory_is_refused_before_it_starts(vb, empty_scene):
    bones = 64
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(empty_scene, rings=65, sides=4, bone_count=bones, max_influences=3)
    make_active(obj)
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    frames = 2 * 1048574 + 1
    need = 2 * 128 * frames * bones
    if need <= total:
        pytest.skip(f"this machine has {total / 2**30:.0f} GiB: the pose set fits")
    refused(
        vb,
        obj,
        bpy.ops.vblend.limit_influences,
        f"Limit Influences: the pose set of {frames} frames x {bones} bones would need {need / 2**30:.1f} GiB, more "
        f"than this machine's {total / 2**30:.1f} GiB of memory: give a shorter frame range or a larger step.",
        use_action_range=False,
        frame_start=-1048574,
        frame_end=1048574,
    )


@pytest.mark.parametrize("frames", ["1:1048575", "-1048575:1", "1:2147483647"])
@pytest.mark.parametrize("verb", ["verify", "limit", "bake"])
def test_cli_frames_outside_blenders_limits_are_a_usage_error(vb, tmp_path, capsys, verb, frames):
    text = frames
    lines = tmp_path / "lines.jsonl"
    code = vb.operators.cli.main([verb, "--json", str(lines), f"--frames={text}", str(tmp_path / "never_loaded.blend")])
    assert code == 2
    err = capsys.readouterr().err
    assert f"argument --frames: '{text}' is outside Blender's frames -1048574..1048574" in err
    assert not lines.exists()
