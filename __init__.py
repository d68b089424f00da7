"""vblend: Direct3D-style vertex blending for Blender (register/unregister only)."""

from . import operators


def register():
    operators.register()


def unregister():
    operators.unregister()
