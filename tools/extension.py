"""Build vblend's zip with Blender's own extension tool and install it into a bpy session.

Used by the test suite and the command-line entry point. Import this module
before anything imports bpy: it points BLENDER_USER_RESOURCES at a private
temporary folder so nothing touches the user's own Blender settings.

Everything a session creates (the Blender profile, the user repository) lives
in one ``vblend-session-*`` folder in the temp folder, removed when the process
exits. ``install(cached=True)`` (the command line) keeps the built zip and the
installed extension in a cache folder (``VBLEND_CACHE_DIR``, else
``$XDG_CACHE_HOME/vblend`` or ``~/.cache/vblend``), one entry per hash of the
extension's sources (the files the zip holds) and the bpy version, so a run on
unchanged sources neither builds nor installs. An entry is built in a
temporary folder and renamed into place whole: concurrent runs see a complete
entry or none, and the one that loses the race uses the winner's.
"""

from __future__ import annotations

import atexit
import compileall
import contextlib
import fnmatch
import hashlib
import importlib
import importlib.metadata
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
REPO_MODULE = "vblend_local"

# Registered before bpy is imported, so it runs after bpy's own exit handlers.
_SESSION = Path(tempfile.mkdtemp(prefix="vblend-session-"))
atexit.register(shutil.rmtree, _SESSION, ignore_errors=True)


def session_folder(prefix: str) -> Path:
    """A new folder inside this process's session folder (removed at exit)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=_SESSION))


if "BLENDER_USER_RESOURCES" not in os.environ:
    os.environ["BLENDER_USER_RESOURCES"] = str(session_folder("vblend-user-"))


def extension_tool() -> Path:
    """Path of blender_ext.py inside the installed bpy wheel (found without importing bpy)."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        raise RuntimeError("The bpy module is not installed in this Python.")
    base = Path(spec.origin).parent
    matches = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not matches:
        raise RuntimeError(f"blender_ext.py not found under {base}.")
    return matches[-1]


def run_extension_tool(*args: str) -> str:
    """Run Blender's extension tool; raise with its output when it fails."""
    result = subprocess.run(
        [sys.executable, str(extension_tool()), *args], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise RuntimeError(f"blender_ext.py {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout


def build_zip(output_dir: Path) -> Path:
    """Validate the manifest and build the extension zip into output_dir."""
    output_dir.mkdir(parents=True, exist_ok=True)
    run_extension_tool("validate", str(REPO_ROOT))
    run_extension_tool("build", "--source-dir", str(REPO_ROOT), "--output-dir", str(output_dir))
    zips = sorted(output_dir.glob("vblend-*.zip"))
    if not zips:
        raise RuntimeError(f"The build wrote no zip into {output_dir}.")
    return zips[-1]


def install(linked: bool = False, cached: bool = False):
    """Install vblend into a temporary user repository and enable it; returns the add-on module.

    linked=False installs the built zip, as a user gets it. linked=True
    points the repository at a symlink to this checkout (faster to iterate).
    cached=True takes the extension from the cache entry of the current
    sources (`cached_extension`, built and installed from the zip on a miss).
    """
    import bpy

    repo_dir = session_folder("vblend-repo-")
    repos = bpy.context.preferences.extensions.repos
    repo = repos.get(REPO_MODULE) if hasattr(repos, "get") else None
    if repo is None:
        repo = repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(repo_dir), source="USER")
    module_name = f"bl_ext.{REPO_MODULE}.vblend"
    source = REPO_ROOT if linked else _usable_cache_entry() if cached else None
    if source is not None:
        (Path(repo.custom_directory) / "vblend").symlink_to(source, target_is_directory=True)
        bpy.ops.preferences.addon_enable(module=module_name)
    else:
        archive = build_zip(session_folder("vblend-build-"))
        result = bpy.ops.extensions.package_install_files(
            filepath=str(archive), repo=REPO_MODULE, enable_on_install=True
        )
        if result != {"FINISHED"}:
            raise RuntimeError(f"Installing {archive} returned {result}.")
    if module_name not in bpy.context.preferences.addons:
        raise RuntimeError(f"{module_name} is not enabled after install.")
    return importlib.import_module(module_name)


# --- The cache of built and installed extensions -------------------------

# Raised when an entry's layout changes, so old entries are never read as new ones.
CACHE_LAYOUT = 1
# Entries unused this long are removed when a new one is made.
CACHE_UNUSED_DAYS = 14
_DEFAULT_EXCLUDES = ["__pycache__/", ".*", "/*.zip", "*.blend[1-9]"]


def cache_root() -> Path:
    """Where the cache entries live: VBLEND_CACHE_DIR, else $XDG_CACHE_HOME/vblend or ~/.cache/vblend."""
    if os.environ.get("VBLEND_CACHE_DIR"):
        return Path(os.environ["VBLEND_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vblend"


def manifest() -> dict:
    with open(REPO_ROOT / "blender_manifest.toml", "rb") as handle:
        return tomllib.load(handle)


def bpy_version() -> str:
    """The installed bpy wheel's version, from its metadata (bpy is not imported)."""
    try:
        return importlib.metadata.version("bpy")
    except importlib.metadata.PackageNotFoundError:
        raise RuntimeError("The bpy module is not installed in this Python.") from None


def _excluded(parts: tuple[str, ...], is_dir: bool, patterns: list[str]) -> bool:
    """Whether the path (its components from the extension root) matches a ``paths_exclude_pattern``.

    The manifest's patterns are gitignore-like: a leading ``/`` anchors at the
    root, a trailing ``/`` matches folders only, anything else matches a name
    at any depth.
    """
    for pattern in patterns:
        anchored, folder_only = pattern.startswith("/"), pattern.endswith("/")
        core = pattern.strip("/")
        if folder_only and not is_dir:
            continue
        if "/" in core or anchored:
            if fnmatch.fnmatchcase("/".join(parts), core):
                return True
        elif fnmatch.fnmatchcase(parts[-1], core):
            return True
    return False


def source_files() -> list[Path]:
    """The files the extension zip holds, relative to the root, sorted (the manifest's exclude patterns applied)."""
    patterns = manifest().get("build", {}).get("paths_exclude_pattern", _DEFAULT_EXCLUDES)
    found = []
    for folder, dirs, names in os.walk(REPO_ROOT):
        base = Path(folder).relative_to(REPO_ROOT).parts
        dirs[:] = sorted(d for d in dirs if not _excluded((*base, d), True, patterns))
        found += [Path(*base, n) for n in names if not _excluded((*base, n), False, patterns)]
    return sorted(found)


def source_key() -> str:
    """SHA-256 of the extension's files (names and bytes), the bpy version and the cache layout."""
    digest = hashlib.sha256(f"vblend cache {CACHE_LAYOUT} bpy {bpy_version()}\n".encode())
    for relative in source_files():
        data = (REPO_ROOT / relative).read_bytes()
        digest.update(f"{relative.as_posix()}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def cache_entry() -> Path:
    """The cache folder for the current sources (it may not exist yet)."""
    return cache_root() / source_key()


def cached_extension() -> Path:
    """The installed extension folder of the current sources, built and installed from the zip into the cache on a miss."""
    entry = cache_entry()
    installed = entry / "repo" / "vblend"
    if not installed.is_dir():
        _fill_cache_entry(entry)
    with contextlib.suppress(OSError):  # a read-only cache is still a cache
        os.utime(entry)  # last use, for pruning
    return installed


def _usable_cache_entry() -> Path | None:
    """`cached_extension`, or None (said on stderr) when the cache folder cannot be written: then this run installs its own."""
    try:
        return cached_extension()
    except OSError as error:
        where = f" ({error.filename})" if error.filename else ""
        print(
            f"vblend: cannot use the extension cache in '{cache_root()}': {error.strerror or error}{where}; "
            "building the extension for this run only (set VBLEND_CACHE_DIR to a writable folder)",
            file=sys.stderr,
        )
        return None


def _fill_cache_entry(entry: Path) -> None:
    """Build the zip and install it into a temporary folder, then rename that to ``entry`` (atomic; a loser uses the winner's)."""
    import bpy

    entry.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".tmp-{entry.name[:12]}-", dir=entry.parent))
    module = f"vblend_cache_{os.getpid()}"
    repos = bpy.context.preferences.extensions.repos
    repo = None
    try:
        archive = build_zip(staging / "zip")
        (staging / "repo").mkdir()
        repo = repos.new(name=module, module=module, custom_directory=str(staging / "repo"), source="USER")
        result = bpy.ops.extensions.package_install_files(filepath=str(archive), repo=module, enable_on_install=False)
        if result != {"FINISHED"} or not (staging / "repo" / "vblend" / "blender_manifest.toml").is_file():
            raise RuntimeError(f"Installing {archive} into the cache returned {result}.")
        repos.remove(repo)
        repo = None
        # Blender turns bytecode writing off, so without this every run compiled every module again.
        if not compileall.compile_dir(str(staging / "repo" / "vblend"), quiet=1):
            raise RuntimeError("Compiling the installed extension in the cache failed.")
        try:
            os.rename(staging, entry)  # a folder appears whole; fails when another run made it first
        except OSError:
            if not (entry / "repo" / "vblend").is_dir():
                raise
    finally:
        if repo is not None:
            repos.remove(repo)
        shutil.rmtree(staging, ignore_errors=True)
    _prune_cache(entry)


def _prune_cache(keep: Path) -> None:
    """Remove entries (and their texts) unused for CACHE_UNUSED_DAYS, and temporary folders older than a day (a run that died)."""
    now = time.time()
    for path in keep.parent.iterdir():
        try:
            age = now - path.stat().st_mtime
        except OSError:
            continue
        stale_entry = len(path.name.split(".")[0]) == 64 and age > CACHE_UNUSED_DAYS * 86400  # entries and their texts
        stale_staging = path.name.startswith(".tmp-") and age > 86400
        if path != keep and (stale_entry or stale_staging):
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    path.unlink()


def cached_text(name: str) -> str | None:
    """A text stored with `store_text` for the current sources, or None."""
    try:
        return (cache_root() / f"{source_key()}.{name}").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, RuntimeError):  # RuntimeError: no bpy, so no key
        return None


def store_text(name: str, text: str) -> None:
    """Keep ``text`` under ``name`` for the current sources (atomically: temporary file, then os.replace)."""
    target = cache_root() / f"{source_key()}.{name}"
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(prefix=".tmp-", dir=target.parent)
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise


def exit_without_teardown(status: int) -> None:
    """End the process with ``status`` once everything is written, skipping the interpreter's teardown.

    The bpy 4.2.23 wheel crashes (SIGSEGV, exit 139) in the interpreter's
    final teardown once the glTF exporter's animation modules have been
    imported, after every test passed or the command finished. What that
    teardown would clean up is done here instead, on every version alike:
    Python's exit handlers (this module's session folder among them) and
    Blender's session temp folder (``bpy.app.tempdir``, a ``blender_*`` folder).
    """
    bpy = sys.modules.get("bpy")
    blender_temp = Path(bpy.app.tempdir) if bpy is not None and bpy.app.tempdir else None
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    if blender_temp is not None and blender_temp.name.startswith("blender_"):
        shutil.rmtree(blender_temp, ignore_errors=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(status))
