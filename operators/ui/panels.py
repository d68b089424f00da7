"""The artist's panels: Object Data properties of a mesh, and the 3D View sidebar in Weight Paint.

Both draw the same thing for the active mesh:

* live facts that cost nothing to look up (the deforming armatures, the
  shape-key count, the last `vblend.verify` result);
* weight counts (max influences found, vertices over the cap, unnormalized
  and undeformed vertices), which need every vertex's weights. They are never
  computed in ``draw()``. Live: after every depsgraph update that changed the
  active mesh's geometry (a stroke, Normalize, Limit Total, a vblend write)
  and after undo and redo, a handler recounts it (`LiveCounts`: the weights
  through the bridge's .blend file route, counted by the engine); with a UI
  the count waits until the weights have settled for `SETTLE_SECONDS` (a
  timer), so a stroke is counted once, after it. Up to
  `LIVE_COUNT_MAX_VERTICES` vertices, where a count stays within about 30 ms
  (bench/stages/live_counts.py); above that, in Edit Mode or where the file
  route does not apply, the panel says so and shows the last Refresh. The
  handler writes nothing to the scene (a Python dict, no undo step);
* Refresh's facts (`vblend.refresh_facts`: every group at once through the
  bridge, cached per object, marked out of date when the vertex count or the
  groups changed since), which also hold the expensive ones: the draw calls
  per profile and whether the blend stream and palettes still match;
* the scene's `VBLEND_PG_settings`, headed as the scene's (shared by every
  mesh, saved with the file), and a button for every vblend operator that is
  registered (the others are simply not drawn).

The panel ("Vertex Blending") holds the facts and the frame range; its
subpanels Influences, Palette, Bake and Export, and Verify hold the rest
(Palette and Bake and Export start closed). Every operator is also in a menu,
so that F3 finds it: the Vertex Blending submenu of the 3D View's Object and
Weights menus, Edit Mode's Select menu for the two Select operators, and the
Vertex Group and Shape Key context menus.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import bpy
import numpy as np

from ...vblend_addon.errors import VBlendError
from ...vblend_addon.facts import subsets_per_profile, weight_facts, weight_facts_from_entries
from ...vblend_addon.profiles import CUSTOM_ID
from ...vblend_addon.provenance import fingerprint_from_rows
from .. import bridge, results, vertex_groups
from ..common import in_command_line_run
from ..jobs import Offload, StepJob, run_steps
from ..names import PALETTE_SOURCE_PROPERTY, STREAM_SOURCE
from ..scene.baked import baked_keys
from ..scene.discovery import deforming_armatures
from ..scene.polls import mesh_poll
from ..scene.refusals import require_finite_positions, require_mesh
from ..verbs import registry as verbs
from ..verbs.registry import operator_available

__all__ = [
    "MeshFacts",
    "compute_facts",
    "cached_facts",
    "LIVE_COUNT_MAX_VERTICES",
    "LiveCounts",
    "count_live",
    "live_counts",
    "shown_weight_counts",
    "operator_available",
    "draw_vblend",
    "VBLEND_OT_refresh_facts",
    "VBLEND_PT_mesh_data",
    "VBLEND_PT_weight_paint",
    "VBLEND_MT_vertex_blending",
    "SUBPANELS",
    "SECTIONS",
]



class _WeightCounts:
    """What Refresh's facts and the live counts share: the counts read from the influence histogram."""

    vertex_count: int
    group_names: tuple[str, ...]
    influence_histogram: tuple[int, ...]

    @property
    def max_influences(self) -> int:
        return len(self.influence_histogram) - 1

    def over_cap(self, cap: int) -> int:
        """Vertices with more than ``cap`` deforming weights."""
        return int(sum(self.influence_histogram[cap + 1 :]))

    def is_current(self, obj: bpy.types.Object) -> bool:
        """False when the vertex count or the vertex groups changed since the counts were taken."""
        return len(obj.data.vertices) == self.vertex_count and tuple(g.name for g in obj.vertex_groups) == self.group_names


@dataclass(frozen=True)
class MeshFacts(_WeightCounts):
    """Weight statistics of one mesh object, as of the last Refresh.

    influence_histogram : entry k is the number of vertices with exactly k
                          non-zero deforming weights (k = 0 .. max found)
    """

    vertex_count: int
    group_names: tuple[str, ...]
    deform_group_count: int
    influence_histogram: tuple[int, ...]
    unnormalized: int
    undeformed: int
    invalid: int
    # Profile id -> draw calls for the weights as they are, or why none fit.
    subsets: tuple[tuple[str, int | str], ...] = ()
    # (what, the operator that wrote it, whether it still matches the weights and faces)
    # for the blend stream and the palettes on the mesh (vblend_addon.provenance).
    written: tuple[tuple[str, str, bool], ...] = ()


def _deform_group_names(obj: bpy.types.Object) -> list[str]:
    """Groups that name a deforming bone of a deforming armature; every group when no armature deforms the mesh."""
    names = [g.name for g in obj.vertex_groups]
    deforms = deforming_armatures(obj, include_disabled=True)
    armatures = [d.armature for d in deforms if d.armature is not None and d.armature.type == "ARMATURE"]
    if not armatures:
        return names
    return [n for n in names if any(n in a.data.bones and a.data.bones[n].use_deform for a in armatures)]


def compute_facts(obj: bpy.types.Object, scene: bpy.types.Scene) -> MeshFacts:
    """Read every deforming group's weights at once (bridge) and count."""
    return run_steps(facts_steps(obj, scene))


# The steps of `facts_steps`: the weight read, the counts, the draw calls per profile, the written data and the result.
FACTS_STEPS = 4


@dataclass(frozen=True, eq=False)
class FactsPlan:
    """What Refresh keeps for the panel: the mesh and its facts."""

    obj: bpy.types.Object
    facts: MeshFacts


def plan_facts(obj: bpy.types.Object, scene: bpy.types.Scene, _values=None) -> StepJob:
    """Refresh's plan as a StepJob (the verb's entry point); its result is the FactsPlan."""
    return StepJob(facts_steps(obj, scene), FACTS_STEPS, lambda facts: FactsPlan(obj, facts), label=f"Refresh '{obj.name}'")


def apply_facts(plan: FactsPlan) -> dict:
    """Keep the facts for the panel (runtime only, nothing written); what was counted."""
    _FACTS[plan.obj.name_full] = plan.facts
    return {"object": plan.obj.name, "vertices": plan.facts.vertex_count, "max_influences": plan.facts.max_influences}


def facts_steps(obj: bpy.types.Object, scene: bpy.types.Scene):
    """`compute_facts` as steps (operators/jobs.py); returns the MeshFacts. It writes nothing."""
    require_mesh(obj)
    require_finite_positions(obj)
    names = _deform_group_names(obj)
    with vertex_groups.DeformInputReader(obj, scene) as reader:
        weights = reader.read_weights(names)
    yield
    histogram, unnormalized, undeformed, invalid = weight_facts(weights)
    yield
    faces = bridge.read_face_corners(obj.data)
    # The engine alone: on a worker thread in the modal path.
    subsets = (yield Offload(lambda: subsets_per_profile(*faces, weights))) if not invalid else ()
    written = _written_data_status(obj.data, names, weights)
    return MeshFacts(
        vertex_count=len(obj.data.vertices),
        group_names=tuple(g.name for g in obj.vertex_groups),
        deform_group_count=len(names),
        influence_histogram=histogram,
        unnormalized=unnormalized,
        undeformed=undeformed,
        invalid=invalid,
        subsets=subsets,
        written=written,
    )


def _written_data_status(mesh, names: list[str], weights: np.ndarray) -> tuple[tuple[str, str, bool], ...]:
    """Whether the blend stream and the palettes on the mesh still match its weights and faces.

    weights : (V, G) float32, the deforming groups ``names``, in group order
    """
    stored = [
        (what, operator, mesh.get(key))
        for what, operator, key in (
            ("Blend stream", "Limit Influences", STREAM_SOURCE),
            ("Palettes", "Build Palette", PALETTE_SOURCE_PROPERTY),
        )
        if key in mesh
    ]
    if not stored:
        return ()
    current = fingerprint_from_rows([weights.T], names, len(mesh.vertices), bridge.read_face_corners(mesh))
    return tuple((what, operator, source == current) for what, operator, source in stored)


_FACTS: dict[str, MeshFacts] = {}


def cached_facts(obj: bpy.types.Object) -> MeshFacts | None:
    """The facts of the last Refresh of this object, or None."""
    return _FACTS.get(obj.name_full)


# --- Live counts: recounted by a handler after each weight change, no Refresh ----------------------

# Above this many vertices the handler does not count: the panel shows Refresh's facts and says why.
# Measured (bench/stages/live_counts.py, 2 shared cores, bpy 5.0.1, 64 groups): a count takes 6, 10.5,
# 29 and 100 ms at 10k, 30k, 100k and 300k vertices, and 2.5 to 3 times that while other processes
# wrote to the same disk (the count is mostly the bridge's weight read: the mesh written to a
# temporary .blend and parsed). 50k keeps the one count after a stroke near 30 ms on a busy machine.
LIVE_COUNT_MAX_VERTICES = 50_000


@dataclass(frozen=True)
class LiveCounts(_WeightCounts):
    """The weight counts of one mesh object as of its last weight change (`count_live`).

    influence_histogram : entry k is the number of vertices with exactly k non-zero deforming weights
    seconds             : what counting took
    """

    vertex_count: int
    group_names: tuple[str, ...]
    influence_histogram: tuple[int, ...]
    unnormalized: int
    undeformed: int
    invalid: int
    seconds: float


# Object name_full -> its live counts, or the sentence saying why there are none; and its mesh's name_full. Never saved.
_LIVE: dict[str, LiveCounts | str] = {}
_LIVE_MESHES: dict[str, str] = {}


def count_live(obj: bpy.types.Object, scene: bpy.types.Scene, max_vertices: int | None = None) -> LiveCounts | str:
    """The mesh's weight counts, or why the panel has no live counts for it. Writes nothing.

    max_vertices : the size above which it does not count (None: `LIVE_COUNT_MAX_VERTICES`; the bench lifts it)

    Only the .blend file route reads the weights here: the Geometry Nodes
    fallback adds an object to the scene, which a handler must not do.
    """
    vertex_count = len(obj.data.vertices)
    limit = LIVE_COUNT_MAX_VERTICES if max_vertices is None else max_vertices
    if vertex_count > limit:
        return f"Live counts off above {limit} vertices: press Refresh"
    if obj.mode == "EDIT" or obj.data.is_editmode:
        return "Live counts off in Edit Mode: press Refresh"
    started = time.perf_counter()
    names = _deform_group_names(obj)
    with vertex_groups.DeformInputReader(obj, scene) as reader:
        entries = reader.read_weight_entries(names) if names else None
    if entries is None and names:
        return "Live counts off for this mesh (linked, no temporary folder, or a group listed twice): press Refresh"
    vertices = entries.vertices if entries is not None else np.zeros(0, np.int32)
    weights = entries.weights if entries is not None else np.zeros(0, np.float32)
    histogram, unnormalized, undeformed, invalid = weight_facts_from_entries(vertex_count, vertices, weights)
    return LiveCounts(
        vertex_count=vertex_count,
        group_names=tuple(g.name for g in obj.vertex_groups),
        influence_histogram=histogram,
        unnormalized=unnormalized,
        undeformed=undeformed,
        invalid=invalid,
        seconds=time.perf_counter() - started,
    )


def live_counts(obj: bpy.types.Object) -> LiveCounts | str | None:
    """The handler's last counts of this object, the reason it has none, or None before its first count."""
    return _LIVE.get(obj.name_full)


def shown_weight_counts(obj: bpy.types.Object) -> tuple[LiveCounts | MeshFacts | None, str | None]:
    """(the counts the panel shows, why they are not live): the live counts while current, else Refresh's facts."""
    live = live_counts(obj)
    if _current(live, obj):
        return live, None
    return cached_facts(obj), live if isinstance(live, str) else None


def _current(live: LiveCounts | str | None, obj: bpy.types.Object) -> bool:
    """Whether ``live`` counts this object's mesh as it is: its mesh (not a deleted object's of the same name), groups, size."""
    return isinstance(live, LiveCounts) and live.is_current(obj) and _LIVE_MESHES.get(obj.name_full) == obj.data.name_full


def _recount(obj: bpy.types.Object | None, scene: bpy.types.Scene) -> None:
    """Count the active mesh into `_LIVE`; a failure becomes the panel's sentence, never a traceback in a handler."""
    if obj is None or obj.type != "MESH":
        return
    _LIVE_MESHES[obj.name_full] = obj.data.name_full
    try:
        _LIVE[obj.name_full] = count_live(obj, scene)
    except Exception as error:  # noqa: BLE001 (a handler's traceback would repeat on every update: say it in the panel)
        reason = str(error) if isinstance(error, VBlendError) else f"{type(error).__name__}: {error}"
        _LIVE[obj.name_full] = f"Live counts failed ({reason}): press Refresh"
    _redraw_panels()


def _redraw_panels() -> None:
    """Tag the areas that show the panel (Properties, 3D View) for redraw; none headless."""
    manager = bpy.context.window_manager
    for window in manager.windows if manager is not None else ():
        for area in window.screen.areas if window.screen is not None else ():
            if area.type in ("PROPERTIES", "VIEW_3D"):
                area.tag_redraw()


# With a UI, a count waits until the weights have not changed for this long: a stroke's many
# updates are counted once, after it, and never slow it down. Headless (no event loop, no
# timers, no strokes) each update is counted at once.
SETTLE_SECONDS = 0.2
# Objects (name_full) waiting for their count, with their (scene, view layer) names; the time of the last change.
_PENDING: dict[str, tuple[str, str]] = {}
_last_change = 0.0


def _recount_soon(
    obj: bpy.types.Object, scene: bpy.types.Scene, view_layer: bpy.types.ViewLayer, defer: bool | None = None
) -> None:
    """Count now headless; with a UI (``defer``), once no weight has changed for `SETTLE_SECONDS` (a timer)."""
    global _last_change
    if defer is None:
        defer = not bpy.app.background
    if not defer:
        _recount(obj, scene)
        return
    _PENDING[obj.name_full] = (scene.name, view_layer.name)
    _last_change = time.monotonic()
    if not bpy.app.timers.is_registered(_count_settled):
        bpy.app.timers.register(_count_settled, first_interval=SETTLE_SECONDS)


def _count_settled() -> float | None:
    """The timer: count the waiting objects once the weights settled; else come back when they may have."""
    wait = SETTLE_SECONDS - (time.monotonic() - _last_change)
    if wait > 0:
        return wait
    pending = dict(_PENDING)
    _PENDING.clear()
    for name, (scene_name, layer_name) in pending.items():
        scene = bpy.data.scenes.get(scene_name)
        view_layer = scene.view_layers.get(layer_name) if scene is not None else None
        found = [o for o in view_layer.objects if o.name_full == name] if view_layer is not None else []
        if found:
            _recount(found[0], scene)
    return None


@bpy.app.handlers.persistent
def _recount_after_depsgraph_update(scene, depsgraph) -> None:
    """After an update that changed the active mesh's geometry (weights among it), or its first: recount it."""
    if in_command_line_run():  # no panel there to show them
        return
    updated = {
        update.id.original.name_full
        for update in depsgraph.updates
        if update.is_updated_geometry and isinstance(update.id, bpy.types.Mesh)
    }
    obj = depsgraph.view_layer.objects.active
    active = obj.name_full if obj is not None and obj.type == "MESH" else None
    # Another object's mesh changed (a script, an operator on every selected object): its counts are
    # stale, and it is counted again when it becomes the active one.
    for name in [name for name, mesh in _LIVE_MESHES.items() if mesh in updated and name != active]:
        _LIVE.pop(name, None)
        _LIVE_MESHES.pop(name, None)
    # A deleted group tags the object, not its mesh; an object renamed to a deleted one's name was never counted.
    stale = isinstance(_LIVE.get(active), LiveCounts) and not _current(_LIVE[active], obj)
    if active is not None and (active not in _LIVE or obj.data.name_full in updated or stale):
        _recount_soon(obj, depsgraph.scene, depsgraph.view_layer)


@bpy.app.handlers.persistent
def _recount_after_undo(*_args) -> None:
    """Undo and redo reload the data (the IDs may be new): recount the active mesh."""
    _LIVE.clear()
    _LIVE_MESHES.clear()
    _PENDING.clear()
    if in_command_line_run():  # no panel there to show them
        return
    view_layer = bpy.context.view_layer
    obj = view_layer.objects.active if view_layer is not None else None
    if obj is not None and obj.type == "MESH":
        _recount_soon(obj, bpy.context.scene, view_layer)


class VBLEND_OT_refresh_facts(verbs.VerbJobOperator, bpy.types.Operator):
    """Count influences, unnormalized and undeformed vertices of the active mesh for the Vertex Blending panel (Esc cancels)"""

    bl_idname = "vblend.refresh_facts"
    bl_label = "Refresh Facts"
    bl_options = {"REGISTER"}
    job_status = "Counting influences"

    # Refresh only reads, and counts every group when no armature deforms the mesh.
    poll = mesh_poll(armature=False, editable=False)

    def reported(self, context, plan: FactsPlan, _report: dict) -> set[str]:
        obj, facts = plan.obj, plan.facts
        cap = context.scene.vblend.max_influences
        self.report(
            {"INFO"},
            f"'{obj.name}': {facts.vertex_count} vertices, up to {facts.max_influences} influences, "
            f"{facts.over_cap(cap)} over the cap of {cap}, {facts.unnormalized} unnormalized, "
            f"{facts.undeformed} undeformed",
        )
        return {"FINISHED"}


# --- Buttons ---------------------------------------------------------------

def _operator_button(layout, verb: str, settings) -> None:
    """A button for ``vblend.<verb>`` with the scene's settings filled in; nothing if it is not registered."""
    verbs.operator_button(layout, verb, settings)


def _draw_armatures(layout, obj) -> None:
    armatures = deforming_armatures(obj, include_disabled=True)
    if not armatures:
        layout.label(text="No armature deforms this mesh", icon="ERROR")
    for armature, label in ((d.armature, "parent" if d.modifier is None else d.modifier.name) for d in armatures):
        if armature is None:
            layout.label(text=f"{label}: no armature object", icon="ERROR")
        else:
            layout.label(text=f"{armature.name} ({label})", icon="ARMATURE_DATA")


def _draw_weight_facts(layout, obj, settings) -> None:
    """The live counts, else those of the last Refresh (never computed here)."""
    facts, not_live = shown_weight_counts(obj)
    col = layout.column(align=True)
    if not_live is not None:
        col.label(text=not_live, icon="INFO")
    if facts is None:
        col.label(text="Weights not counted yet", icon="INFO")
        return
    if isinstance(facts, LiveCounts):
        col.label(text="Live counts (no Refresh needed)", icon="CHECKMARK")
    elif not facts.is_current(obj):
        col.label(text="Out of date: vertices or groups changed", icon="ERROR")
    cap = settings.max_influences
    over = facts.over_cap(cap)
    col.label(text=f"Max influences found: {facts.max_influences}")
    row = col.row()
    row.alert = over > 0
    row.label(text=f"Over the cap of {cap}: {over} of {facts.vertex_count}")
    row = col.row()
    row.alert = facts.unnormalized > 0
    row.label(text=f"Unnormalized: {facts.unnormalized}")
    if facts.undeformed:
        col.label(text=f"Undeformed (total weight <= 1e-4): {facts.undeformed}", icon="INFO")
    if facts.invalid:
        row = col.row()
        row.alert = True
        row.label(text=f"NaN, infinite, negative or huge weights: {facts.invalid}", icon="ERROR")


def _draw_written(layout, obj, what: str) -> None:
    """Whether the blend stream or the palettes on the mesh still match, as of the last Refresh."""
    facts = cached_facts(obj)
    for name, operator, current in facts.written if facts is not None else ():
        if name != what:
            continue
        row = layout.row()
        row.alert = not current
        if current:
            row.label(text=f"{name}: matches the weights and faces", icon="CHECKMARK")
        else:
            row.label(text=f"{name}: stale, weights or faces changed since {operator}", icon="ERROR")


def _scene_settings(layout, scene):
    """A column for settings of the scene (shared by every mesh, saved with the file), headed as such."""
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.label(text=f"Scene '{scene.name}' settings", icon="SCENE_DATA")
    return col


def draw_main(layout, obj, scene) -> None:
    """The top of the panel: who deforms the mesh, the weight counts, the frame range (a scene setting)."""
    settings = scene.vblend
    box = layout.box()
    _draw_armatures(box, obj)
    _draw_weight_facts(box, obj, settings)
    _operator_button(box.row(), "refresh_facts", settings)
    col = _scene_settings(layout, scene)
    col.prop(settings, "use_action_range")
    sub = col.column(align=True)
    sub.enabled = not settings.use_action_range
    sub.prop(settings, "frame_start")
    sub.prop(settings, "frame_end")
    col.prop(settings, "frame_step")


def draw_influences(layout, obj, scene) -> None:
    settings = scene.vblend
    col = _scene_settings(layout, scene)
    col.prop(settings, "max_influences")
    col.prop(settings, "method")
    col.prop(settings, "quantize")
    _draw_written(layout, obj, "Blend stream")
    col = layout.column(align=True)
    for verb in ("limit_influences", "restore_influences", "select_over_limit"):
        _operator_button(col, verb, settings)


def draw_palette(layout, obj, scene) -> None:
    settings = scene.vblend
    col = _scene_settings(layout, scene)
    col.prop(settings, "profile")
    if settings.profile == CUSTOM_ID:
        col.prop(settings, "palette_size")
    col.prop(settings, "fit_faces")
    facts = cached_facts(obj)
    subsets = dict(facts.subsets).get(settings.profile) if facts is not None else None
    if subsets is not None:
        layout.label(text=f"Draw calls for {settings.profile}: {subsets}", icon="GROUP_BONE")
    _draw_written(layout, obj, "Palettes")
    col = layout.column(align=True)
    for verb in ("build_palette", "select_over_palette"):
        _operator_button(col, verb, settings)


def draw_bake_and_export(layout, obj, scene) -> None:
    keys = obj.data.shape_keys
    names = keys.key_blocks.keys() if keys is not None else []
    baked = len(baked_keys(obj))
    if not names:
        layout.label(text="No shape keys", icon="SHAPEKEY_DATA")
    else:
        layout.label(text=f"Shape keys: {len(names)}, baked frames: {baked}", icon="SHAPEKEY_DATA")
    col = layout.column(align=True)
    for verb in ("bake_shape_keys", "export_frames"):
        _operator_button(col, verb, scene.vblend)


def draw_verify(layout, obj, scene) -> None:
    settings = scene.vblend
    col = _scene_settings(layout, scene)
    col.prop(settings, "tolerance")
    result = results.last_verify(obj)
    if result is None:
        layout.label(text="Not verified yet", icon="QUESTION")
    else:
        verdict = "passed" if result.passed else "FAILED"
        row = layout.row()
        row.alert = not result.passed
        row.label(
            text=f"Verify {verdict}: "
            + (
                f"{result.max_error_relative:.3g} of the diagonal"
                if result.max_error_relative is not None
                else f"max error {result.max_error:.3g} ({result.relative_error_undefined})"
            ),
            icon="CHECKMARK" if result.passed else "CANCEL",
        )
    _operator_button(layout, "verify", settings)


# (subpanel id, label, draw function, closed by default): the less used ones start closed.
SECTIONS = (
    ("influences", "Influences", draw_influences, False),
    ("palette", "Palette", draw_palette, True),
    ("bake_export", "Bake and Export", draw_bake_and_export, True),
    ("verify", "Verify", draw_verify, False),
)


def draw_vblend(layout, obj, scene) -> None:
    """The whole panel with every subpanel open, for mesh object ``obj``; reads only cached or per-object data."""
    draw_main(layout, obj, scene)
    for _key, _label, draw, _closed in SECTIONS:
        draw(layout, obj, scene)


class _VBlendPanel:
    bl_label = "Vertex Blending"

    @classmethod
    def poll(cls, context):
        obj = context.object
        return obj is not None and obj.type == "MESH"

    def draw(self, context):
        draw_main(self.layout, context.object, context.scene)


class VBLEND_PT_mesh_data(_VBlendPanel, bpy.types.Panel):
    """Object Data properties of a mesh, after Vertex Groups and Shape Keys."""

    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "data"


class VBLEND_PT_weight_paint(_VBlendPanel, bpy.types.Panel):
    """3D View sidebar, tab 'vblend', in Weight Paint mode."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "vblend"

    @classmethod
    def poll(cls, context):
        return context.mode == "PAINT_WEIGHT" and super().poll(context)


def _section_draw(draw):
    """A Panel.draw(self, context) for a section's draw function (Blender checks the argument count)."""

    def panel_draw(self, context):
        draw(self.layout, context.object, context.scene)

    return panel_draw


def _subpanels(parent: type) -> tuple[type, ...]:
    """The SECTIONS as subpanels of ``parent`` (each parent needs its own classes)."""
    made = []
    for key, label, draw, closed in SECTIONS:
        attributes = {
            "bl_label": label,
            "bl_parent_id": parent.__name__,
            "bl_space_type": parent.bl_space_type,
            "bl_region_type": parent.bl_region_type,
            "bl_options": {"DEFAULT_CLOSED"} if closed else set(),
            "poll": parent.poll,  # bound to the parent: the subpanel shows where the panel does
            "draw": _section_draw(draw),
            "__doc__": f"The {label} part of the Vertex Blending panel.",
        }
        for name in ("bl_context", "bl_category"):
            if hasattr(parent, name):
                attributes[name] = getattr(parent, name)
        made.append(type(f"{parent.__name__}_{key}", (bpy.types.Panel,), attributes))
    return tuple(made)


SUBPANELS = {parent: _subpanels(parent) for parent in (VBLEND_PT_mesh_data, VBLEND_PT_weight_paint)}


# --- Menus: F3 finds an operator through a menu entry --------------------------------------------------



class VBLEND_MT_vertex_blending(bpy.types.Menu):
    """Every vblend operator (Object and Weights menus), so that F3 finds each one"""

    bl_idname = "VBLEND_MT_vertex_blending"
    bl_label = "Vertex Blending"

    def draw(self, context):
        settings = context.scene.vblend
        for verb in verbs.menu_order():
            _operator_button(self.layout, verb, settings)


def draw_vertex_blending_menu(self, context) -> None:
    """The Vertex Blending submenu in the 3D View's Object menu (Object Mode) and Weights menu (Weight Paint)."""
    self.layout.separator()
    self.layout.menu(VBLEND_MT_vertex_blending.bl_idname)


def draw_select_menu(self, context) -> None:
    """Select Over Limit and Select Over Palette in Edit Mode's Select menu."""
    settings = context.scene.vblend
    self.layout.separator()
    for verb in ("select_over_limit", "select_over_palette"):
        _operator_button(self.layout, verb, settings)


def draw_vertex_group_menu(self, context) -> None:
    """Entries in the Vertex Group specials menu (MESH_MT_vertex_group_context_menu)."""
    settings = context.scene.vblend
    self.layout.separator()
    for verb in verbs.menu_entries("vertex_group"):
        _operator_button(self.layout, verb, settings)


def draw_shape_key_menu(self, context) -> None:
    """Entries in the Shape Key specials menu (MESH_MT_shape_key_context_menu)."""
    settings = context.scene.vblend
    self.layout.separator()
    for verb in verbs.menu_entries("shape_key"):
        _operator_button(self.layout, verb, settings)


# (menu, entry): where vblend adds itself.
MENU_ENTRIES = (
    ("VIEW3D_MT_object", draw_vertex_blending_menu),
    ("VIEW3D_MT_paint_weight", draw_vertex_blending_menu),
    ("VIEW3D_MT_select_edit_mesh", draw_select_menu),
    ("MESH_MT_vertex_group_context_menu", draw_vertex_group_menu),
    ("MESH_MT_shape_key_context_menu", draw_shape_key_menu),
)


@bpy.app.handlers.persistent
def _forget_facts(*_args) -> None:
    """A newly loaded file starts with no cached facts or live counts."""
    _FACTS.clear()
    _LIVE.clear()
    _LIVE_MESHES.clear()
    _PENDING.clear()


# (handler list, handler): registered and removed with the extension; persistent across file loads.
HANDLERS = (
    ("load_post", _forget_facts),
    ("depsgraph_update_post", _recount_after_depsgraph_update),
    ("undo_post", _recount_after_undo),
    ("redo_post", _recount_after_undo),
)


verbs.declare(
    verbs.Verb(
        "refresh_facts", "Refresh", "FILE_REFRESH", menus={"facts": 10, "vertex_group": 40}, plan=plan_facts, apply=apply_facts
    )
)

classes = (
    VBLEND_OT_refresh_facts,
    VBLEND_MT_vertex_blending,
    VBLEND_PT_mesh_data,
    VBLEND_PT_weight_paint,
    *(sub for subs in SUBPANELS.values() for sub in subs),
)


def register() -> None:
    for menu, entry in MENU_ENTRIES:
        getattr(bpy.types, menu).append(entry)
    for name, handler in HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        if handler not in handlers:
            handlers.append(handler)


def unregister() -> None:
    for menu, entry in reversed(MENU_ENTRIES):
        getattr(bpy.types, menu).remove(entry)
    for name, handler in HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        while handler in handlers:
            handlers.remove(handler)
    if bpy.app.timers.is_registered(_count_settled):
        bpy.app.timers.unregister(_count_settled)
    _FACTS.clear()
    _LIVE.clear()
    _LIVE_MESHES.clear()
    _PENDING.clear()
