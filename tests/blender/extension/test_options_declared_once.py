"""Each verb option is declared once (operators/verbs/options.py, a verb's ``options=(...)``), and everything comes from it.

A throwaway option on a throwaway verb, declared in one place, becomes the
operator's property, a CLI flag with its help and its range check, and an
entry of the report's ``settings``. The settings the review found declared
several times (max_influences, palette_size, report_path, use_action_range)
have one declaration each in operators/, and one range check.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import re
from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest
from report_schemas import validate_report

REPO_ROOT = Path(__file__).resolve().parents[3]
OPERATORS = REPO_ROOT / "operators"
THE_FOUR = ("max_influences", "palette_size", "report_path", "use_action_range")
PROPERTY_MAKERS = {"IntProperty", "FloatProperty", "BoolProperty", "StringProperty", "EnumProperty"}


def _options_doc():
    spec = importlib.util.spec_from_file_location("options_doc", REPO_ROOT / "tools" / "options_doc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _saved_tube(vb, path: Path) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=3)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


# --- A throwaway option, declared once ------------------------------------------------------------


@pytest.fixture
def throwaway(vb, monkeypatch):
    """A verb 'throwaway' (vblend.throwaway_wobble) whose one option, --wobble 1..7, is declared in one place only."""
    verbs, options = vb.operators.verbs.registry, vb.operators.verbs.options
    wobble = options.Option(
        "wobble", "int", "Wobble", "How far each vertex wobbles", default=3, min=1, max=7, units="wobbles"
    )
    seen = []

    def plan(obj, scene, values):
        # The settings echo checks each value by its declaration (a script's namespace skips bpy and argparse).
        # A verb's plan is a StepJob whose result is the plan (operators/verbs/registry.py).
        planned = SimpleNamespace(obj=obj, settings=verbs.settings_echo("throwaway_wobble", values))
        return vb.operators.jobs.StepJob.of_result(planned)

    def apply(plan):
        seen.append(plan.settings)
        return {"settings": plan.settings}

    class VBLEND_OT_throwaway_wobble(bpy.types.Operator):
        bl_idname = "vblend.throwaway_wobble"
        bl_label = "Throwaway Wobble"

        def execute(self, context):
            apply(plan(context.active_object, context.scene, self).run())
            return {"FINISHED"}

    verb = verbs.Verb(
        "throwaway_wobble", "Wobble", "NONE", cli="throwaway", help="a verb of this test", options=(wobble,),
        plan=plan, apply=apply,
    )
    monkeypatch.setitem(verbs.VERBS, verb.idname, verb)
    # A verb's report has a schema version (vblend_addon/reports.py); a real verb would add its schema file.
    monkeypatch.setitem(vb.vblend_addon.reports.REPORT_SCHEMAS, "throwaway", 1)
    verbs.add_option_properties([VBLEND_OT_throwaway_wobble])
    bpy.utils.register_class(VBLEND_OT_throwaway_wobble)
    try:
        yield SimpleNamespace(option=wobble, verb=verb, seen=seen)
    finally:
        bpy.utils.unregister_class(VBLEND_OT_throwaway_wobble)


def test_a_throwaway_option_is_the_operators_property(vb, throwaway, tube):
    prop = bpy.ops.vblend.throwaway_wobble.get_rna_type().properties["wobble"]
    assert (prop.type, prop.name, prop.default, prop.hard_min, prop.hard_max) == ("INT", "Wobble", 3, 1, 7)
    assert prop.description == "How far each vertex wobbles"
    assert bpy.ops.vblend.throwaway_wobble(wobble=5) == {"FINISHED"}
    assert throwaway.seen == [{"wobble": 5}]


def test_a_throwaway_option_is_a_cli_flag_with_help_and_its_range(vb, throwaway, tmp_path, capsys):
    cli = vb.operators.cli
    assert cli.main(["throwaway", "--help"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"--wobble N\s+how far each vertex wobbles \(default: 3\)", out), out
    blend = _saved_tube(vb, tmp_path / "tube.blend")
    for value in ("0", "8"):
        assert cli.main(["throwaway", "--wobble", value, str(blend)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("usage: vblend throwaway")
        assert f"argument --wobble: {value} is outside 1..7 (How far each vertex wobbles)" in err, err
    assert cli.main(["throwaway", "--wobble", "two", str(blend)]) == 2
    assert "argument --wobble: must be a whole number, got 'two'" in capsys.readouterr().err
    assert throwaway.seen == [], "a usage error runs nothing"


def test_a_throwaway_option_is_echoed_in_the_report(vb, throwaway, tmp_path):
    blend = _saved_tube(vb, tmp_path / "tube.blend")
    lines = tmp_path / "lines.jsonl"

    def settings(*flags) -> list[dict]:
        assert vb.operators.cli.main(["throwaway", *flags, "--json", str(lines), str(blend)]) == 0
        (line,) = [json.loads(row) for row in lines.read_text().splitlines()]
        # (removed: this verb has no schema file for the suite's check of the temp folder)
        lines.unlink()
        return [entry["settings"] for entry in line["objects"]]

    assert settings("--wobble", "6") == [{"wobble": 6}]
    assert settings() == [{"wobble": 3}], "not given: the declared default"


def test_a_plan_given_a_value_out_of_range_from_python_refuses_it(vb, throwaway, tube):
    """A script's namespace skips bpy's clamping and argparse: the plan meets the same check."""
    verbs, obj = vb.operators.verbs.registry, tube[0]
    values = verbs.operator_values(throwaway.verb, wobble=9)
    with pytest.raises(vb.operators.verbs.options.OptionValueError, match=r"^Wobble \(wobble\): 9 is outside 1\.\.7 \("):
        throwaway.verb.plan(obj, bpy.context.scene, values)
    assert throwaway.seen == []


def test_the_declarations_check_names_the_setting_and_its_range(vb):
    options = vb.operators.verbs.options
    with pytest.raises(options.OptionValueError, match=r"Max Influences \(max_influences\): 5 is outside 1\.\.4"):
        options.MAX_INFLUENCES.validate(5)
    with pytest.raises(options.OptionValueError, match="must be a whole number, got 2.5"):
        options.MAX_INFLUENCES.validate(2.5)
    palette = vb.operators.verbs.palette.PALETTE_TARGET[1]
    assert palette.validate(0) == 0, "0: the profile's own"
    with pytest.raises(options.OptionValueError, match=r"257 is outside 0\.\.256"):
        palette.validate(257)
    assert options.PALETTE_SIZE.for_settings().low == 1


# --- The four settings the review counted ---------------------------------------------------------


def _property_sites(name: str) -> list[str]:
    """Where operators/ makes a bpy property or an option called ``name``: class annotations, dict keys
    of a ``*Property(...)`` value, ``Option("name", ...)`` and ``*Property(**{...})`` dicts with that name."""
    sites = []
    for path in sorted(OPERATORS.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            where = f"{path.relative_to(REPO_ROOT)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == name:
                # name: IntProperty(...) (a dataclass field "report_path: str" is no property)
                if isinstance(node.annotation, ast.Call) and getattr(node.annotation.func, "id", "") in PROPERTY_MAKERS:
                    sites.append(where)
            elif isinstance(node, ast.Dict):
                for key, value in zip(node.keys, node.values, strict=True):
                    is_property = isinstance(value, ast.Call) and getattr(value.func, "id", "") in PROPERTY_MAKERS
                    if isinstance(key, ast.Constant) and key.value == name and is_property:
                        sites.append(where)
            elif isinstance(node, ast.Call) and getattr(node.func, "id", "") == "Option":
                if node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value == name:
                    sites.append(where)
    return sites


@pytest.mark.parametrize("name", THE_FOUR)
def test_each_of_the_four_is_declared_once(name):
    sites = _property_sites(name)
    assert len(sites) == 1, f"{name} is declared at {sites}"


def test_no_use_of_a_declaration_restates_its_range():
    """A verb uses a shared declaration as it is or with ``.variant(...)``: never with a range literal of its own."""
    shared = {"MAX_INFLUENCES", "PALETTE_SIZE", "REPORT_PATH", "FRAMES", "TOLERANCE"}
    found = []
    for path in sorted(OPERATORS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "variant"):
                continue
            if getattr(node.func.value, "id", None) in shared:
                for keyword in node.keywords:
                    if keyword.arg in ("min", "max") and isinstance(keyword.value, ast.Constant):
                        found.append(f"{path.name}:{node.lineno} {node.func.value.id} {keyword.arg}={keyword.value.value}")
    assert found == []


def test_no_verb_imports_the_ui_for_its_options():
    """The shared declarations live below the UI (operators/verbs/options.py): no verb module imports properties.py."""
    importers = []
    for path in sorted(OPERATORS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[-1] == "properties":
                importers.append(path.name)
            elif isinstance(node, ast.ImportFrom) and node.level and any(a.name == "properties" for a in node.names):
                importers.append(path.name)
    assert set(importers) <= {"__init__.py"}, importers


def test_the_ranges_users_see(vb, empty_scene):
    """The choice made for each: the cap is Direct3D's 1..4, Select Over Limit counts up to 32, Build
    Palette and the palette size take 0 for the profile's own; the panel's settings hold what they did."""

    def bounds(idname, prop):
        rna = getattr(bpy.ops.vblend, idname).get_rna_type().properties[prop]
        return rna.hard_min, rna.hard_max, rna.default

    assert bounds("limit_influences", "max_influences") == (1, 4, 4)
    assert bounds("select_over_limit", "max_influences") == (1, 32, 4)
    assert bounds("build_palette", "max_influences") == (0, 4, 0)
    assert bounds("build_palette", "palette_size") == (0, 256, 0)
    assert bounds("select_over_palette", "palette_size") == (0, 256, 0)
    settings = empty_scene.vblend.bl_rna.properties
    assert (settings["max_influences"].hard_min, settings["max_influences"].hard_max) == (1, 4)
    assert (settings["palette_size"].hard_min, settings["palette_size"].hard_max, settings["palette_size"].default) == (
        1, 256, 58
    )
    for idname in ("verify", "limit_influences", "bake_shape_keys"):
        props = getattr(bpy.ops.vblend, idname).get_rna_type().properties
        assert props["use_action_range"].default is True and props["frame_step"].hard_min == 1
    for idname in ("verify", "limit_influences", "restore_influences", "build_palette"):
        prop = getattr(bpy.ops.vblend, idname).get_rna_type().properties["report_path"]
        assert prop.subtype == "FILE_PATH" and prop.is_skip_save


def test_the_engine_boundary_uses_the_same_check(vb, tube):
    """A Python caller past bpy's clamping (capping_steps) meets the declaration's check, naming the setting."""
    obj, _arm = tube
    steps = vb.operators.verbs.influences.capping_steps(obj, bpy.context.scene, 9, "DROP_LOWEST", "NONE", None)
    with pytest.raises(vb.operators.verbs.options.OptionValueError, match=r"max_influences\): 9 is outside 1\.\.4"):
        vb.operators.jobs.run_steps(steps)


# --- The report's settings, on the real verbs -------------------------------------------------------


def test_the_operators_report_echoes_its_settings(vb, tube, tmp_path):
    path = tmp_path / "limit.json"
    assert bpy.ops.vblend.limit_influences(
        max_influences=2, method="DROP_LOWEST", frame_start=1, frame_end=5, report_path=str(path)
    ) == {"FINISHED"}
    report = json.loads(path.read_text())
    validate_report(report)
    assert report["settings"] == {
        "max_influences": 2,
        "method": "DROP_LOWEST",
        "quantize": "NONE",
        "frames": {"action_range": False, "start": 1, "end": 5, "step": 1},
        "tolerance": None,
        "compare_methods": False,
        "write_heatmap": True,
        "use_envelopes_as_weights": False,
    }


def test_the_cli_lines_echo_the_settings_of_each_verb(vb, tmp_path):
    blend = _saved_tube(vb, tmp_path / "tube.blend")
    lines = tmp_path / "lines.jsonl"
    argv = ["verify,palette", "--frames", "1:4", "--tolerance", "0.01", "--profile", "CUSTOM", "--palette-size", "8"]
    assert vb.operators.cli.main([*argv, "--json", str(lines), str(blend)]) == 0
    (line,) = [json.loads(row) for row in lines.read_text().splitlines()]
    verify, palette = (step["objects"][0]["settings"] for step in line["steps"])
    assert verify == {
        "frames": {"action_range": False, "start": 1, "end": 4, "step": 1}, "tolerance": 0.01, "write_heatmap": False
    }
    assert palette == {
        "profile": "CUSTOM", "palette_size": 8, "fit_faces": False, "blend_normals": False, "max_influences": 0,
        "show_colors": False,
    }


# --- The generated docs -----------------------------------------------------------------------------


def test_the_option_tables_and_the_schemas_settings_are_up_to_date(vb):
    """docs/options.md and each verb schema's settings are what tools/options_doc.py makes of the declarations."""
    doc = _options_doc()
    assert doc.stale(vb) == [], "run python tools/options_doc.py"
    text = (REPO_ROOT / "docs" / "options.md").read_text()
    assert "| `max_influences` | `--max-influences` | `max_influences` | int | 1..4 | `4` |" in text
    assert "| `palette_size` | `--palette-size` | `palette_size` | int | 0..256 (0: the profile's own) | `0` |" in text
