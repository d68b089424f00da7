"""vblend's settings: one PropertyGroup on the scene, saved with the .blend.

The settings live on ``bpy.types.Scene.vblend`` (not on each object) because
they describe the target (hardware profile, influence cap, tolerance) that a
whole file is prepared for; the panels and the operators' buttons read them.
Each setting's property is made from the declaration the verbs use
(`operators/verbs/options.py` `SETTINGS`), so its range, default and help are the
operators' and the command line's.
"""

from __future__ import annotations

import bpy
from bpy.props import PointerProperty

from ..verbs.options import SETTINGS, property_annotations

__all__ = ["VBLEND_PG_settings"]


class VBLEND_PG_settings(bpy.types.PropertyGroup):
    """What the file is prepared for: the hardware profile, the influence cap, the bake range, the tolerance."""

    # The settings' form of each declaration: Palette Size is the Custom profile's (1..256, 58),
    # since the panel asks for the profile's own size by the profile (verbs' `_palette_size_setting`).
    __annotations__ = property_annotations(option.for_settings() for option in SETTINGS)


classes = (VBLEND_PG_settings,)


def register() -> None:
    bpy.types.Scene.vblend = PointerProperty(type=VBLEND_PG_settings, name="vblend")


def unregister() -> None:
    if hasattr(bpy.types.Scene, "vblend"):
        del bpy.types.Scene.vblend
