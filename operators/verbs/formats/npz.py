"""NPZ: the baked frames, their bone matrices and the blend stream as a NumPy archive (vblend_addon/frames.py)."""

from __future__ import annotations

from ..options import Option
from . import ExportFormat, ExportTarget
from .glb import summary  # the summary of the baked frames, GLB's and NPZ's alike

# The operator's NPZ Precision and the CLI's --npz-precision: how the NPZ stores positions (vblend_addon/frame_precision.py).
NPZ_PRECISION = Option(
    "npz_precision",
    "enum",
    "NPZ Precision",
    "NPZ: how the positions are stored; the report gives the worst decode error and its bound",
    default="FLOAT32",
    items=(
        ("FLOAT32", "Float32", "The baked positions exactly (schema vblend-frames/1, as before)"),
        ("FLOAT16", "Float16", "Half the bytes; error up to 2^-11 of each value's distance from the origin"),
        ("INT16", "Int16", "Half the bytes; quantized within each frame's per-axis bounds, error up to half a step "
                           "(1/131070 of the frame's extent)"),
    ),
    cli_help="NPZ: the positions as FLOAT32 (exact, the default), FLOAT16 or INT16 (half the bytes; the report gives "
    "the worst decode error and its bound)",
)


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
    options=(NPZ_PRECISION,),
)
