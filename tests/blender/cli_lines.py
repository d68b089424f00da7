"""The command line's JSON lines checked against docs/schemas/cli-line.schema.json.

jsonschema (Draft 2020-12) when it is installed; otherwise a small validator
of the keywords that schema uses (type, const, enum, pattern, minimum,
required, properties, additionalProperties, items, $ref to $defs), so the
check never silently passes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

SCHEMA_PATH = Path(__file__).resolve().parents[2] / "docs" / "schemas" / "cli-line.schema.json"
SCHEMA = json.loads(SCHEMA_PATH.read_text())

_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "null": type(None),
}


def _is_type(value, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def _errors(value, schema: dict, where: str) -> list[str]:
    if "$ref" in schema:
        name = schema["$ref"].removeprefix("#/$defs/")
        return _errors(value, SCHEMA["$defs"][name], where)
    problems = []
    types = schema.get("type")
    if types is not None:
        names = [types] if isinstance(types, str) else types
        if not any(_is_type(value, name) for name in names):
            return [f"{where}: {value!r} is not of type {types}"]
    if "const" in schema and value != schema["const"]:
        problems.append(f"{where}: {value!r} is not {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        problems.append(f"{where}: {value!r} is not one of {schema['enum']}")
    if "pattern" in schema and isinstance(value, str) and not re.search(schema["pattern"], value):
        problems.append(f"{where}: {value!r} does not match {schema['pattern']}")
    if "minimum" in schema and _is_type(value, "number") and value < schema["minimum"]:
        problems.append(f"{where}: {value!r} is below {schema['minimum']}")
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                problems.append(f"{where}: '{key}' is required")
        properties = schema.get("properties", {})
        for key, item in value.items():
            if key in properties:
                problems += _errors(item, properties[key], f"{where}.{key}")
            elif schema.get("additionalProperties") is False:
                problems.append(f"{where}: additional property '{key}'")
    if isinstance(value, list) and "items" in schema:
        for index, item in enumerate(value):
            problems += _errors(item, schema["items"], f"{where}[{index}]")
    return problems


def cli_line_errors(line: dict) -> list[str]:
    """What is wrong with ``line`` against the schema (empty: valid)."""
    try:
        import jsonschema
    except ImportError:
        return _errors(line, SCHEMA, "line")
    validator = jsonschema.Draft202012Validator(SCHEMA)
    return [f"line.{'.'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(line)]


def validate_cli_line(line: dict) -> dict:
    """``line`` if it is a valid vblend.cli-line/2 line; AssertionError naming every problem otherwise."""
    problems = cli_line_errors(line)
    assert not problems, "\n".join(problems)
    return line


def read_lines(path) -> list[dict]:
    """The JSON lines of a --json file, each validated."""
    text = Path(path).read_text() if Path(path).exists() else ""
    return [validate_cli_line(json.loads(row)) for row in text.splitlines() if row.strip()]


def run(cli, tmp_path, *argv, json_name="lines.jsonl"):
    """(exit code, JSON lines) of one command run in this process, with --json into tmp_path.

    cli  : the ``cli`` fixture (operators.cli); argv starts with the verb or chain, --json goes right after it
    each line read back is checked against docs/schemas/cli-line.schema.json (`read_lines`)
    """
    target = tmp_path / json_name
    if target.exists():
        target.unlink()
    verb, *rest = argv
    code = cli.main([verb, "--json", str(target), *rest])
    return code, read_lines(target)


def run_vblend(cwd, *argv, env: dict | None = None, timeout: float = 900) -> tuple[int, list[dict], str]:
    """(exit code, JSON lines, stderr) of one command line run as a subprocess in ``cwd`` with --json -.

    Each line is checked against the line schema (`validate_cli_line`); a traceback on stderr fails the test.
    """
    import subprocess

    from scene_tools import subprocess_env, vblend_command

    result = subprocess.run(
        vblend_command(*argv, "--json", "-"), capture_output=True, env=env or subprocess_env(), cwd=cwd,
        timeout=timeout, check=False,
    )
    stderr = result.stderr.decode("utf-8", "replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [validate_cli_line(json.loads(row)) for row in result.stdout.decode("utf-8").splitlines() if row.strip()]
    return result.returncode, lines, stderr
