"""Select Over Limit and Select Over Palette write the selection through Blender's selection attributes (issue 27).

``foreach_set('select')`` on vertices, edges and faces took 5.4 s at 300k
vertices with 256 groups; the BOOLEAN attributes ``.select_vert``,
``.select_edge`` and ``.select_poly`` take microseconds. What the
attributes hold must be what Blender's own API reads back (``vertex.select``,
``foreach_get('select')``) and what Edit Mode (bmesh) shows. A selection layer
of another type or domain (a script or a file can make one) crashed Blender
on the old write: those run in a child process.
"""

import json
import subprocess
import sys

import bmesh
import bpy
import numpy as np
import pytest
from scene_tools import REPO_ROOT, make_active, subprocess_env

# (the operator, its arguments) per case, on `_tube`.
SELECTS = {
    "limit": ("select_over_limit", {"max_influences": 1}),
    "palette": ("select_over_palette", {"profile": "D3D8_NONINDEXED_2"}),
}
DOMAINS = (("vertices", "POINT", ".select_vert"), ("edges", "EDGE", ".select_edge"), ("faces", "FACE", ".select_poly"))


def _tube(vb, scene):
    obj, _arm = vb.operators.verbs.demo.build_tube_rig(scene, bone_count=6, max_influences=2, falloff=0.6)
    make_active(obj)
    for group in obj.vertex_groups[1:]:
        group.remove(list(range(100)))  # the first 100 vertices: at most one influence, under the limit of 1
    return obj


def _collections(mesh):
    return {"vertices": mesh.vertices, "edges": mesh.edges, "faces": mesh.polygons}


def _old_api_selection(mesh) -> dict[str, np.ndarray]:
    """Each domain's selection as Blender's element API reads it (foreach_get('select'))."""
    out = {}
    for key, collection in _collections(mesh).items():
        flags = np.zeros(len(collection), bool)
        collection.foreach_get("select", flags)
        out[key] = flags
    return out


def _expected_selection(vb, obj, case: str) -> dict[str, np.ndarray]:
    """From Blender's stored groups and topology: the vertices (or faces) over the limit, with what they select."""
    mesh = obj.data
    names = [g.name for g in obj.vertex_groups]
    with vb.operators.vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        weighted = reader.read_weights(names) != 0  # (V, G)
    corner_verts = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corner_verts)
    totals = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    corner_edges = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("edge_index", corner_edges)
    edge_verts = np.empty(len(mesh.edges) * 2, np.int32)
    mesh.edges.foreach_get("vertices", edge_verts)
    face_of_corner = np.repeat(np.arange(len(mesh.polygons)), totals)
    if case == "limit":
        vertices = weighted.sum(axis=1) > 1
        edges = vertices[edge_verts.reshape(-1, 2)].all(axis=1)
        faces = np.ones(len(mesh.polygons), bool)
        np.logical_and.at(faces, face_of_corner, vertices[corner_verts])
    else:
        face_groups = np.zeros((len(mesh.polygons), len(names)), bool)
        np.logical_or.at(face_groups, face_of_corner, weighted[corner_verts])
        faces = face_groups.sum(axis=1) > 2
        vertices = np.zeros(len(mesh.vertices), bool)
        vertices[corner_verts[faces[face_of_corner]]] = True
        edges = np.zeros(len(mesh.edges), bool)
        edges[corner_edges[faces[face_of_corner]]] = True
    assert vertices.any() and not vertices.all()
    return {"vertices": vertices, "edges": edges, "faces": faces}


def _select(case: str) -> None:
    verb, options = SELECTS[case]
    assert getattr(bpy.ops.vblend, verb)(**options) == {"FINISHED"}


def _edit_mode_selection(obj) -> dict[str, np.ndarray]:
    """What Edit Mode shows selected (bmesh), back in Object Mode after."""
    make_active(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bm = bmesh.from_edit_mesh(obj.data)
        picked = {key: np.array([e.select for e in seq], bool) for key, seq in zip(
            ("vertices", "edges", "faces"), (bm.verts, bm.edges, bm.faces), strict=True)}
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    return picked


def _attribute_selection(mesh) -> dict[str, np.ndarray]:
    """Each domain's selection attribute, which must be BOOLEAN on its domain."""
    out = {}
    for key, domain, name in DOMAINS:
        layer = mesh.attributes[name]
        assert (layer.domain, layer.data_type) == (domain, "BOOLEAN"), name
        flags = np.zeros(len(_collections(mesh)[key]), bool)
        layer.data.foreach_get("value", flags)
        out[key] = flags
    return out


def _assert_same(found: dict, expected: dict) -> None:
    for key in ("vertices", "edges", "faces"):
        np.testing.assert_array_equal(np.asarray(found[key], bool), expected[key], err_msg=key)


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
@pytest.mark.parametrize("case", list(SELECTS))
def test_the_selection_attributes_are_what_blender_reads_back(vb, empty_scene, case, mode):
    obj = _tube(vb, empty_scene)
    expected = _expected_selection(vb, obj, case)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")  # an earlier selection of everything is replaced
    if mode == "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    _select(case)
    assert obj.mode == mode
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="OBJECT")
    mesh = obj.data
    _assert_same(_attribute_selection(mesh), expected)
    _assert_same(_old_api_selection(mesh), expected)
    assert [v.select for v in mesh.vertices] == expected["vertices"].tolist()
    _assert_same(_edit_mode_selection(obj), expected)


@pytest.mark.parametrize("case", list(SELECTS))
def test_selection_attributes_missing_are_made(vb, empty_scene, case):
    # A mesh that has never had anything selected may lack the layers: they are created, BOOLEAN on their domain.
    obj = _tube(vb, empty_scene)
    expected = _expected_selection(vb, obj, case)
    mesh = obj.data
    for _key, _domain, name in DOMAINS:
        layer = mesh.attributes.get(name)
        if layer is not None:
            mesh.attributes.remove(layer)
    _select(case)
    _assert_same(_attribute_selection(mesh), expected)
    _assert_same(_old_api_selection(mesh), expected)
    _assert_same(_edit_mode_selection(obj), expected)


# A child process: on the old code these layers crashed Blender (SIGSEGV) in foreach_set('select').
MALFORMED_LAYER = """
import json, sys
sys.path.insert(0, sys.argv[1])
import vblend
vb = vblend.installed_vblend()
import bpy
import numpy as np

name, data_type, domain, verb, options = sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5], json.loads(sys.argv[6])
bpy.ops.wm.read_homefile(use_empty=True)
obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=6, max_influences=2, falloff=0.6)
bpy.context.view_layer.objects.active = obj
for group in obj.vertex_groups[1:]:
    group.remove(list(range(100)))  # as the parent's _tube
mesh = obj.data
layer = mesh.attributes.get(name)
if layer is not None:
    mesh.attributes.remove(layer)
try:
    mesh.attributes.new(name, data_type, domain)
except RuntimeError as error:  # a Blender that refuses the internal name: no file can carry such a layer then
    print(json.dumps({"refused": str(error)}))
    sys.exit(0)
print("made", [(a.name, a.domain, a.data_type) for a in mesh.attributes if a.name.startswith(".select")], file=sys.stderr)
getattr(bpy.ops.vblend, verb)(**options)
out = {"layers": sorted([a.name, a.domain, a.data_type] for a in mesh.attributes if a.name.startswith(".select"))}
for key, collection in (("vertices", mesh.vertices), ("edges", mesh.edges), ("faces", mesh.polygons)):
    flags = np.zeros(len(collection), bool)
    collection.foreach_get("select", flags)
    out[key] = flags.tolist()
print(json.dumps(out))
"""


@pytest.mark.parametrize("case", list(SELECTS))
@pytest.mark.parametrize(
    "name, data_type, domain",
    [
        (".select_vert", "INT", "POINT"),
        (".select_vert", "BOOLEAN", "FACE"),
        (".select_poly", "FLOAT", "FACE"),
        (".select_edge", "INT32_2D", "EDGE"),  # what bpy 5.0.1's from_pydata makes
    ],
)
def test_a_malformed_selection_layer_is_replaced_not_a_crash(vb, empty_scene, tmp_path, case, name, data_type, domain):
    script = tmp_path / "malformed.py"
    script.write_text(MALFORMED_LAYER)
    verb, options = SELECTS[case]
    run = subprocess.run(
        [sys.executable, str(script), str(REPO_ROOT / "tools"), name, data_type, domain, verb, json.dumps(options)],
        capture_output=True, text=True, env=subprocess_env(), cwd=tmp_path, timeout=300, check=False,
    )
    assert run.returncode == 0, f"exit {run.returncode}: {run.stderr[-2000:]}"
    found = json.loads(run.stdout.splitlines()[-1])
    if "refused" in found:
        pytest.skip(f"Blender {bpy.app.version_string} does not make {name} as {data_type}: {found['refused']}")
    assert found["layers"] == [[".select_edge", "EDGE", "BOOLEAN"], [".select_poly", "FACE", "BOOLEAN"],
                               [".select_vert", "POINT", "BOOLEAN"]]
    _assert_same(found, _expected_selection(vb, _tube(vb, empty_scene), case))
