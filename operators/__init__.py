"""Everything that touches bpy, in layers (each imports only the ones below it; tests/blender/extension/test_layers.py):

- ``cli/``: the command line;
- ``ui/``: the scene settings, the panel, its subpanels and menus;
- ``verbs/``: one module per verb (its operators, plan and apply) and the registry;
- ``scene/``: reading a rig from the scene, and the refusals;
- the kit at this level: bridge, vertex_groups, files, compat, names, transaction, jobs, common, results.

Each module lists its Blender classes in ``classes`` and may define its own
``register``/``unregister`` for anything else (properties, menus, the CLI).
"""

from __future__ import annotations

import bpy

from . import cli, results
from .ui import panels, properties
from .verbs import bake, demo, export, influences, palette, registry, verify  # demo: its CLI command (verbs.COMMANDS)
from .verbs.registry import add_option_properties

# Order matters: properties before the panels and menus that draw them.
_modules = (results, properties, verify, influences, palette, bake, export, registry, panels, cli)
# Each module is reached through its layer (operators.verbs.bake, operators.ui.panels), not from here.
del bake, demo, export, influences, palette, panels, properties, registry, verify

_classes = tuple(cls for module in _modules for cls in module.classes)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(_classes)


def register() -> None:
    # Each verb's options become its operator's properties (operators/verbs/options.py), before registering.
    add_option_properties(_classes)
    _register_classes()
    for module in _modules:
        if hasattr(module, "register"):
            module.register()


def unregister() -> None:
    for module in reversed(_modules):
        if hasattr(module, "unregister"):
            module.unregister()
    _unregister_classes()
