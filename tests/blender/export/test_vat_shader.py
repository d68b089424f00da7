"""docs/vat.md's GLSL ES 3.00 decoder, compiled and run by real GL implementations (issue 31: "the textures will
be played back by a GPU shader nobody here wrote").

The shader is read from the docs (the ```glsl block under "## GLSL ES 3.00", verbatim: the docs are the
source, this file holds no copy of it); a minimal ``main`` that calls ``vatDecode`` is appended. Then:

- Khronos' reference compiler (glslangValidator, Debian's glslang-tools) compiles it as a GLSL ES 3.00
  vertex shader;
- Mesa's software rasterizer (llvmpipe, a conforming GL implementation, headless through EGL with
  moderngl) runs it on an exported set: the PNGs uploaded as RGB16 UNORM textures (the EXR as RGB16F),
  the GLB's TEXCOORD_1 as the vertex input, the decoded positions and normals captured with transform
  feedback at every baked frame and compared with Blender's deformation. Desktop Mesa accepts
  ``#version 300 es`` as it is (ARB_ES3_compatibility): no line of the docs' shader is changed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from gltf_validator import accessor, read_glb
from scene_tools import import_rig
from test_export_vat import RIGS, bake, bake_action, blender_frames, export_vat, read_png16, read_texels, tube

REQUIRE_TOOLS = os.environ.get("VBLEND_REQUIRE_TOOLS") == "1"  # CI (.ci/run): tools/dev installs them, never a skip
DOCS = Path(__file__).resolve().parents[3] / "docs" / "vat.md"

# What an engine adds around the docs' function: the frame to play, and the decoded values as outputs
# (captured with transform feedback; gl_Position so the shader is a complete vertex shader).
MAIN = """
uniform int vatFrame;
out vec3 decodedPosition;
out vec3 decodedNormal;

void main() {
    vatDecode(TEXCOORD_1, vatFrame, decodedPosition, decodedNormal);
    gl_Position = vec4(decodedPosition, 1.0);
}
"""


def docs_shader() -> str:
    """The ```glsl block of docs/vat.md's "## GLSL ES 3.00" section, verbatim."""
    section = DOCS.read_text().split("\n## GLSL ES 3.00", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"^```glsl\n(.*?)^```", section, re.S | re.M)
    assert len(blocks) == 1, "docs/vat.md's GLSL ES 3.00 section must hold one ```glsl block"
    return blocks[0]


def vertex_shader() -> str:
    return docs_shader() + MAIN


def webgl2_integer_shader() -> str:
    """The docs' plain-WebGL-2 route (no EXT_texture_norm16): the PNGs as RGB16UI, read through a usampler2D,
    with the line the docs give in their prose for the position and "the same for the normals' .rg"."""
    prose = " ".join(DOCS.read_text().split())  # the docs wrap the line across two
    line = re.search(r"`(vec3 t = vec3\(texelFetch\(vatPosition, texel, 0\)\.rgb\) / 65535\.0)`", prose)
    assert line, "docs/vat.md no longer gives the RGB16UI line"
    source = docs_shader()
    for old, new in (
        ("uniform highp sampler2D vatPosition;", "uniform highp usampler2D vatPosition;"),
        ("uniform highp sampler2D vatNormal;", "uniform highp usampler2D vatNormal;"),
        ("vec3 t = texelFetch(vatPosition, texel, 0).rgb;", line.group(1) + ";"),
        ("vatOctahedral(texelFetch(vatNormal, texel, 0).rg)", "vatOctahedral(vec2(texelFetch(vatNormal, texel, 0).rg) / 65535.0)"),
    ):
        assert source.count(old) == 1, old
        source = source.replace(old, new)
    return source + MAIN


def glslang() -> str:
    found = shutil.which("glslangValidator")
    if found is None:
        message = "glslangValidator is missing (apt-get install glslang-tools; tools/dev installs it)"
        if REQUIRE_TOOLS:
            pytest.fail(message)
        pytest.skip(message)
    return found


def compile_es_vertex_shader(tmp_path, source: str) -> subprocess.CompletedProcess:
    path = tmp_path / "vat.vert"
    path.write_text(source)
    return subprocess.run([glslang(), "-S", "vert", str(path)], capture_output=True, text=True, check=False)


# --- Level 1: Khronos' reference compiler -----------------------------------------------------------------


def test_docs_shader_is_glsl_es_300():
    source = docs_shader()
    assert source.startswith("#version 300 es\n")
    assert "vatDecode(" in source and "texelFetch(" in source


def test_docs_shader_compiles_as_an_es_vertex_shader(tmp_path):
    done = compile_es_vertex_shader(tmp_path, vertex_shader())
    assert done.returncode == 0, done.stdout + done.stderr


def test_webgl2_integer_route_compiles(tmp_path):
    done = compile_es_vertex_shader(tmp_path, webgl2_integer_shader())
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_compiler_refuses_a_broken_shader(tmp_path):
    """The check can fail: the same source with one statement's semicolon gone, or an ES-only rule broken."""
    source = vertex_shader()
    broken = source.replace("return texel;", "return texel", 1)
    assert broken != source
    done = compile_es_vertex_shader(tmp_path, broken)
    assert done.returncode != 0 and "ERROR" in done.stdout, done.stdout
    # GLSL ES has no implicit int-to-float conversion (desktop GLSL has): glslang checks the ES rules.
    strict = source.replace("vec2 f = t * 2.0 - 1.0;", "vec2 f = t * 2 - 1;", 1)
    assert strict != source
    done = compile_es_vertex_shader(tmp_path, strict)
    assert done.returncode != 0, done.stdout


# --- Level 2: Mesa's llvmpipe runs it ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def gl():
    """A headless GL context (EGL), Mesa's software rasterizer unless LIBGL_ALWAYS_SOFTWARE says otherwise."""
    if REQUIRE_TOOLS:
        import moderngl
    else:
        moderngl = pytest.importorskip("moderngl", reason="tools/requirements.txt pins moderngl for the shader run")
    previous = os.environ.get("LIBGL_ALWAYS_SOFTWARE")
    os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl")
    except Exception as error:  # no libEGL / Mesa driver on this machine
        message = f"no headless GL context (apt-get install libegl1 libgl1-mesa-dri; tools/dev installs them): {error}"
        if REQUIRE_TOOLS:
            pytest.fail(message)
        pytest.skip(message)
    finally:
        if previous is None:
            os.environ.pop("LIBGL_ALWAYS_SOFTWARE", None)
    # Mesa refuses draw calls without a framebuffer (GL_INVALID_FRAMEBUFFER_OPERATION), transform feedback too.
    framebuffer = ctx.simple_framebuffer((1, 1))
    framebuffer.use()
    yield HeadlessGL(moderngl, ctx)
    framebuffer.release()
    ctx.release()


class HeadlessGL:
    def __init__(self, moderngl, ctx):
        self.moderngl, self.ctx = moderngl, ctx
        self.renderer = f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"

    def texture(self, path: Path, integer: bool = False):
        """The texture as the docs say to load it: the PNG's rows top first, RGB16 UNORM (pypng's exact values);
        the EXR as RGB16F. NEAREST, no mipmaps."""
        if path.suffix == ".png":
            texels = read_png16(path)  # (H, W, 3) uint16
            dtype = "u2" if integer else "nu2"  # GL_RGB16UI, or normalized unsigned 16-bit: GL_RGB16
        else:
            texels = read_texels(path).astype(np.float16)  # exact: the EXR's halves
            dtype = "f2"  # GL_RGB16F
        height, width, _ = texels.shape
        texture = self.ctx.texture((width, height), 3, np.ascontiguousarray(texels).tobytes(), dtype=dtype, alignment=1)
        texture.filter = (self.moderngl.NEAREST, self.moderngl.NEAREST)
        return texture

    def decode(self, glb_path: Path, integer: bool = False) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
        """Run the docs' shader on every glTF vertex at every frame of the set (``integer``: the RGB16UI route).

        Returns the glTF vertices' Blender vertices (N,) int, their TEXCOORD_1 (N, 2) float32, and per frame
        the decoded mesh-local positions and normals, (N, 3) float32 each, as the GPU computed them.
        """
        meta = json.loads(glb_path.with_suffix(".vat.json").read_text())
        document, binary = read_glb(glb_path)
        primitives = [p["attributes"] for m in document["meshes"] for p in m["primitives"]]
        uv = np.concatenate([accessor(document, binary, a["TEXCOORD_1"]) for a in primitives]).astype(np.float32)
        vertices = np.concatenate([accessor(document, binary, a["_VBLEND_VERTEX"])[:, 0] for a in primitives]).astype(int)
        ctx = self.ctx
        source = webgl2_integer_shader() if integer else vertex_shader()
        program = ctx.program(vertex_shader=source, varyings=["decodedPosition", "decodedNormal"])
        position = self.texture(glb_path.parent / meta["position"]["file"], integer)
        normal = self.texture(glb_path.parent / meta["normal"]["file"], integer)
        assert position.size == (meta["width"], meta["height"])
        position.use(0)
        normal.use(1)
        program["vatPosition"].value = 0
        program["vatNormal"].value = 1
        program["vatBoundsMin"].value = tuple(meta["position"]["bounds_min"])
        program["vatBoundsMax"].value = tuple(meta["position"]["bounds_max"])
        program["vatRowsPerFrame"].value = meta["rows_per_frame"]
        uv_buffer = ctx.buffer(uv.tobytes())
        vao = ctx.vertex_array(program, [(uv_buffer, "2f", "TEXCOORD_1")])
        captured = ctx.buffer(reserve=len(uv) * 6 * 4)  # decodedPosition, decodedNormal: 6 float32 a vertex
        frames = []
        try:
            for k in range(meta["frame_count"]):
                program["vatFrame"].value = k
                vao.transform(captured, mode=self.moderngl.POINTS, vertices=len(uv))
                out = np.frombuffer(captured.read(), np.float32).reshape(len(uv), 6)
                frames.append((out[:, :3].copy(), out[:, 3:].copy()))
            assert ctx.error == "GL_NO_ERROR", ctx.error
        finally:
            for resource in (vao, captured, uv_buffer, position, normal, program):
                resource.release()
        return vertices, uv, frames


def compare_with_blender(gl, obj, glb_path, report, integer=False) -> dict:
    """The GPU's decoded set against Blender at every baked frame; the worst errors."""
    meta = json.loads(glb_path.with_suffix(".vat.json").read_text())
    vertices, _uv, decoded = gl.decode(glb_path, integer)
    assert set(vertices) == set(range(len(obj.data.vertices)))
    lo, hi = np.array(meta["position"]["bounds_min"]), np.array(meta["position"]["bounds_max"])
    diagonal = float(np.linalg.norm(hi - lo))
    step = 0.5 / 65535 if meta["position"]["encoding"] == "UNORM16" else 2.0**-12
    # Half a step of each axis's range, plus float32 rounding (the bake's and the GPU's): 8 ulps of the largest coordinate.
    floor = 8 * np.finfo(np.float32).eps * float(np.abs([lo, hi]).max())
    bound = float(np.linalg.norm((hi - lo) * step)) + floor
    normal_bound = min(0.5, report["vat"]["normal_error_degrees"] + 0.01)  # the report's own error, plus the GPU's rounding
    worst = {"position_relative": 0.0, "normal_degrees": 0.0, "bound_relative": bound / diagonal}
    for k, (frame, (blender, blender_normal)) in enumerate(blender_frames(obj, meta["frames"]).items()):
        position, normal = (a.astype(np.float64) for a in decoded[k])  # float64 from here: arccos near 1 needs it
        off = np.abs(position - blender[vertices])
        over = np.argwhere(off > (hi - lo) * step + floor)
        assert over.size == 0, f"frame {frame} vertex {vertices[over[0][0]]} axis {over[0][1]}: {off[tuple(over[0])]}"
        distance = np.linalg.norm(position - blender[vertices], axis=1)
        g = int(np.argmax(distance))
        assert distance[g] <= bound, f"frame {frame} vertex {vertices[g]}: GPU {position[g]}, Blender {blender[vertices[g]]}"
        reference = blender_normal[vertices]
        length = np.linalg.norm(reference, axis=1)
        shown = length > 0.5  # a loose vertex has no normal in Blender
        assert np.allclose(np.linalg.norm(normal, axis=1), 1, atol=1e-5)
        cosine = (normal[shown] * reference[shown]).sum(1) / length[shown] / np.linalg.norm(normal[shown], axis=1)
        angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
        assert angle.max(initial=0) <= normal_bound, f"frame {frame}: GPU normal {angle.max()} degrees from Blender's"
        worst["position_relative"] = max(worst["position_relative"], float(distance[g]) / diagonal)
        worst["normal_degrees"] = max(worst["normal_degrees"], float(angle.max(initial=0)))
    return worst


def shown(gl, name, report, worst) -> str:
    info = report["vat"]
    return (f"GPU VAT {name} on {gl.renderer}: {info['width']}x{info['height']}, {report['frames']} frames, "
            f"{info['rows_per_frame']} rows a frame: position {worst['position_relative']:.3g} of the diagonal "
            f"(bound {worst['bound_relative']:.3g}), normal {worst['normal_degrees']:.4f} deg "
            f"(report {info['normal_error_degrees']:.4f})")


@pytest.mark.parametrize("precision", ["UINT16", "FLOAT16"])
def test_gpu_decodes_the_demo_tube_to_blenders_deformation(vb, empty_scene, tmp_path, gl, precision):
    if precision == "FLOAT16":
        pytest.importorskip("OpenEXR")
    obj = tube(vb, empty_scene)
    bake(obj, use_action_range=True)
    path = tmp_path / "tube.glb"
    report = export_vat(vb, obj, path, vat_precision=precision)
    assert report["vat"]["rows_per_frame"] == 1 and report["frames"] > 10
    worst = compare_with_blender(gl, obj, path, report)
    print(shown(gl, f"tube {precision}", report, worst))


def test_gpu_decodes_a_wrapped_layout(vb, empty_scene, tmp_path, gl):
    """More vertices than the width: each frame takes five rows, the last one shorter, so the shader's row
    arithmetic (frame * rows_per_frame plus the vertex's own row from TEXCOORD_1) is exercised."""
    obj = tube(vb, empty_scene)
    count = len(obj.data.vertices)
    bake(obj, frame_start=1, frame_end=10)
    path = tmp_path / "wrapped.glb"
    report = export_vat(vb, obj, path, vat_max_size=-(-count // 5))  # 5 rows a frame (288 vertices: 58 + 58 + 58 + 58 + 56)
    info = report["vat"]
    assert info["rows_per_frame"] == 5 and info["width"] * 4 < count < info["width"] * 5 and info["height"] == 50
    worst = compare_with_blender(gl, obj, path, report)
    print(shown(gl, "tube wrapped", report, worst))


def test_gpu_decodes_the_webgl2_integer_route(vb, empty_scene, tmp_path, gl):
    """The docs' route for WebGL 2 without EXT_texture_norm16: RGB16UI textures, a usampler2D, t = texel / 65535."""
    obj = tube(vb, empty_scene)
    bake(obj, frame_start=1, frame_end=10)
    path = tmp_path / "uint.glb"
    report = export_vat(vb, obj, path, vat_max_size=100)  # 3 rows a frame
    assert report["vat"]["rows_per_frame"] == 3
    worst = compare_with_blender(gl, obj, path, report, integer=True)
    print(shown(gl, "tube RGB16UI", report, worst))


@pytest.mark.parametrize("rig", RIGS)
def test_gpu_decodes_every_real_rig(vb, rigs_dir, tmp_path, gl, rig):
    """Every rig in ../shared/rigs, split at seams and hard edges by Blender's exporter; wrapped where it fits."""
    meshes = import_rig(rigs_dir / rig)
    assert meshes
    for i, obj in enumerate(meshes):
        bake_action(obj)
        path = tmp_path / f"mesh{i}.glb"
        # 512 wide at most: the larger meshes (RobotExpressive's hands, Male_Casual) wrap onto two rows a frame.
        report = export_vat(vb, obj, path, vat_max_size=512)
        worst = compare_with_blender(gl, obj, path, report)
        print(shown(gl, f"{rig} '{obj.name}'", report, worst))
