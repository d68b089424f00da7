"""The Khronos glTF-Validator (npm ``gltf-validator``, pinned in tools/package.json) from the tests.

`validate` runs ``gltf_validator.js`` under node and returns the validator's
report (a dict: ``issues.numErrors``, ``issues.messages`` ...). It skips the
calling test, with the reason, when node or the package is missing:
``tools/dev test`` installs the package, or run ``npm install`` in tools/.
Also here: `read_glb`, the JSON and binary chunks of a GLB, for checks of
what the validator cannot know (counts, animation values).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

_HERE = Path(__file__).resolve().parent
_NODE_MODULES = _HERE.parents[1] / "tools" / "node_modules"


def validate(path) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the glTF-Validator cannot run")
    if not (_NODE_MODULES / "gltf-validator").is_dir():
        pytest.skip(f"gltf-validator is not installed in {_NODE_MODULES}: run `npm install` in tools/")
    env = dict(os.environ, NODE_PATH=str(_NODE_MODULES))
    result = subprocess.run(
        [node, str(_HERE / "gltf_validator.js"), str(path)], capture_output=True, text=True, env=env, check=False
    )
    if result.returncode != 0:
        raise AssertionError(f"gltf-validator failed to run: {result.stderr}")
    return json.loads(result.stdout)


def error_messages(report: dict) -> list[str]:
    """The report's errors (severity 0) as 'CODE at POINTER: message' lines."""
    return [
        f"{m['code']} at {m.get('pointer', '?')}: {m['message']}"
        for m in report["issues"]["messages"]
        if m["severity"] == 0
    ]


def read_glb(path) -> tuple[dict, bytes]:
    """(glTF JSON, BIN chunk) of a GLB file."""
    data = Path(path).read_bytes()
    magic, version, _length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2, f"{path} is not a GLB 2.0 file"
    offset, document, binary = 12, None, b""
    while offset < len(data):
        size, kind = struct.unpack_from("<I4s", data, offset)
        chunk = data[offset + 8 : offset + 8 + size]
        if kind == b"JSON":
            document = json.loads(chunk)
        elif kind == b"BIN\x00":
            binary = chunk
        offset += 8 + size
    return document, binary


_COMPONENTS = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def accessor(document: dict, binary: bytes, index: int) -> np.ndarray:
    """(count, width) array of one accessor: tightly packed, zero-initialized or sparse."""
    acc = document["accessors"][index]
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    count = acc["count"]
    if "bufferView" in acc:
        view = document["bufferViews"][acc["bufferView"]]
        assert view.get("byteStride", dtype.itemsize * width) == dtype.itemsize * width, "strided accessor"
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        out = np.frombuffer(binary, dtype, count * width, start).reshape(count, width).copy()
    else:
        out = np.zeros((count, width), dtype)
    sparse = acc.get("sparse")
    if sparse:
        n = sparse["count"]
        idx_info, val_info = sparse["indices"], sparse["values"]
        idx_view = document["bufferViews"][idx_info["bufferView"]]
        val_view = document["bufferViews"][val_info["bufferView"]]
        indices = np.frombuffer(
            binary, _COMPONENTS[idx_info["componentType"]], n, idx_view.get("byteOffset", 0) + idx_info.get("byteOffset", 0)
        )
        values = np.frombuffer(binary, dtype, n * width, val_view.get("byteOffset", 0) + val_info.get("byteOffset", 0))
        out[indices.astype(np.int64)] = values.reshape(n, width)
    return out
