"""Why a vblend button is grey: each operator's ``poll``, with the refusal its execute would raise.

A poll runs the same checks as the operator (operators/scene/refusals.py), so the
message under a grey button (``poll_message_set``, as pose_library does) is
word for word the error a click would have given. Each check is cheap:
object type, mode, library flags and the modifier list, never the weights.
"""

from __future__ import annotations

import bpy

from ...vblend_addon.errors import InvalidRigError, VBlendError
from ..common import ui_message
from .discovery import deforming_armatures
from .refusals import no_armature_error, require_editable, require_mesh, require_present

__all__ = ["refusal", "poll_with_message", "mesh_poll"]


def refusal(
    obj: bpy.types.Object | None, *, armature: bool = True, editable: bool = True, edit_mode: bool = False
) -> str | None:
    """Why an operator cannot run on ``obj``, or None.

    armature  : the operator needs an armature that deforms the mesh
    editable  : the operator writes on the mesh (linked or overridden data is refused)
    edit_mode : the operator works on a mesh in Edit Mode (the selection operators)

    What takes a longer explanation than a tooltip holds (bpy.ops cuts a poll
    message at 200 bytes) passes here and is refused by the operator on
    the click, in full: a missing library, Armature modifiers turned off.
    """
    if obj is None:
        return "Select a mesh that an armature deforms: there is no active object."
    try:
        require_present(obj)
    except VBlendError:
        return None
    try:
        if not (edit_mode and obj.type == "MESH" and obj.mode == "EDIT"):
            require_mesh(obj)
        elif obj.type != "MESH":
            raise InvalidRigError(f"Object '{obj.name}' is of type {obj.type}, not a mesh.")
        if editable:
            require_editable(obj)
        if armature and not deforming_armatures(obj, include_disabled=True):
            raise no_armature_error(obj)
    except VBlendError as error:
        return str(error)
    return None


def poll_with_message(cls, message: str | None) -> bool:
    """False with ``message`` shown under the grey button; True when there is none.

    The message's paths are shortened and it fits the 199 bytes bpy.ops keeps (`common.ui_message`).
    """
    if message is None:
        return True
    cls.poll_message_set(ui_message(message, cut=True))
    return False


def mesh_poll(*, armature: bool = True, editable: bool = True, edit_mode: bool = False):
    """A ``poll`` classmethod refusing what `refusal` refuses on the active object."""

    def poll(cls, context) -> bool:
        message = refusal(context.active_object, armature=armature, editable=editable, edit_mode=edit_mode)
        return poll_with_message(cls, message)

    return classmethod(poll)
