"""The panel's live weight counts (issue 27): what the handler adds to each weight change.

After each depsgraph update that changed the active mesh (every step of a
weight-paint stroke), `panels.count_live` reads the deforming weights through
the bridge's .blend file route and counts them. The competitor is what Blender
itself spends on such an update: one weight changed through
``vertex_groups[...].add`` and ``view_layer.update()`` re-evaluating the mesh
and its Armature modifier, with vblend's handler taken off for the timing. The
ratio says how much slower each update gets with live counts. Sizes 10k, 30k,
100k and 300k (coherent weights, 4 per vertex, 64 groups). Target: at most 30 ms a
count up to `panels.LIVE_COUNT_MAX_VERTICES`, the size above which the panel
does not count live (it says so and shows Refresh's facts).
"""

from __future__ import annotations

import sys

import bpy
from harness import Check, Row, interleaved, size_label, stage

from stages.kernel import shared_tube

# 30k besides the three sizes: near where counting crosses the budget.
SIZES = (10_000, 30_000, 100_000, 300_000)
GROUPS = 64
BUDGET_S = 0.030


@stage("live_counts", order=37, title="Live weight counts per update vs Blender's own update after a weight change")
def run(ctx) -> list[Row]:
    panels = ctx.vb.operators.ui.panels
    handlers = bpy.app.handlers.depsgraph_update_post
    ours = panels._recount_after_depsgraph_update
    registered = ours in handlers
    rows = []
    try:
        if registered:
            handlers.remove(ours)  # Blender's side is timed alone; vblend's side calls the count itself
        for vertex_count in SIZES:
            tube = shared_tube(ctx, vertex_count, GROUPS, "coherent")
            obj, scene = tube.obj, bpy.context.scene
            bpy.context.view_layer.objects.active = obj
            group = obj.vertex_groups[0]
            member = int(tube.bone_indices[:, 0].argmin())  # a vertex of group 0
            step = iter(range(1 << 30))

            def count(obj=obj, scene=scene):
                counts = panels.count_live(obj, scene, max_vertices=sys.maxsize)
                assert isinstance(counts, panels.LiveCounts), counts

            def blender_update(group=group, member=member, step=step):
                group.add([member], 0.25 + 0.25 * (next(step) % 2), "REPLACE")
                bpy.context.view_layer.update()

            t = interleaved({"count": count, "blender": blender_update}, repeats=3 if ctx.quick else 7)
            live = tube.vertex_count <= panels.LIVE_COUNT_MAX_VERTICES
            count_s, blender_s = t["count"].median, t["blender"].median
            notes = (
                f"live in the panel (up to {panels.LIVE_COUNT_MAX_VERTICES} vertices)"
                if live
                else f"above {panels.LIVE_COUNT_MAX_VERTICES} vertices: the panel shows Refresh's facts and says so"
            )
            ctx.log(
                f"    {size_label(vertex_count)}: count {count_s * 1e3:.1f} ms, Blender's update "
                f"{blender_s * 1e3:.1f} ms, ratio {count_s / blender_s:.2f}x; {notes}"
            )
            rows.append(
                Row(
                    stage="live_counts",
                    case=f"{size_label(vertex_count)} · 4 weights · {GROUPS} groups",
                    vblend_s=count_s,
                    competitor="Blender's update after a weight change",
                    competitor_s=blender_s,
                    checks=[Check("seconds", count_s, BUDGET_S)] if live else [],
                    notes=notes,
                    details={
                        "vertex_count": tube.vertex_count,
                        "live": live,
                        "count": t["count"].summary(),
                        "blender": t["blender"].summary(),
                    },
                )
            )
    finally:
        if registered and ours not in handlers:
            handlers.append(ours)
    return rows
