"""Export formats as plug-ins (operators/verbs/formats/): one module and one registration make a format.

A throwaway format is written as ONE module in a temporary folder, imported, and registered
through `formats.register`; nothing else changes. It must then be a choice of the operator's
Format enum, of the CLI's --format, be picked by its suffix, appear in File > Export, satisfy the
export's poll by its own prerequisites (none), and write its file with its report fields, from
Python (bpy.ops.vblend.export_frames) and from the command line.
"""

import importlib.util
import json
from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest
from cli_lines import read_lines
from scene_tools import make_active

PLUGIN = '''"""A throwaway export format: the mesh's name and vertex count as one line of text."""

import importlib

formats = importlib.import_module("{package}.operators.verbs.formats")
files = importlib.import_module("{package}.operators.files")


def write(target):
    obj = target.obj
    count = len(obj.data.vertices)

    def produce(temp):
        with open(temp, "w", encoding="utf-8") as handle:
            handle.write(f"{{obj.name}} {{count}}\\n")

    files.write_via(target.filepath, produce, suffix=".vbtxt", overwrite=target.overwrite)
    return {{"vertices": count}}


FORMAT = formats.ExportFormat(
    name="VBTXT",
    label="Vertex count (.vbtxt)",
    description="The mesh's name and vertex count",
    suffixes=(".vbtxt",),
    write=write,
    menu="Vertex Count (test plug-in)",
)
'''


@pytest.fixture
def plugin(vb, tmp_path):
    """The throwaway format's module, written to a folder of its own and registered; unregistered after."""
    folder = tmp_path / "plugin"
    folder.mkdir()
    path = folder / "vbtxt_format.py"
    path.write_text(PLUGIN.format(package=vb.__name__), encoding="utf-8")
    spec = importlib.util.spec_from_file_location("vbtxt_format", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    formats = vb.operators.verbs.formats
    formats.register(module.FORMAT)
    yield module
    formats.unregister("VBTXT")


def saved_tube(vb, path: Path) -> Path:
    bpy.ops.wm.read_homefile(use_empty=True)
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def test_the_built_in_formats_are_the_registry_s(vb):
    formats = vb.operators.verbs.formats
    assert formats.names() == ["GLB", "NPZ", "SKINNED", "VAT"]
    items = bpy.ops.vblend.export_frames.get_rna_type().properties["format"].enum_items
    assert [(i.identifier, i.name) for i in items] == [
        ("GLB", "glTF Binary (.glb)"), ("NPZ", "NumPy archive (.npz)"), ("SKINNED", "Skinned glTF (.glb)"),
        ("VAT", "Vertex animation textures (.glb + textures)"),
    ]
    # .glb is GLB's by suffix; SKINNED only by name; no suffix: the first format.
    assert [formats.for_output(p, None).name for p in ("a.glb", "a.NPZ", "a.bin")] == ["GLB", "NPZ", "GLB"]
    assert formats.for_output("a.glb", "SKINNED").name == "SKINNED"
    assert formats.menu_entries() == [
        ("Pre-skinned Frames (vblend)", None), ("Skinned glTF by Palette (vblend)", "SKINNED"),
        ("Vertex Animation Textures (vblend)", "VAT"),
    ]


def test_a_format_from_one_module_exports_from_python(vb, plugin, tube, tmp_path):
    obj, _arm = tube
    make_active(obj)
    count = len(obj.data.vertices)
    # A choice of the operator's Format enum (a dynamic enum: registered after the operator).
    items = bpy.ops.vblend.export_frames.get_rna_type().properties["format"].enum_items
    assert "VBTXT" in [item.identifier for item in items]
    # The tube has no bake and no stream: the export's poll passes because this format needs neither.
    target = tmp_path / "tube.vbtxt"
    assert bpy.ops.vblend.export_frames(filepath=str(target), format="VBTXT") == {"FINISHED"}
    assert target.read_text(encoding="utf-8") == f"Tube {count}\n"
    # The report, through the verb's one entry point (what the operator and the CLI run).
    verbs = vb.operators.verbs.registry
    export = verbs.VERBS["export_frames"]
    second = tmp_path / "second.vbtxt"
    _plan, report = export.run(obj, bpy.context.scene, verbs.operator_values(export, filepath=str(second), format="VBTXT"))
    settings = report.pop("settings")  # the export verb's options as given (operators/verbs/options.py)
    assert settings["overwrite"] is False
    assert report == {"output": str(second), "format": "VBTXT", "bytes": second.stat().st_size, "vertices": count}
    assert vb.operators.verbs.export._summary(obj, report) == (
        f"Exported 'Tube' to '{second}' (VBTXT, {second.stat().st_size / 1e6:.2f} MB)."
    )
    # Its suffix is the one the file browser gives, and its files show in the browser's filter.
    cls = vb.operators.verbs.export.VBLEND_OT_export_frames
    assert cls.filename_ext.fget(SimpleNamespace(format="VBTXT")) == ".vbtxt"
    assert "*.vbtxt" in vb.operators.verbs.formats.filter_glob().split(";")
    # A wrong suffix is refused as for the built-in formats; nothing written.
    with pytest.raises(RuntimeError, match=r"does not end in \.vbtxt, the suffix of the VBTXT format"):
        bpy.ops.vblend.export_frames(filepath=str(tmp_path / "tube.glb"), format="VBTXT")
    assert not (tmp_path / "tube.glb").exists()


def test_a_format_from_one_module_is_in_file_export(vb, plugin):
    class Layout:
        def __init__(self):
            self.entries = []

        def operator(self, idname, text=""):
            self.entries.append((idname, text, SimpleNamespace()))
            return self.entries[-1][2]

    menu = SimpleNamespace(layout=Layout())
    vb.operators.verbs.export._export_menu_entry(menu, bpy.context)
    texts = [(text, getattr(props, "format", None)) for _idname, text, props in menu.layout.entries]
    assert texts == [
        ("Pre-skinned Frames (vblend)", None),
        ("Skinned glTF by Palette (vblend)", "SKINNED"),
        ("Vertex Animation Textures (vblend)", "VAT"),
        ("Vertex Count (test plug-in)", "VBTXT"),
    ]


def test_a_format_from_one_module_exports_from_the_cli(vb, plugin, tmp_path, capsys):
    cli = vb.operators.cli
    blend = saved_tube(vb, tmp_path / "tube.blend")
    assert cli.main(["export", "--help"]) == 0
    assert "--format {GLB,NPZ,SKINNED,VAT,VBTXT}" in capsys.readouterr().out
    lines_path = tmp_path / "lines.jsonl"
    # By its suffix, and by --format.
    for extra, name in (([], "{stem}.vbtxt"), (["--format", "VBTXT"], "{stem}_named.vbtxt")):
        output = tmp_path / "out" / name
        output.parent.mkdir(exist_ok=True)
        code = cli.main(["export", *extra, "--output", str(output), "--json", str(lines_path), str(blend)])
        assert code == 0, capsys.readouterr().err
        (line,) = read_lines(lines_path)
        lines_path.unlink()
        (entry,) = line["objects"]
        written = tmp_path / "out" / name.replace("{stem}", "tube")
        assert entry["output"] == str(written) and entry["format"] == "VBTXT" and entry["passed"]
        assert entry["bytes"] == written.stat().st_size and entry["vertices"] == int(written.read_text().split()[1])
        assert written.read_text(encoding="utf-8").startswith("Tube ")
        assert json.loads(json.dumps(entry)) == entry
    # A suffix that is not the format's: a usage error before any file loads.
    code = cli.main(["export", "--format", "VBTXT", "--output", str(tmp_path / "x.glb"), str(blend)])
    assert code == 2 and "does not end in .vbtxt, the suffix of VBTXT" in capsys.readouterr().err


def test_an_unregistered_format_is_no_choice_any_more(vb, tmp_path, capsys):
    formats = vb.operators.verbs.formats
    module = SimpleNamespace(FORMAT=formats.ExportFormat("GONE", "Gone", "", (".gone",), write=lambda target: {}))
    formats.register(module.FORMAT)
    formats.unregister("GONE")
    assert "GONE" not in formats.names()
    assert "GONE" not in [i.identifier for i in bpy.ops.vblend.export_frames.get_rna_type().properties["format"].enum_items]
    code = vb.operators.cli.main(["export", "--format", "GONE", "--output", str(tmp_path / "x.gone"), "x.blend"])
    assert code == 2 and "invalid choice: 'GONE'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"name": "GLB"}, "registered already"),
        ({"name": "lower"}, "upper-case identifier"),
        ({"suffixes": ("txt",)}, "start with '.'"),
        ({"suffixes": (".TXT",)}, "lower case"),
        ({"needs": ("rig",)}, "unknown prerequisite"),
    ],
)
def test_a_malformed_format_is_refused_at_registration(vb, fields, message):
    formats = vb.operators.verbs.formats
    declared = {"name": "PROBE", "label": "Probe", "description": "", "suffixes": (".probe",), "write": lambda t: {}}
    with pytest.raises(ValueError, match=message):
        formats.register(formats.ExportFormat(**(declared | fields)))
    assert formats.names() == ["GLB", "NPZ", "SKINNED", "VAT"]


def test_a_format_s_prerequisites_grey_the_button_with_what_to_run(vb, tube):
    obj, _arm = tube
    make_active(obj)
    formats = vb.operators.verbs.formats
    # Built-in only: the tube has no bake and no stream.
    assert formats.missing_prerequisites(obj) == (
        "has no baked frames (vblend_#### shape keys): bake it first (or Limit Influences, for the SKINNED format)"
    )
    assert not bpy.ops.vblend.export_frames.poll()
    formats.register(formats.ExportFormat("NEEDSPAL", "Palette", "", (".pal",), write=lambda t: {}, needs=("palette",)))
    try:
        assert formats.missing_prerequisites(obj).endswith(
            "(or Limit Influences, for the SKINNED format) (or Build Palette, for the NEEDSPAL format)"
        )
        assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4", fit_faces=True) == {"FINISHED"}
        assert formats.missing_prerequisites(obj) is None and bpy.ops.vblend.export_frames.poll()
    finally:
        formats.unregister("NEEDSPAL")
