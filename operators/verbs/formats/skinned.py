"""SKINNED: a skinned glTF split by palette into draw calls; needs Limit Influences, no bake (operators/verbs/export_skinned.py)."""

from __future__ import annotations

from .. import export_skinned
from ..options import QUANTIZE
from . import ExportFormat, ExportTarget

# The scene settings' Quantize as SKINNED takes it (the panel's button fills it in from the settings).
QUANTIZE_WEIGHTS = QUANTIZE.variant(
    help="SKINNED: the WEIGHTS_0 encoding, the blend stream's own (Limit Influences' Quantize)",
    cli_help="SKINNED: the WEIGHTS_0 encoding, which must be the blend stream's own",
    list_items=False,
)


def write(target: ExportTarget) -> dict:
    quantize = getattr(target.values, "quantize", "NONE")
    return export_skinned.export_skinned(target.context, target.obj, target.filepath, target.overwrite, quantize)


FORMAT = ExportFormat(
    name=export_skinned.SKINNED,
    label="Skinned glTF (.glb)",
    description="A glTF skin per palette subset (draw call) with Limit Influences' capped weights; needs no bake",
    suffixes=(".glb",),
    write=write,
    needs=("limit",),
    by_suffix=False,  # .glb is GLB's unless --format SKINNED says it
    menu="Skinned glTF by Palette (vblend)",
    summary=export_skinned.summary,
    options=(QUANTIZE_WEIGHTS,),
)
