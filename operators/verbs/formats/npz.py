"""NPZ: the baked frames, their bone matrices and the blend stream as a NumPy archive (vblend_addon/frames.py)."""

from __future__ import annotations

from . import ExportFormat, ExportTarget
from .glb import summary  # the summary of the baked frames, GLB's and NPZ's alike


def write(target: ExportTarget) -> dict:
    from .. import export  # (export.py dispatches to the formats: imported when one writes)

    precision = getattr(target.values, "npz_precision", "FLOAT32")
    _path, frames, vertices, rest = export.export_npz(
        target.obj, target.scene, target.filepath, target.overwrite, precision, target.part
    )
    return {"frames": frames, "vertices": vertices, **rest}


FORMAT = ExportFormat(
    name="NPZ",
    label="NumPy archive (.npz)",
    description="Positions, frame numbers and bone matrices per frame",
    suffixes=(".npz",),
    write=write,
    needs=("bake",),
    by_action=True,
    summary=summary,
)
