"""Select Over Limit and Select Over Palette on a 300k tube with 256 groups (issue 27).

vblend's side is the whole operator as a click runs it (``bpy.ops.vblend.select_over_limit`` /
``select_over_palette``): the rig read, the mask, the selection written
through Blender's ``.select_vert``/``.select_edge``/``.select_poly`` attributes.
The competitor is the baseline the issue names: walking ``mesh.vertices[i].groups``
in Python (only the weight read, `stages.weights.python_walk`). Targets: at most
0.5x the walk and at most 0.5 s. The old write (``foreach_set('select')`` on
vertices, edges and faces, 5.4 s in the issue) is timed once for the notes (not in --quick).
Both rows check that the selection is the walk's answer.
"""

from __future__ import annotations

import time

import bpy
import numpy as np
from harness import Check, Row, interleaved, size_label, stage

from stages.kernel import shared_tube
from stages.weights import python_walk

VERTICES = 300_000
GROUPS = 256
# Each vertex has 4 influences: a cap of 3 selects every vertex, as writing all of them costs most.
CAP = 3
# A Custom palette of 12 bones: some faces of 4 random-bone vertices need more.
PALETTE = 12


def _selected(collection) -> np.ndarray:
    flags = np.zeros(len(collection), bool)
    collection.foreach_get("select", flags)
    return flags


def _old_write_seconds(ctx, mesh) -> float:
    """One run of the old write: foreach_set('select') on vertices, edges and faces (of the current selection)."""
    bridge = ctx.vb.operators.bridge
    flags = [_selected(c) for c in (mesh.vertices, mesh.edges, mesh.polygons)]
    ctx.vb.operators.compat.edge_selection_writable(mesh)
    start = time.perf_counter()
    for collection, values in zip((mesh.vertices, mesh.edges, mesh.polygons), flags, strict=True):
        bridge.write_flags(collection, "select", values)
    return time.perf_counter() - start


@stage("selection", order=35, title="Select Over Limit / Over Palette at 300k vertices, 256 groups, vs Python walk")
def run(ctx) -> list[Row]:
    tube = shared_tube(ctx, VERTICES, GROUPS, "incoherent")
    obj, mesh = tube.obj, tube.obj.data
    bpy.context.view_layer.objects.active = obj
    corner_verts = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corner_verts)
    totals = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    face_of_corner = np.repeat(np.arange(len(mesh.polygons)), totals)

    def walk():
        return python_walk(mesh, GROUPS)

    def select_over_limit():
        assert bpy.ops.vblend.select_over_limit(max_influences=CAP) == {"FINISHED"}

    def select_over_palette():
        assert bpy.ops.vblend.select_over_palette(profile="CUSTOM", palette_size=PALETTE) == {"FINISHED"}

    weighted = walk() != 0
    expected_vertices = weighted.sum(axis=1) > CAP
    face_bones = np.zeros((len(mesh.polygons), GROUPS), bool)
    np.logical_or.at(face_bones, face_of_corner, weighted[corner_verts])
    expected_faces = face_bones.sum(axis=1) > PALETTE
    del weighted, face_bones

    rows = []
    repeats = 2 if ctx.quick else 3
    cases = (
        ("Select Over Limit", select_over_limit, f"cap {CAP}", lambda: _selected(mesh.vertices), expected_vertices),
        ("Select Over Palette", select_over_palette, f"Custom {PALETTE}", lambda: _selected(mesh.polygons), expected_faces),
    )
    for label, operator, setting, selection, expected in cases:
        t = interleaved({"vblend": operator, "walk": walk}, repeats=repeats)
        agree = bool(np.array_equal(selection(), expected))
        old_write = None if ctx.quick else _old_write_seconds(ctx, mesh)  # 6 to 15 s: the full run only
        vblend_s, walk_s = t["vblend"].median, t["walk"].median
        notes = f"{int(expected.sum())} of {expected.size} selected"
        if old_write is not None:
            notes += f"; the old foreach_set('select') write alone {old_write:.2f} s"
        if not agree:
            notes += "; SELECTION DIFFERS FROM THE WALK'S"
        ctx.log(f"    {label}: {vblend_s:.3f} s, Python walk {walk_s:.3f} s, ratio {vblend_s / walk_s:.2f}x; {notes}")
        rows.append(
            Row(
                stage="selection",
                case=f"{label} · {setting} · {size_label(VERTICES)} · {GROUPS} groups",
                vblend_s=vblend_s,
                competitor="Python walk of vertex.groups",
                competitor_s=walk_s,
                checks=[Check("ratio", vblend_s / walk_s, 0.5), Check("seconds", vblend_s, 0.5)],
                notes=notes,
                details={
                    "vertex_count": tube.vertex_count,
                    "groups": GROUPS,
                    "agree": agree,
                    "old_foreach_set_write_s": old_write,
                    "vblend": t["vblend"].summary(),
                    "walk": t["walk"].summary(),
                },
            )
        )
    return rows
