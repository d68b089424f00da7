"""vblend's settings: one PropertyGroup on the scene, saved with the .blend.

The settings live on ``bpy.types.Scene.vblend`` (not on each object) because
they describe the target (hardware profile, influence cap, tolerance) that a
whole file is prepared for; the panels and the operators' buttons read them.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty

from ...vblend_addon.profiles import MAX_INDEXED_PALETTE, list_profiles
from ...vblend_addon.verification import DEFAULT_TOLERANCE
from ..common import FrameRangeProperties

__all__ = [
    "VBLEND_PG_settings",
    "METHOD_ITEMS",
    "QUANTIZE_ITEMS",
    "PROFILE_ITEMS",
    "MAX_INFLUENCES",
    "METHOD",
    "QUANTIZE",
    "PROFILE",
    "FIT_FACES",
    "TOLERANCE",
]

# (identifier, name, description): the values the influence and palette operators accept.
METHOD_ITEMS = (
    ("OPTIMAL", "Optimal", "Refit the kept weights so the capped deformation stays closest to the original"),
    ("DROP_LOWEST", "Drop Lowest", "Drop the lowest weights and renormalize (what glTF exporters and Assimp do)"),
)
QUANTIZE_ITEMS = (
    ("NONE", "None", "Keep float weights"),
    ("UNORM8", "8-bit", "Round weights to multiples of 1/255 (D3DCOLOR / UBYTE4N), summing to exactly 1"),
    ("UNORM16", "16-bit", "Round weights to multiples of 1/65535, summing to exactly 1"),
)


def _profile_items() -> tuple[tuple[str, str, str], ...]:
    """(id, label with its numbers, source) for each profile, in display order."""
    items = []
    for p in list_profiles():
        if p.palette_size is None:
            numbers = "palette size set by you"
        else:
            halved = ", halved with normals" if p.normals_halve_palette else ""
            numbers = f"{p.palette_size} bones{halved}, {p.max_influences} per vertex"
        items.append((p.id, f"{p.label} ({numbers})", p.source))
    return tuple(items)


PROFILE_ITEMS = _profile_items()

# One definition of each value the settings, the operators and the command line
# share: keyword arguments of the bpy property (the CLI checks its ranges and
# choices from the same dicts, before any file loads).
MAX_INFLUENCES = {
    "name": "Max Influences",
    "default": 4,
    "min": 1,
    "max": 4,
    "description": "Bone influences a vertex may keep (Direct3D 8 blends up to 4 matrices)",
}
METHOD = {"name": "Method", "items": METHOD_ITEMS, "default": "OPTIMAL"}
QUANTIZE = {"name": "Quantize", "items": QUANTIZE_ITEMS, "default": "NONE"}
PROFILE = {
    "name": "Profile",
    "items": PROFILE_ITEMS,
    "default": "D3D_INDEXED_58",
    "description": "Hardware target: how many bone matrices one draw call can use",
}
FIT_FACES = {
    "name": "Fit Faces",
    "default": False,
    "description": "Reduce the influences inside faces needing more bones than the palette, instead of refusing",
}
TOLERANCE = {
    "name": "Tolerance",
    "default": DEFAULT_TOLERANCE,
    "min": 0.0,
    "precision": 7,
    "description": "Allowed deformation error as a fraction of the mesh's bounding-box diagonal",
}


class VBLEND_PG_settings(FrameRangeProperties, bpy.types.PropertyGroup):
    """What the file is prepared for: the hardware profile, the influence cap, the bake range, the tolerance."""

    profile: EnumProperty(**PROFILE)
    palette_size: IntProperty(
        name="Palette Size",
        default=58,
        min=1,
        max=MAX_INDEXED_PALETTE,
        description="Bone matrices per draw call for the Custom profile",
    )
    fit_faces: BoolProperty(**FIT_FACES)
    max_influences: IntProperty(**MAX_INFLUENCES)
    method: EnumProperty(**METHOD)
    quantize: EnumProperty(**QUANTIZE)
    use_action_range: BoolProperty(
        name="Action Range", default=True, description="Use the frames of the armature's active action"
    )
    tolerance: FloatProperty(**TOLERANCE)


classes = (VBLEND_PG_settings,)


def register() -> None:
    bpy.types.Scene.vblend = PointerProperty(type=VBLEND_PG_settings, name="vblend")


def unregister() -> None:
    if hasattr(bpy.types.Scene, "vblend"):
        del bpy.types.Scene.vblend
