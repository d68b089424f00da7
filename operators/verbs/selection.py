"""Selecting what a Select operator found, in Blender's selection attributes.

Vertices, edges and faces are written together (`bridge.write_selection` on
each domain: the ``.select_vert``/``.select_edge``/``.select_poly`` BOOLEAN
attributes, which ``vertex.select`` and Edit Mode read; ``foreach_set('select')``
took seconds at 300k vertices), so that Edit Mode shows one consistent selection: vertices alone
with nothing else selected (Select Over Limit), or faces with their edges and
vertices (Select Over Palette). Hidden elements are never selected: Blender
never selects them either, and Edit Mode tools (Delete) would act on them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import bpy
import numpy as np

from .. import bridge
from ..scene.discovery import other_users
from ..scene.refusals import require_editable

__all__ = ["select_vertices", "select_faces", "select_found"]


def _write_selection(mesh: bpy.types.Mesh, vertices: np.ndarray, edges: np.ndarray, faces: np.ndarray) -> None:
    """vertices (V,), edges (E,), faces (F,) bool: exactly the selected elements."""
    bridge.write_selection(mesh, "POINT", vertices)
    bridge.write_selection(mesh, "EDGE", edges)
    bridge.write_selection(mesh, "FACE", faces)
    mesh.update()


def select_vertices(mesh: bpy.types.Mesh, mask: np.ndarray) -> int:
    """Select exactly the masked vertices that are not hidden. mask : (V,) bool.

    Edges and faces are selected where all their vertices are, as Edit Mode
    (vertex select mode) shows them. Returns how many masked vertices are
    hidden and left unselected.
    """
    hidden = bridge.read_hidden(mesh, "POINT") & mask
    vertices = mask & ~hidden
    # A face hidden in face select mode keeps its vertices (and edges) shown when they are shared:
    # all of them selected, Edit Mode still leaves the hidden face (edge) unselected.
    edges = vertices[bridge.read_edge_vertices(mesh)].all(axis=1) & ~bridge.read_hidden(mesh, "EDGE")
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    # A face is selected when none of its corners is unselected.
    unselected = np.zeros(len(mesh.polygons), np.int32)
    if corner_verts.size:
        unselected = np.add.reduceat((~vertices[corner_verts]).astype(np.int32), face_starts[:-1])
    _write_selection(mesh, vertices, edges, (unselected == 0) & ~bridge.read_hidden(mesh, "FACE"))
    return int(hidden.sum())


def select_faces(mesh: bpy.types.Mesh, mask: np.ndarray) -> int:
    """Select exactly the masked faces that are not hidden, with their edges and vertices. mask : (F,) bool.

    Returns how many masked faces are hidden and left unselected.
    """
    hidden = bridge.read_hidden(mesh, "FACE") & mask
    faces = mask & ~hidden
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    corners = np.repeat(faces, np.diff(face_starts))
    vertices = np.zeros(len(mesh.vertices), bool)
    vertices[corner_verts[corners]] = True
    edges = np.zeros(len(mesh.edges), bool)
    edges[bridge.read_corner_edges(mesh)[corners]] = True
    _write_selection(mesh, vertices, edges, faces)
    return int(hidden.sum())


@contextmanager
def _in_object_mode(obj: bpy.types.Object) -> Iterator[None]:
    """Leave Edit Mode for the duration and go back to it: selection written in Object Mode carries into Edit Mode."""
    was_edit = obj.type == "MESH" and obj.mode == "EDIT"
    if was_edit:
        bpy.ops.object.mode_set(mode="OBJECT")
    try:
        yield
    finally:
        if was_edit:
            bpy.ops.object.mode_set(mode="EDIT")


def select_found(
    obj: bpy.types.Object, find: Callable[[], np.ndarray], select: Callable[[bpy.types.Mesh, np.ndarray], int]
) -> tuple[np.ndarray, int]:
    """What a Select operator does: ``find()`` the mask in Object Mode, ``select`` it, back to the mode it was in.

    find   : returns the (V,) or (F,) bool mask; it reads the rig, and refuses what it cannot read
    select : `select_vertices` or `select_faces`
    returns: the mask and how many of its elements are hidden (left unselected)
    """
    if obj.type == "MESH":
        # Selection is mesh data: on linked data it would be lost on save.
        require_editable(obj)
    with _in_object_mode(obj):
        mask = find()
        hidden = select(obj.data, mask)
    return mask, hidden


def selection_report(obj: bpy.types.Object, summary: str, hidden: int = 0, what: str = "vertices") -> tuple[set[str], str]:
    """The report of a Select operator: a warning naming the linked duplicates, which share the selection,
    and saying how many of the elements found are hidden (left unselected)."""
    warnings = []
    if hidden:
        warnings.append(f"{hidden} of those {what} are hidden and not selected (Alt+H reveals them)")
    shared_with = other_users(obj)
    if shared_with:
        names = ", ".join(f"'{name}'" for name in shared_with)
        warnings.append(f"the mesh is shared: {names} get the same selection")
    if not warnings:
        return {"INFO"}, summary
    return {"WARNING"}, "; ".join([summary, *warnings])
