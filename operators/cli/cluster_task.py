"""What a Dask worker runs for --scheduler: shipped by value (cloudpickle), so it imports only the standard library.

On the client vblend is ``bl_ext.<repo>.vblend``, a module a fresh worker
cannot import by that name (Blender makes ``bl_ext`` when it enables an
extension). So these functions travel as code (``cluster.py`` registers this
module with ``cloudpickle.register_pickle_by_value``), find vblend on the
worker (an extension already enabled in its bpy, else the checkout on
``PYTHONPATH``, installed as ``tools/vblend.py`` installs it) and hand over to
``operators/cli/cluster.py``'s ``run_on_worker``. Nothing here may name a
vblend module at import: the worker would have to import it to unpickle.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys

# The checkout on PYTHONPATH: the folder that holds the manifest and tools/extension.py.
_MANIFEST = "blender_manifest.toml"


def _enabled_vblend():
    """The vblend module an enabled extension gave this process (``bl_ext.<repo>.vblend``), or None."""
    for name, module in list(sys.modules.items()):
        if name.startswith("bl_ext.") and name.endswith(".vblend") and hasattr(module, "operators"):
            return module
    return None


def _checkout() -> str | None:
    for entry in sys.path:
        root = os.path.abspath(entry or ".")
        if os.path.isfile(os.path.join(root, _MANIFEST)) and os.path.isfile(os.path.join(root, "tools", "extension.py")):
            return root
    return None


def vblend_module(linked: bool):
    """vblend in this worker, installed on first use (once per worker process: bpy stays imported).

    RuntimeError saying what to do when neither an enabled extension nor a checkout is found.
    """
    found = _enabled_vblend()
    if found is not None:
        return found
    root = _checkout()
    if root is None:
        raise RuntimeError(
            "vblend is not importable on this worker: start it with the vblend checkout on PYTHONPATH "
            "(PYTHONPATH=/path/to/vblend dask worker ADDRESS --nthreads 1), see docs/cluster.md"
        )
    tools = os.path.join(root, "tools")
    if tools not in sys.path:
        sys.path.insert(0, tools)
    extension = importlib.import_module("extension")  # before bpy: it gives Blender a private profile
    with contextlib.redirect_stdout(sys.stderr):
        return extension.install(linked=linked, cached=True)


def run_file(payload: dict) -> dict:
    """One input file of the batch (a Dask task): its result dict (``cluster.run_on_worker``), or
    {"refused": [PROBLEM, ...], "worker": ADDRESS} when this worker cannot run it: it cannot read the input or
    write an output folder, or runs another vblend version. The client checked the workers it saw at the start;
    this checks the one the file landed on (one that joined later, or a nanny's restart of a checked one)."""
    from distributed import get_worker

    worker = get_worker().address
    inputs = [payload["path"]] if payload["check_input"] else []
    problems = check_paths(payload["cwd"], inputs, payload["folders"])
    if problems:
        return {"refused": problems, "worker": worker}
    try:
        vblend = vblend_module(payload["linked"])
    except Exception as error:  # (RuntimeError: no checkout on PYTHONPATH; ImportError: no bpy)
        return {"refused": [f"cannot run vblend: {error}"], "worker": worker}
    theirs = vblend.operators.cli.cluster.worker_version()
    if theirs != payload["version"]:
        return {"refused": [f"runs vblend {theirs}, this computer {payload['version']}"], "worker": worker}
    return vblend.operators.cli.cluster.run_on_worker(payload)


def warm_up(linked: bool) -> str:
    """Import vblend on this worker (bpy with it) before any file is submitted; vblend's version."""
    vblend = vblend_module(linked)
    return vblend.operators.cli.cluster.worker_version()


def check_paths(cwd: str, inputs: list[str], folders: list[str]) -> list[str]:
    """What this worker cannot do of the batch: each a path and why (empty: it can run every file).

    cwd     : the client's working folder (relative paths are resolved there, as on the client)
    inputs  : files the client can read; each must open here
    folders : output folders; a file must be creatable in each (tried: root reads and writes past chmod)
    """
    problems = []
    if not os.path.isdir(cwd):
        return [f"'{cwd}' (the working folder of the command) does not exist"]
    for path in inputs:
        full = os.path.join(cwd, path)
        try:
            with open(full, "rb") as handle:
                handle.read(1)
        except OSError as error:
            problems.append(f"cannot read the input '{path}': {error.strerror or error}")
    for folder in folders:
        full = os.path.join(cwd, folder)
        try:
            _try_writing(full)
        except OSError as error:
            problems.append(f"cannot write to the output folder '{folder}': {error.strerror or error}")
    return problems


def _try_writing(folder: str) -> None:
    """OSError unless a file can be made in ``folder``. An unnamed file (O_TMPFILE, Linux) where the file system
    has them: a worker killed during the check leaves nothing; elsewhere a folder made and removed at once."""
    import tempfile

    if hasattr(os, "O_TMPFILE"):
        try:
            os.close(os.open(folder, os.O_TMPFILE | os.O_WRONLY, 0o600))
            return
        except OSError:
            pass  # not supported there (NFS, /proc say ENOENT or EOPNOTSUPP), or refused: the folder's own error below
    os.rmdir(tempfile.mkdtemp(dir=folder, prefix=".vblend-tmp-check."))
