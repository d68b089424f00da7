"""GLB: the baked frames as glTF morph targets, the Key's action as the weights animation (operators/verbs/export.py)."""

from __future__ import annotations

from ..export_morphs import QUANTIZE_MORPHS
from ..options import Option
from . import ExportFormat, ExportTarget

# The operator's Max Targets and the CLI's --max-targets (GLB): refuse instead of warning (vblend_addon/budgets.py).
MAX_TARGETS = Option(
    "max_targets",
    "int",
    "Max Targets",
    "GLB: refuse to write a file with more morph targets than this (0: no maximum; the report warns "
    "past the engine limits either way)",
    default=0,
    min=0,
    max=1_000_000,
    units="morph targets per file",
    cli_help="GLB: refuse (nothing written) a file with more than N morph targets instead of warning (0: no maximum)",
)
# The CLI's --clip-frames (GLB): at most N baked frames per file, each file playing its own from time 0.
CLIP_FRAMES = Option(
    "clip_frames",
    "int",
    "Clip Frames",
    "GLB: write the baked frames as files of at most N frames each, {clip} in --output numbering them "
    "(0: one file)",
    default=0,
    min=0,
    max=1_000_000,
    units="baked frames per file",
    prop=False,  # the command line's: it runs one export per clip (operators/cli/runner.py)
    cli_help="GLB: write at most N baked frames per file, each playing its own from time 0; {clip} in --output "
    "(1, 2, ...) is required when more than one file results",
)


def write(target: ExportTarget) -> dict:
    from .. import export  # (export.py dispatches to the formats: imported when one writes)

    values = target.values
    details: dict = {}  # the morph targets' encoding and decode error (export_morphs.report_fields)
    path, frames, vertices = export.export_glb(
        target.context, target.obj, target.filepath, target.overwrite, int(getattr(values, "max_targets", 0)), target.part,
        getattr(values, "quantize_morphs", None) or "NONE", details,
    )
    budget = export.glb_budget(path)
    fields = {"frames": frames, "vertices": vertices, "budget": {k: v for k, v in budget.items() if k != "warnings"}}
    fields |= details
    if target.part is not None:
        first, last = target.part
        held = [frame for frame, _block in export.baked_keys(target.obj) if first <= frame <= last]
        fields["clip"] = {"number": target.part_number, "frames": held, "first_frame": first}
    if budget["warnings"]:
        fields["warnings"] = budget["warnings"]
    return fields


def parts(obj, values) -> list[tuple[int, int]]:
    """--clip-frames N: the first and last Blender frame of each file (empty: one file)."""
    from .. import export

    clip_frames = int(getattr(values, "clip_frames", 0) or 0)
    return export.glb_clips(obj, clip_frames) if clip_frames else []


def summary(obj, report: dict) -> str:
    from .. import export

    return export.frames_summary(obj, report)


FORMAT = ExportFormat(
    name="GLB",
    label="glTF Binary (.glb)",
    description="One morph target per baked frame plus the weights animation",
    suffixes=(".glb",),
    write=write,
    needs=("bake",),
    by_action=True,
    menu="Pre-skinned Frames (vblend)",
    summary=summary,
    parts=parts,
    splits=lambda values: bool(getattr(values, "clip_frames", 0)),
    options=(MAX_TARGETS, QUANTIZE_MORPHS, CLIP_FRAMES),
)
