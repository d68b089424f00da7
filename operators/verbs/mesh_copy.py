"""Temporary objects the exporters work on: a copy of the user's mesh object (or a stand-in), linked to the scene.

Blender's glTF exporter exports objects as they are in the scene, so the GLB, VAT and SKINNED
routes each give it a temporary object of their own and leave the user's object untouched. The
copy, its mesh and any shape-key datablock left without an owner are removed afterwards,
whatever happens: ``shape_key_clear`` and ``Mesh.copy`` leave a Key that keeps a user but has
no owning mesh (measured on 5.0: ``users == 1``, ``user is None``), and a .blend saved with it
reports it invalid.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import bpy

from ..names import TEMP_PREFIX

__all__ = ["temporary_object"]


@contextmanager
def temporary_object(
    obj: bpy.types.Object, scene: bpy.types.Scene, suffix: str, new_mesh: Callable[[], bpy.types.Mesh]
) -> Iterator[bpy.types.Object]:
    """A copy of ``obj`` (its modifiers, transform, parent) holding ``new_mesh()``, named ``<TEMP_PREFIX>_<suffix>``.

    ``new_mesh`` makes the copy's mesh datablock (``obj.data.copy``, or ``new_from_object``); the
    mesh is removed with the object afterwards, and so is every Key made from here on that no mesh
    owns (``Mesh.copy`` copies the Key too, so the Keys are counted before it runs).
    """
    keys_before = set(bpy.data.shape_keys)
    mesh = new_mesh()
    mesh.name = f"{TEMP_PREFIX}_{suffix}"
    copy = obj.copy()
    copy.data = mesh
    copy.name = f"{TEMP_PREFIX}_{suffix}"
    try:
        scene.collection.objects.link(copy)
        yield copy
    finally:
        bpy.data.objects.remove(copy)
        bpy.data.meshes.remove(mesh)
        orphans = [key for key in set(bpy.data.shape_keys) - keys_before if key.user is None]
        if orphans:
            bpy.data.batch_remove(orphans)
