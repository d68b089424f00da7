"""An export format brings its own options (operators/verbs/formats/, ``ExportFormat.options``).

A throwaway format is ONE module in a temporary folder that declares its own setting, ``--vbpad-padding``
(an int 1..9, default 2), besides its writer; it is registered through `formats.register` and nothing
else changes. The setting must then be the export operator's property (its range Blender's), a CLI flag
with its ``--help`` line and its range check (exit 2 naming the flag, nothing written; ``--jobs 2``
alike), the value its ``write`` gets, an entry of the report's ``settings`` and a row of docs/options.md;
unregistering the format takes all of it away again. The built-in formats' options are the same
declarations as before, now in their formats' modules.
"""

import dataclasses
import importlib.util
import re
from pathlib import Path

import bpy
import pytest
from cli_lines import read_lines
from scene_tools import make_active

REPO_ROOT = Path(__file__).resolve().parents[3]

PLUGIN = '''"""A throwaway export format with a setting of its own: the mesh's vertex count after N spaces."""

import importlib

formats = importlib.import_module("{package}.operators.verbs.formats")
options = importlib.import_module("{package}.operators.verbs.options")
files = importlib.import_module("{package}.operators.files")

PADDING = options.Option(
    "vbpad_padding", "int", "Padding", "Spaces before the vertex count", default=2, min=1, max=9, units="spaces",
)
SEEN = []  # the padding each write got


def write(target):
    padding = target.values.vbpad_padding
    SEEN.append(padding)
    count = len(target.obj.data.vertices)

    def produce(temp):
        with open(temp, "w", encoding="utf-8") as handle:
            handle.write(" " * padding + f"{{count}}\\n")

    files.write_via(target.filepath, produce, suffix=".vbpad", overwrite=target.overwrite)
    return {{"vertices": count}}


FORMAT = formats.ExportFormat(
    name="VBPAD",
    label="Padded vertex count (.vbpad)",
    description="The mesh's vertex count after some spaces",
    suffixes=(".vbpad",),
    write=write,
    options=(PADDING,),
)
'''


def _load_plugin(vb, folder: Path):
    folder.mkdir(exist_ok=True)
    path = folder / "vbpad_format.py"
    path.write_text(PLUGIN.format(package=vb.__name__), encoding="utf-8")
    spec = importlib.util.spec_from_file_location("vbpad_format", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def plugin(vb, tmp_path):
    """The throwaway format's module, registered; unregistered after."""
    module = _load_plugin(vb, tmp_path / "plugin")
    formats = vb.operators.verbs.formats
    formats.register(module.FORMAT)
    try:
        yield module
    finally:
        formats.unregister("VBPAD")


def _saved_tube(vb, path: Path) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def _export_properties() -> dict:
    return {p.identifier: p for p in bpy.ops.vblend.export_frames.get_rna_type().properties}


def _options_doc():
    spec = importlib.util.spec_from_file_location("options_doc", REPO_ROOT / "tools" / "options_doc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_format_s_option_is_the_export_operator_s_property(vb, plugin, tube, tmp_path):
    prop = _export_properties()["vbpad_padding"]
    assert (prop.type, prop.name, prop.default, prop.hard_min, prop.hard_max) == ("INT", "Padding", 2, 1, 9)
    assert prop.description == "Spaces before the vertex count"
    obj, _arm = tube
    make_active(obj)
    count = len(obj.data.vertices)
    target = tmp_path / "tube.vbpad"
    assert bpy.ops.vblend.export_frames(filepath=str(target), format="VBPAD", vbpad_padding=5) == {"FINISHED"}
    assert target.read_text(encoding="utf-8") == " " * 5 + f"{count}\n"
    # Blender clamps a property to its range, as for every option of the operator: the declared 1..9.
    again = tmp_path / "again.vbpad"
    assert bpy.ops.vblend.export_frames(filepath=str(again), format="VBPAD", vbpad_padding=12) == {"FINISHED"}
    assert plugin.SEEN == [5, 9]
    # Not given: the declared default.
    default = tmp_path / "default.vbpad"
    assert bpy.ops.vblend.export_frames(filepath=str(default), format="VBPAD") == {"FINISHED"}
    assert plugin.SEEN[-1] == 2 and default.read_text(encoding="utf-8") == f"  {count}\n"


def test_a_format_s_option_reaches_its_write_and_the_report(vb, plugin, tube, tmp_path):
    obj, _arm = tube
    verbs = vb.operators.verbs.registry
    export = verbs.VERBS["export_frames"]
    target = tmp_path / "tube.vbpad"
    values = verbs.operator_values(export, filepath=str(target), format="VBPAD", vbpad_padding=7)
    _plan, report = export.run(obj, bpy.context.scene, values)
    assert plugin.SEEN == [7]
    assert report["settings"]["vbpad_padding"] == 7
    # The built-in formats' settings are echoed as before, beside it.
    assert report["settings"]["max_targets"] == 0 and report["settings"]["vat_precision"] == "UINT16"
    assert report["settings"]["quantize"] == "NONE" and report["settings"]["overwrite"] is False


def test_a_script_s_value_out_of_the_format_s_range_is_refused_naming_it(vb, plugin, tube, tmp_path):
    """A script's namespace skips Blender's clamping and argparse: the export's plan meets the declaration's check."""
    obj, _arm = tube
    verbs = vb.operators.verbs.registry
    export = verbs.VERBS["export_frames"]
    target = tmp_path / "tube.vbpad"
    for value in (0, 12):
        values = verbs.operator_values(export, filepath=str(target), format="VBPAD", vbpad_padding=value)
        with pytest.raises(
            vb.operators.verbs.options.OptionValueError,
            match=rf"^Padding \(vbpad_padding\): {value} is outside 1\.\.9 \(Spaces before the vertex count\)\.$",
        ):
            export.run(obj, bpy.context.scene, values)
    assert plugin.SEEN == [] and not target.exists()


def test_a_format_s_option_is_a_cli_flag_with_help_and_its_range(vb, plugin, tmp_path, capsys):
    cli = vb.operators.cli
    assert cli.main(["export", "--help"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"--vbpad-padding N\s+spaces before the vertex count \(default: 2\)", out), out
    blend = _saved_tube(vb, tmp_path / "tube.blend")
    output = tmp_path / "out" / "{stem}.vbpad"
    output.parent.mkdir()
    # Out of range, or not a number: a usage error naming the flag before any file loads, with --jobs 2 alike.
    for jobs in ([], ["--jobs", "2"]):
        for value, message in (
            ("0", "argument --vbpad-padding: 0 is outside 1..9 (Spaces before the vertex count)"),
            ("10", "argument --vbpad-padding: 10 is outside 1..9 (Spaces before the vertex count)"),
            ("two", "argument --vbpad-padding: must be a whole number, got 'two'"),
        ):
            code = cli.main(["export", "--vbpad-padding", value, "--output", str(output), *jobs, str(blend)])
            err = capsys.readouterr().err
            assert code == 2 and err.startswith("usage: vblend export"), err
            assert message in err, err
    assert plugin.SEEN == [] and list(output.parent.iterdir()) == []
    # A good value reaches the write and the line's report.
    lines_path = tmp_path / "lines.jsonl"
    code = cli.main(["export", "--vbpad-padding", "4", "--output", str(output), "--json", str(lines_path), str(blend)])
    assert code == 0, capsys.readouterr().err
    (line,) = read_lines(lines_path)
    lines_path.unlink()  # the export schema knows the built-in formats' settings only (the suite validates its files)
    (entry,) = line["objects"]
    written = tmp_path / "out" / "tube.vbpad"
    assert entry["format"] == "VBPAD" and entry["settings"]["vbpad_padding"] == 4
    assert plugin.SEEN == [4] and written.read_text(encoding="utf-8").startswith("    ")
    # Not given: the declared default.
    code = cli.main(["export", "--overwrite", "--output", str(output), str(blend)])
    assert code == 0 and plugin.SEEN == [4, 2], capsys.readouterr().err


def test_a_format_s_option_is_in_the_options_doc_under_its_format(vb, plugin):
    text = _options_doc().render_options_md(vb)
    table = text.split("### format `VBPAD`\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert table[2:] == [
        "| `vbpad_padding` | `--vbpad-padding` | `vbpad_padding` | int | 1..9 | `2` | spaces | Spaces before the vertex count |"
    ]
    schema = _options_doc().settings_schema(vb.operators.verbs.registry.VERBS["export_frames"])
    assert schema["properties"]["vbpad_padding"] == {
        "type": "integer", "description": "Spaces before the vertex count (spaces)", "minimum": 1, "maximum": 9
    }


def test_unregistering_the_format_removes_its_option(vb, tmp_path, capsys):
    formats, verbs = vb.operators.verbs.formats, vb.operators.verbs.registry
    module = _load_plugin(vb, tmp_path / "plugin")
    before = set(_export_properties())
    formats.register(module.FORMAT)
    assert set(_export_properties()) == before | {"vbpad_padding"}
    formats.unregister("VBPAD")
    assert set(_export_properties()) == before
    export = verbs.VERBS["export_frames"]
    assert "vbpad_padding" not in [option.name for option in export.options]
    assert "vbpad_padding" not in verbs.settings_echo("export_frames", verbs.operator_values(export))
    assert "VBPAD" not in _options_doc().render_options_md(vb)
    cli = vb.operators.cli
    assert cli.main(["export", "--help"]) == 0
    assert "--vbpad-padding" not in capsys.readouterr().out
    code = cli.main(["export", "--vbpad-padding", "3", "--output", str(tmp_path / "x.glb"), "x.blend"])
    assert code == 2 and "unrecognized arguments: --vbpad-padding" in capsys.readouterr().err
    # Registered again, it is back (the operator is registered again each time).
    formats.register(module.FORMAT)
    try:
        assert _export_properties()["vbpad_padding"].hard_max == 9
    finally:
        formats.unregister("VBPAD")


def _probe(formats, **fields):
    declared = {"name": "PROBE", "label": "Probe", "description": "", "suffixes": (".probe",), "write": lambda t: {}}
    return formats.ExportFormat(**(declared | fields))


@pytest.mark.parametrize(
    ("option", "taken"),
    [
        # Another format's option of that name (GLB's max_targets), not the same declaration.
        (dict(name="max_targets"), "'max_targets', which the GLB format declares already"),
        # Another format's flag under another name.
        (dict(name="probe_size", flag="--vat-max-size"), "'--vat-max-size', which the VAT format declares already"),
        # The export verb's own options and its operator's own properties.
        (dict(name="overwrite"), "'overwrite', which the export verb declares already"),
        (dict(name="probe_out", flag="--output"), "'--output', which the export verb declares already"),
        (dict(name="filepath"), "'filepath', which the export verb declares already"),
        (dict(name="check_existing"), "'check_existing', which the export verb declares already"),
        (dict(name="format"), "'format', which the export verb declares already"),
    ],
)
def test_an_option_name_or_flag_already_taken_is_refused_at_registration(vb, option, taken):
    formats, options = vb.operators.verbs.formats, vb.operators.verbs.options
    clash = options.Option(**({"kind": "int", "label": "Clash", "help": "a clash", "default": 1} | option))
    before = set(_export_properties())
    with pytest.raises(ValueError, match=re.escape(f"export format 'PROBE': option '{clash.name}' takes {taken}")):
        formats.register(_probe(formats, options=(clash,)))
    assert formats.names() == ["GLB", "NPZ", "SKINNED", "VAT"] and set(_export_properties()) == before


def test_two_options_of_one_format_with_one_name_are_refused(vb):
    formats, options = vb.operators.verbs.formats, vb.operators.verbs.options
    first = options.Option("probe_level", "int", "Level", "a level", default=1)
    second = options.Option("probe_level", "bool", "Level", "another level", default=False)
    with pytest.raises(ValueError, match="option 'probe_level' takes 'probe_level', which the PROBE format's own"):
        formats.register(_probe(formats, options=(first, second)))
    assert "PROBE" not in formats.names()


def test_the_same_option_shared_on_purpose_is_one_option(vb, tmp_path, capsys):
    """A format of the GLB family may take GLB's own declaration: one property, one flag, one setting, under GLB."""
    formats, verbs = vb.operators.verbs.formats, vb.operators.verbs.registry
    shared = formats.get("GLB").options[0]
    assert shared.name == "max_targets"
    formats.register(_probe(formats, options=(shared,)))
    try:
        names = [option.name for option in verbs.VERBS["export_frames"].options]
        assert names.count("max_targets") == 1
        groups = dict(verbs.VERBS["export_frames"].options.groups())
        assert groups["format `PROBE`"] == () and shared in groups["format `GLB`"]
        assert vb.operators.cli.main(["export", "--help"]) == 0
        assert capsys.readouterr().out.count("--max-targets N ") == 1
        assert _export_properties()["max_targets"].hard_max == 1_000_000
    finally:
        formats.unregister("PROBE")
    # GLB still declares it.
    assert "max_targets" in _export_properties()


def test_the_built_in_formats_declare_their_options(vb):
    formats, verbs = vb.operators.verbs.formats, vb.operators.verbs.registry
    declared = {name: [option.name for option in fmt.options] for name, fmt in formats.registered().items()}
    assert declared == {
        "GLB": ["max_targets", "quantize_morphs", "clip_frames"],
        "NPZ": ["npz_precision"],
        "SKINNED": ["quantize"],
        "VAT": ["vat_max_size", "vat_precision"],
    }
    export = verbs.VERBS["export_frames"]
    assert [option.name for option in export.options.own] == ["output", "format", "overwrite"]
    assert [option.name for option in export.options] == [
        "output", "format", "overwrite", *(name for names in declared.values() for name in names)
    ]


def test_a_vat_set_file_in_the_way_is_refused_before_the_mesh_s_refusals(vb, tube, tmp_path):
    """VAT's writer checks the set's files once (export_vat.require_set_writable), still before the bake is asked for."""
    obj, _arm = tube  # not baked
    verbs = vb.operators.verbs.registry
    export = verbs.VERBS["export_frames"]
    target = tmp_path / "tube.glb"
    normal = tmp_path / "tube.vat-normal.png"
    normal.write_bytes(b"not vblend's")
    values = verbs.operator_values(export, filepath=str(target), format="VAT")
    with pytest.raises(vb.vblend_addon.errors.OutputPathError, match=r"\(the VAT normal file of '.*tube\.glb'\) already exists"):
        export.run(obj, bpy.context.scene, values)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tube.vat-normal.png"]
    assert normal.read_bytes() == b"not vblend's"
    # Out of the way, the mesh's own refusal comes next.
    normal.unlink()
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match="has no baked frames"):
        export.run(obj, bpy.context.scene, values)
    assert list(tmp_path.iterdir()) == []


def _output_help(verbs) -> str:
    (output,) = [option for option in verbs.VERBS["export_frames"].options if option.name == "output"]
    return output.help


def test_the_output_help_names_the_registry_s_formats(vb, plugin):
    """--output's help says which suffix picks which format and which formats --format alone chooses, from the registry."""
    formats, verbs = vb.operators.verbs.formats, vb.operators.verbs.registry
    assert _output_help(verbs) == (
        "file to write, repeat for several; may contain {stem} (the input's name), {object} and {action} (a file per "
        "action or NLA strip, GLB and NPZ); the format follows the suffix (.glb: GLB, .npz: NPZ, .vbpad: VBPAD) unless "
        "--format says it (SKINNED and VAT write .glb too)"
    )
    formats.register(_probe(formats, name="PROBE", by_suffix=False, by_action=True, suffixes=(".probe", ".glb")))
    try:
        assert _output_help(verbs).endswith(
            "(a file per action or NLA strip, GLB, NPZ and PROBE); the format follows the suffix (.glb: GLB, .npz: NPZ, "
            ".vbpad: VBPAD) unless --format says it (SKINNED and VAT write .glb too; PROBE writes .probe or .glb too)"
        )
    finally:
        formats.unregister("PROBE")
    formats.register(_probe(formats, name="PROBE", by_suffix=False))
    try:
        assert _output_help(verbs).endswith("(SKINNED and VAT write .glb too; PROBE writes .probe)")
    finally:
        formats.unregister("PROBE")


def test_an_option_s_properties_are_taken_too(vb):
    """A START:END[:STEP] option makes four properties (use_action_range, frame_start, ...): no other format's option takes one."""
    formats, options = vb.operators.verbs.formats, vb.operators.verbs.options
    frames = options.Option("probe_frames", "frames", "Probe Frames", "the frames to write")
    formats.register(_probe(formats, options=(frames,)))
    try:
        assert "frame_start" in _export_properties()
        start = options.Option("frame_start", "int", "Start", "a start", default=1)
        with pytest.raises(ValueError, match="option 'frame_start' takes 'frame_start', which the PROBE format declares"):
            formats.register(_probe(formats, name="PROBE_TWO", options=(start,)))
    finally:
        formats.unregister("PROBE")
    assert "frame_start" not in _export_properties()


def test_a_format_option_taking_a_flag_of_the_command_line_is_a_clear_error(vb, tmp_path, capsys):
    """The formats cannot see the command line's own flags (the CLI is the layer above): a plug-in's option
    spelled ``--jobs`` is registered, and the command line names the clash instead of argparse's traceback."""
    options = vb.operators.verbs.options
    formats = vb.operators.verbs.formats
    module = _load_plugin(vb, tmp_path / "plugin")
    clashing = options.Option("vbpad_jobs", "int", "Jobs", "A flag the command line has", default=1, min=1, max=4,
                              flag="--jobs")
    formats.register(dataclasses.replace(module.FORMAT, options=(clashing,)))
    try:
        code = vb.operators.cli.main(["export", "--output", str(tmp_path / "x.vbpad"), "x.blend"])
    finally:
        formats.unregister("VBPAD")
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert "'export' cannot run: argument --jobs: conflicting option string: --jobs" in err
    assert vb.operators.cli.main(["export", "--help"]) == 0  # unregistered: the command line is whole again
