"""The schema check of every report the tests write (tests/report_schemas.py) can fail a run, and passes a good one.

It needs jsonschema (a pin of the test harness), so it sits beside report_schemas.py and not in
tests/engine, which runs with numpy, pytest and hypothesis alone.
"""

import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS_DIR))
from report_schemas import ReportSchemaError, schema_names, validate_report  # noqa: E402

GOOD_BAKE = {
    "schema": "vblend.bake/1",
    "vblend_version": "0.1.0",
    "object": "Tube",
    "passed": True,
    "shape_keys_before": 0,
    "shape_keys_after": 3,
    "baked_frames": 2,
    "shared_with": [],
}


def _inner_run(report_lines: list[dict]) -> subprocess.CompletedProcess:
    """A separate pytest session (outside this one's temp folder) whose one test writes these JSON lines."""
    with tempfile.TemporaryDirectory(prefix="vblend-schema-hook-") as folder:
        root = Path(folder)
        (root / "conftest.py").write_text(
            f"import sys\nsys.path.insert(0, {str(TESTS_DIR)!r})\n"
            "from report_schemas import every_report_validated  # noqa: F401\n"
        )
        (root / "test_writes.py").write_text(
            textwrap.dedent(
                f"""
                def test_writes(tmp_path):
                    (tmp_path / "lines.jsonl").write_text({"".join(json.dumps(line) + chr(10) for line in report_lines)!r})
                """
            )
        )
        return subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--basetemp", str(root / "temp"), str(root)],
            cwd=root,
            capture_output=True,
            text=True,
            check=False,
        )


def test_a_valid_report_passes_the_session():
    result = _inner_run([GOOD_BAKE, {"verb": "bake", "exit_code": 0, "objects": [GOOD_BAKE]}])
    assert result.returncode == 0, result.stdout + result.stderr


def test_an_invalid_report_fails_the_session_naming_the_file():
    broken = dict(GOOD_BAKE, baked_frames=-1)
    result = _inner_run([GOOD_BAKE, {"verb": "bake", "exit_code": 0, "objects": [broken]}])
    assert result.returncode != 0
    assert "1 of 2 reports written by the tests do not match their schema" in result.stdout
    assert "lines.jsonl" in result.stdout and "baked_frames" in result.stdout


@pytest.mark.parametrize(
    "change",
    [
        {"unexpected": 1},  # additionalProperties: false
        {"schema": "vblend.bake/2"},  # a major version this schema is not
        {"vblend_version": "0.1"},
        {"shape_keys_after": 2.5},
    ],
)
def test_validate_report_refuses(change):
    with pytest.raises(ReportSchemaError):
        validate_report({**GOOD_BAKE, **change})


def test_validate_report_refuses_a_missing_field_and_an_unknown_schema():
    with pytest.raises(ReportSchemaError, match="shape_keys_before"):
        validate_report({k: v for k, v in GOOD_BAKE.items() if k != "shape_keys_before"})
    with pytest.raises(ReportSchemaError, match="no schema file"):
        validate_report({**GOOD_BAKE, "schema": "vblend.nothing/1"})
    with pytest.raises(ReportSchemaError, match="not a vblend report"):
        validate_report({"object": "Tube"})


def test_every_schema_file_is_a_valid_draft_2020_12_schema():
    import jsonschema

    names = schema_names()
    assert {"verify", "limit", "restore", "palette", "bake", "export"} <= set(names)
    for name in names:
        schema = json.loads((TESTS_DIR.parent / "docs" / "schemas" / f"{name}.schema.json").read_text())
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["additionalProperties"] is False and {"schema", "vblend_version"} <= set(schema["required"])
