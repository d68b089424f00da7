"""three.js (npm ``three``, pinned in tools/package.json) playing a GLB's morph-target animation, from the tests.

`play` runs ``three_player.mjs`` under node: three's GLTFLoader reads the file, its AnimationMixer plays
the weights clip at each time, and ``Mesh.getVertexPosition`` gives each vertex's position as three
evaluates it (morph influences, relative and normalized targets). It skips the calling test, with the
reason, when node or three is missing (``tools/dev test`` installs it, or run ``npm install`` in tools/),
except under VBLEND_REQUIRE_TOOLS=1 (CI), where a missing player fails the test.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

_HERE = Path(__file__).resolve().parent
_THREE = _HERE.parents[1] / "tools" / "node_modules" / "three"


def _missing(reason: str):
    if os.environ.get("VBLEND_REQUIRE_TOOLS") == "1":
        pytest.fail(f"{reason} (VBLEND_REQUIRE_TOOLS=1: the three.js playback must run)")
    pytest.skip(reason)


def play(path, times) -> SimpleNamespace:
    """three.js's playback of a GLB at each time (seconds).

    Returns clip (name), duration, morph_targets, and primitives: one per morphed primitive, each with
    name, vertex_count and positions, a (len(times), vertex_count, 3) float64 array (node-local, glTF axes).
    """
    node = shutil.which("node")
    if node is None:
        _missing("node is not installed: three.js cannot play the GLB")
    if not (_THREE / "package.json").is_file():
        _missing(f"three is not installed in {_THREE.parent}: run `npm install` in tools/")
    result = subprocess.run(
        [node, str(_HERE / "three_player.mjs"), str(path), *(repr(float(t)) for t in times)],
        capture_output=True, text=True, check=False, timeout=600,
    )
    if result.returncode != 0:
        raise AssertionError(f"three.js could not play {path}: {result.stderr[-3000:]}")
    played = json.loads(result.stdout)
    primitives = [
        SimpleNamespace(name=p["name"], vertex_count=p["vertex_count"], positions=np.array(p["positions"], np.float64))
        for p in played["primitives"]
    ]
    return SimpleNamespace(clip=played["clip"], duration=played["duration"], morph_targets=played["morph_targets"],
                           primitives=primitives)
