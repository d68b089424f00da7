"""`vblend.build_palette`: split a mesh into draw calls whose bones fit a hardware palette.

What is written on the mesh (``obj.data``), replacing any earlier result:

* ``vblend_subset``: FACE-domain INT attribute, the subset (draw call) of each face;
* ``vblend_palettes``: custom property, one list of bone names per subset, in
  palette slot order (slot i of subset s is ``vblend_palettes[s][i]``);
* ``vblend_palette_profile`` (profile id), ``vblend_palette_size`` (matrices
  per draw call after halving for normals), ``vblend_palette_max_influences``
  and ``vblend_palette_fit_faces``: custom properties, the settings the
  palettes were built for (re-running `partition_palette` with them on the
  same weights gives the same subsets, fitted weights included);
* with Show Colors, ``vblend_subset_color``: a CORNER-domain BYTE_COLOR
  attribute, each corner coloured by its face's subset, made the active colour
  (Blender's viewport shows only POINT and CORNER colours, so a FACE-domain
  colour would not display). Without Show Colors an earlier one is removed, so
  colours never show stale subsets.

Influences come from the mesh's one deforming armature (an ARMATURE parent or
an Armature modifier); a mesh that several armatures deform is refused, since
a palette indexes one skeleton. A vertex used by a face with more influences
than the profile blends is refused, naming the vertex and pointing to
`vblend.limit_influences`; with Fit Faces on a non-indexed profile, fitting
itself reduces those vertices (inside each face to the face's matrices).

Everything is computed before anything is written; a failure while writing
puts back the attributes and properties as they were.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import bpy
import numpy as np

from ...vblend_addon.errors import InvalidRigError, PaletteFitError
from ...vblend_addon.influences import Influences, sort_slots
from ...vblend_addon.metrics import bounding_diagonal
from ...vblend_addon.palette import (
    FittingError,
    FittingErrorMeter,
    PalettePartition,
    PaletteReport,
    face_bone_counts,
    partition_palette,
    require_drawn_influences_fit,
    subset_colors,
)
from ...vblend_addon.profiles import (
    CUSTOM_ID,
    HardwareProfile,
    effective_palette_size,
    resolve_profile,
)
from ...vblend_addon.provenance import fingerprint_from_influences
from .. import bridge
from ..common import (
    guarded,
    require_free_attribute_names,
    restored_frame,
    show_color_attribute,
    write_json_report,
)
from ..jobs import Offload, StepJob
from ..names import PALETTE_FIT_FACES_PROPERTY as FIT_FACES_PROPERTY
from ..names import PALETTE_INFLUENCES_PROPERTY as INFLUENCES_PROPERTY
from ..names import PALETTE_PROFILE_PROPERTY as PROFILE_PROPERTY
from ..names import PALETTE_PROPERTIES as _PROPERTIES
from ..names import PALETTE_SIZE_PROPERTY as SIZE_PROPERTY
from ..names import PALETTE_SOURCE_PROPERTY as SOURCE_PROPERTY
from ..names import PALETTES_PROPERTY, SUBSET_ATTRIBUTE
from ..names import SUBSET_COLOR_ATTRIBUTE as COLOR_ATTRIBUTE
from ..scene.discovery import other_users, resolve_frames
from ..scene.polls import mesh_poll
from ..scene.reading import MeshRig, read_rig
from ..scene.refusals import require_editable, require_mesh, require_one_skeleton, require_one_weighted_armature
from ..transaction import Transaction, set_active_names
from . import registry as verbs
from .options import FIT_FACES, MAX_INFLUENCES, PALETTE_SIZE, PROFILE, PROFILES_OWN, REPORT_PATH, Option
from .selection import select_faces, select_found, selection_report

__all__ = [
    "PalettePlan",
    "palette_steps",
    "plan_build_palette",
    "apply_build_palette",
    "apply_palette",
    "VBLEND_OT_build_palette",
]


@dataclass(frozen=True, eq=False)
class PalettePlan:
    """Everything `vblend.build_palette` writes, computed before writing.

    face_subset : (F,) int32, subset of each face
    palettes    : S tuples of bone names, slot order
    colors      : (C, 4) float32 linear RGBA per face corner, or None
    report      : the JSON report
    source      : fingerprint of the weights and faces, stored with the table
    """

    profile: HardwareProfile
    palette_size: int
    fit_faces: bool
    partition: PalettePartition
    bone_names: tuple[str, ...]
    face_subset: np.ndarray
    palettes: tuple[tuple[str, ...], ...]
    colors: np.ndarray | None
    report: dict
    source: str

    def summary(self, object_name: str) -> str:
        r = self.report
        fit = r["fitting"]
        if not fit["fitted_faces"]:
            fitted = "no face fitted"
        elif fit["max_error"] is None:
            fitted = f"{fit['fitted_faces']} faces fitted (max error not finite)"
        elif fit["max_error_relative"] is None:
            fitted = f"{fit['fitted_faces']} faces fitted (max error {fit['max_error']:.3g}; {fit['relative_error_undefined']})"
        else:
            fitted = (
                f"{fit['fitted_faces']} faces fitted (max error {fit['max_error']:.3g}, "
                f"{fit['max_error_relative']:.2e} of the diagonal)"
            )
        return (
            f"'{object_name}': {r['subset_count']} subsets for {self.profile.id} (palette {self.palette_size}), "
            f"{r['duplicated_vertices']} vertices duplicated, fill max {r['max_fill']} mean {r['mean_fill']:.1f}, "
            f"{fitted}"
        )


def _fitting_error(rig: MeshRig, influences: Influences, part: PalettePartition, frames: list[int], scene) -> FittingError:
    """Fit Faces' error over the frames (`FittingErrorMeter`): Blender gives each frame's positions and pose.

    A step generator (operators/jobs.py): yields after each frame measured.
    """
    mod = rig.stack.modifiers[0]
    meter = FittingErrorMeter(influences, part, bounding_diagonal(bridge.read_positions(rig.obj.data)))
    if meter.changed_count:
        for frame in frames:
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            meter.add(frame, rig.input_positions(depsgraph), rig.mesh_space_matrices(depsgraph), mod.mask)
            yield
    return meter.result(frames)


_ONE_SKELETON = "a palette indexes one skeleton"


def palette_frames(obj: bpy.types.Object, scene: bpy.types.Scene) -> list[int]:
    """The frames Fit Faces' error is measured on: the action's range, else the scene's."""
    return resolve_frames(obj, scene, True, scene.frame_start, scene.frame_end, 1, "Build Palette")


def palette_steps(
    obj: bpy.types.Object,
    scene: bpy.types.Scene,
    profile: HardwareProfile,
    blend_normals: bool = False,
    fit_faces: bool = False,
    show_colors: bool = False,
):
    """Read the mesh, partition its faces and compute the report, as steps (operators/jobs.py): the
    partition, then each frame of the fitting error (when Fit Faces changed a face). Returns the
    PalettePlan; it writes nothing.
    """
    require_mesh(obj)
    require_editable(obj)
    # CUSTOM arrives with the user's size filled in (`resolve_profile`).
    size = effective_palette_size(profile, blend_normals)
    frames = palette_frames(obj, scene)
    with restored_frame(scene), read_rig(obj, scene) as rig:
        mod = require_one_weighted_armature(rig, "split into palettes", _ONE_SKELETON)
        require_free_attribute_names(obj, [SUBSET_ATTRIBUTE, COLOR_ATTRIBUTE], "Build Palette")
        bone_names = mod.bone_names
        # Preserve Volume rigs are read in group order; fitting keeps each vertex's
        # first slot as its strongest bone, so the slots are sorted here.
        influences = Influences(*sort_slots(mod.influences.bone_indices, mod.influences.weights))
        face_starts, corner_verts = bridge.read_face_corners(obj.data)
        require_drawn_influences_fit(obj.name, influences, corner_verts, bone_names, profile, fit_faces)
        try:
            # The engine alone: on a worker thread in the modal path.
            part = yield Offload(
                lambda: partition_palette(
                    face_starts,
                    corner_verts,
                    influences,
                    size,
                    bone_count=len(bone_names),
                    fit_faces=fit_faces,
                    bone_names=bone_names,
                )
            )
        except PaletteFitError as error:
            raise PaletteFitError(f"Mesh '{obj.name}': {error}") from None
        fitting = yield from _fitting_error(rig, influences, part, frames, scene)
        source = fingerprint_from_influences(mod.influences, bone_names, (face_starts, corner_verts))
        modifier_label = mod.name
        armature_name = mod.armature_name
    palettes = tuple(tuple(bone_names[b] for b in pal) for pal in part.palettes)
    report = PaletteReport(
        object_name=obj.name,
        mesh_name=obj.data.name,
        modifier=modifier_label,
        armature=armature_name,
        profile=profile,
        blend_normals=bool(blend_normals),
        palette_size=size,
        fit_faces=bool(fit_faces),
        bones=tuple(bone_names),
        partition=part,
        vertex_count=influences.vertex_count,
        fitting=fitting,
        shared_with=tuple(other_users(obj)),
        written={
            "face_attribute": SUBSET_ATTRIBUTE,
            "palettes_property": PALETTES_PROPERTY,
            "color_attribute": COLOR_ATTRIBUTE if show_colors else None,
        },
    ).to_dict()
    colors = subset_colors(part.face_subset, face_starts) if show_colors else None
    return PalettePlan(profile, size, fit_faces, part, tuple(bone_names), part.face_subset, palettes, colors, report, source)


def _palette_transaction(obj: bpy.types.Object) -> Transaction:
    """Puts back everything `apply_palette` may write, if it or what follows it fails."""
    return Transaction(obj, attributes=[SUBSET_ATTRIBUTE, COLOR_ATTRIBUTE], properties=_PROPERTIES)


def _write(mesh: bpy.types.Mesh, plan: PalettePlan) -> None:
    """The write phase: attribute, table, colours (see the module docstring)."""
    saved_active = mesh.attributes.active.name if mesh.attributes.active is not None else None
    bridge.write_attribute(mesh, SUBSET_ATTRIBUTE, "FACE", "INT", plan.face_subset)
    mesh[PALETTES_PROPERTY] = [list(p) for p in plan.palettes]
    mesh[PROFILE_PROPERTY] = plan.profile.id
    mesh[SIZE_PROPERTY] = plan.palette_size
    mesh[INFLUENCES_PROPERTY] = plan.profile.max_influences
    mesh[FIT_FACES_PROPERTY] = plan.fit_faces
    mesh[SOURCE_PROPERTY] = plan.source
    colors = mesh.color_attributes
    active_color, render_color = colors.active_color_name or None, colors.default_color_name or None
    if plan.colors is not None:
        bridge.write_attribute(mesh, COLOR_ATTRIBUTE, "CORNER", "BYTE_COLOR", plan.colors)
        active_color = COLOR_ATTRIBUTE
    else:
        bridge.remove_attribute(mesh, COLOR_ATTRIBUTE)
    set_active_names(mesh, saved_active, active_color, render_color)
    mesh.update()


def apply_palette(obj: bpy.types.Object, plan: PalettePlan) -> None:
    """Write the plan on the mesh; on any failure, put back what was there."""
    mesh = obj.data
    if len(mesh.polygons) != plan.face_subset.size:
        raise InvalidRigError(f"Mesh '{obj.name}' changed since the palette was planned.")
    with _palette_transaction(obj):
        _write(mesh, plan)


# The hardware target shared by Build Palette and Select Over Palette (their options, below).
PALETTE_TARGET = (
    PROFILE.variant(cli_help="hardware target: how many bone matrices one draw call can use"),
    # The operators take 0, the profile's own; the settings hold Custom's size (`_palette_size_setting`).
    PALETTE_SIZE.variant(
        unset=PROFILES_OWN, default=0, cli_help="bone matrices per draw call for --profile CUSTOM (0: the profile's own)"
    ),
    Option(
        "blend_normals",
        "bool",
        "Blend Normals",
        "Normals are blended too: profiles that need a second matrix per bone get half the palette",
        default=False,
        cli_help="normals are blended too: some profiles then get half the palette",
    ),
)


class VBLEND_OT_build_palette(verbs.VerbJobOperator, bpy.types.Operator):
    """Split the mesh into draw calls whose bones fit the hardware's matrix palette (Esc cancels)"""

    bl_idname = "vblend.build_palette"
    bl_label = "Build Matrix Palette"
    bl_options = {"REGISTER", "UNDO"}
    job_status = "Building the matrix palette"
    # Its properties come from the verb's options (below; `verbs.add_option_properties`).

    poll = mesh_poll()

    def reported(self, context, plan: BuildPalettePlan, _report: dict) -> set[str]:
        obj = context.active_object
        if self.show_colors:
            show_color_attribute(context)
        shared = plan.palette.report["shared_with"]
        if shared:
            names = ", ".join(f"'{name}'" for name in shared)
            self.report({"WARNING"}, f"{plan.palette.summary(obj.name)}; the mesh is shared: {names} get the same subsets")
        else:
            self.report({"INFO"}, plan.palette.summary(obj.name))
        return {"FINISHED"}


@dataclass(frozen=True)
class BuildPalettePlan:
    """What `apply_build_palette` writes: the palette plan, on which object, and the JSON report's path."""

    obj: bpy.types.Object
    palette: PalettePlan
    report_path: str
    settings: dict = field(default_factory=dict)  # the report's echo of the options


def plan_build_palette(obj, scene, values) -> StepJob:
    """Build Palette's plan as a StepJob (the verb's entry point); its result is a BuildPalettePlan.

    values : the operator's properties, or the command line's namespace
    """
    profile = resolve_profile(values.profile, values.palette_size, values.max_influences)
    report_path = getattr(values, "report_path", "") or ""
    require_mesh(obj)
    settings = verbs.settings_echo("build_palette", values)
    steps = palette_steps(obj, scene, profile, values.blend_normals, values.fit_faces, values.show_colors)
    # The partition, each frame of the fitting error (when Fit Faces changed a face), the report.
    return StepJob(
        steps,
        2 + len(palette_frames(obj, scene)),
        lambda palette: BuildPalettePlan(obj, palette, report_path, settings),
        label=f"Build Palette '{obj.name}'",
    )


def apply_build_palette(plan: BuildPalettePlan) -> dict:
    """Write the subsets and palettes, then the JSON report (a failure of either puts the mesh back); the report dict."""
    obj = plan.obj
    # The report last, once the mesh holds what it describes: a failure (a bad path too)
    # puts the mesh back and leaves any earlier report as it was.
    report = plan.palette.report | {"settings": plan.settings}
    with _palette_transaction(obj):
        apply_palette(obj, plan.palette)
        if plan.report_path:
            write_json_report(plan.report_path, report, "palette")
    return report


def over_palette_mask(obj: bpy.types.Object, scene: bpy.types.Scene, palette_size: int) -> np.ndarray:
    """(F,) bool: the faces whose vertices' bones (non-zero weight) are more than ``palette_size``."""
    with read_rig(obj, scene) as rig:
        require_one_skeleton(rig, _ONE_SKELETON)
        influences = rig.stack.modifiers[0].influences
    face_starts, corner_verts = bridge.read_face_corners(obj.data)
    return face_bone_counts(face_starts, corner_verts, influences) > palette_size


class VBLEND_OT_select_over_palette(bpy.types.Operator):
    """Select the faces whose vertices use more bones than the profile's palette holds (what Build Palette refuses)"""

    bl_idname = "vblend.select_over_palette"
    bl_label = "Select Over Palette"
    bl_options = {"REGISTER", "UNDO"}

    poll = mesh_poll(edit_mode=True)  # it leaves Edit Mode for the write and goes back

    def execute(self, context):
        def work():
            obj = context.active_object
            size = effective_palette_size(resolve_profile(self.profile, self.palette_size, 0), self.blend_normals)
            mask, hidden = select_found(obj, lambda: over_palette_mask(obj, context.scene, size), select_faces)
            summary = f"{int(mask.sum())} faces of '{obj.name}' need more than {size} bones ({self.profile})"
            self.report(*selection_report(obj, summary, hidden, "faces"))
            return {"FINISHED"}

        return guarded(self, work)


def _check_profile_options(values) -> None:
    """--profile and --palette-size alone (CUSTOM needs a size, a fixed profile takes none), before any file loads."""
    resolve_profile(values.profile, values.palette_size, 0)


def _palette_size_setting(settings) -> int:
    """0 asks for the profile's own palette; only Custom takes the user's size."""
    return settings.palette_size if settings.profile == CUSTOM_ID else 0


verbs.declare(
    verbs.Verb(
        "build_palette",
        "Build Palette",
        "GROUP_BONE",
        settings={"profile": "profile", "fit_faces": "fit_faces", "palette_size": _palette_size_setting},
        menus={"panel": 40},
        cli="palette",
        help="split meshes into draw calls whose bones fit a palette (vblend.build_palette)",
        options=(
            *PALETTE_TARGET[:2],
            FIT_FACES.variant(cli_help="reduce faces needing more bones than the palette, instead of refusing"),
            PALETTE_TARGET[2],
            # For scripts: the Custom profile's influences per vertex (the panel and the CLI give the profile's own).
            MAX_INFLUENCES.variant(
                unset=PROFILES_OWN,
                default=0,
                flag=None,
                help="Influences per vertex for the Custom profile (0: the profile's own, 4 for Custom)",
            ),
            Option(
                "show_colors",
                "bool",
                "Show Colors",
                "Color faces by subset (active color attribute)",
                default=False,
                flag=None,
            ),
            REPORT_PATH,
        ),
        plan=plan_build_palette,
        apply=apply_build_palette,
        check=_check_profile_options,
        changes_file=True,
    )
)
verbs.declare(
    verbs.Verb(
        "select_over_palette",
        "Select Over Palette",
        "FACESEL",
        settings={"profile": "profile", "palette_size": _palette_size_setting},
        menus={"facts": 30},
        options=PALETTE_TARGET,
    )
)

classes = (VBLEND_OT_build_palette, VBLEND_OT_select_over_palette)
