"""Test set-up shared by the engine and Blender suites.

The repository root is put on sys.path so that the engine imports as the
plain package ``vblend_addon`` (it never imports bpy). The Blender suite's
fixtures live in tests/blender/conftest.py. Every report the tests write is
checked against its schema at the end of the run (tests/report_schemas.py).
"""

import os
import sys
from pathlib import Path

from hypothesis import settings

REPO_ROOT = Path(__file__).resolve().parent.parent
RIGS_DIR = REPO_ROOT.parent / "shared" / "rigs"

if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from report_schemas import every_report_validated  # noqa: E402, F401  (an autouse session fixture)

# CI (.ci/run sets VBLEND_REQUIRE_TOOLS=1): the same examples every run, no database carried from
# one Blender version's run to the next, a failure printed with its reproduction blob. Local runs
# keep exploring new examples.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("VBLEND_REQUIRE_TOOLS") == "1":
    settings.load_profile("ci")
