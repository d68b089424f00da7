"""The reports' contract: every JSON report vblend writes names its schema and vblend's version.

A report is stamped with ``schema`` ("vblend.<name>/<major>", the schema in
docs/schemas/<name>.schema.json, described in docs/reports.md) and
``vblend_version`` (the extension's blender_manifest.toml) as its first two
fields. The major version goes up when a field is removed or changes meaning,
so a pipeline can refuse a report it cannot read.
"""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path

__all__ = ["REPORT_SCHEMAS", "schema_name", "stamped_report", "vblend_version"]

# Each report's schema major version.
REPORT_SCHEMAS = {"verify": 1, "limit": 1, "restore": 1, "palette": 1, "bake": 1, "export": 1}

_MANIFEST = Path(__file__).resolve().parent.parent / "blender_manifest.toml"


@functools.cache
def vblend_version() -> str:
    """vblend's version, from the extension's blender_manifest.toml (read once)."""
    with open(_MANIFEST, "rb") as handle:
        return str(tomllib.load(handle)["version"])


def schema_name(name: str) -> str:
    """"vblend.<name>/<major>"; KeyError for a report without a schema (a bug)."""
    return f"vblend.{name}/{REPORT_SCHEMAS[name]}"


def stamped_report(name: str, payload: dict) -> dict:
    """``payload`` with ``schema`` and ``vblend_version`` first (a stamp already in it is replaced)."""
    return {"schema": schema_name(name), "vblend_version": vblend_version(), **payload}
