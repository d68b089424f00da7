"""Validate vblend's reports against their JSON Schemas (docs/schemas/<name>.schema.json, draft 2020-12).

``validate_report(obj)`` picks the schema from the report's own ``schema``
field ("vblend.limit/1" -> docs/schemas/limit.schema.json, whose ``schema``
const pins the major version). ``invalid_reports_under(folder)`` finds every
report in a folder tree (``*.json`` files and JSON-lines files, and the
reports nested in them, as in the CLI's lines) and returns what fails; the autouse
session fixture ``every_report_validated`` (registered by tests/conftest.py)
runs it over pytest's base temp folder at the end of the run, so every report
the suite writes is checked.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import pytest

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "docs" / "schemas"
_SCHEMA_NAME = re.compile(r"vblend\.([a-z][a-z0-9-]*)/([0-9]+)")


class ReportSchemaError(AssertionError):
    pass


@functools.cache
def _validator(name: str):
    try:
        import jsonschema
    except ImportError:
        raise ReportSchemaError("jsonschema is not installed: tools/dev test installs the dev pins (tools/requirements.txt)") from None

    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.is_file():
        raise ReportSchemaError(f"no schema file {path} for report 'vblend.{name}'")
    schema = json.loads(path.read_text(encoding="utf-8"))
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def schema_names() -> list[str]:
    """The report names that have a schema file."""
    return sorted(p.name.removesuffix(".schema.json") for p in SCHEMA_DIR.glob("*.schema.json"))


def validate_report(obj) -> None:
    """ReportSchemaError listing every violation unless ``obj`` is valid against the schema its ``schema`` field names."""
    if not isinstance(obj, dict) or not isinstance(obj.get("schema"), str):
        raise ReportSchemaError(f"not a vblend report (no 'schema' field): {str(obj)[:200]}")
    match = _SCHEMA_NAME.fullmatch(obj["schema"])
    if match is None:
        raise ReportSchemaError(f"schema {obj['schema']!r} is not of the form 'vblend.<name>/<major>'")
    errors = sorted(_validator(match.group(1)).iter_errors(obj), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in errors[:20]]
        raise ReportSchemaError(f"{obj['schema']} report is invalid:\n  " + "\n  ".join(lines))


def _reports_in(document) -> list:
    """Every vblend report in a parsed JSON document, at any depth (a CLI line and the reports in its objects and steps)."""
    found, pending = [], [document]
    while pending:
        node = pending.pop()
        if isinstance(node, dict):
            if isinstance(node.get("schema"), str) and node["schema"].startswith("vblend."):
                found.append(node)
            pending.extend(node.values())
        elif isinstance(node, list):
            pending.extend(node)
    return found


def validate_reports_in(document) -> None:
    """`validate_report` on every report in a parsed document, at any depth."""
    for report in _reports_in(document):
        validate_report(report)


def _documents(path: Path) -> list:
    """The JSON documents of a .json file (one) or a JSON-lines file (one per line); [] for anything else."""
    try:
        text = path.read_text(encoding="utf-8", errors="surrogateescape")
    except OSError:
        return []
    try:
        return [json.loads(text)]
    except ValueError:
        pass
    documents = []
    for line in text.splitlines():
        try:
            documents.append(json.loads(line))
        except ValueError:
            continue  # tests write broken lines on purpose (the --json refusals)
    return documents


def invalid_reports_under(folder: Path) -> tuple[int, list[str]]:
    """(reports checked, one message per invalid report) for every report in ``folder``'s tree."""
    checked, problems = 0, []
    for path in sorted(folder.rglob("*")):
        if not path.is_file() or path.is_symlink() or path.suffix.lower() not in {".json", ".jsonl", ".ndjson", ".jsonlines"}:
            continue
        for document in _documents(path):
            for report in _reports_in(document):
                checked += 1
                try:
                    validate_report(report)
                except ReportSchemaError as error:
                    problems.append(f"{path}: {error}")
    return checked, problems


@pytest.fixture(scope="session", autouse=True)
def every_report_validated(tmp_path_factory):
    """At the end of the session, fail (as a teardown error) if any report written under the base temp folder is invalid."""
    yield
    checked, problems = invalid_reports_under(tmp_path_factory.getbasetemp())
    if problems:
        pytest.fail(
            f"{len(problems)} of {checked} reports written by the tests do not match their schema:\n"
            + "\n".join(problems[:20]),
            pytrace=False,
        )
