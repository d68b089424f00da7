"""The SKINNED export (issue 29): its time against Blender's own glTF export of the same unsplit mesh,
and its draw calls and duplicated vertices against Assimp's SplitByBoneCount at P = 24, 39 and 58.

Each mesh is imported (the rigs in ../shared/rigs, and the procedural limb of
`assimp_split/`: 11k vertices, 93 bones) and capped with Limit Influences
(UNORM8) once. Per palette size P, Build Palette (Custom, P) runs untimed; then
vblend's SKINNED export (the export verb's plan and apply: Blender's exporter on a copy,
the split into draw calls, the read-back check at every frame of the action)
and `bpy.ops.export_scene.gltf` of the mesh and its armature with skins on (one
draw call, no check) are timed interleaved, median of 3. The ratio is the
price of the split and of the check. Assimp's numbers come from
`assimp_split/split_by_bones.cpp` on the same file (its own import; its
vertex counts are per face corner of a split mesh, `split_step_added`, and
after re-welding, `joined_added`); vblend's duplicated vertices are the
export report's (Blender's import, the palette's count).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import bpy
import harness
from assimp_split import run as assimp_run
from harness import Row, interleaved, stage

from stages.palette import BUILD_DIR, assimp_missing

LIMITS = (24, 39, 58)


def _rigs() -> list[Path]:
    files = sorted(p for p in assimp_run.RIGS.glob("*/*") if p.suffix.lower() in {".glb", ".gltf", ".fbx"})
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    limb = BUILD_DIR / "limb_11k_93bones.gltf"
    assimp_run.write_limb_gltf(limb, assimp_run.LIMB_RINGS, assimp_run.LIMB_SIDES, assimp_run.LIMB_BONES)
    return [*files, limb]


def _import(path: Path) -> list:
    bpy.ops.wm.read_homefile(use_empty=True)
    if path.suffix.lower() == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    return [o for o in bpy.context.scene.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]


def _blender_export(obj, target: str) -> None:
    """Blender's glTF exporter on the mesh and its armature, skins on: the unsplit file."""
    armature = next(m.object for m in obj.modifiers if m.type == "ARMATURE")
    for o in bpy.context.view_layer.objects:
        o.select_set(o in (obj, armature))
    bpy.ops.export_scene.gltf(
        filepath=target, export_format="GLB", use_selection=True, export_skins=True, export_animations=True,
        export_animation_mode="ACTIONS", export_force_sampling=True,
    )


def _rig_row(ctx, exe, path: Path, folder: Path, repeats: int) -> Row | None:
    meshes = _import(path)
    if not meshes:
        return None
    verbs = ctx.vb.operators.verbs.registry
    per_limit = []
    vblend_total = blender_total = 0.0
    for obj in meshes:
        bpy.context.view_layer.objects.active = obj
        bpy.ops.vblend.limit_influences(max_influences=4, quantize="UNORM8")
    for limit in LIMITS:
        reports = []
        for obj in meshes:
            bpy.context.view_layer.objects.active = obj
            bpy.ops.vblend.build_palette(profile="CUSTOM", palette_size=limit)

        def vblend(limit=limit, reports=reports):
            reports.clear()
            for i, obj in enumerate(meshes):
                values = SimpleNamespace(
                    filepath=str(folder / f"{i}_{limit}_skinned.glb"), format="SKINNED", overwrite=True, quantize="UNORM8"
                )
                reports.append(verbs.VERBS["export_frames"].run(obj, bpy.context.scene, values)[1])

        def blender(limit=limit):
            for i, obj in enumerate(meshes):
                _blender_export(obj, str(folder / f"{i}_{limit}_blender.glb"))

        timing = interleaved({"vblend": vblend, "blender": blender}, repeats=repeats, warmup=0)
        vblend_total += timing["vblend"].median
        blender_total += timing["blender"].median
        entry = {
            "limit": limit,
            "vblend_draw_calls": sum(r["draw_calls"] for r in reports),
            "vblend_duplicated": sum(r["duplicated_vertices"] for r in reports),
            "vblend_check_max_relative": max(r["check"]["max_error_relative"] for r in reports),
            "vblend_s": timing["vblend"].median,
            "blender_s": timing["blender"].median,
        }
        if exe is not None:
            assimp = assimp_run.run_assimp(exe, path, limit, BUILD_DIR / f"{path.stem}.skinned.{limit}.json")
            entry.update(
                {"assimp_timeout": True}
                if assimp is None
                else {
                    "assimp_draw_calls": assimp["submeshes"],
                    "assimp_added": assimp["split_step_added"],
                    "assimp_joined_added": assimp["joined_added"],
                }
            )
        per_limit.append(entry)
    parts = []
    for p in per_limit:
        text = f"{p['limit']}: {p['vblend_draw_calls']} draw calls, +{p['vblend_duplicated']} vertices"
        if "assimp_draw_calls" in p:
            text += (
                f" vs Assimp {p['assimp_draw_calls']}, +{p['assimp_added']} (re-welded +{p['assimp_joined_added']})"
            )
        elif p.get("assimp_timeout"):
            text += " vs Assimp timed out"
        parts.append(text)
    vertices = sum(len(o.data.vertices) for o in meshes)
    return Row(
        stage="skinned",
        case=f"{path.name} · {harness.size_label(vertices)} vertices · P {'/'.join(map(str, LIMITS))}",
        vblend_s=vblend_total,
        competitor="Blender glTF export (unsplit, skins)",
        competitor_s=blender_total,
        notes="; ".join(parts) + f"; times summed over the limits, {repeats} repeats",
        details={"file": str(path), "limits": per_limit, "meshes": [o.name for o in meshes], "repeats": repeats},
    )


@stage("skinned", order=70, title="SKINNED export vs Blender's glTF export; draw calls vs Assimp's SplitByBoneCount")
def run(ctx) -> list[Row]:
    repeats = 1 if ctx.quick else 3
    why_not = assimp_missing()
    exe = None
    if why_not is not None:
        ctx.log(f"  skinned: no Assimp comparison: {why_not}")
    else:
        exe = assimp_run.build(BUILD_DIR)
    folder = Path(tempfile.mkdtemp(prefix="vblend_bench_skinned_"))
    rows = []
    try:
        files = _rigs()
        if ctx.quick:
            files = [p for p in files if "RiggedFigure" in p.name or "limb" in p.name]
        ctx.log(f"  skinned: {len(files)} files, P {LIMITS}, {repeats} repeats")
        for path in files:
            row = _rig_row(ctx, exe, path, folder, repeats)
            if row is not None:
                ctx.log(f"    {row.case}: {row.notes}")
                rows.append(row)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        bpy.ops.wm.read_homefile(use_empty=True)
    return rows
