"""VAT: vertex animation textures beside a GLB at rest; needs a bake (operators/verbs/export_vat.py, docs/vat.md)."""

from __future__ import annotations

from .. import export_vat
from . import ExportFormat, ExportTarget


def _settings(values) -> tuple[int, str]:
    max_size = int(getattr(values, "vat_max_size", export_vat.VAT_MAX_SIZE.default))
    return max_size, getattr(values, "vat_precision", export_vat.VAT_PRECISION.default)


def write(target: ExportTarget) -> dict:
    max_size, precision = _settings(target.values)
    return export_vat.export_vat(target.context, target.obj, target.filepath, target.overwrite, max_size, precision)


def companions(filepath: str, values) -> list[str]:
    """The textures and the metadata written beside the GLB ``filepath``."""
    _max_size, precision = _settings(values)
    return [path for role, path in export_vat.set_paths(filepath, precision).items() if role != "glb"]


FORMAT = ExportFormat(
    name=export_vat.VAT,
    label="Vertex animation textures (.glb + textures)",
    description="The mesh at rest as GLB, each baked frame's positions and normals in textures beside it",
    suffixes=(".glb",),
    write=write,
    needs=("bake",),
    by_suffix=False,  # .glb is GLB's unless --format VAT says it
    menu="Vertex Animation Textures (vblend)",
    summary=export_vat.summary,
    companions=companions,
    options=(export_vat.VAT_MAX_SIZE, export_vat.VAT_PRECISION),
)
