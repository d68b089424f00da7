"""The verb registry: each operator module declares its verb once, here.

A `Verb` says what the operator is called everywhere: its idname, its button
(label, icon, the scene settings that fill it in), the menus it appears in,
its options (each declared once, `operators/verbs/options.py`: the operator's
properties, the CLI flags and the report's ``settings`` are made from them),
and, for the verbs the command line knows, the CLI name and its one entry
point, the plan/apply pair that the operator (its execute and its modal job),
the command line's runner and the demo all call through `Verb.job` and
`Verb.run`:

    plan(obj, scene, values) -> StepJob  checks and computes in steps (progress, Esc); its result is the plan
    apply(plan) -> dict                  writes to the scene or a file; the report

``values`` has the operator's property names as attributes (the operator
itself, or the namespace the command line builds). What the command line
needs to know about a verb is a property of it: ``changes_file`` (``--save``
is offered) and ``outputs`` (one run per file it writes, the export's
``--output``). The panel's buttons (`BUTTONS`), its menus (`menu_entries`),
the CLI grammar and the demo are read from here; nothing else lists the verbs.
Commands of the command line that are not a verb (the demo) are declared
here too (`Command`), so the CLI imports no verb module.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import bpy

from ...vblend_addon.errors import OutputPathError
from ..jobs import ModalJobOperator
from . import options as _options
from .options import Option

__all__ = [
    "Option",
    "Verb",
    "VerbJobOperator",
    "Command",
    "declare",
    "declare_command",
    "VERBS",
    "COMMANDS",
    "pipeline_order",
    "check_template",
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
    options  : the verb's settings (`operators/verbs/options.py`), each declared once: the operator's properties
               (`add_option_properties`), its CLI flags (those with one) and its report's ``settings``
    passed   : ``passed(report, values) -> dict`` with ``passed`` (and what it judged by) for the command
               line's exit code (None: passed)
    summary  : ``summary(plan, report) -> str``, the command line's line for one object (None: a generic one)
    check    : ``check(values)``, raising VBlendError for option values wrong on any file: the command
               line calls it before any file loads (None: nothing to check)
    plan     : ``plan(obj, scene, values) -> StepJob``: the checks and the computing in steps (progress and
               Esc in the UI); it writes nothing the job's cancel does not put back. Its result is the plan.
    apply    : ``apply(plan) -> dict``: the writes; the report
    changes_file : the verb changes the scene, so ``--save`` and ``--upgrade-file`` are offered
    outputs  : ``outputs(values, obj, stem) -> Iterator[values]``: one set of values per file the verb writes
               for ``obj`` (each with its absolute ``filepath``, which the command line claims: no path twice,
               never an input); None: one run with ``values``. ``stem`` fills ``{stem}``.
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
    changes_file: bool = False
    outputs: Callable | None = None

    def job(self, obj, scene, values):
        """The StepJob of the plan (what the operator runs, modal or not); its result is the plan."""
        return self.plan(obj, scene, values)

    def planned(self, obj, scene, values):
        """The plan, computed at once (the job run to its end, synchronously)."""
        return self.job(obj, scene, values).run()

    def run(self, obj, scene, values) -> tuple[object, dict]:
        """Plan, then apply, synchronously: (the plan, the report)."""
        plan = self.planned(obj, scene, values)
        return plan, self.apply(plan)

    def verdict(self, report: dict, values) -> dict:
        """``passed`` (and what it judged by) for the command line's exit code."""
        return self.passed(report, values) if self.passed is not None else {"passed": True}

    def summary_line(self, obj, plan, report: dict) -> str:
        """The human line for one object."""
        return self.summary(plan, report) if self.summary is not None else f"{self.cli} done on '{obj.name}'"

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


# The order the command line lists its verbs in (a verb not here comes after, by name).
pipeline_order = ("verify", "limit", "palette", "bake", "export")


def cli_verbs() -> dict[str, Verb]:
    """CLI name -> Verb for the verbs the command line knows, in the order of the pipeline."""
    order = pipeline_order
    known = {v.cli: v for v in VERBS.values() if v.cli}
    return {name: known[name] for name in sorted(known, key=lambda n: (order.index(n) if n in order else len(order), n))}


@dataclass(frozen=True)
class Command:
    """A command of the command line that is not a verb (``vblend demo``): it runs alone, on no file.

    name      : the word on the command line
    help      : its line in ``vblend --help``
    arguments : ``arguments(parser)`` adds its options to its argparse parser
    run       : ``run(args, io) -> exit code``; ``io`` is what the command line gives it: ``io.say(text,
                error=False)``, ``io.write(line)`` (a JSON line), ``io.new_line(file)`` (a line's common
                fields), ``io.run_verb(verb, obj, scene, values, prefix="") -> entry`` (the runner's own route
                for one verb on one mesh; its summary line after ``prefix``), ``io.quiet()`` (Blender's messages held back)
    """

    name: str
    help: str
    arguments: Callable
    run: Callable


# name -> Command, in declaration order.
COMMANDS: dict[str, Command] = {}


def declare_command(command: Command) -> Command:
    """Add ``command`` to the command line (called once, by the module that defines it)."""
    COMMANDS[command.name] = command
    return command


def check_template(flag: str, template: str, known: tuple[str, ...]) -> None:
    """OutputPathError for a placeholder the option does not know (``{obj}``, ``{name}``): it would stay in the file name."""
    unknown = sorted(set(re.findall(r"\{[^{}]*\}", template)) - set(known))
    if unknown:
        raise OutputPathError(
            f"{flag} '{template}' has unknown placeholder(s) {', '.join(unknown)}; it knows "
            + (f"{', '.join(known[:-1])} and {known[-1]}" if len(known) > 1 else known[0])
        )


class VerbJobOperator(ModalJobOperator):
    """The operator of a verb whose plan is long: it runs the verb's plan and apply from the registry.

    Modal from the UI (progress, Esc) and synchronous otherwise (`jobs.ModalJobOperator`): its job is
    `Verb.job` on the active object with the operator's properties as the values, and its finish
    `Verb.apply`, then ``reported(context, plan, report) -> set[str]``, the operator's own message.
    """

    def _verb(self) -> Verb:
        # "vblend.verify" on the class, "VBLEND_OT_verify" on the instance Blender made.
        name = self.bl_idname
        return VERBS[name.split(".", 1)[1] if "." in name else name.split("_OT_", 1)[1]]

    def make_job(self, context):
        return self._verb().job(context.active_object, context.scene, self)

    def finish(self, context, plan) -> set[str]:
        return self.reported(context, plan, self._verb().apply(plan))

    def reported(self, context, plan, report: dict) -> set[str]:
        raise NotImplementedError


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
