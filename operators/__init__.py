"""Everything that touches bpy: scene reading and writing, operators, panels, CLI."""

from __future__ import annotations

import bpy

from . import demo, verify  # noqa: F401  (demo: rigs built from code)

_modules = (verify,)

_classes = tuple(cls for module in _modules for cls in module.classes)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(_classes)


def register() -> None:
    _register_classes()


def unregister() -> None:
    _unregister_classes()
