"""What every benchmark stage shares: the stage registry, interleaved timing,
memory peaks, the machine header and the results table.

A stage is a function ``run(ctx) -> list[Row]`` registered with `stage`; put
it in a module under ``bench/stages/`` and `run.py` finds it. Each row
compares vblend with one competitor measured in the same process, interleaved
(A B, B A, A B, ...), as the median of several repeats; the table shows the
ratio vblend / competitor, so lower is better for vblend.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import platform
import statistics
import sys
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "Check",
    "Row",
    "Stage",
    "STAGES",
    "stage",
    "Context",
    "Timing",
    "interleaved",
    "repeats_for",
    "traced_peak_bytes",
    "rss_peak_bytes",
    "machine_header",
    "copy_bandwidth",
    "parallel_speedup",
    "markdown_table",
    "format_seconds",
    "size_label",
]


# ---------------------------------------------------------------- rows


@dataclass
class Check:
    """One target: ``value <= limit`` (value and limit in the same unit)."""

    name: str
    value: float
    limit: float

    @property
    def met(self) -> bool:
        return bool(np.isfinite(self.value) and self.value <= self.limit)

    def label(self) -> str:
        mark = "met" if self.met else "MISSED"
        return f"{self.name} <= {self.limit:g}: {self.value:.3g} {mark}"


@dataclass
class Row:
    """One line of the table: vblend against one competitor.

    vblend_s, competitor_s : seconds per unit of work (a frame, a read ...),
                             medians over interleaved repeats
    peak_bytes_per_vertex  : {"vblend": ..., "competitor": ...}, extra memory
                             at the peak of one unit of work, per vertex;
                             vblend's from tracemalloc (every numpy
                             allocation), the competitor's from the resident
                             high-water mark (only what the allocator does
                             not reuse: often 0), so only vblend's is tabled
    details                : anything else worth keeping in results.json
    """

    stage: str
    case: str
    vblend_s: float
    competitor: str
    competitor_s: float
    checks: list[Check] = field(default_factory=list)
    peak_bytes_per_vertex: dict = field(default_factory=dict)
    notes: str = ""
    details: dict = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        if self.competitor_s > 0:
            return self.vblend_s / self.competitor_s
        return math.inf

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ratio"] = self.ratio
        d["checks"] = [{**asdict(c), "met": c.met} for c in self.checks]
        return d


# ---------------------------------------------------------------- registry


@dataclass(frozen=True)
class Stage:
    name: str
    order: int
    title: str
    run: Callable


STAGES: dict[str, Stage] = {}


def stage(name: str, order: int, title: str):
    """Register ``run(ctx) -> list[Row]`` as a benchmark stage (runs by ``order``)."""

    def register(fn):
        if name in STAGES:
            raise ValueError(f"stage {name!r} is registered twice")
        STAGES[name] = Stage(name, order, title, fn)
        return fn

    return register


@dataclass
class Context:
    """Handed to every stage.

    vb        : the installed add-on module (``vb.operators.bridge`` ...)
    engine    : dict of the add-on's engine modules by short name
    quick     : the short run (--quick): fewer sizes and repeats
    bandwidth : bytes per second moved by a large numpy copy (read + write)
    cache     : free for stages to share built scenes (see stages/kernel.py)
    """

    vb: object
    engine: dict
    quick: bool
    bandwidth: float
    seed: int = 0
    cache: dict = field(default_factory=dict)
    log: Callable = print

    def bandwidth_bound(self, vertex_count: int, bytes_per_vertex: float = 44.0) -> float:
        """Seconds to move ``bytes_per_vertex`` for each vertex at this machine's copy bandwidth."""
        return bytes_per_vertex * vertex_count / self.bandwidth


# ---------------------------------------------------------------- timing


@dataclass
class Timing:
    """Repeated measurements of one side: total seconds and named components."""

    totals: list[float] = field(default_factory=list)
    parts: dict = field(default_factory=dict)

    @property
    def median(self) -> float:
        return statistics.median(self.totals) if self.totals else math.nan

    def part(self, name: str) -> float:
        values = self.parts.get(name)
        return statistics.median(values) if values else math.nan

    def summary(self) -> dict:
        return {
            "median_s": self.median,
            "samples_s": self.totals,
            "parts_median_s": {k: statistics.median(v) for k, v in self.parts.items()},
        }


def _timed(fn: Callable) -> tuple[float, dict | None]:
    start = time.perf_counter()
    parts = fn()
    return time.perf_counter() - start, parts if isinstance(parts, dict) else None


def interleaved(sides: dict[str, Callable], repeats: int, warmup: int = 1) -> dict[str, Timing]:
    """Time each side ``repeats`` times, alternating which goes first.

    A side is a callable doing one unit of work; it may return a dict of
    component seconds (e.g. {"kernel": ...}), kept per repeat. Warm-up calls
    are not recorded.
    """
    names = list(sides)
    for _ in range(warmup):
        for name in names:
            sides[name]()
    out = {name: Timing() for name in names}
    for r in range(repeats):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            total, parts = _timed(sides[name])
            out[name].totals.append(total)
            for key, value in (parts or {}).items():
                out[name].parts.setdefault(key, []).append(value)
    return out


def repeats_for(seconds_per_call: float, budget: float, low: int, high: int) -> int:
    """How many repeats fit ``budget`` seconds, clamped to [low, high]."""
    if not seconds_per_call > 0:
        return high
    return int(min(high, max(low, budget // seconds_per_call)))


# ---------------------------------------------------------------- memory


def traced_peak_bytes(fn: Callable) -> int:
    """Peak bytes allocated through Python and numpy during ``fn()`` above what was live before.

    Sees numpy arrays and Python objects, not Blender's own C allocations.
    """
    was_tracing = tracemalloc.is_tracing()
    if not was_tracing:
        tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        if not was_tracing:
            tracemalloc.stop()
    return max(0, peak - before)


def _status_kib(field_name: str) -> int:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    raise KeyError(field_name)


def rss_peak_bytes(fn: Callable) -> int | None:
    """Peak resident memory during ``fn()`` above the resident size before it (Linux).

    Resets the kernel's high-water mark through /proc/self/clear_refs, so it
    sees every allocation, Blender's included; memory that an allocator keeps
    from earlier calls is not counted again. None where unsupported.
    """
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as refs:
            refs.write("5")
        before = _status_kib("VmRSS")
    except OSError:
        return None
    fn()
    return max(0, _status_kib("VmHWM") - before) * 1024


# ---------------------------------------------------------------- machine


def copy_bandwidth(megabytes: int = 256, repeats: int = 9) -> dict:
    """This machine's memory bandwidth from a numpy copy of a large array.

    Returns bytes per second counted as STREAM counts Copy (bytes read plus
    bytes written) for the fastest repeat, the bound being what the machine
    can do when nobody else is using it, and the plain copy rate.
    """
    n = megabytes * (1 << 20) // 4
    src = np.ones(n, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - start)
    best = min(times)
    return {
        "array_bytes": src.nbytes,
        "best_s": best,
        "median_s": statistics.median(times),
        "traffic_bytes_per_s": 2 * src.nbytes / best,
        "copied_bytes_per_s": src.nbytes / best,
    }


def parallel_speedup(threads: int = 2) -> float:
    """How much faster ``threads`` numpy threads finish the same work than one (1 = no free core).

    Both Blender's modifier and numpy code that uses threads need free cores;
    on a shared machine this says how many there were.
    """
    from concurrent.futures import ThreadPoolExecutor

    arrays = [np.random.default_rng(i).random(1 << 20).astype(np.float32) for i in range(threads)]

    def work(x):
        for _ in range(60):
            np.multiply(x, x, out=x)
            np.sqrt(x, out=x)

    start = time.perf_counter()
    for x in arrays:
        work(x)
    serial = time.perf_counter() - start
    with ThreadPoolExecutor(threads) as pool:
        start = time.perf_counter()
        list(pool.map(work, arrays))
        parallel = time.perf_counter() - start
    return serial / parallel


def _openblas_info() -> dict:
    """Thread count and core type of the OpenBLAS that numpy loaded, read through ctypes."""
    info = {}
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            libs = sorted(
                {line.split()[-1] for line in maps if "openblas" in line.lower() and line.strip().endswith(".so")}
            )
    except OSError:
        libs = []
    for lib_path in libs:
        try:
            lib = ctypes.CDLL(lib_path)
        except OSError:
            continue
        entry = {"library": lib_path}
        # numpy's own OpenBLAS is built with a "64_" symbol suffix (ILP64).
        for base, key, restype in (
            ("openblas_get_num_threads", "num_threads", ctypes.c_int),
            ("openblas_get_config", "config", ctypes.c_char_p),
            ("openblas_get_corename", "core", ctypes.c_char_p),
        ):
            for symbol in (base, base + "64_", "scipy_" + base, "scipy_" + base + "64_"):
                fn = getattr(lib, symbol, None)
                if fn is not None:
                    fn.restype = restype
                    value = fn()
                    entry[key] = value.decode() if isinstance(value, bytes) else value
                    break
        info[os.path.basename(lib_path)] = entry
    return info


def _threadpools() -> list | str:
    try:
        import threadpoolctl
    except ImportError:
        return "threadpoolctl not installed; OpenBLAS read through ctypes instead"
    return threadpoolctl.threadpool_info()


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _numpy_config() -> dict:
    try:
        return np.show_config(mode="dicts")
    except TypeError:  # numpy < 1.26 has no mode
        return {}


def _git_state() -> dict:
    """The commit measured, and which tracked files differ from it (read-only git commands)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*args):
        try:
            done = subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=10, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return ""
        return done.stdout.rstrip("\n")

    # Porcelain lines are "XY path": the first two columns are the status.
    changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines() if line]
    return {"commit": git("rev-parse", "--short", "HEAD"), "modified": changed}


def machine_header(bpy_module, bandwidth: dict, speedup: float) -> dict:
    """Everything that decides how fast this run could be."""
    config = _numpy_config()
    blas = config.get("Build Dependencies", {}).get("blas", {})
    simd = config.get("SIMD Extensions", {})
    env = {
        k: os.environ.get(k)
        for k in (
            "OPENBLAS_CORETYPE",
            "OPENBLAS_L2_SIZE",
            "OPENBLAS_NUM_THREADS",
            "OMP_NUM_THREADS",
            "MKL_NUM_THREADS",
            "NUMEXPR_NUM_THREADS",
            "VBLEND_THREADS",
            "BLENDER_USER_RESOURCES",
        )
    }
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "load_average_at_start": load,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "numpy_blas": {k: blas.get(k) for k in ("name", "version", "openblas configuration")},
        "numpy_simd_found": simd.get("found"),
        "openblas_runtime": _openblas_info(),
        "threadpools": _threadpools(),
        "bpy": bpy_module.app.version_string,
        "environment": env,
        "bandwidth": bandwidth,
        "parallel_speedup_2_threads": speedup,
        "git": _git_state(),
    }


def print_header(header: dict, log=print) -> None:
    bw = header["bandwidth"]
    log(f"# vblend benchmarks, {header['date']}")
    log("")
    log(
        f"- machine: {header['cpu']}, {header['cpus_usable']} usable of {header['cpu_count']} CPUs, "
        f"{header['memory_gib']} GiB; load average at start {header['load_average_at_start']}"
    )
    log(
        f"- Python {header['python']}, numpy {header['numpy']} "
        f"(BLAS {header['numpy_blas'].get('name')} {header['numpy_blas'].get('version')}), bpy {header['bpy']}"
    )
    git = header.get("git", {})
    engine_changes = [f for f in git.get("modified", []) if not f.startswith("bench/")]
    log(
        f"- code: commit {git.get('commit')}"
        + (f", plus uncommitted changes to {', '.join(engine_changes)}" if engine_changes else "")
    )
    env = ", ".join(f"{k}={v}" for k, v in header["environment"].items() if k != "BLENDER_USER_RESOURCES")
    log(f"- thread settings: {env}")
    for name, entry in header["openblas_runtime"].items() or {}:
        log(
            f"- OpenBLAS at run time ({name}): threads={entry.get('num_threads')}, core={entry.get('core')}, "
            f"config={entry.get('config')}"
        )
    if isinstance(header["threadpools"], str):
        log(f"- threadpools: {header['threadpools']}")
    else:
        for pool in header["threadpools"]:
            log(f"- threadpool: {pool.get('internal_api')} {pool.get('version')} threads={pool.get('num_threads')}")
    log(
        f"- numpy copy of {bw['array_bytes'] / 2**20:.0f} MiB: best {bw['best_s'] * 1e3:.1f} ms "
        f"(median {bw['median_s'] * 1e3:.1f} ms), {bw['traffic_bytes_per_s'] / 1e9:.1f} GB/s read+write "
        f"({bw['copied_bytes_per_s'] / 1e9:.1f} GB/s copied)"
    )
    log(
        f"- two numpy threads ran {header['parallel_speedup_2_threads']:.2f}x as fast as one "
        "(2 = both cores free; others' load on a shared machine lowers it)"
    )
    if header.get("vblend_threads") is not None:
        log(
            f"- vblend threads: {header['vblend_threads']} (parallel.thread_count: VBLEND_THREADS, else os.cpu_count() "
            f"= {header['cpu_count']})"
        )


# ---------------------------------------------------------------- table


def format_seconds(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "n/a"
    if seconds >= 1:
        return f"{seconds:.2f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.1f} ms"
    return f"{seconds * 1e6:.0f} us"


def size_label(vertex_count: int) -> str:
    if vertex_count >= 1_000_000:
        return f"{vertex_count / 1e6:g}M"
    if vertex_count >= 1000:
        return f"{vertex_count / 1e3:g}k"
    return str(vertex_count)


def _peak_label(peak: dict) -> str:
    value = (peak or {}).get("vblend")
    return "" if value is None else f"{value:.0f}"


def _ratio_label(ratio: float) -> str:
    return f"{ratio:.2f}x" if np.isfinite(ratio) else "n/a"


def markdown_table(rows: list[Row]) -> str:
    lines = [
        "| stage | case | vblend | competitor | competitor time | ratio | targets | vblend peak extra B/vertex | notes |",
        "|---|---|---:|---|---:|---:|---|---:|---|",
    ]
    for row in rows:
        checks = "; ".join(c.label() for c in row.checks)
        lines.append(
            f"| {row.stage} | {row.case} | {format_seconds(row.vblend_s)} | {row.competitor} | "
            f"{format_seconds(row.competitor_s)} | {_ratio_label(row.ratio)} | {checks} | "
            f"{_peak_label(row.peak_bytes_per_vertex)} | {row.notes} |"
        )
    return "\n".join(lines)


def _margin(check: Check) -> str:
    """How far a check is from its limit: a factor for positive limits, a difference otherwise."""
    if not np.isfinite(check.value):
        return "not measured"
    if check.limit > 0 and check.value > 0:
        factor = check.value / check.limit
        return f"{factor:.2f}x the limit" if not check.met else f"{1 / factor:.2f}x inside the limit"
    return f"{check.value - check.limit:+g} from the limit"


def targets_summary(rows: list[Row]) -> list[str]:
    out = []
    for row in rows:
        for check in row.checks:
            out.append(
                f"{'met   ' if check.met else 'MISSED'}  {row.stage}: {row.case}: {check.label()} ({_margin(check)})"
            )
    return out


def report_markdown(header: dict, rows: list[Row], mode: str, elapsed: float) -> str:
    """The block for bench/README.md: when, where, which commit, the load, the table and the targets."""
    git = header.get("git", {})
    changed = git.get("modified", [])
    bw = header["bandwidth"]
    blas = header["numpy_blas"]
    threads = ", ".join(
        f"{entry.get('num_threads')} threads" for entry in (header.get("openblas_runtime") or {}).values()
    )
    start_load = header.get("load_average_at_start")
    end_load = header.get("load_average_at_end")

    def load(values):
        return "n/a" if not values else " / ".join(f"{x:.2f}" for x in values)

    lines = [
        f"{header['date']}, {mode} run in {elapsed / 60:.1f} minutes.",
        "",
        f"- machine: {header['cpu']}, {header['cpus_usable']} usable of {header['cpu_count']} CPUs, "
        f"{header['memory_gib']} GiB; {header['platform']}",
        f"- Python {header['python']}, numpy {header['numpy']} (BLAS {blas.get('name')} {blas.get('version')}"
        + (f", {threads}" if threads else "")
        + f"), bpy {header['bpy']}",
        f"- code: commit {git.get('commit')}"
        + (f", plus uncommitted changes to {', '.join(changed)}" if changed else ", no uncommitted changes"),
        f"- load average (1 / 5 / 15 min): {load(start_load)} at the start, {load(end_load)} at the end; "
        f"two numpy threads ran {header['parallel_speedup_2_threads']:.2f}x as fast as one",
        f"- copy bandwidth {bw['traffic_bytes_per_s'] / 1e9:.1f} GB/s read + write",
        "",
        markdown_table(rows),
        "",
        "Targets:",
        "",
        *[f"- {line}" for line in targets_summary(rows)],
    ]
    return "\n".join(lines)


def write_results(path: str, header: dict, rows: list[Row], mode: str, elapsed: float) -> None:
    payload = {
        "mode": mode,
        "elapsed_s": elapsed,
        "header": header,
        "rows": [row.to_dict() for row in rows],
        "table_markdown": markdown_table(rows),
        "report_markdown": report_markdown(header, rows, mode, elapsed),
    }
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(_plain(payload), handle, indent=2, allow_nan=False)
        handle.write("\n")


def _plain(value):
    """JSON-ready copy: numpy scalars and arrays to Python, NaN and infinities to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)
