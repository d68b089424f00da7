"""Review R2 of --scheduler (issue 32): what the user reads on a cluster run is what --jobs 1 shows.

One scheduler and one worker for the module (tools/local_cluster.py, as test_cli_cluster.py starts
them; one worker: the machine is shared), the command lines run as test_cli_cluster.py runs them.
"""

from __future__ import annotations

import os
import re
import shutil

import pytest
from test_cli_cluster import saved_tube, vblend, without_times

if os.environ.get("VBLEND_REQUIRE_TOOLS") != "1":
    pytest.importorskip("distributed", reason="tools/requirements.txt pins distributed for these tests")
import local_cluster  # noqa: E402 (tools/; tests/blender/conftest.py puts it on sys.path)


@pytest.fixture(scope="module")
def address(tmp_path_factory):
    log = open(tmp_path_factory.mktemp("cluster") / "cluster.log", "w")  # noqa: SIM115 (closed below)
    started = local_cluster.start(1, log=log)
    try:
        yield started.address
    finally:
        started.stop()
        log.close()


def _vblend_messages(stderr: str) -> list[str]:
    """vblend's own lines on stderr (its errors, summaries and progress), times taken out; Blender's log left out."""
    kept = [line for line in stderr.splitlines() if line.startswith(("vblend: ", "Exported ", "saved '"))]
    return [re.sub(r"in [0-9.]+ s", "in X s", line) for line in kept]


def test_the_files_messages_reach_the_client_as_with_jobs(vb, tmp_path, address):
    """A missing input, a folder input, a refusal inside a file (its output exists), a file exported and one
    saved as: the same JSON lines, and the same messages on stderr (each file's error and summary, not only
    'FAILED (exit 2)'), as one process gives."""
    saved_tube(vb, tmp_path / "in" / "a.blend", name="A")
    saved_tube(vb, tmp_path / "in" / "b.blend", name="B", bone_count=2)
    argv = ["bake,export", "--frames", "1:2", "--output", "out/{stem}.npz", "--save-as", "saved/{stem}.blend",
            "missing.blend", "in"]
    runs = {}
    for mode in (("--jobs", "1"), ("--scheduler", address)):
        for folder in ("out", "saved"):
            shutil.rmtree(tmp_path / folder, ignore_errors=True)
            (tmp_path / folder).mkdir()
        (tmp_path / "out" / "a.npz").write_bytes(b"mine")
        code, lines, stderr = vblend(tmp_path, *argv, *mode)
        runs[mode[0]] = code, without_times(lines), _vblend_messages(stderr)
        assert (tmp_path / "out" / "a.npz").read_bytes() == b"mine"
        assert sorted(p.name for p in (tmp_path / "saved").iterdir()) == ["b.blend"]
    one, cluster = runs["--jobs"], runs["--scheduler"]
    assert one[0] == cluster[0] == 2 and one[1] == cluster[1]
    assert cluster[2] == one[2], "\n".join(cluster[2])
    assert "vblend: Input 'missing.blend' does not exist." in one[2]
    assert any("a.npz' already exists" in line for line in one[2])
    assert any(line.startswith("Exported 2 baked frames of 'B'") for line in one[2])
