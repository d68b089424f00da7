"""The verbs' options: each setting declared once, everything else made from the declaration.

An `Option` is one setting of a verb: its name (the operator property and the
CLI's dest), kind, label, help, default, range and units. From it come

- the Blender property on the operator (`add_properties`, at registration) and,
  for the settings the panel shares, on the scene settings
  (`operators/ui/properties.py` builds its PropertyGroup from `SETTINGS`);
- the CLI flag, its argparse type and its check (`Option.argparse`,
  `operators/cli/grammar.py`);
- the report's echo of the settings (`echo`, the ``settings`` object of each
  verb's report);
- the docs' option tables (`tools/options_doc.py` writes docs/options.md).

The range is checked in one place, `Option.validate`: the CLI's type
function, and the operators and the engine boundary where bpy's clamping does
not reach (a Python caller of `influences.capping_steps`).

This module sits below the verbs and the UI: the verbs take their shared
declarations from here and the settings read them, so no verb imports the UI.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ...vblend_addon.capping import CAPPING_METHODS, MAX_BLEND_MATRICES
from ...vblend_addon.errors import InvalidRigError
from ...vblend_addon.profiles import MAX_INDEXED_PALETTE, list_profiles
from ...vblend_addon.verification import DEFAULT_TOLERANCE
from .. import compat
from ..common import uses_action_range
from ..scene.discovery import MAXFRAME, MINAFRAME

__all__ = [
    "Option",
    "OptionGroups",
    "OptionValueError",
    "KINDS",
    "PROFILES_OWN",
    "add_properties",
    "property_annotations",
    "echo",
    "METHOD_ITEMS",
    "QUANTIZE_ITEMS",
    "PROFILE_ITEMS",
    "MAX_INFLUENCES",
    "MAX_COUNTED_INFLUENCES",
    "METHOD",
    "QUANTIZE",
    "PROFILE",
    "PALETTE_SIZE",
    "FIT_FACES",
    "TOLERANCE",
    "FRAMES",
    "REPORT_PATH",
    "SETTINGS",
]

KINDS = ("int", "float", "enum", "bool", "string", "path", "frames")
# The properties a "frames" option stands for: START:END[:STEP] on the command line, or the action's range.
FRAME_PROPERTIES = ("use_action_range", "frame_start", "frame_end", "frame_step")


class OptionValueError(InvalidRigError):
    """A setting's value that its declaration does not accept; ``reason`` is the message without the setting's name."""

    def __init__(self, option: Option, reason: str):
        self.option, self.reason = option, reason
        super().__init__(f"{option.label} ({option.name}): {reason}.")


def _number(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class Option:
    """One setting of a verb, declared once.

    name     : the operator property ("max_influences"); the CLI's dest
    kind     : one of KINDS
    label    : the property's name in the UI ("Max Influences")
    help     : the tooltip; the CLI's help too unless ``cli_help``
    default  : the value when not given (a "frames" option: None, the action's range)
    min, max : the accepted range (int, float); None: unbounded
    unset    : (value, meaning) accepted besides min..max, asking for the value elsewhere
               ((0, "the profile's own")); None: no such value
    items    : enum items (identifier, name, description), or a function returning them (a registry's,
               read each time: the export's formats)
    units    : what the number counts ("bone influences per vertex"), for the docs
    flag     : the CLI flag; "" (the default): "--" and the name with dashes; None: not on the command line
    cli_help : the CLI's help where it says more or less than the tooltip
    list_items : the CLI help lists the enum's items and their descriptions
    prop     : False: a CLI-only option, no operator property (limit's --tolerance)
    setting_default : the scene setting's default, where it differs (the settings never take ``unset``)
    echo_in_report  : False: left out of the report's ``settings`` (paths the report already has)
    repeat   : the CLI flag may be given several times (a list)
    bpy      : further keywords for the bpy property (subtype, options, precision, update)
    """

    name: str
    kind: str
    label: str
    help: str
    default: object = None
    min: int | float | None = None
    max: int | float | None = None
    unset: tuple[object, str] | None = None
    items: tuple | Callable[[], tuple] = ()
    units: str = ""
    flag: str | None = ""
    cli_help: str | None = None
    list_items: bool = False
    prop: bool = True
    setting_default: object = None
    echo_in_report: bool = True
    repeat: bool = False
    bpy: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"option {self.name!r}: kind {self.kind!r} is not one of {KINDS}")
        if self.flag == "":
            object.__setattr__(self, "flag", "--" + self.name.replace("_", "-"))

    @property
    def enum_items(self) -> tuple:
        """The enum's items now (``items`` itself, or what its function returns)."""
        return tuple(self.items()) if callable(self.items) else self.items

    def variant(self, **changes) -> Option:
        """The same setting as one verb uses it: its own help, default or flag (the range stays this one's)."""
        return dataclasses.replace(self, **changes)

    # --- the command line ------------------------------------------------------------------------

    # The grammar's names (operators/cli/grammar.py).
    @property
    def dest(self) -> str:
        return self.name

    @property
    def cli_default(self):
        """The value the CLI's namespace holds when the flag is not given (a switch: not given)."""
        return False if self.kind == "bool" else self.default

    @property
    def cli_text(self) -> str:
        # The CLI's help starts in lower case, as argparse's own lines do.
        text = self.cli_help if self.cli_help is not None else self.help[:1].lower() + self.help[1:]
        if self.list_items:
            text += ": " + "; ".join(f"{item[0]}: {item[2]}" for item in self.enum_items)
        return text

    @property
    def argparse(self) -> dict:
        """Keywords for ``add_argument`` besides default and help."""
        if self.kind == "bool":
            return {"action": "store_true", "dest": self.name}
        kwargs: dict = {"dest": self.name}
        if self.repeat:
            kwargs["action"] = "append"
        if self.kind == "enum":
            kwargs["choices"] = [item[0] for item in self.enum_items]
            return kwargs
        kwargs["type"] = self.parse
        kwargs["metavar"] = {"int": "N", "float": "T", "frames": "START:END[:STEP]"}.get(self.kind, "PATH")
        return kwargs

    def parse(self, text: str):
        """The CLI's type function: the value of ``text``, checked by `validate`; ArgumentTypeError otherwise."""
        try:
            return self.validate(self._convert(text), shown=text)
        except OptionValueError as error:
            raise argparse.ArgumentTypeError(error.reason) from None

    def _convert(self, text: str):
        if self.kind == "int":
            try:
                return int(text)
            except ValueError:
                raise OptionValueError(self, f"must be a whole number, got '{text}'") from None
        if self.kind == "float":
            try:
                return float(text)
            except ValueError:
                raise OptionValueError(self, f"must be a number, got '{text}'") from None
        if self.kind == "frames":
            return _frames_value(self, text)
        return text

    def properties(self, value) -> dict:
        """The operator properties a CLI value sets: {name: value} (a switch: the default turned over)."""
        if not self.prop:
            return {}
        if self.kind == "frames":
            use_action, start, end, step = value if value is not None else (True, 1, 250, 1)
            return dict(zip(FRAME_PROPERTIES, (use_action, start, end, step), strict=True))
        if self.kind == "bool":
            return {self.name: (not self.default) if value else self.default}
        return {self.name: value}

    # --- the one check of the range ---------------------------------------------------------------

    @property
    def low(self):
        """The smallest value accepted: ``min``, or the unset value below it."""
        if self.unset is not None and isinstance(self.unset[0], (int, float)) and self.min is not None:
            return min(self.min, self.unset[0])
        return self.min

    @property
    def range_text(self) -> str:
        """"1..4", "0..256 (0: the profile's own)", ">= 0", "" (unbounded)."""
        if self.low is not None and self.max is not None:
            text = f"{_number(self.low)}..{_number(self.max)}"
        elif self.low is not None:
            text = f">= {_number(self.low)}"
        elif self.max is not None:
            text = f"<= {_number(self.max)}"
        else:
            return ""
        return text

    def validate(self, value, shown: str | None = None):
        """``value`` if this setting accepts it; OptionValueError naming the setting and its range otherwise.

        shown : the text the value was read from (the CLI's), for the message
        """
        shown = str(value) if shown is None else shown
        if value is None and self.default is None:
            return value
        if self.unset is not None and value == self.unset[0] and type(value) is type(self.unset[0]):
            return value
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise OptionValueError(self, f"must be a whole number, got {value!r}")
            self._check_range(value, shown)
        elif self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                low = f" >= {_number(self.low)}" if self.low is not None else ""
                units = f" ({self.units})" if self.units else ""
                raise OptionValueError(self, f"must be a finite number{low}{units}, got '{shown}'")
            self._check_range(value, shown)
        elif self.kind == "enum":
            known = [item[0] for item in self.enum_items]
            if value not in known:
                raise OptionValueError(self, f"{value!r} is not one of {', '.join(known)}")
        elif self.kind == "bool" and not isinstance(value, bool):
            raise OptionValueError(self, f"must be true or false, got {value!r}")
        return value

    def _check_range(self, value, shown: str) -> None:
        low, high = self.low, self.max
        if (low is not None and value < low) or (high is not None and value > high):
            if self.kind == "float":
                units = f" ({self.units})" if self.units else ""
                raise OptionValueError(self, f"must be a finite number {self.range_text}{units}, got '{shown}'")
            raise OptionValueError(self, f"{_number(value)} is outside {self.range_text} ({self.description})")

    # --- Blender properties -----------------------------------------------------------------------

    @property
    def description(self) -> str:
        """The tooltip: the help, and what the unset value means."""
        if self.unset is None or f"({_number(self.unset[0])}:" in self.help:
            return self.help
        return f"{self.help} ({_number(self.unset[0])}: {self.unset[1]})"

    def for_settings(self) -> Option:
        """The scene setting's form: its own default, without the unset value (the panel asks for it otherwise)."""
        default = self.default if self.setting_default is None else self.setting_default
        return dataclasses.replace(self, unset=None, default=default)

    def bpy_properties(self) -> dict:
        """{property name: bpy.props deferred property} made from this declaration (empty for a CLI-only option)."""
        if not self.prop:
            return {}
        common = {"name": self.label, "description": self.description}
        if self.kind == "frames":
            return {
                "use_action_range": BoolProperty(name=self.label, default=True, description=self.description),
                "frame_start": IntProperty(name="Start", default=1),
                "frame_end": IntProperty(name="End", default=250),
                "frame_step": IntProperty(name="Step", default=1, min=1),
            }
        if self.kind in ("int", "float"):
            bounds = {key: value for key, value in (("min", self.low), ("max", self.max)) if value is not None}
            maker = IntProperty if self.kind == "int" else FloatProperty
            return {self.name: maker(**common, default=self.default, **bounds, **self.bpy)}
        if self.kind == "enum":
            return {self.name: EnumProperty(**common, items=self.enum_items, default=self.default, **self.bpy)}
        if self.kind == "bool":
            return {self.name: BoolProperty(**common, default=bool(self.default), **self.bpy)}
        extra = dict(self.bpy)
        if self.kind == "path":
            extra.setdefault("subtype", "FILE_PATH")
            # A path typed in the UI may be blend-relative (//), where the Blender version says so.
            extra["options"] = set(extra.get("options", set())) | compat.blend_relative_path_options()
        return {self.name: StringProperty(**common, default=self.default or "", **extra)}

    @property
    def property_names(self) -> tuple[str, ...]:
        if not self.prop:
            return ()
        return FRAME_PROPERTIES if self.kind == "frames" else (self.name,)

    # --- the report ------------------------------------------------------------------------------

    def echo(self, values):
        """The JSON value of this setting as ``values`` (an operator, or the CLI's namespace) hold it."""
        if self.kind == "frames":
            if uses_action_range(values):
                return {"action_range": True}
            return {
                "action_range": False,
                "start": int(values.frame_start),
                "end": int(values.frame_end),
                "step": int(values.frame_step),
            }
        value = self.validate(getattr(values, self.name, self.default))
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        return value


class OptionGroups(Sequence):
    """A verb's options made of groups read when asked: its own, then each group's (the export's formats,
    operators/verbs/formats/, whose options come and go with the formats). Iterated like the tuple a verb
    usually declares; an Option two groups share (the same object) is listed once, in the first.

    own    : the verb's own options, or a function returning them (read each time)
    groups : ``groups() -> [(heading, options)]``, in their order (the docs' per-group tables)
    """

    def __init__(self, own: tuple[Option, ...] | Callable[[], tuple[Option, ...]], groups: Callable[[], list]):
        self._own, self._groups = own, groups

    @property
    def own(self) -> tuple[Option, ...]:
        return tuple(self._own()) if callable(self._own) else tuple(self._own)

    def groups(self) -> list[tuple[str, tuple[Option, ...]]]:
        """[(heading, options)] after the own options, each Option in the first group that has it."""
        seen = {id(option) for option in self.own}
        result = []
        for heading, options in self._groups():
            fresh = []
            for option in options:
                if id(option) not in seen:
                    seen.add(id(option))
                    fresh.append(option)
            result.append((heading, tuple(fresh)))
        return result

    def _all(self) -> tuple[Option, ...]:
        return self.own + tuple(option for _heading, options in self.groups() for option in options)

    def __getitem__(self, index):
        return self._all()[index]

    def __iter__(self) -> Iterator[Option]:
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())


def _frames_value(option: Option, text: str) -> tuple[bool, int, int, int]:
    """(use_action_range, start, end, step) from START:END[:STEP], inside Blender's frame limits."""
    parts = text.split(":")
    # ASCII digits only: str.isdigit() takes '²', which int() then refuses.
    if len(parts) not in (2, 3) or not all(re.fullmatch(r"-?[0-9]+", p) for p in parts):
        raise OptionValueError(option, f"must be START:END or START:END:STEP, got '{text}'")
    start, end = int(parts[0]), int(parts[1])
    step = int(parts[2]) if len(parts) == 3 else 1
    if step < 1 or end < start:
        raise OptionValueError(option, f"'{text}' is empty: END must not be before START and STEP must be at least 1")
    if start < MINAFRAME or end > MAXFRAME:
        raise OptionValueError(
            option, f"'{text}' is outside Blender's frames {MINAFRAME}..{MAXFRAME} (Blender clamps frames beyond them)"
        )
    return False, start, end, step


def property_annotations(options: Iterable[Option]) -> dict:
    """{property name: deferred bpy property} for ``options``, in their order."""
    annotations: dict = {}
    for option in options:
        annotations.update(option.bpy_properties())
    return annotations


def add_properties(cls, options: Iterable[Option]) -> None:
    """Give the operator class ``cls`` the bpy properties of ``options`` (before it is registered).

    The class's own annotations stay (stringified ones too, which Blender
    evaluates at registration); an option's property replaces one of the same
    name, so registering twice gives the same class.
    """
    own = dict(inspect.get_annotations(cls))
    cls.__annotations__ = {**own, **property_annotations(options)}


def echo(options: Iterable[Option], values) -> dict:
    """The report's ``settings``: each option's value as the verb ran with it (JSON types), each checked by
    its declaration (a script's namespace passed to a plan has not been through bpy's clamping or argparse)."""
    return {option.name: option.echo(values) for option in options if option.echo_in_report}


# --- The declarations the scene settings share with the verbs -------------------------------------

# (identifier, name, description): the values the influence and palette operators accept.
METHOD_ITEMS = (
    ("OPTIMAL", "Optimal", "Refit the kept weights so the capped deformation stays closest to the original"),
    ("DROP_LOWEST", "Drop Lowest", "Drop the lowest weights and renormalize (what glTF exporters and Assimp do)"),
)
assert {item[0] for item in METHOD_ITEMS} == set(CAPPING_METHODS), "a capping method without its enum item"
QUANTIZE_ITEMS = (
    ("NONE", "None", "Keep float weights"),
    ("UNORM8", "8-bit", "Round weights to multiples of 1/255 (D3DCOLOR / UBYTE4N), summing to exactly 1"),
    ("UNORM16", "16-bit", "Round weights to multiples of 1/65535, summing to exactly 1"),
)


def _profile_items() -> tuple[tuple[str, str, str], ...]:
    """(id, label with its numbers, source) for each profile, in display order."""
    items = []
    for p in list_profiles():
        if p.palette_size is None:
            numbers = "palette size set by you"
        else:
            halved = ", halved with normals" if p.normals_halve_palette else ""
            numbers = f"{p.palette_size} bones{halved}, {p.max_influences} per vertex"
        items.append((p.id, f"{p.label} ({numbers})", p.source))
    return tuple(items)


PROFILE_ITEMS = _profile_items()
# The value of a palette setting that asks for the hardware profile's own number.
PROFILES_OWN = (0, "the profile's own")

# The cap a verb keeps: Direct3D 8 blends at most MAX_BLEND_MATRICES matrices per vertex.
MAX_INFLUENCES = Option(
    "max_influences",
    "int",
    "Max Influences",
    "Bone influences a vertex may keep (Direct3D 8 blends up to 4 matrices)",
    default=4,
    min=1,
    max=MAX_BLEND_MATRICES,
    units="bone influences per vertex",
)
# Select Over Limit counts influences, it does not keep them: it finds vertices over any count a mesh
# may have (Blender stores any number; 32 covers every rig we know), past the 8 OPTIMAL considers.
MAX_COUNTED_INFLUENCES = 32
METHOD = Option(
    "method",
    "enum",
    "Method",
    "How the kept weights are chosen",
    default="OPTIMAL",
    items=METHOD_ITEMS,
    list_items=True,
)
QUANTIZE = Option(
    "quantize",
    "enum",
    "Quantize",
    "Round the kept weights",
    default="NONE",
    items=QUANTIZE_ITEMS,
    list_items=True,
)
PROFILE = Option(
    "profile",
    "enum",
    "Profile",
    "Hardware target: how many bone matrices one draw call can use",
    default="D3D_INDEXED_58",
    items=PROFILE_ITEMS,
)
# The operators take 0, the profile's own (`PALETTE_SIZE.variant(unset=PROFILES_OWN, default=0)`);
# the settings hold the Custom profile's size, 1..256 (the panel passes 0 unless the profile is Custom).
PALETTE_SIZE = Option(
    "palette_size",
    "int",
    "Palette Size",
    "Bone matrices per draw call for the Custom profile",
    default=58,
    min=1,
    max=MAX_INDEXED_PALETTE,
    units="bone matrices per draw call",
)
FIT_FACES = Option(
    "fit_faces",
    "bool",
    "Fit Faces",
    "Reduce the influences inside faces needing more bones than the palette, instead of refusing",
    default=False,
)
TOLERANCE = Option(
    "tolerance",
    "float",
    "Tolerance",
    "Allowed deformation error as a fraction of the mesh's bounding-box diagonal",
    default=DEFAULT_TOLERANCE,
    min=0.0,
    units="a fraction of the diagonal",
    bpy={"precision": 7},
)
FRAMES = Option(
    "frames",
    "frames",
    "Action Range",
    "Use the frames of the armature's active action (a script that gives Start or End gets that range)",
    default=None,
    units="scene frames",
)
REPORT_PATH = Option(
    "report_path",
    "path",
    "JSON Report",
    "Write the JSON report to this file (nothing when empty)",
    default="",
    flag=None,  # the command line's --json takes every report
    echo_in_report=False,
    bpy={"options": {"SKIP_SAVE"}},
)

# The scene settings (operators/ui/properties.py), in the panel's order.
SETTINGS = (PROFILE, PALETTE_SIZE, FIT_FACES, MAX_INFLUENCES, METHOD, QUANTIZE, FRAMES, TOLERANCE)
