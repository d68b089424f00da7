"""`vblend.verify`: the kernel against Blender's own Armature modifier, frame by frame."""

from __future__ import annotations

import dataclasses

import bpy
import numpy as np

from ...vblend_addon.errors import InvalidRigError
from ...vblend_addon.metrics import bounding_diagonal
from ...vblend_addon.parallel import Background, blas_threads
from ...vblend_addon.skinning import FRAME_BLOCK
from ...vblend_addon.verification import (
    DEFAULT_TOLERANCE,
    VerifyReport,
    build_report,
    displacements,
    frame_error,
    require_tolerance,
)
from .. import bridge, results
from ..common import (
    heat_colors,
    require_free_attribute_names,
    restored_frame,
    show_color_attribute,
    uses_action_range,
    viewport_disabled,
    write_json_report,
)
from ..jobs import StepJob, run_steps
from ..names import VERIFY_HEATMAP
from ..scene.discovery import armatures_in_rest_position, other_users, resolve_frames
from ..scene.polls import mesh_poll
from ..scene.reading import read_rig
from ..scene.refusals import require_editable, require_mesh
from ..transaction import Transaction
from . import registry as verbs
from .options import FRAMES, REPORT_PATH, TOLERANCE, Option

__all__ = ["verify_object", "verify_steps", "plan_verify", "apply_verify", "VerifyPlan", "VBLEND_OT_verify"]


def _require_evaluated(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> None:
    """InvalidRigError when Blender does not evaluate ``obj`` in this view layer: there is no deformation to compare with."""
    if obj.evaluated_get(depsgraph).is_evaluated:
        return
    view_layer = depsgraph.view_layer
    if not any(o == obj for o in view_layer.objects):  # by identity: a linked and a local object may share a name
        where = f"is not in view layer '{view_layer.name}' (not in the scene, or its collection is excluded)"
    else:
        where = "is disabled in viewports (itself or its collection)"
    raise InvalidRigError(
        f"Mesh '{obj.name}' {where}, so Blender does not deform it here and there is nothing to compare with: "
        "enable it in the view layer to verify."
    )


def verify_object(obj, scene, frames: list[int], tolerance: float = DEFAULT_TOLERANCE) -> VerifyReport:
    """Compare vblend's deformation of ``obj`` with Blender's at each frame; the scene is left as it was."""
    return run_steps(verify_steps(obj, scene, frames, tolerance))


def verify_steps(obj, scene, frames: list[int], tolerance: float = DEFAULT_TOLERANCE):
    """`verify_object` as steps (operators/jobs.py): yields after each frame read, returns the VerifyReport.

    Frame by frame, Blender sets the frame (its Armature modifier) and the
    result is read; every `FRAME_BLOCK` frames vblend evaluates the block
    (one kernel call: `DeformStack.evaluate_frames`) and compares it, in
    frame order. It writes nothing: closing it puts the frame and the paused
    modifiers back.
    """
    tolerance = require_tolerance(tolerance, "Verify")
    require_mesh(obj)
    rest = bridge.read_positions(obj.data)
    diagonal = bounding_diagonal(rest)
    vertex_max = np.zeros(len(rest), np.float32)
    results = []
    largest = [float(np.abs(rest).max()) if rest.size else 0.0]
    with restored_frame(scene), read_rig(obj, scene) as rig, viewport_disabled(obj, rig.trailing_modifiers):
        rig.stack.track_order = True  # Preserve Volume: which vertices the weight order could matter for
        depsgraph = bpy.context.evaluated_depsgraph_get()  # frame_set evaluates this same depsgraph
        # No shape keys and nothing before the armature: the input is the stored positions on every frame.
        fixed_input = rest if rig.input_is_stored_positions else None
        ours_block = None  # (FRAME_BLOCK, V, 3) float32, reused by every block
        mesh_name = obj.name  # read here: `compare` runs on the background thread, which reads no bpy data

        def read_frame(frame: int):
            scene.frame_set(frame)
            _require_evaluated(obj, depsgraph)
            reference = bridge.read_evaluated_positions(obj, depsgraph)
            positions = fixed_input if fixed_input is not None else rig.input_positions(depsgraph)
            return frame, reference, positions, rig.poses(depsgraph)

        def compare(block: list) -> None:
            nonlocal ours_block
            if ours_block is None:
                ours_block = np.empty((FRAME_BLOCK, len(rest), 3), np.float32)
            positions = [item[2] for item in block]  # frames sharing one array blend together
            evaluated = rig.stack.evaluate_frames(positions, [item[3] for item in block], out=ours_block[: len(block)])
            for (frame, reference, _, _), ours in zip(block, evaluated, strict=True):
                if reference.shape != ours.shape:
                    raise InvalidRigError(
                        f"Mesh '{mesh_name}': Blender's result has {len(reference)} vertices and vblend's "
                        f"{len(ours)}: something after the armature changes the topology."
                    )
                distances = displacements(reference, ours)
                results.append(frame_error(frame, reference, ours, diagonal, distances))
                np.maximum(vertex_max, distances, out=vertex_max)  # NaN stays NaN: shown red
                largest[0] = max(largest[0], _largest_finite(reference))

        # Frames are read one by one and compared FRAME_BLOCK at a time (one kernel call a block),
        # each block on a background thread while Blender evaluates the next frames (`Background`;
        # it waits for one block before starting the next, so `ours_block` is never shared).
        # BLAS on one thread for the whole loop: its idle workers would spin on the cores the
        # next frame_set evaluates on (`parallel.blas_threads`), and a background job must not
        # change its thread count while this thread does.
        block = []
        with blas_threads(1), Background() as background:
            for i, frame in enumerate(frames):
                block.append(read_frame(frame))
                if len(block) == FRAME_BLOCK or i == len(frames) - 1:
                    background.run(compare, block)
                    block = []
                yield
        labels = tuple(m.name for m in rig.stack.modifiers)
        ignored = rig.ignored_groups
        after = rig.trailing_modifiers
        order = tuple(
            {
                "modifier": labels[i],
                "vertices": int(found.sum()),
                "first_vertices": np.flatnonzero(found)[:_ORDER_VERTICES_LISTED].tolist(),
                # Read from the mesh: these vertices are reproduced in Blender's order.
                "order_read": rig.stack.modifiers[i].weight_order == "JOINED",
            }
            for i, found in sorted(rig.stack.order_sensitive.items())
        )
    report = build_report(obj.name, labels, rest, results, tolerance, ignored, largest[0], vertex_max)
    return dataclasses.replace(report, modifiers_not_compared=after, preserve_volume_order=order)


# How many order-sensitive vertices the report lists by number (all are counted).
_ORDER_VERTICES_LISTED = 100


def _largest_finite(positions: np.ndarray) -> float:
    """Largest |coordinate| of (V, 3) positions, ignoring NaN and infinities."""
    if positions.size == 0:
        return 0.0
    # Two reductions, no (V, 3) |x| array per frame; NaN or infinity falls through to the filter.
    largest = max(float(positions.max()), -float(positions.min()))
    if np.isfinite(largest):
        return largest
    finite = positions[np.isfinite(positions)]
    return float(np.abs(finite).max()) if finite.size else 0.0


class VBLEND_OT_verify(verbs.VerbJobOperator, bpy.types.Operator):
    """Check vblend's deformation against Blender's Armature modifier, frame by frame (Esc cancels)"""

    bl_idname = "vblend.verify"
    bl_label = "Verify Against Blender"
    # UNDO: the optional heatmap is the one thing verify writes.
    bl_options = {"REGISTER", "UNDO"}
    job_status = "Verifying against Blender"
    # Its properties come from the verb's options (below; `verbs.add_option_properties`).

    # Verify only reads (its heatmap is refused on linked data by `_plan_steps`): linked rigs can be checked.
    poll = mesh_poll(editable=False)

    def reported(self, context, plan: VerifyPlan, _report: dict) -> set[str]:
        obj = context.active_object
        report = plan.report
        summary = report.summary()
        resting = armatures_in_rest_position(obj)
        if resting:
            names = ", ".join(f"'{name}'" for name in resting)
            summary += f"; armature {names} is in Rest Position: nothing deforms, only the rest shape was compared"
        shared_with = other_users(obj) if self.write_heatmap else []
        if shared_with:
            names = ", ".join(f"'{name}'" for name in shared_with)
            summary += f"; the mesh is shared: {names} show the heatmap too"
        self.report({"INFO"} if report.passed and not shared_with and not resting else {"WARNING"}, summary)
        if self.write_heatmap:
            show_color_attribute(context)
        return {"FINISHED"}


@dataclasses.dataclass(frozen=True)
class VerifyPlan:
    """What `apply_verify` writes: the comparison, and whether to show it as a heatmap or a JSON report."""

    obj: bpy.types.Object
    report: VerifyReport
    write_heatmap: bool
    report_path: str
    settings: dict = dataclasses.field(default_factory=dict)  # the report's echo of the options


def plan_verify(obj, scene, values) -> StepJob:
    """Verify's plan as a StepJob, one step per frame (the verb's entry point): its result is a VerifyPlan.

    values : use_action_range, frame_start/end/step, tolerance, write_heatmap, report_path
             (the operator, or the command line's namespace)
    """
    frames = resolve_frames(obj, scene, uses_action_range(values), values.frame_start, values.frame_end, values.frame_step)
    return StepJob(_plan_steps(obj, scene, frames, values), len(frames) + 1, label=f"Verify '{obj.name}'")


def _plan_steps(obj, scene, frames: list[int], values):
    write = bool(getattr(values, "write_heatmap", False))
    if write:
        require_editable(obj)  # the heatmap is an attribute of the mesh: lost on save when linked
    report = yield from verify_steps(obj, scene, frames, values.tolerance)
    if write:
        require_free_attribute_names(obj, [VERIFY_HEATMAP], "Verify")
    return VerifyPlan(obj, report, write, getattr(values, "report_path", "") or "", verbs.settings_echo("verify", values))


def apply_verify(plan: VerifyPlan) -> dict:
    """Write the heatmap, then the JSON report (a failure of either puts the heatmap back); the report dict."""
    obj, report = plan.obj, plan.report
    # The report last, once the mesh holds the heatmap it goes with; a failure of either
    # puts the heatmap back and leaves an earlier report as it was.
    with Transaction(obj, attributes=[VERIFY_HEATMAP] if plan.write_heatmap else []):
        if plan.write_heatmap:
            write_heatmap(obj, report.vertex_max_error, report.allowed_error)
        if plan.report_path:
            write_json_report(plan.report_path, report.to_dict() | {"settings": plan.settings}, "verify")
    _remember(obj, report)
    return report.to_dict() | {"settings": plan.settings}


def write_heatmap(obj, vertex_error: np.ndarray, allowed: float) -> None:
    """vertex_error : (V,) float64. Colors run blue (0) to red (the allowed error and above)."""
    scale = allowed if allowed > 0 else float(vertex_error.max(initial=0.0)) or 1.0
    with Transaction(obj, attributes=[VERIFY_HEATMAP]):
        bridge.write_point_colors(obj.data, VERIFY_HEATMAP, heat_colors(vertex_error / scale))


def _remember(obj, report: VerifyReport) -> None:
    """Keep the last result for the panel (runtime only, not saved: operators/results.py)."""
    results.remember_verify(obj, report)


verbs.declare(
    verbs.Verb(
        "verify",
        "Verify",
        "CHECKMARK",
        settings={**verbs.FRAME_SETTINGS, "tolerance": "tolerance"},
        menus={"panel": 10, "vertex_group": 50, "shape_key": 30},
        cli="verify",
        help="compare vblend's deformation with Blender's, frame by frame",
        options=(
            FRAMES.variant(cli_help="frames to compare (default: the armature's action; else the scene's)"),
            TOLERANCE.variant(
                cli_help="allowed error, a fraction of the mesh's bounding-box diagonal; over it the file exits 1"
            ),
            REPORT_PATH,
            Option(
                "write_heatmap",
                "bool",
                "Error Heatmap",
                f"Write each vertex's worst error as the color attribute '{VERIFY_HEATMAP}' and show it",
                default=False,
                flag=None,
            ),
        ),
        plan=plan_verify,
        apply=apply_verify,
        passed=lambda report, _values: {"passed": bool(report["passed"])},
        summary=lambda plan, _report: plan.report.summary(),
    )
)

classes = (VBLEND_OT_verify,)
