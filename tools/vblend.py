"""vblend's command line where only the bpy module is installed (no Blender binary).

    python tools/vblend.py [--file FILE ...] VERB [options]

does what ``blender -b FILE --command vblend VERB [options]`` does: it builds
and installs the extension into a private temporary Blender profile, loads
each file (with Python auto-execution off) and runs the same handler.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extension  # noqa: E402  (must come before bpy)


def main(argv: list[str]) -> int:
    vblend = extension.install(linked=False)
    return vblend.operators.cli.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
