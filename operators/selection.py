"""Selecting what a Select operator found, through Blender's public selection API.

Vertices, edges and faces are written together (``foreach_set('select', ...)``
on each), so that Edit Mode shows one consistent selection: vertices alone
with nothing else selected (Select Over Limit), or faces with their edges and
vertices (Select Over Palette). Hidden elements are never selected: Blender
never selects them either, and Edit Mode tools (Delete) would act on them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import bpy
import numpy as np

from . import bridge, compat
from .rig import require_editable

__all__ = ["select_vertices", "select_faces", "select_found"]


def _hidden(collection, count: int) -> np.ndarray:
    """(count,) bool: the hidden elements (vertices or faces)."""
    hidden = np.zeros(count, bool)
    if count:
        collection.foreach_get("hide", hidden)
    return hidden


def _write_selection(mesh: bpy.types.Mesh, vertices: np.ndarray, edges: np.ndarray, faces: np.ndarray) -> None:
    """vertices (V,), edges (E,), faces (F,) bool: exactly the selected elements."""
    compat.edge_selection_writable(mesh)
    mesh.vertices.foreach_set("select", np.ascontiguousarray(vertices, bool))
    mesh.edges.foreach_set("select", np.ascontiguousarray(edges, bool))
    mesh.polygons.foreach_set("select", np.ascontiguousarray(faces, bool))
    mesh.update()


def select_vertices(mesh: bpy.types.Mesh, mask: np.ndarray) -> int:
    """Select exactly the masked vertices that are not hidden. mask : (V,) bool.

    Edges and faces are selected where all their vertices are, as Edit Mode
    (vertex select mode) shows them. Returns how many masked vertices are
    hidden and left unselected.
    """
    hidden = _hidden(mesh.vertices, len(mesh.vertices)) & mask
    vertices = mask & ~hidden
    edge_verts = np.empty(len(mesh.edges) * 2, np.int32)
    if edge_verts.size:
        mesh.edges.foreach_get("vertices", edge_verts)
    edges = vertices[edge_verts.reshape(-1, 2)].all(axis=1)
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    # A face is selected when none of its corners is unselected.
    unselected = np.add.reduceat((~vertices[corner_verts]).astype(np.int32), face_starts[:-1]) if corner_verts.size else []
    faces = np.asarray(unselected, np.int32) == 0
    _write_selection(mesh, vertices, edges, faces)
    return int(hidden.sum())


def select_faces(mesh: bpy.types.Mesh, mask: np.ndarray) -> int:
    """Select exactly the masked faces that are not hidden, with their edges and vertices. mask : (F,) bool.

    Returns how many masked faces are hidden and left unselected.
    """
    hidden = _hidden(mesh.polygons, len(mesh.polygons)) & mask
    faces = mask & ~hidden
    face_starts, corner_verts = bridge.read_face_corners(mesh)
    corners = np.repeat(faces, np.diff(face_starts))
    corner_edges = np.empty(len(mesh.loops), np.int32)
    if corner_edges.size:
        mesh.loops.foreach_get("edge_index", corner_edges)
    vertices = np.zeros(len(mesh.vertices), bool)
    vertices[corner_verts[corners]] = True
    edges = np.zeros(len(mesh.edges), bool)
    edges[corner_edges[corners]] = True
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
