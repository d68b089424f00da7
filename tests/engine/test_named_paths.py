"""Every repository path the docs, the README and the sources' comments spell exists.

Issue 28 moved the modules and the tests into folders, and a dozen sentences kept the old paths (the
demo module's, the VAT tests', ...): a reader following one found nothing.
Needs no bpy: it reads text.
"""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TEXTS = ("README.md", "docs", "bench", "operators", "vblend_addon", "tools", "tests", ".ci")
# Paths inside the repository's own folders, as sentences spell them (a trailing dot or comma is punctuation).
PATH = re.compile(r"(?<![\w/.-])((?:operators|vblend_addon|tools|tests|bench|docs)/[\w./-]*\w\.(?:py|md|json|toml|txt|sh))\b")
# Spellings that are not paths of this checkout: a placeholder, and a test's made-up module.
NOT_PATHS = {"tools/requirements-X.txt", "operators/kit_module.py"}


def texts() -> list[Path]:
    found = []
    for name in TEXTS:
        root = REPO / name
        if root.is_file():
            found.append(root)
        elif root.is_dir():
            found += [p for p in sorted(root.rglob("*")) if p.suffix in (".py", ".md", ".toml", "") and p.is_file()
                      and "node_modules" not in p.parts and "__pycache__" not in p.parts]
    return found


def test_every_path_the_texts_name_exists():
    missing = []
    for path in texts():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            for named in PATH.findall(line):
                if named not in NOT_PATHS and not (REPO / named).exists():
                    missing.append(f"{path.relative_to(REPO)}:{number}: {named}")
    assert missing == [], "\n".join(missing)
