"""Issue 26, item 6: an untrusted glTF must not read local files outside its folder into the output.

A material image (or a buffer) whose URI is an absolute path, climbs out with
'..' (also percent-encoded or with backslashes), is a file: URI or a drive
letter, or goes through a symlink out of the folder, is refused by name
before the importer opens anything, exit 2, with one process and with
--jobs 2 alike; --allow-outside-uris imports it. data: URIs and files inside
the folder are fine.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import zlib
from pathlib import Path

import bpy
import pytest
from cli_lines import read_lines, validate_cli_line
from scene_tools import subprocess_env, vblend_command

SIMPLE = "khronos_simpleskin/SimpleSkin.gltf"


def png_bytes(rgb: tuple[int, int, int]) -> bytes:
    """A valid 1x1 RGB PNG (Blender loads it)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", 1, 1, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(bytes([0, *rgb]))) + chunk(b"IEND", b"")


def textured_simpleskin(rigs_dir: Path, image_uri: str) -> dict:
    """SimpleSkin (embedded buffers) with a material whose base colour image has ``image_uri``."""
    gltf = json.loads((rigs_dir / SIMPLE).read_text())
    gltf["images"] = [{"uri": image_uri}]
    gltf["textures"] = [{"source": 0}]
    gltf["materials"] = [{"name": "Skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    gltf["meshes"][0]["primitives"][0]["material"] = 0
    return gltf


def write_glb(path: Path, gltf: dict) -> Path:
    """A .glb holding ``gltf`` as its JSON chunk (its buffers stay data: URIs), no BIN chunk."""
    body = json.dumps(gltf).encode()
    body += b" " * (-len(body) % 4)
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + 8 + len(body)) + struct.pack("<I4s", len(body), b"JSON") + body)
    return path


@pytest.fixture
def layout(tmp_path):
    """tmp/private/secret.png (outside), tmp/assets/ (the glTF's folder) with tex/inside.png and a link out."""
    private = tmp_path / "private"
    private.mkdir()
    secret = private / "secret.png"
    secret.write_bytes(png_bytes((200, 10, 10)))
    secret.chmod(0o600)
    assets = tmp_path / "assets"
    (assets / "tex").mkdir(parents=True)
    (assets / "tex" / "inside.png").write_bytes(png_bytes((10, 200, 10)))
    (assets / "tex" / "link.png").symlink_to(secret)
    (tmp_path / "out").mkdir()
    return assets, secret


OUTSIDE = [
    ("absolute", lambda secret: str(secret)),
    ("dot-dot", lambda secret: "../private/secret.png"),
    ("dot-dot inside a path", lambda secret: "tex/../../private/secret.png"),
    ("percent-encoded dots", lambda secret: "%2e%2e/private/secret.png"),
    ("percent-encoded slash", lambda secret: "..%2Fprivate%2Fsecret.png"),
    ("percent-encoded absolute", lambda secret: "%2F" + str(secret).lstrip("/")),
    ("backslashes", lambda secret: "..\\private\\secret.png"),
    ("file URI", lambda secret: "file://" + str(secret)),
    ("drive letter", lambda secret: "C:/private/secret.png"),
    ("symlink out of the folder", lambda secret: "tex/link.png"),
]


@pytest.mark.parametrize("uri_of", [uri for _name, uri in OUTSIDE], ids=[name for name, _uri in OUTSIDE])
def test_an_image_uri_leaving_the_folder_is_refused_by_name(vb, cli, rigs_dir, layout, uri_of):
    assets, secret = layout
    uri = uri_of(secret)
    gltf = assets / "rig.gltf"
    gltf.write_text(json.dumps(textured_simpleskin(rigs_dir, uri)))
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError) as refused:
        cli.inputs.load_input(str(gltf))
    message = str(refused.value)
    assert f"Input '{gltf}'" in message and f"image 0 has URI '{uri}'" in message and "--allow-outside-uris" in message
    # Nothing was imported (the importer never ran): no image.
    assert not any(image.filepath for image in bpy.data.images)


def test_uris_inside_the_folder_and_data_uris_import(vb, cli, rigs_dir, layout):
    assets, _secret = layout
    for uri in ("tex/inside.png", "tex/../tex/inside.png", "tex%2Finside.png", "./tex/inside.png"):
        gltf = assets / "inside.gltf"
        gltf.write_text(json.dumps(textured_simpleskin(rigs_dir, uri)))
        cli.inputs.load_input(str(gltf))
        loaded = [os.path.realpath(bpy.path.abspath(image.filepath)) for image in bpy.data.images if image.filepath]
        assert loaded == [str(assets / "tex" / "inside.png")], uri
    # The rigs' own buffers are data: URIs.
    cli.inputs.load_input(str(rigs_dir / SIMPLE))
    assert any(o.type == "MESH" for o in bpy.data.objects)


def test_a_buffer_uri_and_a_glb_json_chunk_are_checked_too(vb, cli, rigs_dir, layout):
    assets, secret = layout
    document = json.loads((rigs_dir / SIMPLE).read_text())
    document["buffers"][1]["uri"] = "../private/secret.png"
    gltf = assets / "buffer.gltf"
    gltf.write_text(json.dumps(document))
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match=r"buffer 1 has URI '\.\./private/secret\.png'"):
        cli.inputs.load_input(str(gltf))
    glb = write_glb(assets / "rig.glb", textured_simpleskin(rigs_dir, str(secret)))
    with pytest.raises(vb.vblend_addon.errors.InvalidRigError, match=f"Input '{glb}': image 0 has URI '{secret}'"):
        cli.inputs.load_input(str(glb))


def test_save_as_writes_nothing_for_a_refused_gltf_and_the_option_imports_it(vb, cli, rigs_dir, layout, tmp_path):
    """The probe of the issue: `limit --save-as out/{stem}.blend` packed the private file into the output."""
    assets, secret = layout
    gltf = assets / "rig.gltf"
    gltf.write_text(json.dumps(textured_simpleskin(rigs_dir, str(secret))))
    lines = tmp_path / "lines.jsonl"
    out = tmp_path / "out"
    argv = ["limit", "--save-as", str(out / "{stem}.blend"), "--json", str(lines), str(gltf)]
    assert cli.main(argv) == 2
    [line] = read_lines(lines)
    assert line["exit_code"] == 2 and line["saved_as"] is None
    assert f"image 0 has URI '{secret}'" in line["error"]
    assert list(out.iterdir()) == []
    # Asked for, the file is imported and its image read from the outside file.
    lines.unlink()
    assert cli.main([*argv, "--allow-outside-uris"]) == 0
    [line] = read_lines(lines)
    assert line["saved_as"] == str(out / "rig.blend")
    bpy.ops.wm.open_mainfile(filepath=line["saved_as"], load_ui=False, use_scripts=False)
    assert [os.path.realpath(bpy.path.abspath(i.filepath)) for i in bpy.data.images if i.filepath] == [str(secret)]


def test_jobs_2_refuses_as_one_process_does(rigs_dir, layout, tmp_path):
    assets, secret = layout
    bad = assets / "bad.gltf"
    bad.write_text(json.dumps(textured_simpleskin(rigs_dir, "../private/secret.png")))
    good = assets / "good.gltf"
    good.write_text(json.dumps(textured_simpleskin(rigs_dir, "tex/inside.png")))
    results = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"out{jobs}"
        out.mkdir()
        argv = ["limit", "--save-as", str(out / "{stem}.blend"), "--jobs", jobs, "--json", "-", str(bad), str(good)]
        result = subprocess.run(
            vblend_command(*argv), capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=600, check=False
        )
        assert result.returncode == 2, result.stderr[-3000:]
        lines = [validate_cli_line(json.loads(text)) for text in result.stdout.splitlines()]
        assert sorted(p.name for p in out.iterdir()) == ["good.blend"]
        results[jobs] = [(line["file"], line["exit_code"], line["error"]) for line in lines]
        assert "image 0 has URI '../private/secret.png'" in result.stderr
    assert results["1"] == results["2"]
    assert [code for _file, code, _error in results["1"]] == [2, 0]
