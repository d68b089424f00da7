"""Palette partition against Assimp's SplitByBoneCount, with `bench/assimp_split`.

Rig rows: the rigs in ../shared/rigs (those present), the procedural
100x100 grid rig (64 bones) and the procedural limb (11k vertices, 93 chain
bones), at palette limits 58, 26 and 12. For each file
and limit, `assimp_split.run.run_assimp` runs the compiled
split_by_bones.cpp (libassimp-dev) and dumps the meshes Assimp loaded; vblend
partitions exactly those meshes (`load_dump`, `partition_meshes`). The two are
interleaved, repeated, and the row sums the medians over the three limits.
Assimp's time is its SplitByBoneCount step alone (a separate
``ApplyPostProcessing`` after the same import; in ReadFile the step's output
is also re-joined by JoinIdenticalVertices, which is not counted); vblend's
is `partition_palette` only. Subsets = draw calls; "added" = vertex
copies (vblend's `duplicated_vertices`, Assimp's vertices after minus before).
Assimp's added vertices are given twice: its SplitByBoneCount step alone
(a vertex per face corner of every split mesh, the issue's measurement) and
its ReadFile output, re-welded by JoinIdenticalVertices (border copies only).
Checks, at every limit: never more subsets than Assimp; added vertices at
most a tenth of the step's; never more than the re-welded output's.

1M-triangle row: `partition_palette` on the 1,002,528-triangle procedural grid
(256 bones) timed with `assimp_split.speed.time_partition` at palettes 256,
58, 26, 12 and 4 (with face fitting); the row is palette 58, the check is the
slowest palette against 2 s. The full run also gives Assimp the same grid as
glTF at limit 58 (about 45 s) for subsets and time; --quick does not.

Without g++ or libassimp-dev the Assimp parts are skipped with a printed reason.
"""

from __future__ import annotations

import math
import shutil
import statistics
import tempfile
from pathlib import Path

import harness
from assimp_split import run as assimp_run
from assimp_split import speed as assimp_speed
from harness import Check, Row, interleaved, size_label, stage, traced_peak_bytes

LIMITS = (58, 26, 12)
BIG_LIMIT = 58
BIG_ASSIMP_TIMEOUT = 300
BUILD_DIR = Path(tempfile.gettempdir()) / "vblend_assimp_build"


def assimp_missing() -> str | None:
    """Why Assimp cannot run here, or None."""
    if shutil.which("g++") is None:
        return "g++ is not installed"
    if not Path("/usr/include/assimp/Importer.hpp").exists():
        return "libassimp-dev is not installed (no /usr/include/assimp/Importer.hpp)"
    return None


def _split_cost(result: dict) -> float:
    """Seconds of Assimp's SplitByBoneCount step alone (else the difference of the two ReadFile calls)."""
    step = result.get("split_step_seconds", -1.0)
    return step if step >= 0 else result["split_seconds"] - result["baseline_seconds"]


def _added_ratio(ours: int, theirs: int) -> float:
    """vblend's added vertices over Assimp's; 0 when neither adds any, inf when only vblend does."""
    if theirs == 0:
        return 0.0 if ours == 0 else math.inf
    return ours / theirs


def _rig_row(ctx, exe: Path, path: Path, repeats: int) -> Row:
    per_limit = []
    vblend_total = assimp_total = 0.0
    peak = None
    vertices = 0
    for limit in LIMITS:
        dump = BUILD_DIR / f"{path.stem}.{limit}.json"
        first = assimp_run.run_assimp(exe, path, limit, dump)
        if first is None:
            per_limit.append({"limit": limit, "timeout": True})
            continue
        vertices = first["vertices_before"]
        meshes = assimp_run.load_dump(dump)
        assimp_results, vblend_results = [], []

        def assimp(limit=limit, dump=dump, results=assimp_results):
            result = assimp_run.run_assimp(exe, path, limit, dump)
            results.append(result)
            return {"split": math.nan if result is None else _split_cost(result)}

        def vblend(limit=limit, meshes=meshes, results=vblend_results):
            result = assimp_run.partition_meshes(meshes, limit)
            results.append(result)
            return {"split": result["seconds"]}

        timing = interleaved({"assimp": assimp, "vblend": vblend}, repeats=repeats, warmup=0)
        ours = vblend_results[-1]
        a_s = statistics.median([_split_cost(r) for r in [first, *assimp_results] if r is not None])
        v_s = timing["vblend"].part("split")
        vblend_total += v_s
        assimp_total += a_s
        if limit == min(LIMITS):
            peak = traced_peak_bytes(lambda meshes=meshes, limit=limit: assimp_run.partition_meshes(meshes, limit))
        per_limit.append(
            {
                "limit": limit,
                "assimp_subsets": first["submeshes"],
                "assimp_added": first["split_step_added"],
                "assimp_joined_added": first["joined_added"],
                "vblend_subsets": ours["subsets"],
                "vblend_added": ours["added"],
                "vblend_error": ours["error"],
                "assimp_split_s": a_s,
                "vblend_s": v_s,
            }
        )
    done = [p for p in per_limit if not p.get("timeout") and not p.get("vblend_error")]
    excess = max((p["vblend_subsets"] - p["assimp_subsets"] for p in done), default=math.nan)
    added_ratio = max((_added_ratio(p["vblend_added"], p["assimp_added"]) for p in done), default=math.nan)
    added_excess = max((p["vblend_added"] - p["assimp_joined_added"] for p in done), default=math.nan)
    parts = []
    for p in per_limit:
        if p.get("timeout"):
            parts.append(f"{p['limit']}: Assimp timed out")
        elif p.get("vblend_error"):
            parts.append(f"{p['limit']}: vblend failed ({p['vblend_error']})")
        else:
            parts.append(
                f"{p['limit']}: {p['vblend_subsets']} vs {p['assimp_subsets']} subsets, "
                f"+{p['vblend_added']} vs +{p['assimp_added']} vertices (re-welded +{p['assimp_joined_added']})"
            )
    return Row(
        stage="palette",
        case=f"{path.name} · {size_label(vertices)} vertices · limits {'/'.join(map(str, LIMITS))}",
        vblend_s=vblend_total,
        competitor="Assimp SplitByBoneCount",
        competitor_s=assimp_total if assimp_total > 0 else math.nan,
        checks=[
            Check("subsets - Assimp's", excess, 0),
            Check("added / Assimp step's", added_ratio, 0.1),
            Check("added - Assimp re-welded's", added_excess, 0),
        ],
        peak_bytes_per_vertex={"vblend": None if peak is None or not vertices else peak / vertices},
        notes="vblend vs Assimp, " + "; ".join(parts) + f"; times summed over the limits; {repeats} repeats",
        details={"file": str(path), "vertices_before": vertices, "limits": per_limit, "repeats": repeats},
    )


def _big_row(ctx, exe: Path | None, why_not: str | None, repeats: int) -> Row:
    _, face_starts, corner_verts, influences, bones = assimp_run.grid_rig(assimp_speed.QUADS, assimp_speed.BONE_GRID)
    triangles = face_starts.size - 1
    v = influences.vertex_count
    ctx.log(f"  palette: {triangles} triangles, {v} vertices, {bones} bones")
    per_palette = {}
    for palette, fit in assimp_speed.PALETTES:
        times, part = assimp_speed.time_partition(face_starts, corner_verts, influences, bones, palette, fit, repeats)
        per_palette[(palette, fit)] = {
            "median_s": statistics.median(times),
            "samples_s": times,
            "subsets": part.subset_count,
            "duplicated": part.duplicated_vertices,
            "fitted_faces": int(part.fitted_faces.size),
        }
    peak = traced_peak_bytes(
        lambda: assimp_speed.time_partition(face_starts, corner_verts, influences, bones, BIG_LIMIT, False, 1)
    )
    ours = per_palette[(BIG_LIMIT, False)]
    slowest_key = max(per_palette, key=lambda k: per_palette[k]["median_s"])
    slowest = per_palette[slowest_key]["median_s"]
    checks = [Check("slowest palette s", slowest, 2.0)]
    assimp_s = math.nan
    assimp_note = ""
    details = {}
    if exe is None:
        assimp_note = f"Assimp skipped: {why_not}"
    elif ctx.quick:
        assimp_note = "Assimp not run on 1M triangles in --quick (about 45 s)"
    else:
        path = BUILD_DIR / f"grid_{assimp_speed.QUADS}_{assimp_speed.BONE_GRID}.gltf"
        assimp_speed_dump = BUILD_DIR / f"{path.stem}.{BIG_LIMIT}.json"
        assimp_run.write_grid_gltf(path, assimp_speed.QUADS, assimp_speed.BONE_GRID)
        result = assimp_run.run_assimp(exe, path, BIG_LIMIT, assimp_speed_dump, timeout=BIG_ASSIMP_TIMEOUT)
        if result is None:
            assimp_note = f"Assimp timed out after {BIG_ASSIMP_TIMEOUT} s"
        else:
            assimp_s = _split_cost(result)
            on_dump = assimp_run.run_vblend(assimp_speed_dump, BIG_LIMIT)
            checks.append(Check("subsets - Assimp's", on_dump["subsets"] - result["submeshes"], 0))
            checks.append(
                Check("added / Assimp step's", _added_ratio(on_dump["added"], result["split_step_added"]), 0.1)
            )
            checks.append(Check("added - Assimp re-welded's", on_dump["added"] - result["joined_added"], 0))
            assimp_note = (
                f"Assimp {result['submeshes']} subsets, +{result['split_step_added']} vertices from the step, "
                f"+{result['joined_added']} re-welded "
                f"(vblend on Assimp's import: {on_dump['subsets']}, +{on_dump['added']}); "
                f"Assimp ReadFile {result['baseline_seconds']:.1f} s without the split, "
                f"{result['split_seconds']:.1f} s with it; 1 run"
            )
            details = {"assimp": result, "vblend_on_assimp_dump": on_dump}
            assimp_speed_dump.unlink(missing_ok=True)
        path.unlink(missing_ok=True)
    palette_text = ", ".join(
        f"{p}{' fit' if fit else ''}: {harness.format_seconds(m['median_s'])} ({m['subsets']} subsets)"
        for (p, fit), m in per_palette.items()
    )
    return Row(
        stage="palette",
        case=f"{triangles / 1e6:.1f}M triangles · {bones} bones · palette {BIG_LIMIT}",
        vblend_s=ours["median_s"],
        competitor="Assimp SplitByBoneCount",
        competitor_s=assimp_s,
        checks=checks,
        peak_bytes_per_vertex={"vblend": peak / v},
        notes=(
            f"vblend {ours['subsets']} subsets, +{ours['duplicated']} vertices; {assimp_note}; "
            f"all palettes: {palette_text}; {repeats} repeats"
        ),
        details={
            "triangles": triangles,
            "vertex_count": v,
            "bones": bones,
            "palettes": {f"{p}{'_fit' if fit else ''}": m for (p, fit), m in per_palette.items()},
            "traced_peak_bytes": peak,
            **details,
        },
    )


@stage("palette", order=60, title="Palette partition vs Assimp's SplitByBoneCount")
def run(ctx) -> list[Row]:
    repeats = 3 if ctx.quick else 5
    why_not = assimp_missing()
    rows = []
    exe = None
    if why_not is not None:
        ctx.log(f"  palette: skipping the Assimp comparison: {why_not}")
    else:
        exe = assimp_run.build(BUILD_DIR)
        files = assimp_run.default_files(BUILD_DIR)
        missing = "" if assimp_run.RIGS.is_dir() else f" ({assimp_run.RIGS} is missing: grid only)"
        ctx.log(f"  palette: {len(files)} files{missing}, limits {LIMITS}, {repeats} repeats")
        for path in files:
            row = _rig_row(ctx, exe, path, repeats)
            ctx.log(f"    {row.case}: {row.notes}")
            rows.append(row)
    row = _big_row(ctx, exe, why_not, 3)
    ctx.log(f"    {row.case}: vblend {harness.format_seconds(row.vblend_s)}; {row.notes}")
    rows.append(row)
    return rows
