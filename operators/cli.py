"""vblend's command line: ``blender -b FILE --command vblend VERB [options]``.

The same handler runs under the bpy module (no Blender binary) through
``tools/vblend.py``. Exit codes: 0 passed, 1 verification over tolerance,
2 bad input or usage. One JSON line per input file goes to stdout when
``--json -`` is given, or to the file named by ``--json PATH``.
"""

from __future__ import annotations

import argparse
import json
import sys

import bpy

from ..vblend_addon.errors import VBlendError
from ..vblend_addon.verification import DEFAULT_TOLERANCE
from . import demo
from .verify import resolve_frames, verify_object

__all__ = ["main", "EXIT_PASSED", "EXIT_FAILED", "EXIT_BAD_INPUT"]

EXIT_PASSED = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so Blender keeps control of the exit code."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: {message}")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vblend", description="Direct3D-style vertex blending checks and exports.")
    verbs = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser)

    demo_cmd = verbs.add_parser("demo", help="build the built-in demo rigs and verify them")
    demo_cmd.add_argument("--json", metavar="PATH", help="write the JSON report lines here ('-' for stdout)")

    verify_cmd = verbs.add_parser("verify", help="compare vblend's deformation with Blender's, frame by frame")
    verify_cmd.add_argument("--object", help="mesh object to check (default: every mesh an armature deforms)")
    verify_cmd.add_argument("--frames", metavar="START:END[:STEP]", help="frame range (default: the action's)")
    verify_cmd.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE, help="fraction of the diagonal")
    verify_cmd.add_argument("--json", metavar="PATH", help="write the JSON report lines here ('-' for stdout)")
    return parser


def _parse_frames(text: str | None) -> tuple[bool, int, int, int]:
    if not text:
        return True, 1, 250, 1
    parts = text.split(":")
    if len(parts) not in (2, 3) or not all(p.lstrip("-").isdigit() for p in parts):
        raise _UsageError(f"--frames must be START:END or START:END:STEP, got '{text}'")
    start, end = int(parts[0]), int(parts[1])
    return False, start, end, int(parts[2]) if len(parts) == 3 else 1


def _deformed_meshes(scene) -> list:
    return [
        o
        for o in scene.objects
        if o.type == "MESH"
        and (any(m.type == "ARMATURE" for m in o.modifiers) or (o.parent and o.parent_type == "ARMATURE"))
    ]


def _emit(lines: list[dict], target: str | None) -> None:
    text = "".join(json.dumps(line, allow_nan=False) + "\n" for line in lines)
    if target == "-":
        sys.stdout.write(text)
    elif target:
        with open(target, "w", encoding="utf-8") as handle:
            handle.write(text)


def _verify_scene(scene, object_name, frames_text, tolerance) -> list[dict]:
    use_action, start, end, step = _parse_frames(frames_text)
    if object_name:
        obj = scene.objects.get(object_name)
        if obj is None:
            raise VBlendError(f"No object named '{object_name}' in scene '{scene.name}'.")
        targets = [obj]
    else:
        targets = _deformed_meshes(scene)
        if not targets:
            raise VBlendError(f"Scene '{scene.name}' has no mesh deformed by an armature.")
    lines = []
    for obj in targets:
        frames = resolve_frames(obj, scene, use_action, start, end, step)
        report = verify_object(obj, scene, frames, tolerance)
        print(report.summary())
        lines.append({"verb": "verify", "file": bpy.data.filepath, **report.to_dict()})
    return lines


def main(argv: list[str]) -> int:
    """Run one vblend command; returns the process exit code."""
    try:
        args = _parser().parse_args(argv)
    except _UsageError as error:
        print(error, file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        if args.verb == "demo":
            lines = []
            for bones, influences in ((2, 2), (6, 3)):
                bpy.ops.wm.read_homefile(use_empty=True)
                demo.build_tube_rig(bpy.context.scene, name=f"Tube{bones}", bone_count=bones, max_influences=influences)
                lines += _verify_scene(bpy.context.scene, None, None, DEFAULT_TOLERANCE)
        else:
            lines = _verify_scene(bpy.context.scene, args.object, args.frames, args.tolerance)
    except VBlendError as error:
        print(f"vblend: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _emit(lines, args.json)
    return EXIT_PASSED if all(line.get("passed", True) for line in lines) else EXIT_FAILED


def register() -> None:
    if hasattr(bpy.utils, "register_cli_command"):
        global _cli_handle
        _cli_handle = bpy.utils.register_cli_command("vblend", main)


def unregister() -> None:
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None


_cli_handle = None
classes = ()
