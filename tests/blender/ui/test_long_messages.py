"""Poll messages and reports with a studio's long paths: what to do comes first and is never cut (issue 27).

bpy.ops keeps 200 bytes of a poll message ("Operator bpy.ops.%.200s.poll()
%.200s", bpy_operator.cc, 4.2 to 5.0), cutting mid-character too: the
library refusal with a 110-character path lost "make it local". Each message
here names a path of 200 characters (ASCII, and Cyrillic: 2 bytes a
character); vblend's message must fit in 199 bytes of UTF-8 with the
instruction whole, and Blender must hand it back uncut (the RuntimeError a
script gets holds it whole). The command line keeps its paths whole.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
import pytest
from cli_lines import read_lines
from scene_tools import link_tube_from_a_library, make_active, refusal_of

TUBE_RIG = {"bone_count": 3, "max_influences": 3}
PATH_CHARACTERS = 200
WRITERS = ["limit_influences", "restore_influences", "select_over_limit", "select_over_palette", "build_palette", "bake_shape_keys"]
EVERY_OPERATOR = ["verify", *WRITERS, "export_frames", "refresh_facts"]
# Folder names: ASCII, and Cyrillic (2 bytes a character in UTF-8).
LETTERS = {"ascii": "studio_assets_", "cyrillic": "проект_"}


def long_path(base: Path, letters: str, name: str = "lib.blend", total: int = PATH_CHARACTERS) -> Path:
    """A path of ``total`` characters below ``base`` ending in ``name``: folders of at most 60 characters, made."""
    folders: list[str] = []
    need = total - len(str(base)) - len(name) - 1
    while need > 0:
        size = min(60, need - 1) if need > 61 else need - 1
        if size <= 0:  # one character left: lengthen the file name instead
            name = "x" + name
            break
        folders.append((letters * 60)[:size])
        need -= size + 1
    path = base.joinpath(*folders, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert len(str(path)) == total, (len(str(path)), path)
    return path


def utf8(text: str) -> int:
    return len(text.encode("utf-8"))


def poll_message(verb: str) -> str:
    """The message a script gets from a refused poll, which is the one under the grey button."""
    operator = getattr(bpy.ops.vblend, verb)
    assert not operator.poll()
    with pytest.raises(RuntimeError) as caught:
        operator()
    return refusal_of(caught.value)


def error_report(operator, **options) -> str:
    with pytest.raises(RuntimeError) as caught:
        operator(**options)
    return refusal_of(caught.value)


def assert_shortened(message: str, path: Path, limit: int | None = 199) -> None:
    """The path in the message keeps its start and its file name; the message is whole UTF-8, in ``limit`` bytes."""
    assert "\ufffd" not in message, message  # no character cut in two
    if limit is not None:
        assert utf8(message) <= limit, (utf8(message), message)
    assert str(path) not in message
    assert f"/.../{path.name}'" in message and f"'{str(path)[:10]}" in message, message


def capped_and_baked(obj):
    make_active(obj)
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=2) == {"FINISHED"}


# --- Poll messages ---------------------------------------------------------------------------------


@pytest.mark.parametrize("letters", list(LETTERS))
@pytest.mark.parametrize("verb", WRITERS)
def test_linked_data_refusal_with_a_200_character_library_path(vb, tube, tmp_path, verb, letters):
    capped_and_baked(tube[0])
    path = long_path(tmp_path, LETTERS[letters])
    link_tube_from_a_library(path)
    message = poll_message(verb)
    assert message.startswith("Make 'Tube' local first: it is linked from '"), message
    assert message.endswith("', so edits would be lost on save."), message
    assert_shortened(message, path)


@pytest.mark.parametrize("letters", list(LETTERS))
@pytest.mark.parametrize("verb", WRITERS)
def test_library_override_refusal_with_a_200_character_library_path(vb, tube, tmp_path, verb, letters):
    obj, arm = tube
    capped_and_baked(obj)
    collection = bpy.data.collections.new("Rig")
    bpy.context.scene.collection.children.link(collection)
    for o in (obj, arm):
        collection.objects.link(o)
        bpy.context.scene.collection.objects.unlink(o)
    path = long_path(tmp_path, LETTERS[letters])
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(path), link=True) as (_src, dst):
        dst.collections = ["Rig"]
    bpy.context.scene.collection.children.link(dst.collections[0])
    dst.collections[0].override_hierarchy_create(bpy.context.scene, bpy.context.view_layer)
    overridden = next(o for o in bpy.data.objects if o.name == "Tube" and o.override_library is not None)
    overridden.data.override_create(remap_local_usages=True)
    make_active(overridden)
    message = poll_message(verb)
    assert message.startswith("Make mesh 'Tube' of 'Tube' local first: it is a library override of '"), message
    assert message.endswith("', so vblend's edits to it would be lost on reload."), message
    assert_shortened(message, path)


def test_a_poll_message_with_a_long_name_keeps_its_instruction(vb, tube):
    """Names may take 255 bytes from Blender 4.3: the name is shortened in the middle, between characters."""
    obj, _arm = tube
    obj.name = "Рука_" * 60  # Blender keeps what fits its name limit (63 bytes on 4.2, 255 from 4.3)
    make_active(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        for verb in ["verify", *WRITERS[:1], "build_palette", "bake_shape_keys", "export_frames", "refresh_facts"]:
            message = poll_message(verb)
            assert "\ufffd" not in message and utf8(message) <= 199, message
            assert message.startswith(f"Mesh '{obj.name[:10]}") and f"{obj.name[-10:]}' is in Edit Mode" in message, message
            assert message.endswith("' is in Edit Mode: leave it first so its edits reach the mesh data."), message
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize("verb", EVERY_OPERATOR)
def test_every_poll_message_fits(vb, tube, verb):
    """Each poll refusal of a rigged scene (no object, not a mesh, no armature, no backup, no baked frames), long names."""
    obj, arm = tube
    obj.name, arm.name = "Körper_" * 40, "Скелет_" * 40  # cut by Blender to its name limit
    obj.modifiers.clear()
    for active in (None, arm, obj):
        make_active(active)
        operator = getattr(bpy.ops.vblend, verb)
        if operator.poll():
            continue
        message = poll_message(verb)
        assert "\ufffd" not in message and utf8(message) <= 199 and message.endswith((".", ")")), message


# --- Reports ---------------------------------------------------------------------------------------


def test_missing_library_report_puts_what_to_do_first_and_shortens_both_paths(vb, tmp_path):
    """A click on a mesh whose library file is gone: the report names the fix first, then the paths shortened."""
    folder = long_path(tmp_path, LETTERS["cyrillic"], name="main.blend", total=PATH_CHARACTERS).parent
    library = folder / "lib.blend"
    build = vb.operators.verbs.demo.build_tube_rig
    build(bpy.context.scene, bone_count=3, max_influences=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(library), link=True, relative=True) as (_src, dst):
        dst.objects = ["Tube", "TubeRig"]
    main = folder / "main.blend"
    for obj in dst.objects:
        bpy.context.scene.collection.objects.link(obj)
    bpy.ops.wm.save_as_mainfile(filepath=str(main))
    library.unlink()
    bpy.ops.wm.open_mainfile(filepath=str(main))
    make_active(bpy.data.objects["Tube"])
    for operator in (bpy.ops.vblend.verify, bpy.ops.vblend.limit_influences, bpy.ops.vblend.build_palette):
        message = error_report(operator)
        assert message.startswith("Put back the library file of object 'Tube' (or relink it with File > External Data"), message
        assert f"/.../{library.name}')" in message and str(library) not in message, message
        assert "\ufffd" not in message


def test_export_reports_with_a_200_character_output_path(vb, tube, tmp_path, capfd):
    obj, _arm = tube
    capped_and_baked(obj)
    target = long_path(tmp_path, LETTERS["cyrillic"], name="frames.npz")
    capfd.readouterr()
    assert bpy.ops.vblend.export_frames(filepath=str(target), format="NPZ") == {"FINISHED"}
    with np.load(target) as frames:  # written where asked: only the message is short
        assert frames["positions"].shape[0] == 2
    (said,) = [line for line in capfd.readouterr().out.splitlines() if "Exported" in line]
    assert_shortened(said.removeprefix("Info: "), target)
    message = error_report(bpy.ops.vblend.export_frames, filepath=str(target), format="NPZ")
    assert "turn on Overwrite" in message
    assert_shortened(message, target)


def test_report_path_refusal_with_a_200_character_path(vb, tube, tmp_path):
    obj, _arm = tube
    make_active(obj)
    target = long_path(tmp_path, LETTERS["ascii"], name="report.txt")
    message = error_report(bpy.ops.vblend.verify, report_path=str(target))
    assert message.endswith("does not end in .json: vblend writes reports only to .json files."), message
    assert_shortened(message, target)


def test_the_command_line_keeps_the_whole_path(vb, tube, tmp_path):
    """A shell or a script reading the JSON line needs the path itself."""
    obj, _arm = tube
    capped_and_baked(obj)
    path = long_path(tmp_path, LETTERS["cyrillic"])
    link_tube_from_a_library(path)
    main = tmp_path / "main.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(main), relative_remap=False)  # the library path stays absolute
    lines = tmp_path / "lines.jsonl"
    assert vb.operators.cli.main(["limit", "--object", "Tube", "--json", str(lines), str(main)]) == 2
    (line,) = read_lines(lines)
    assert line["error"] == f"Make 'Tube' local first: it is linked from '{path}', so edits would be lost on save."


# --- The shortening itself -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path, budget, expected",
    [
        ("/short/rig.blend", 60, "/short/rig.blend"),
        ("/studio/show/" + "a" * 80 + "/rig_v012.blend", 60, "/studio/show/.../rig_v012.blend"),
        ("/" + "é" * 100 + "/lib.blend", 60, "/.../lib.blend"),
        ("C:\\proj\\" + "d" * 100 + "\\lib.blend", 40, "C:\\proj\\...\\lib.blend"),
        ("//textures/" + "t" * 90 + "/skin.png", 40, "//textures/.../skin.png"),
    ],
)
def test_short_path_keeps_the_start_and_the_file_name(vb, path, budget, expected):
    assert vb.operators.common.short_path(path, budget) == expected


@pytest.mark.parametrize("character", ["a", "é", "漢", "😀"])
def test_short_path_cuts_between_characters_and_measures_bytes(vb, character):
    short_path = vb.operators.common.short_path
    name = character * 80 + ".blend"  # a file name too long by itself: its start and its extension
    for budget in range(40, 90):
        shortened = short_path(f"/{character * 50}/{name}", budget)
        assert utf8(shortened) <= budget and "\ufffd" not in shortened
        assert shortened.startswith("/.../" + character) and shortened.endswith(".blend"), shortened
