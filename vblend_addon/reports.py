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

__all__ = ["REPORT_SCHEMAS", "STAMP_FIELDS", "schema_name", "stamped_report", "unstamped", "vblend_version"]

# Each report's schema major version.
REPORT_SCHEMAS = {"verify": 1, "limit": 1, "restore": 1, "palette": 1, "bake": 1, "export": 1, "vat": 1}

# The fields stamped_report puts first.
STAMP_FIELDS = ("schema", "vblend_version")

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


def unstamped(report: dict) -> dict:
    """``report`` without its stamp, for a dict that holds a report plus fields its schema does not know."""
    return {key: value for key, value in report.items() if key not in STAMP_FIELDS}
