"""Reading vertex-group weights: the bridge's read (`DeformInputReader.read_weights`:
the mesh written alone to a temporary .blend and its deform weights parsed
with numpy, Geometry Nodes where that does not apply) against walking
``mesh.vertices[i].groups`` in Python, the only other way the Python API offers.

The Python walk exists only here, to show the ratio. It is measured at 10k
and 100k vertices and extrapolated linearly to larger meshes (it visits each
vertex and each of its group entries once, independent of how many groups
the mesh has); extrapolated numbers are marked as such. The bridge's read
is always measured. Targets (issue 17): never slower than the walk, at most
0.5x at 256 groups. Meshes have 4 weights per vertex on random bones.
"""

from __future__ import annotations

import bpy
import numpy as np
from harness import Check, Row, interleaved, size_label, stage, traced_peak_bytes

from stages.kernel import shared_tube, tube_nominal


def python_walk(mesh: bpy.types.Mesh, group_count: int) -> np.ndarray:
    """(V, G) float32 weights by walking every vertex's groups in Python."""
    rows, cols, values = [], [], []
    for vertex in mesh.vertices:
        index = vertex.index
        for element in vertex.groups:
            rows.append(index)
            cols.append(element.group)
            values.append(element.weight)
    dense = np.zeros((len(mesh.vertices), group_count), np.float32)
    dense[rows, cols] = values
    return dense


def _measure(ctx, vertex_count: int, group_count: int, repeats: int, walk: bool) -> dict:
    tube = shared_tube(ctx, vertex_count, group_count, "incoherent")
    scene = bpy.context.scene
    names = [g.name for g in tube.obj.vertex_groups]
    vertex_groups = ctx.vb.operators.vertex_groups

    def bridge_read():
        with vertex_groups.DeformInputReader(tube.obj, scene) as reader:
            return reader.read_weights(names)

    sides = {"bridge": bridge_read}
    if walk:
        sides["python_walk"] = lambda: python_walk(tube.obj.data, group_count)
    timing = interleaved(sides, repeats=repeats, warmup=0)
    result = {
        "vertex_count": tube.vertex_count,
        "groups": group_count,
        "bridge_s": timing["bridge"].median,
        "bridge_peak": traced_peak_bytes(bridge_read) / tube.vertex_count,
    }
    if walk:
        expected = np.zeros((tube.vertex_count, group_count), np.float32)
        expected[np.arange(tube.vertex_count)[:, None], tube.bone_indices] = tube.weights
        result["python_walk_s"] = timing["python_walk"].median
        result["python_walk_peak"] = (
            traced_peak_bytes(lambda: python_walk(tube.obj.data, group_count)) / tube.vertex_count
        )
        result["agree"] = bool(
            np.array_equal(bridge_read(), expected)
            and np.array_equal(python_walk(tube.obj.data, group_count), expected)
        )
    return result


@stage("weights", order=30, title="Reading weights: the bridge (.blend file route) vs Python walk")
def run(ctx) -> list[Row]:
    repeats = 3
    rows = []
    small = _measure(ctx, 10_000, 64, repeats, walk=True)
    walk_per_vertex = {}
    measured = []
    for groups in (64, 256):
        m = _measure(ctx, 100_000, groups, repeats, walk=True)
        measured.append(m)
        walk_per_vertex[groups] = m["python_walk_s"] / m["vertex_count"]
    linearity = (measured[0]["python_walk_s"] / measured[0]["vertex_count"]) / (
        small["python_walk_s"] / small["vertex_count"]
    )
    for m in measured:
        rows.append(_row(m, m["python_walk_s"], "measured", linearity))
    larger = [(500_000, 64)] if ctx.quick else [(500_000, 64), (500_000, 256), (2_000_000, 64)]
    for vertex_count, groups in larger:
        # The full run walks 500k once, to check the extrapolation.
        walk = not ctx.quick and (vertex_count, groups) == (500_000, 64)
        m = _measure(ctx, vertex_count, groups, 1 if vertex_count > 500_000 or walk else repeats, walk=walk)
        predicted = walk_per_vertex[groups] * m["vertex_count"]
        if walk:
            row = _row(m, m["python_walk_s"], "measured", linearity)
            row.notes += f"; extrapolating 100k linearly predicted {predicted:.2f} s"
            row.details["python_walk_predicted_s"] = predicted
        else:
            row = _row(m, predicted, "extrapolated", linearity)
        rows.append(row)
    for row in rows:
        ctx.log(
            f"    {row.case}: bridge read {row.vblend_s:.3f} s, Python walk {row.competitor_s:.3f} s "
            f"({row.details['python_walk']}), ratio {row.ratio:.2f}x"
        )
    return rows


def _row(m: dict, walk_s: float, how: str, linearity: float) -> Row:
    v, g = m["vertex_count"], m["groups"]
    notes = f"Python walk {how}"
    if how == "extrapolated":
        notes += " linearly from 100k"
    elif v < 200_000:
        notes += f"; walk time per vertex at 100k / at 10k = {linearity:.2f}"
    if not m.get("agree", True):
        notes += "; RESULTS DIFFER"
    ratio = m["bridge_s"] / walk_s
    checks = [Check("ratio", ratio, 1.0)] + ([Check("ratio", ratio, 0.5)] if g >= 256 else [])
    return Row(
        stage="weights",
        checks=checks,
        case=f"{size_label(tube_nominal(v))} · 4 weights · {g} groups",
        vblend_s=m["bridge_s"],
        competitor="Python walk of vertex.groups",
        competitor_s=walk_s,
        peak_bytes_per_vertex={"vblend": m["bridge_peak"], "competitor": m.get("python_walk_peak")},
        notes=notes,
        details={**m, "python_walk": how, "python_walk_s": walk_s},
    )
