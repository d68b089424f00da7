"""The verb registry: each operator module declares its verb once, here.

A `Verb` says what the operator is called everywhere: its idname, its button
(label, icon, the scene settings that fill it in), the menus it appears in,
its options (each declared once, `operators/options.py`: the operator's
properties, the CLI flags and the report's ``settings`` are made from them),
and, for the verbs the command line knows, the CLI name and the
plan/apply pair that the operator's ``execute`` and the command line both call:

    plan(obj, scene, values) -> plan     checks and computes; changes nothing
    apply(plan) -> dict                  writes to the scene; the report

``values`` has the operator's property names as attributes (the operator
itself, or the namespace the command line builds). The panel's buttons
(`BUTTONS`), its menus (`menu_entries`) and the CLI grammar are read from
here; nothing else lists the verbs.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import bpy

from . import options as _options
from .options import Option

__all__ = [
    "Option",
    "Verb",
    "declare",
    "VERBS",
    "cli_verbs",
    "BUTTONS",
    "menu_entries",
    "operator_available",
    "operator_values",
    "operator_button",
    "menu_order",
    "add_option_properties",
    "settings_echo",
    "FRAME_SETTINGS",
]


@dataclass(frozen=True)
class Verb:
    """One operator as the panel, the menus and the command line see it.

    idname   : the operator's name after ``vblend.`` ("limit_influences")
    settings : {operator property: scene settings property, or ``f(settings) -> value``} filled in on its button
    menus    : {menu: position}; menus are "panel", "facts", "vertex_group", "shape_key"
    cli      : the command-line verb ("limit"), or None for a UI-only operator
    options  : the verb's settings (`operators/options.py`), each declared once: the operator's properties
               (`add_option_properties`), its CLI flags (those with one) and its report's ``settings``
    passed   : ``passed(report, values) -> dict`` with ``passed`` (and what it judged by) for the command
               line's exit code (None: passed)
    summary  : ``summary(plan, report) -> str``, the command line's line for one object (None: a generic one)
    check    : ``check(values)``, raising VBlendError for option values wrong on any file: the command
               line calls it before any file loads (None: nothing to check)
    """

    idname: str
    label: str
    icon: str
    settings: dict = field(default_factory=dict)
    menus: dict = field(default_factory=dict)
    cli: str | None = None
    help: str = ""
    options: tuple[Option, ...] = ()
    plan: Callable | None = None
    apply: Callable | None = None
    passed: Callable | None = None
    summary: Callable | None = None
    check: Callable | None = None

    def defaults(self) -> dict:
        """The operator properties every option sets when it is not given."""
        values: dict = {}
        for option in self.options:
            values.update(option.properties(option.cli_default))
        return values


# idname -> Verb, in declaration order (the import order of operators/__init__.py).
VERBS: dict[str, Verb] = {}


def declare(verb: Verb) -> Verb:
    """Add ``verb`` to the registry (called once, by the module that defines its operator)."""
    VERBS[verb.idname] = verb
    return verb


def cli_verbs() -> dict[str, Verb]:
    """CLI name -> Verb for the verbs the command line knows, in the order of the pipeline."""
    order = ("verify", "limit", "palette", "bake", "export")
    known = {v.cli: v for v in VERBS.values() if v.cli}
    return {name: known[name] for name in sorted(known, key=lambda n: (order.index(n) if n in order else len(order), n))}


def operator_values(verb: Verb, **given) -> argparse.Namespace:
    """The values ``verb.plan`` takes: the operator's property defaults, its options' defaults, then ``given``."""
    values = {}
    for prop in getattr(bpy.ops.vblend, verb.idname).get_rna_type().properties:
        if prop.identifier != "rna_type" and not getattr(prop, "is_array", False):
            values[prop.identifier] = prop.default
    values.update(verb.defaults())
    values.update(given)
    return argparse.Namespace(**values)


def operator_available(idname: str) -> bool:
    """Whether ``vblend.<idname>`` is registered (a build may leave an operator out)."""
    return hasattr(bpy.types, f"VBLEND_OT_{idname}")


class _Buttons(Mapping):
    """idname -> (button text, icon, {operator property: settings property}), read from the registry when asked."""

    def __getitem__(self, idname: str):
        verb = VERBS[idname]
        return verb.label, verb.icon, verb.settings

    def __iter__(self) -> Iterator[str]:
        return iter(VERBS)

    def __len__(self) -> int:
        return len(VERBS)


BUTTONS = _Buttons()


def menu_entries(menu: str) -> list[str]:
    """The idnames of the verbs in ``menu``, in their declared positions."""
    entries = [(verb.menus[menu], verb.idname) for verb in VERBS.values() if menu in verb.menus]
    return [idname for _position, idname in sorted(entries)]


def operator_button(layout, idname: str, settings) -> None:
    """A button for ``vblend.<idname>`` with the scene's settings filled in; nothing if it is not registered."""
    if not operator_available(idname):
        return
    text, icon, mapping = BUTTONS[idname]
    known = getattr(bpy.ops.vblend, idname).get_rna_type().properties
    props = layout.operator(f"vblend.{idname}", text=text, icon=icon)
    for op_name, source in mapping.items():
        if known.get(op_name) is not None:
            setattr(props, op_name, source(settings) if callable(source) else getattr(settings, source))


def add_option_properties(classes: Iterable[type]) -> None:
    """Give each operator class of a declared verb the bpy properties of its options (before registering it)."""
    for cls in classes:
        idname = getattr(cls, "bl_idname", "")
        verb = VERBS.get(idname.removeprefix("vblend.")) if idname.startswith("vblend.") else None
        if verb is not None and issubclass(cls, bpy.types.Operator):
            _options.add_properties(cls, verb.options)


def settings_echo(idname: str, values) -> dict:
    """The ``settings`` object of a report: the verb's options as ``values`` (operator or CLI namespace) hold them."""
    verb = VERBS.get(idname)
    return _options.echo(verb.options, values) if verb is not None else {}


def menu_order() -> list[str]:
    """Every verb's idname for the Vertex Blending menu (F3 finds them there): the panel's order, then the rest."""
    order = menu_entries("panel")
    order += [idname for idname in menu_entries("facts") if idname not in order]
    return order + [idname for idname in VERBS if idname not in order]


classes = ()


# The frame range as the buttons take it from the scene settings.
FRAME_SETTINGS = {
    "use_action_range": "use_action_range",
    "frame_start": "frame_start",
    "frame_end": "frame_end",
    "frame_step": "frame_step",
}
