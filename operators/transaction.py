"""Undo-safe writing: what a write phase changes is put back if the phase fails part way.

Operators compute first and write last; a `Transaction` covers the write.
It keeps two kinds of record:

* snapshots taken when it starts, of what the write may replace: vertex
  groups (weights, order, zero-weight members, locks, the active group),
  mesh attributes, mesh custom properties, and the active attribute, active
  colour and render colour names;
* an undo log of what the write creates as it goes (`undo_with`): the bake's
  staged shape keys, F-Curves and modifier flags.

Leaving the ``with`` block by an exception (a cancelled bake's GeneratorExit
too) rolls back: the undo log last-in first-out, then the snapshots; the
exception then propagates. Without an exception nothing is put back.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import bpy
import numpy as np

from ..vblend_addon.errors import InvalidRigError
from . import bridge, vertex_groups
from .names import GROUP_REWRITE_NAME, GROUP_SORT_PREFIX

__all__ = ["Transaction", "set_active_names"]


def _plain_copy(value):
    """A custom property's value as plain Python: ID property arrays and groups are views that die with the key."""
    for convert in ("to_dict", "to_list"):
        if hasattr(value, convert):
            return getattr(value, convert)()
    if isinstance(value, (list, tuple)):
        return [_plain_copy(v) for v in value]
    return value


def set_active_names(
    mesh: bpy.types.Mesh, active_attribute: str | None, active_color: str | None, render_color: str | None
) -> None:
    """Make these the active attribute, active colour and render colour, where they exist (None: leave as is)."""
    if active_attribute is not None and active_attribute in mesh.attributes:
        mesh.attributes.active = mesh.attributes[active_attribute]
    colors = mesh.color_attributes
    if active_color is not None and active_color in colors:
        colors.active_color_name = active_color
    if render_color is not None and render_color in colors:
        colors.default_color_name = render_color


def _repair_partial_replace(obj: bpy.types.Object, names: list[str], rewritten: list[str]) -> bool:
    """Undo what a `vertex_groups.replace_vertex_groups` stopped part way left behind; True if only ``rewritten`` groups differ.

    names : the groups before the write, in order. A stop can leave groups under
    their sort names, the temporary group or its attribute, and some of
    ``rewritten`` removed (made again here, empty, to be rewritten): the other
    groups were never touched, so they keep even their zero-weight members.
    """
    for group in list(obj.vertex_groups):
        if group.name.startswith(GROUP_SORT_PREFIX):
            position = int(group.name[len(GROUP_SORT_PREFIX) :])
            if position >= len(names) or obj.vertex_groups.get(names[position]) is not None:
                return False
            group.name = names[position]
    temporary = obj.vertex_groups.get(GROUP_REWRITE_NAME)
    if temporary is not None:
        obj.vertex_groups.remove(temporary)
    bridge.remove_attribute(obj.data, GROUP_REWRITE_NAME)
    present = {g.name for g in obj.vertex_groups}
    if not present <= set(names) or not set(names) - present <= set(rewritten):
        return False
    for name in names:
        if name not in present:
            obj.vertex_groups.new(name=name)
    return True


class Transaction:
    """Put back what a write phase touches if it fails part way (see the module docstring).

    obj          : the mesh object
    group_names  : the vertex groups as they are now, rewritten on rollback
    weights      : (V, G) float32 their weights now (None: groups untouched)
    attributes   : names of mesh attributes the write may create or replace
    properties   : mesh custom-property keys the write may set
    rewritten    : the groups the write may rewrite (None: any); when the
                   groups are still all there, in order, only these are put back
                   (`vertex_groups.replace_vertex_groups`), so the others keep even
                   their zero-weight members
    zero_members : (V, len(rewritten)) bool, their members of weight 0 now
                   (None: read here, `vertex_groups.read_zero_weight_members`)

    InvalidRigError, before anything is written, for an attribute to be
    replaced whose type vblend cannot read back (vblend writes none of those).
    """

    def __init__(
        self,
        obj: bpy.types.Object,
        group_names: Iterable[str] | None = None,
        weights: np.ndarray | None = None,
        attributes: Iterable[str] = (),
        properties: Iterable[str] = (),
        rewritten: Iterable[str] | None = None,
        zero_members: np.ndarray | None = None,
    ):
        self._obj = obj
        self._undo_log: list[Callable[[], None]] = []
        self._groups = None
        if weights is not None:
            self._groups = (list(group_names), weights.copy())
        self._rewritten = list(rewritten) if rewritten is not None else None
        self._zero_members = zero_members
        if self._zero_members is None and self._groups is not None and self._rewritten:
            self._zero_members = vertex_groups.read_zero_weight_members(obj, self._rewritten)
        self._locks = {g.name: g.lock_weight for g in obj.vertex_groups}
        active_group = obj.vertex_groups.active
        self._active_group = active_group.name if active_group is not None else None
        mesh = obj.data
        self._attributes = {name: self._saved_attribute(mesh, name) for name in attributes}
        self._properties = {key: _plain_copy(mesh[key]) if key in mesh else None for key in properties}
        active = mesh.attributes.active
        colors = mesh.color_attributes
        self._active_names = (
            active.name if active is not None else None,
            colors.active_color_name or None,
            colors.default_color_name or None,
        )

    @staticmethod
    def _saved_attribute(mesh: bpy.types.Mesh, name: str):
        existing = mesh.attributes.get(name)
        if existing is None:
            return None
        if not bridge.attribute_supported(existing.data_type):
            raise InvalidRigError(
                f"Mesh '{mesh.name}' has an attribute '{name}' of type {existing.data_type}; "
                "vblend would replace it: rename it first."
            )
        return bridge.read_attribute(mesh, name)

    def __enter__(self) -> Transaction:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.rollback()
        return False

    def undo_with(self, undo: Callable[[], None]) -> None:
        """Log how to undo one thing the write just created; rollback calls the log last-in first-out."""
        self._undo_log.append(undo)

    def rollback(self) -> None:
        """Undo the log, then put the snapshots back."""
        while self._undo_log:
            self._undo_log.pop()()
        if self._groups is not None:
            self._restore_groups()
        mesh = self._obj.data
        for name, saved in self._attributes.items():
            bridge.remove_attribute(mesh, name)
            if saved is not None:
                bridge.write_attribute(mesh, name, *saved)
        for key, value in self._properties.items():
            if value is None:
                if key in mesh:
                    del mesh[key]
            else:
                mesh[key] = value
        set_active_names(mesh, *self._active_names)

    def _restore_groups(self) -> None:
        obj = self._obj
        names, weights = self._groups
        if self._rewritten is not None and _repair_partial_replace(obj, names, self._rewritten):
            columns = [names.index(name) for name in self._rewritten]
            zero_members = self._zero_members if self._zero_members is not None else np.zeros((len(weights), 0), bool)
            vertex_groups.replace_vertex_groups(obj, weights[:, columns], self._rewritten, order=names, zero_members=zero_members)
        else:
            vertex_groups.write_vertex_groups(obj, weights, names)
        for group in obj.vertex_groups:
            group.lock_weight = self._locks.get(group.name, False)
        active = obj.vertex_groups.get(self._active_group) if self._active_group is not None else None
        obj.vertex_groups.active_index = active.index if active is not None else -1
