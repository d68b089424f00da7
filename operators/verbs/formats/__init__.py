"""The export formats of Export Frames (`vblend.export_frames`, the CLI's ``export``), as plug-ins.

Each format is one module of this package that defines ``FORMAT``, an `ExportFormat`; `BUILT_IN`
below lists the modules, one line per format, in the order the Format menu, ``--format``'s
choices and File > Export show them. Everything else reads this registry: the operator's Format
enum (`enum_items`; the operator is registered again when a format is added or removed, see
`LISTENERS`), the file browser's filter and suffix, the CLI's ``--format``
choices and the format a ``--output`` suffix picks (`for_output`), the File > Export menu
(`menu_entries`), the export's poll (`missing_prerequisites`), the plan/apply dispatch and the
summary (operators/verbs/export.py), and the demo. A format from outside the package (a test, another
add-on) is added with `register(FORMAT)`.

Adding a format: write ``operators/verbs/formats/<name>.py`` defining ``FORMAT = ExportFormat(...)`` and
add ``"<name>"`` to `BUILT_IN`. Nothing in the CLI, the panel or the other formats changes.
What the module must define (the fields of `ExportFormat`):

- ``name``: the identifier: the Format enum item, ``--format NAME``, the report's ``format``
  ("GLB"). Upper case, unique.
- ``label``, ``description``: the enum item's text and tooltip ("glTF Binary (.glb)").
- ``suffixes``: the file name suffixes it writes, lower case with the dot; the first is the one
  the file browser gives the name (".glb",). The target must end in one of them.
- ``write(target) -> dict``: writes the file, atomically and never over a file unless
  ``target.overwrite`` (use `operators.files.write_via`, or a writer that does); refuses with a
  `VBlendError` naming the mesh and what to do, before anything is written. ``target`` is an
  `ExportTarget`: the mesh, the scene, the context, the absolute checked ``filepath``,
  ``overwrite``, the operator's (or the command line's) ``values`` and the ``part`` to write. It
  returns the report's fields after ``output``, ``format`` and ``bytes`` (which the export adds):
  e.g. ``{"frames": 24, "vertices": 288}``; a ``warnings`` list is said on the command line's
  stderr and makes the operator's message a warning. The report's schema is
  ``docs/schemas/export.schema.json``: new fields go there and in ``docs/reports.md``.
- ``needs``: its prerequisites, names in `PREREQUISITES` ("bake", "limit", "palette"): the
  export's button is grey, saying what to run first, when no format has its prerequisites on
  the active mesh. The writer still checks what it reads (a prerequisite is the poll's hint).
- ``by_suffix``: whether a ``--output`` suffix picks it when ``--format`` is not given (the first
  registered format with the suffix wins; SKINNED shares .glb with GLB and is only chosen by name).
- ``menu``: its own File > Export entry's text, or None. The first format's entry opens with
  the format last used; the others' entries set their format.
- ``summary(obj, report) -> str``: the operator's and the command line's one-line summary (None:
  a generic one naming the file, the format and its size).
- ``parts(obj, values) -> list``: when one ``--output`` makes several files (GLB's
  ``--clip-frames``), the parts in order, each handed to ``write`` as ``target.part`` and numbered
  into ``{clip}`` of the path; an empty list: one file (None: the format never splits).
  ``splits(values) -> bool``: whether the values ask for parts, so ``{clip}`` is allowed in ``--output``.
- ``companions(filepath, values) -> list[str]``: the other files one write makes beside ``filepath``
  (VAT's textures and metadata): the command line claims them too, so no other output, input or
  ``--json`` file is among them. ``write`` must write them as one set (`operators.files.write_set`).
- ``by_action``: whether ``{action}`` in ``--output`` may split its files by action or NLA strip
  (operators/verbs/action_clips.py); ``write`` then gets that strip's frames as ``target.part``.

- ``options``: its settings, `operators.verbs.options.Option` declarations (GLB's ``--max-targets``,
  VAT's ``--vat-max-size``). The export verb's options are its own (``--output``, ``--format``,
  ``--overwrite``) then every registered format's, in the registry's order
  (`option_groups`): each becomes the export operator's property (the operator is registered again
  when a format comes or goes, so a removed format's properties go with it), a CLI flag with its
  check and ``--help`` line, an entry of the report's ``settings``, and a row under the format's
  heading in docs/options.md (``tools/options_doc.py``; its ``settings`` in the export schema).
  An option's name and flag are the format's alone: `register` refuses one another format, or the
  export verb itself, already declares, except the very same `Option` object, shared on purpose by
  formats that take the same setting (listed once, under the first format that declares it, and
  kept while any format declaring it is registered). ``write`` reads the values from
  ``target.values`` by the option's name (``getattr(target.values, "max_targets", 0)``: the
  default where a caller's namespace lacks it).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from ...names import BAKED_PREFIX, PALETTES_PROPERTY

__all__ = [
    "ExportFormat",
    "ExportTarget",
    "PREREQUISITES",
    "BUILT_IN",
    "register",
    "unregister",
    "reserve",
    "option_groups",
    "registered",
    "get",
    "names",
    "enum_items",
    "for_output",
    "filter_glob",
    "suffix_text",
]

# The format modules of this package, one line per format (the menu's order).
BUILT_IN = (
    "glb",
    "npz",
    "skinned",
    "vat",
)


@dataclass(frozen=True)
class ExportTarget:
    """What a format's ``write`` gets: one file to write for one mesh.

    filepath    : absolute, its suffix and folder checked, not an existing file unless ``overwrite``
    values      : the operator (or the command line's namespace): the format's settings by property name
    part        : the part this file holds (an item of the format's ``parts``), or None for the whole
    part_number : 1, 2, ... in the order of ``parts`` (0: not split)
    """

    obj: object
    scene: object
    context: object
    filepath: str
    overwrite: bool
    values: object
    part: object = None
    part_number: int = 0


@dataclass(frozen=True)
class ExportFormat:
    """One export format (the module docstring says what each field means)."""

    name: str
    label: str
    description: str
    suffixes: tuple[str, ...]
    write: Callable[[ExportTarget], dict]
    needs: tuple[str, ...] = ()
    by_suffix: bool = True
    menu: str | None = None
    summary: Callable[[object, dict], str] | None = None
    parts: Callable[[object, object], list] | None = None
    splits: Callable[[object], bool] | None = None
    by_action: bool = False  # {action} in --output: one file per action or NLA strip (the baked frames' formats)
    companions: Callable[[str, object], list[str]] | None = None
    options: tuple = ()  # its settings: operators.verbs.options.Option declarations (the module docstring)

    @property
    def suffix(self) -> str:
        """The suffix the file browser gives a new file name."""
        return self.suffixes[0]

    def accepts(self, path: str) -> bool:
        """Whether ``path`` ends in one of the format's suffixes (any case)."""
        return path.lower().endswith(self.suffixes)

    def split_asked(self, values) -> bool:
        return self.splits is not None and bool(self.splits(values))


@dataclass(frozen=True)
class Prerequisite:
    """What a format needs on the mesh: ``present(obj) -> bool``, and the poll's words when it is missing."""

    present: Callable[[object], bool]
    missing: str  # "has no baked frames (<prefix>#### shape keys): bake it first"
    remedy: str  # "bake it first", said for a format after the first's


def _baked(obj) -> bool:
    from ...scene.baked import baked_keys

    return bool(baked_keys(obj))


def _stream(obj) -> bool:
    from ..export_skinned import has_stream

    return has_stream(obj.data)


def _palette(obj) -> bool:
    return PALETTES_PROPERTY in obj.data


# name -> what it checks; a format's ``needs`` names these.
PREREQUISITES = {
    "bake": Prerequisite(_baked, f"has no baked frames ({BAKED_PREFIX}#### shape keys): bake it first", "bake it first"),
    "limit": Prerequisite(_stream, "has no blend stream: run Limit Influences first", "Limit Influences"),
    "palette": Prerequisite(_palette, "has no palettes: run Build Palette first", "Build Palette"),
}

_FORMATS: dict[str, ExportFormat] = {}
_RESERVED: set[str] = set()  # the export verb's own option names and flags (`reserve`)
_loaded = False
# Each name's enum number, fixed once given: a removed format leaves a gap, never another format's number.
_NUMBERS: dict[str, int] = {}
# Called after a format is added or removed: the export operator registers itself again with the new
# Format items (operators/verbs/export.py). A static enum, not a dynamic one (an ``items`` callback): Blender
# calls a callback only with a context, so without one (the command line reading the operator's defaults,
# ``bl_rna.properties['format'].enum_items``) the enum had no items and Blender printed a warning to stdout.
LISTENERS: list[Callable[[], None]] = []


_loaded_all = False  # the built-in formats are in: a later change tells the LISTENERS


def _load_built_in() -> None:
    global _loaded, _loaded_all
    if _loaded:
        return
    _loaded = True
    for module in BUILT_IN:
        register(importlib.import_module(f".{module}", __name__).FORMAT)
    _loaded_all = True


def register(fmt: ExportFormat) -> ExportFormat:
    """Add ``fmt`` (after the built-in formats); ValueError when its name or suffixes are malformed or taken."""
    _load_built_in()
    if not fmt.name or not fmt.name.isidentifier() or fmt.name != fmt.name.upper():
        raise ValueError(f"export format name '{fmt.name}' must be an upper-case identifier")
    if fmt.name in _FORMATS:
        raise ValueError(f"export format '{fmt.name}' is registered already")
    if not fmt.suffixes or any(not s.startswith(".") or s != s.lower() for s in fmt.suffixes):
        raise ValueError(f"export format '{fmt.name}': suffixes must be lower case and start with '.', got {fmt.suffixes}")
    unknown = [need for need in fmt.needs if need not in PREREQUISITES]
    if unknown:
        raise ValueError(f"export format '{fmt.name}': unknown prerequisite(s) {unknown} (known: {list(PREREQUISITES)})")
    _require_own_options(fmt)
    _FORMATS[fmt.name] = fmt
    _NUMBERS.setdefault(fmt.name, max(_NUMBERS.values(), default=-1) + 1)
    if _loaded_all:
        _changed()
    return fmt


def _require_own_options(fmt: ExportFormat) -> None:
    """ValueError when one of ``fmt``'s options takes a name or CLI flag already taken: by another of its own, by
    the export verb (`reserve`), or by another format's option that is not the very same Option object."""
    taken: dict[str, tuple[object, str]] = {}  # a name or flag -> (the Option holding it, who declares it)
    for key in _RESERVED:
        taken[key] = (None, "the export verb")
    for other in _FORMATS.values():
        for option in other.options:
            for key in _keys(option):
                if key:
                    taken.setdefault(key, (option, f"the {other.name} format"))
    for option in fmt.options:
        for key in _keys(option):
            holder, by = taken.get(key, (option, ""))
            if key and holder is not option:
                raise ValueError(
                    f"export format '{fmt.name}': option '{option.name}' takes '{key}', which {by} declares already "
                    "(share the same Option object, or give it a name and flag of its own)"
                )
            if key and by == "":
                taken[key] = (option, f"the {fmt.name} format's own options")


def _keys(option) -> tuple:
    """What an option takes on the operator and the command line: its name, its properties, its flag."""
    return tuple(dict.fromkeys((option.name, *option.property_names, option.flag)))


def reserve(names) -> None:
    """The option names and CLI flags the export verb takes itself (its own options, its operator's properties):
    no format's option may take one (operators/verbs/export.py calls this before the formats load)."""
    _RESERVED.update(names)


def option_groups() -> list[tuple[str, tuple]]:
    """[(heading, a format's options)] in the registry's order: what the export verb adds to its own options
    (the heading titles the format's table in docs/options.md: "format `GLB`")."""
    return [(f"format `{fmt.name}`", tuple(fmt.options)) for fmt in registered().values()]


def unregister(name: str) -> None:
    """Remove the format ``name`` (a test's throwaway format)."""
    if _FORMATS.pop(name, None) is not None:
        _changed()


def _changed() -> None:
    for listener in LISTENERS:
        listener()


def registered() -> dict[str, ExportFormat]:
    """name -> ExportFormat, in the menu's order."""
    _load_built_in()
    return dict(_FORMATS)


def names() -> list[str]:
    return list(registered())


def get(name: str) -> ExportFormat:
    """The format ``name``; KeyError for one not registered."""
    _load_built_in()
    return _FORMATS[name]


def enum_items() -> tuple[tuple[str, str, str, int], ...]:
    """The Format enum's items: (name, label, description, number) per format, in the menu's order."""
    return tuple((f.name, f.label, f.description, _NUMBERS[f.name]) for f in registered().values())


def for_output(template: str, given: str | None) -> ExportFormat:
    """The format of one ``--output``: ``given`` (--format), else the first that takes its suffix by
    itself, else the first format."""
    formats = registered()
    if given:
        return formats[given]
    for fmt in formats.values():
        if fmt.by_suffix and fmt.accepts(template):
            return fmt
    return next(iter(formats.values()))


def filter_glob() -> str:
    """The file browser's filter: every format's suffixes."""
    seen = dict.fromkeys(f"*{s}" for fmt in registered().values() for s in fmt.suffixes)
    return ";".join(seen)


def suffix_text(fmt: ExportFormat) -> str:
    """'.glb', or '.a or .b' for a format of several suffixes."""
    return " or ".join(fmt.suffixes)


def missing_prerequisites(obj) -> str | None:
    """None when some format has its prerequisites on ``obj``, else what to run first, for the poll:
    the first format's missing prerequisite, then, for the others, theirs
    ("has no baked frames (...): bake it first (or Limit Influences, for the SKINNED format)")."""
    formats = registered().values()
    missing = {fmt.name: [n for n in fmt.needs if not PREREQUISITES[n].present(obj)] for fmt in formats}
    if any(not needs for needs in missing.values()):
        return None
    first, *others = formats
    text = PREREQUISITES[missing[first.name][0]].missing
    alternatives: dict[str, list[str]] = {}
    for fmt in others:
        need = missing[fmt.name][0]
        if need != missing[first.name][0]:
            alternatives.setdefault(need, []).append(fmt.name)
    for need, by in alternatives.items():
        text += f" (or {PREREQUISITES[need].remedy}, for the {' and '.join(by)} format{'s' if len(by) > 1 else ''})"
    return text


def menu_entries() -> list[tuple[str, str | None]]:
    """(the File > Export entry's text, the format it sets or None for the first: the last used)."""
    formats = list(registered().values())
    return [(fmt.menu, None if i == 0 else fmt.name) for i, fmt in enumerate(formats) if fmt.menu]
