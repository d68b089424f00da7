"""The command line's grammar, derived from the verb registry (operators/verbs/registry.py).

    vblend VERB[,VERB...] [options] FILE...     options and files in any order; after -- only files
    vblend COMMAND [options]                    a command of the registry that is not a verb (the demo)
    vblend --version | --help | VERB --help

Each verb's options come from its declaration, so a new verb or option
appears here without an edit; no verb is named here. Every option value is checked while parsing,
before any file loads; a usage error prints the usage line and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from ...vblend_addon import parallel
from ...vblend_addon.errors import VBlendError
from ...vblend_addon.reports import vblend_version
from ..verbs import registry as verbs
from .output import Exit, UsageError

__all__ = ["Request", "parse", "vblend_version", "SAVE_AS_PLACEHOLDERS"]

SAVE_AS_PLACEHOLDERS = ("{stem}",)


def _version_text() -> str:
    import bpy

    return f"vblend {vblend_version()} (Blender {bpy.app.version_string})"


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every default shown, except where the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so Blender keeps control of the exit code."""

    def __init__(self, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        # No abbreviations: --save must not be taken for --save-as, nor a typo for another option.
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(**kwargs)

    def error(self, message):
        raise UsageError(f"{self.format_usage().rstrip()}\n{self.prog}: error: {message}")

    def exit(self, status=0, message=None):
        if message:
            print(message, file=sys.stderr, end="")
        raise Exit(status)


@dataclass
class Request:
    """A parsed command line: the verbs in order (empty for a command), and argparse's namespace."""

    chain: list[verbs.Verb]
    args: argparse.Namespace
    command: verbs.Command | None = None

    @property
    def name(self) -> str:
        return ",".join(v.cli for v in self.chain) if self.chain else self.command.name

    def values(self, verb: verbs.Verb) -> argparse.Namespace:
        """The values for ``verb``'s plan: its operator's defaults, then the options given or defaulted."""
        given = {}
        for option in verb.options:
            value = getattr(self.args, option.dest, None) if option.flag else None
            value = option.cli_default if value is None else value
            given[option.dest] = value
            given.update(option.properties(value))
        return verbs.operator_values(verb, **given)


def _top_parser() -> _Parser:
    known = verbs.cli_verbs()
    lines = [f"  {name:<8} {verb.help}" for name, verb in known.items()]
    lines += [f"  {name:<8} {command.help}" for name, command in verbs.COMMANDS.items()]
    parser = _Parser(
        prog="vblend",
        usage="vblend VERB[,VERB...] [options] FILE...",
        description="Direct3D-style vertex blending checks, fixes and exports. Verbs joined by commas run in "
        "order on each file. Exit codes: 0 passed, 1 over tolerance, 2 bad input or usage, 3 internal error.",
        epilog="verbs:\n" + "\n".join(lines) + "\n\n'vblend VERB --help' lists a verb's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=_version_text(), help="print vblend's and Blender's versions")
    return parser


def _merged_options(chain: list[verbs.Verb]) -> dict[str, list[tuple[verbs.Verb, verbs.Option]]]:
    """flag -> the (verb, option) pairs that declare it, in chain order (a flag shared by verbs is given once)."""
    merged: dict[str, list[tuple[verbs.Verb, verbs.Option]]] = {}
    for verb in chain:
        for option in verb.options:
            if option.flag is None:  # an operator-only setting (report_path: the CLI has --json)
                continue
            pairs = merged.setdefault(option.flag, [])
            if all(v is not verb for v, _o in pairs):
                pairs.append((verb, option))
    return merged


def _default_text(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _add_verb_options(parser: _Parser, chain: list[verbs.Verb]) -> None:
    for flag, pairs in _merged_options(chain).items():
        kwargs = dict(pairs[0][1].argparse)
        if len(pairs) == 1:
            option = pairs[0][1]
            text = option.cli_text
            if "(default" not in text and option.cli_default not in (None, False):
                text += f" (default: {_default_text(option.cli_default)})"
        else:
            # One flag, several verbs: each says what it does with it.
            text = "; ".join(f"{verb.cli}: {option.cli_text}" for verb, option in pairs)
        kwargs["help"] = text.replace("%", "%%")
        # None: not given, so each verb takes its own default.
        parser.add_argument(flag, default=None, **kwargs)


def _chain_parser(name: str, chain: list[verbs.Verb]) -> _Parser:
    parser = _Parser(
        prog=f"vblend {name}",
        description=" then ".join(verb.help for verb in chain) + ". Options and files may come in any order.",
    )
    _add_verb_options(parser, chain)
    common = parser.add_argument_group("every verb")
    common.add_argument(
        "--object",
        action="append",
        metavar="NAME",
        help="mesh object to process; repeat for several (default: every mesh an armature deforms)",
    )
    common.add_argument("--json", metavar="PATH", help="append one JSON line per file here ('-' for stdout)")
    if any(verb.changes_file for verb in chain):
        common.add_argument("--save", action="store_true", help="write a .blend input back (never done without this)")
        common.add_argument(
            "--upgrade-file",
            action="store_true",
            help="with --save: rewrite a .blend from an older Blender in this version's format (refused without it)",
        )
    common.add_argument(
        "--save-as",
        metavar="PATH",
        help="write the resulting scene as a new .blend for any input; may contain {stem}; never over an input",
    )
    common.add_argument(
        "--save-failed",
        action="store_true",
        help="--save or --save-as even when a step fails its check (exit 1); without it nothing is written then",
    )
    if not any(option.flag == "--overwrite" for verb in chain for option in verb.options):
        common.add_argument("--overwrite", action="store_true", help="replace an existing --save-as file")
    common.add_argument(
        "--allow-outside-uris",
        action="store_true",
        help="import a .gltf/.glb whose images or buffers name files outside its folder (refused otherwise)",
    )
    common.add_argument(
        "--enable-autoexec",
        action="store_true",
        help="open .blend files with their scripts on (Python drivers, registered text blocks), as blender -y does; "
        "only for files you trust",
    )
    common.add_argument("--jobs", type=_jobs_value, default=1, metavar="N", help="files run in N worker processes")
    common.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run each file as a task on the Dask cluster of this scheduler (tcp://HOST:8786; docs/cluster.md)",
    )
    common.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # read FILEs from stdin (--jobs)
    common.add_argument(
        "files",
        nargs="*",
        metavar="FILE",
        help=".blend, .glb, .gltf, .fbx, a folder or a glob; none: the file already open (blender -b FILE --command vblend ...)",
    )
    return parser


def _command_parser(command: verbs.Command) -> _Parser:
    parser = _Parser(prog=f"vblend {command.name}", description=command.help[:1].upper() + command.help[1:] + ".")
    command.arguments(parser)
    return parser


def _jobs_value(text: str) -> int:
    try:
        jobs = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got '{text}'") from None
    if jobs < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {jobs}")
    return jobs


def _check_values(parser: _Parser, chain: list[verbs.Verb], args: argparse.Namespace) -> None:
    """What argparse cannot check alone, before any file loads: each verb's own check, then the saving."""
    request = Request(chain, args)
    for verb in chain:
        if verb.check is not None:
            try:
                verb.check(request.values(verb))
            except VBlendError as error:
                parser.error(str(error))
    if args.save_as is not None:
        try:
            verbs.check_template("--save-as", args.save_as, SAVE_AS_PLACEHOLDERS)
        except VBlendError as error:
            parser.error(str(error))
        if not args.save_as.lower().endswith(".blend"):
            parser.error(f"--save-as '{args.save_as}' does not end in .blend")
    if getattr(args, "save", False) and args.save_as is not None:
        parser.error("--save and --save-as: give one (--save writes the input back, --save-as a new file)")
    if getattr(args, "upgrade_file", False) and not args.save:
        parser.error("--upgrade-file goes with --save (--save-as writes a new file and leaves the input as it is)")
    if args.save_failed and not (getattr(args, "save", False) or args.save_as is not None):
        parser.error("--save-failed goes with --save or --save-as")


def parse(argv: list[str]) -> Request:
    """The request ``argv`` makes; UsageError (with the usage line) or Exit (--help, --version)."""
    if not argv or argv[0].startswith("-"):
        top = _top_parser()
        top.parse_args(argv)  # --help and --version exit here
        words = ", ".join([*verbs.cli_verbs(), *verbs.COMMANDS])
        top.error(f"give a VERB ({words}), or several joined by commas")
    name, rest = argv[0], argv[1:]
    problem = parallel.thread_setting_problem()
    if problem:
        _top_parser().error(problem)
    if name in verbs.COMMANDS:
        command = verbs.COMMANDS[name]
        return Request([], _command_parser(command).parse_args(rest), command)
    known = verbs.cli_verbs()
    parts = name.split(",")
    unknown = [part for part in parts if part not in known]
    if unknown:
        choices = ", ".join([*known, *verbs.COMMANDS])
        alone = next((part for part in parts if part in verbs.COMMANDS), None)
        if alone is not None:
            _top_parser().error(f"'{alone}' runs alone: it takes no other verbs and no files")
        _top_parser().error(f"unknown verb {', '.join(repr(u) for u in unknown)} (choose from {choices})")
    chain = [known[part] for part in parts]
    try:
        parser = _chain_parser(",".join(parts), chain)
    except argparse.ArgumentError as error:  # an option declared (by a verb, or a plug-in format) with a taken flag
        _top_parser().error(f"'{name}' cannot run: {error} (two declarations take one flag: rename one of them)")
    # Everything after "--" is a FILE, even "-x.blend" (argparse's own "--" fails there when it comes first).
    options, after = (rest[: rest.index("--")], rest[rest.index("--") + 1 :]) if "--" in rest else (rest, [])
    try:
        args = parser.parse_intermixed_args(options)
    except VBlendError as error:  # a type function that names the setting
        parser.error(str(error))
    args.files = [*args.files, *after]
    _check_values(parser, chain, args)
    return Request(chain, args)
