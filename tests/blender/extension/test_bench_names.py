"""The benchmarks (bench/) reach into the extension by dotted names (``vb.operators.verbs.export``); every
such name must exist in the installed extension.

CI does not run the benchmarks (they take minutes), so a module moved by a reorganisation broke
bench/run.py's morph_glb and vat stages unseen: the full run stopped with an AttributeError. This
resolves each name the benchmark sources spell, attribute by attribute, on the extension as installed.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def _dotted(node: ast.AST) -> list[str] | None:
    """``vb.operators.verbs.demo`` -> ['vb', 'operators', 'verbs', 'demo']; None for anything else."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(parts)]


def extension_names() -> dict[str, list[str]]:
    """Each ``vb.<...>`` chain (also ``ctx.vb.<...>``) in bench/, longest only, with where it is spelled."""
    found: dict[str, list[str]] = {}
    for path in sorted((REPO / "bench").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        inner = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Attribute) or id(node) in inner:
                continue
            parts = _dotted(node)
            if parts is None:
                continue
            if parts[:2] == ["ctx", "vb"]:
                parts = parts[1:]
            if parts[0] == "vb" and len(parts) > 1:
                found.setdefault(".".join(parts[1:]), []).append(f"{path.relative_to(REPO)}:{node.lineno}")
    return found


def test_every_extension_name_the_benchmarks_use_exists(vb):
    names = extension_names()
    assert any(name.startswith("operators.verbs.") for name in names)  # the scan sees the stages' names
    missing = []
    for name, where in sorted(names.items()):
        value = vb
        for attribute in name.split("."):
            if not hasattr(value, attribute):
                missing.append(f"vb.{name} ({', '.join(where)}): no '{attribute}'")
                break
            value = getattr(value, attribute)
    assert missing == [], "\n".join(missing)
