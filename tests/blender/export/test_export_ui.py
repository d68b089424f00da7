"""vblend.export_frames as Blender's own exporters are: ExportHelper, File > Export, the suffix following the format."""

import bpy
import pytest
from bpy_extras.io_utils import ExportHelper


def _properties():
    return bpy.ops.vblend.export_frames.get_rna_type().properties


def test_export_is_an_export_helper_with_its_hidden_settings(vb):
    cls = vb.operators.verbs.export.VBLEND_OT_export_frames
    assert issubclass(cls, ExportHelper)  # its invoke opens the file browser on every click
    props = _properties()
    assert props["check_existing"].default is True and props["check_existing"].is_hidden
    assert props["filter_glob"].is_hidden and set(props["filter_glob"].default.split(";")) == {"*.glb", "*.npz"}
    assert props["filepath"].subtype == "FILE_PATH"
    assert props["overwrite"].default is False  # the browser's warning does not replace a file by itself


@pytest.mark.parametrize(("fmt", "suffix"), [("GLB", ".glb"), ("NPZ", ".npz")])
def test_the_file_name_suffix_follows_the_format(vb, fmt, suffix):
    cls = vb.operators.verbs.export.VBLEND_OT_export_frames

    class Chosen:  # the one attribute the suffix reads
        format = fmt

    assert cls.filename_ext.fget(Chosen()) == suffix == vb.operators.verbs.export.FORMATS[fmt]


def test_file_export_menu_lists_pre_skinned_frames(vb):
    entry = vb.operators.verbs.export._export_menu_entry
    assert entry in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()


@pytest.mark.parametrize("last_path", ["", "/somewhere/last.glb"])
def test_invoke_opens_the_file_browser_even_when_a_path_is_set(vb, last_path):
    # Headless there is no window: the window manager is a stand-in that records what invoke asks of it.
    # A path restored from the last export must not make a click re-export to it without asking.
    cls = vb.operators.verbs.export.VBLEND_OT_export_frames
    browsers = []
    operator = type("Invoked", (), {"filepath": last_path, "format": "GLB", "filename_ext": ".glb"})()
    context = type("Context", (), {"window_manager": type("WM", (), {"fileselect_add": staticmethod(browsers.append)})(),
                                   "blend_data": bpy.data})()
    assert cls.invoke(operator, context, None) == {"RUNNING_MODAL"}
    assert browsers == [operator]
    # An unsaved file: ExportHelper names it Untitled (4.5+; 4.2 writes untitled).
    assert operator.filepath == last_path if last_path else operator.filepath.lower() == "untitled.glb"
