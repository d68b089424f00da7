"""The verb registry: each operator module declares its verb once, here.

A `Verb` says what the operator is called everywhere: its idname, its button
(label, icon, the scene settings that fill it in), the menus it appears in,
and, for the verbs the command line knows, the CLI name, the options (from the
same property dicts as the operator, `operators/properties.py`) and the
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
import math
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import bpy

from ..scene.discovery import MAXFRAME, MINAFRAME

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
    "int_option",
    "enum_option",
    "switch_option",
    "frames_option",
    "fraction_value",
    "FRAME_SETTINGS",
]


@dataclass(frozen=True)
class Option:
    """One command-line option of a verb.

    flag     : "--max-influences"
    help     : the help text (the default is added by the grammar)
    argparse : keyword arguments for ``add_argument`` besides the default (type, choices, action, metavar)
    default  : the value when the option is not given
    props    : the operator properties the value sets: ``props(value) -> {name: value}``
               (None: the option sets the one property named by the flag)
    """

    flag: str
    help: str
    argparse: dict = field(default_factory=dict)
    default: object = None
    props: Callable[[object], dict] | None = None

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")

    def properties(self, value) -> dict:
        return self.props(value) if self.props is not None else {self.dest: value}


@dataclass(frozen=True)
class Verb:
    """One operator as the panel, the menus and the command line see it.

    idname   : the operator's name after ``vblend.`` ("limit_influences")
    settings : {operator property: scene settings property, or ``f(settings) -> value``} filled in on its button
    menus    : {menu: position}; menus are "panel", "facts", "vertex_group", "shape_key"
    cli      : the command-line verb ("limit"), or None for a UI-only operator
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
            values.update(option.properties(option.default))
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


def menu_order() -> list[str]:
    """Every verb's idname for the Vertex Blending menu (F3 finds them there): the panel's order, then the rest."""
    order = menu_entries("panel")
    order += [idname for idname in menu_entries("facts") if idname not in order]
    return order + [idname for idname in VERBS if idname not in order]


classes = ()


# --- Option builders: each reads its range, choices and default from the property dict --------------


def _number(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def int_option(flag: str, spec: dict, help: str, prop: str | None = None) -> Option:
    """An integer option checked against the property's min..max (bpy would clamp silently)."""
    low, high = spec.get("min"), spec.get("max")

    def value(text: str) -> int:
        try:
            number = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got '{text}'") from None
        if (low is not None and number < low) or (high is not None and number > high):
            why = f" ({spec['description']})" if "description" in spec else ""
            raise argparse.ArgumentTypeError(f"{number} is outside {_number(low)}..{_number(high)}{why}")
        return number

    props = (lambda v: {prop: v}) if prop else None
    return Option(flag, help, {"type": value, "metavar": "N"}, spec["default"], props)


def enum_option(flag: str, spec: dict, help: str) -> Option:
    """A choice among the property's enum items."""
    return Option(flag, help, {"choices": [item[0] for item in spec["items"]]}, spec["default"])


def switch_option(flag: str, help: str, prop: str | None = None, invert: bool = False) -> Option:
    """An on/off flag; ``invert``: the flag turns the property off (--no-heatmap)."""
    props = (lambda v: {prop: (not v) if invert else v}) if prop else None
    return Option(flag, help, {"action": "store_true"}, False, props)


def frames_value(text: str) -> tuple[bool, int, int, int]:
    """(use_action_range, start, end, step) from START:END[:STEP], inside Blender's frame limits."""
    parts = text.split(":")
    # ASCII digits only: str.isdigit() takes '²', which int() then refuses.
    if len(parts) not in (2, 3) or not all(re.fullmatch(r"-?[0-9]+", p) for p in parts):
        raise argparse.ArgumentTypeError(f"must be START:END or START:END:STEP, got '{text}'")
    start, end = int(parts[0]), int(parts[1])
    step = int(parts[2]) if len(parts) == 3 else 1
    if step < 1 or end < start:
        raise argparse.ArgumentTypeError(f"'{text}' is empty: END must not be before START and STEP must be at least 1")
    if start < MINAFRAME or end > MAXFRAME:
        raise argparse.ArgumentTypeError(
            f"'{text}' is outside Blender's frames {MINAFRAME}..{MAXFRAME} (Blender clamps frames beyond them)"
        )
    return False, start, end, step


def _frame_props(value) -> dict:
    use_action, start, end, step = value if value is not None else (True, 1, 250, 1)
    return {"use_action_range": use_action, "frame_start": start, "frame_end": end, "frame_step": step}


def frames_option(help: str) -> Option:
    """--frames START:END[:STEP]; not given: the armature's action range."""
    return Option("--frames", help, {"type": frames_value, "metavar": "START:END[:STEP]"}, None, _frame_props)


def fraction_value(text: str) -> float:
    """A finite fraction >= 0: float() also takes 'nan', 'inf' and negatives."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got '{text}'") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (a fraction of the diagonal), got '{text}'")
    return value


# The frame range as the buttons take it from the scene settings.
FRAME_SETTINGS = {
    "use_action_range": "use_action_range",
    "frame_start": "frame_start",
    "frame_end": "frame_end",
    "frame_step": "frame_step",
}
