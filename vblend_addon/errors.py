"""The one exception hierarchy of vblend.

Operators catch `VBlendError` (and only it) at their boundary and turn it into
an ERROR report plus ``{'CANCELLED'}``; any other exception is a bug.
"""

__all__ = [
    "VBlendError",
    "InvalidRigError",
    "UnsupportedFeatureError",
    "PaletteFitError",
    "OutputPathError",
]


class VBlendError(Exception):
    """Base of every error vblend reports to the user."""


class InvalidRigError(VBlendError):
    """The input (object, weights, bones, settings) is unusable as it stands."""


class UnsupportedFeatureError(VBlendError):
    """Blender does something here that vblend cannot reproduce exactly."""


class PaletteFitError(VBlendError):
    """A face needs more bones than the hardware palette holds."""


class OutputPathError(VBlendError):
    """A file the user named cannot be written (exists, unwritable, bad suffix)."""
