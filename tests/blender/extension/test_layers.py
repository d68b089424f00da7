"""The layers of docs/ARCHITECTURE.md, held against every import in the extension's sources.

From the bottom: the engine (vblend_addon/, pure numpy), the operators' kit (operators/*.py:
bridge, vertex_groups, files, compat, names, transaction, jobs, common, results), the scene (operators/scene/:
reading a rig, the refusals), the verbs (operators/verbs/: one module per verb and the registry),
the UI (operators/ui/: settings, panels), the command line (operators/cli/). A module imports
only from its own layer and the ones below it; the command line reaches the verbs through the
registry alone. Imports inside functions (the late ones) count too.
"""

import ast
import zipfile
from pathlib import Path

import extension

REPO = Path(__file__).resolve().parents[3]
LAYERS = ("engine", "kit", "scene", "verbs", "ui", "cli")
FOLDERS = {"scene": "scene", "verbs": "verbs", "ui": "ui", "cli": "cli"}  # operators/<folder>/ -> its layer
BLENDER_MODULES = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "blf", "addon_utils", "_bpy"}

def layer_of(relative: str) -> str | None:
    """The layer of a source file, by its path from the repository root; None for the roots."""
    parts = Path(relative).parts
    if parts[0] == "vblend_addon":
        return "engine"
    if parts[0] != "operators" or relative == "operators/__init__.py":
        return None  # the extension's and the operators' __init__.py register every layer
    if len(parts) == 2:
        return "kit"
    assert parts[1] in FOLDERS, f"{relative}: operators/{parts[1]}/ is in no layer (FOLDERS here, docs/ARCHITECTURE.md)"
    return FOLDERS[parts[1]]


def sources() -> list[str]:
    found = ["__init__.py"]
    for package in ("vblend_addon", "operators"):
        found += [p.relative_to(REPO).as_posix() for p in sorted((REPO / package).rglob("*.py"))]
    return found


def _module_file(parts: list[str]) -> str | None:
    """The source file of a dotted module inside the repository (a module or a package), if there is one."""
    path = REPO.joinpath(*parts)
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py").relative_to(REPO).as_posix()
    if (path / "__init__.py").is_file():
        return (path / "__init__.py").relative_to(REPO).as_posix()
    return None


def imports_of(relative: str) -> list[tuple[int, str]]:
    """(line, target) for each import of ``relative``: a repository file, or 'external:<top-level module>'."""
    tree = ast.parse((REPO / relative).read_text(encoding="utf-8"), relative)
    package = list(Path(relative).parent.parts)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, f"external:{a.name.split('.')[0]}") for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.append((node.lineno, f"external:{node.module.split('.')[0]}"))
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
            assert node.level - 1 <= len(package), f"{relative}:{node.lineno} imports above the extension"
            module = base + (node.module.split(".") if node.module else [])
            for alias in node.names:
                # `from .verbs import registry` imports the submodule; `from .names import X` the module.
                target = _module_file([*module, alias.name]) or _module_file(module)
                assert target is not None, f"{relative}:{node.lineno} imports a module that is not there"
                found.append((node.lineno, target))
    return found


def upward_imports() -> set[tuple[str, str]]:
    """(importer, imported) for every import that points up a layer, or from the CLI to a verb module."""
    found = set()
    for relative in sources():
        layer = layer_of(relative)
        if layer is None:
            continue
        for _line, target in imports_of(relative):
            if target.startswith("external:"):
                continue
            other = layer_of(target)
            assert other is not None, f"{relative} imports {target}, a root that registers every layer"
            upward = LAYERS.index(other) > LAYERS.index(layer)
            cli_to_verb = layer == "cli" and other == "verbs" and target != "operators/verbs/registry.py"
            if upward or cli_to_verb or (layer == "cli" and other == "ui"):
                found.add((relative, target))
    return found


def test_every_source_has_a_layer_and_the_layer_folders_exist():
    layers = {layer_of(relative) for relative in sources()}
    assert layers == {None, *LAYERS}
    for folder in FOLDERS:
        assert (REPO / "operators" / folder / "__init__.py").is_file(), folder


def test_the_engine_imports_no_blender_module_and_nothing_of_operators():
    offenders = []
    for relative in sources():
        if layer_of(relative) != "engine":
            continue
        for line, target in imports_of(relative):
            if target.startswith("external:") and target.split(":")[1] not in BLENDER_MODULES:
                continue
            if target.startswith("vblend_addon/"):
                continue
            offenders.append(f"{relative}:{line} {target}")
    assert offenders == []


def test_imports_point_down_the_layers():
    """Every import points down (or stays in its layer); the verbs import nothing of the UI, and the
    command line reaches the verbs through the registry alone."""
    assert sorted(upward_imports()) == []


def test_no_module_takes_another_modules_private_name():
    """A name with a leading underscore stays in its module: no import of it, no getattr of it on a module."""
    offenders = []
    for relative in sources():
        tree = ast.parse((REPO / relative).read_text(encoding="utf-8"), relative)
        imported = {
            (a.asname or a.name).split(".")[0]
            for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom)) for a in node.names
        }
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                offenders += [f"{relative}:{node.lineno} {a.name}" for a in node.names if a.name.startswith("_")]
            if (
                isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr"
                and len(node.args) >= 2 and isinstance(node.args[0], ast.Name) and node.args[0].id in imported
                and isinstance(node.args[1], ast.Constant)
                and str(node.args[1].value).startswith("_") and not str(node.args[1].value).startswith("__")
            ):
                offenders.append(f"{relative}:{node.lineno} getattr {node.args[1].value}")
    assert offenders == []


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    """The walk resolves relative imports: a kit module importing a verb, and the CLI a verb, are found."""
    for relative, text in {
        "operators/__init__.py": "",
        "operators/kit_module.py": "from .verbs import bake\nfrom .scene.reading import read_rig\n",
        "operators/verbs/__init__.py": "",
        "operators/verbs/bake.py": "def late():\n    from ..ui import panels\n",
        "operators/verbs/registry.py": "",
        "operators/scene/__init__.py": "",
        "operators/scene/reading.py": "from .. import names\n",
        "operators/names.py": "",
        "operators/ui/__init__.py": "",
        "operators/ui/panels.py": "from ..verbs import registry\n",
        "operators/cli/__init__.py": "from ..verbs import registry, bake\n",
        "vblend_addon/__init__.py": "",
    }.items():
        (tmp_path / relative).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / relative).write_text(text)
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    assert upward_imports() == {
        ("operators/kit_module.py", "operators/verbs/bake.py"),
        ("operators/kit_module.py", "operators/scene/reading.py"),
        ("operators/verbs/bake.py", "operators/ui/panels.py"),
        ("operators/cli/__init__.py", "operators/verbs/bake.py"),
    }


def test_the_zip_holds_every_module_of_every_layer(tmp_path):
    archive = extension.build_zip(tmp_path)
    names = set(zipfile.ZipFile(archive).namelist())
    missing = [relative for relative in sources() if relative not in names]
    assert missing == []
    assert {"operators/scene/reading.py", "operators/verbs/registry.py", "operators/ui/panels.py"} <= names


def test_the_installed_extension_has_the_layer_packages(vb):
    for dotted in ("scene.reading", "scene.refusals", "scene.discovery", "verbs.registry", "ui.panels", "results"):
        module = vb.operators
        for part in dotted.split("."):
            module = getattr(module, part)
        assert module.__name__ == f"{vb.__name__}.operators.{dotted}"
