"""Build the extension zip an artist installs: ``dist/vblend-<version>.zip`` (``tools/dev build``).

Blender's own extension tool (``blender_ext.py build``, what ``blender
--command extension build`` runs) builds it from the checkout; the tool then
validates the built zip. The zip is built in a temporary file next to the
target and moved into place, so ``dist/`` never holds half a zip.

    python tools/build.py [--output-dir DIR]   (default: dist/ in the checkout)
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import tomllib
from pathlib import Path

import extension  # Blender's extension tool inside the bpy wheel

REPO_ROOT = Path(__file__).resolve().parent.parent


def zip_name() -> str:
    """``<id>-<version>.zip`` from blender_manifest.toml, the name Blender's tool gives it."""
    manifest = tomllib.loads((REPO_ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
    return f"{manifest['id']}-{manifest['version']}.zip"


def build(output_dir: Path) -> Path:
    """Validate the sources, build the zip into output_dir atomically, validate the zip; returns its path."""
    output_dir.mkdir(parents=True, exist_ok=True)
    target = output_dir / zip_name()
    extension.run_extension_tool("validate", str(REPO_ROOT))
    staging = Path(tempfile.mkdtemp(prefix=".vblend-build-", dir=output_dir))
    try:
        built = staging / target.name
        extension.run_extension_tool("build", "--source-dir", str(REPO_ROOT), "--output-filepath", str(built))
        extension.run_extension_tool("validate", str(built))
        os.replace(built, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="tools/dev build", description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=REPO_ROOT / "dist", help="folder for the zip")
    args = parser.parse_args(argv)
    try:
        path = build(args.output_dir.resolve())
    except RuntimeError as error:
        print(f"ERROR: {error}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
