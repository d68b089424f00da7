"""Everything that touches bpy: scene reading and writing, operators, panels, CLI.

Each module lists its Blender classes in ``classes`` and may define its own
``register``/``unregister`` for anything else (properties, menus, the CLI).
"""

from __future__ import annotations

import bpy

from . import bake, cli, demo, export, influences, palette, panels, properties, verbs, verify  # noqa: F401

# Order matters: properties before the panels and menus that draw them.
_modules = (properties, verify, influences, palette, bake, export, verbs, panels, cli)

_classes = tuple(cls for module in _modules for cls in module.classes)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(_classes)


def register() -> None:
    _register_classes()
    for module in _modules:
        if hasattr(module, "register"):
            module.register()


def unregister() -> None:
    for module in reversed(_modules):
        if hasattr(module, "unregister"):
            module.unregister()
    _unregister_classes()
