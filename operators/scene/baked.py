"""Which shape keys on a mesh are vblend's baked frames (``vblend_<frame>``, names.baked_frame).

Read by the bake (what an earlier bake left), the export (the frames it writes) and the panel
(how many frames are baked); written only by the bake (verbs/bake.py).
"""

from __future__ import annotations

import bpy

from .. import compat
from ..names import BAKED_KEYS_PROPERTY, baked_frame

__all__ = ["baked_keys", "baked_record", "foreign_baked_names", "key_path"]


def baked_keys(obj: bpy.types.Object) -> list[tuple[int, bpy.types.ShapeKey]]:
    """(frame, key block) of every baked key on the mesh, by ascending frame."""
    key = obj.data.shape_keys if obj.type == "MESH" else None
    if key is None:
        return []
    # The reference key is never a baked frame, whatever its name; nor is a user's key named like one.
    foreign = foreign_baked_names(key)
    found = [(baked_frame(kb.name), kb) for kb in key.key_blocks if kb != key.reference_key and kb.name not in foreign]
    return sorted(((f, kb) for f, kb in found if f is not None), key=lambda item: item[0])


def foreign_baked_names(key: bpy.types.Key) -> set[str]:
    """Keys with a baked frame's name (``vblend_0003``) that vblend did not bake: the user's own.

    The latest bake stores its keys' names on the Key. For a file baked before that record, a key
    counts as vblend's when something animates its value: every bake keys its keys for playback.
    """
    named = {kb.name for kb in key.key_blocks if kb != key.reference_key and baked_frame(kb.name) is not None}
    if not named:
        return set()
    record = baked_record(key)
    if record is not None:
        return named - set(record)
    animated = compat.animated_data_paths(key)
    return {name for name in named if f"{key_path(name)}.value" not in animated}


def baked_record(key: bpy.types.Key) -> list[str] | None:
    """The latest bake's key names as stored on the Key; None when absent or not a list of names (edited by hand)."""
    value = key.get(BAKED_KEYS_PROPERTY)
    items = value.to_list() if hasattr(value, "to_list") else value
    if isinstance(items, (list, tuple)) and all(isinstance(name, str) for name in items):
        return list(items)
    return None


def key_path(name: str) -> str:
    """The data path of shape key ``name`` on its Key (its value's path adds '.value')."""
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"]'
