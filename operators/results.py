"""What a verb leaves for the panel to show: runtime only, not saved, forgotten when another file loads.

The verbs write here and the panel reads (operators/ui/panels.py): a kit module below both, so the
panel reads no verb module's state.
"""

from __future__ import annotations

import bpy

from ..vblend_addon.verification import VerifyReport

__all__ = ["VERIFY_RESULTS", "remember_verify", "last_verify", "register", "unregister"]

classes = ()

# The last Verify report of each object, by its name_full (a linked object's name includes its library).
VERIFY_RESULTS: dict[str, VerifyReport] = {}


def remember_verify(obj: bpy.types.Object, report: VerifyReport) -> None:
    """Keep ``obj``'s last Verify report for the panel."""
    VERIFY_RESULTS[obj.name_full] = report


def last_verify(obj: bpy.types.Object) -> VerifyReport | None:
    """``obj``'s last Verify report in this file, or None."""
    return VERIFY_RESULTS.get(obj.name_full)


@bpy.app.handlers.persistent
def _forget_results(*_args) -> None:
    # Results belong to the file they were computed in.
    VERIFY_RESULTS.clear()


def register() -> None:
    bpy.app.handlers.load_post.append(_forget_results)


def unregister() -> None:
    if _forget_results in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_forget_results)
