"""`python -m pytest tests/engine` from the checkout, where bpy, mathutils and bmesh cannot be imported.

tools/dev test runs the engine's suite in a numpy-only venv (.venv-engine); this keeps the reason it
can work in every run: pytest must never collect the repository root, the extension's package, whose
__init__.py imports bpy.
"""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# The command line pytest gets, with Blender's modules made unimportable first.
_WITHOUT_BLENDER = (
    "import sys\n"
    "for name in ('bpy', 'mathutils', 'bmesh'): sys.modules[name] = None\n"
    "import pytest\n"
    "sys.exit(pytest.main(sys.argv[1:]))\n"
)


def test_the_engine_suite_runs_from_the_checkout_without_blender(tmp_path):
    pytest_args = ["-q", "-p", "no:cacheprovider", "--basetemp", str(tmp_path / "temp"), "tests/engine/test_envelope.py"]
    result = subprocess.run(
        [sys.executable, "-c", _WITHOUT_BLENDER, *pytest_args],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "4 passed" in result.stdout, result.stdout
