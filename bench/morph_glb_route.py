"""One route of the morph-GLB bench row (stages/morph_glb.py), in its own process so its peak memory is its own.

    python bench/morph_glb_route.py build BLEND FRAMES VERTICES   # the baked tube, saved
    python bench/morph_glb_route.py vblend BLEND OUT [SHORT]      # Export Frames (GLB): the fast route
    python bench/morph_glb_route.py blender BLEND OUT             # Blender's exporter, every key a morph target

Prints one JSON line: seconds (the export alone, wall), cpu_seconds (its user + system time), maxrss_bytes (the process's resident high-water mark,
ru_maxrss), bytes (the file written) and, for vblend, the report's ``morphs``.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import extension  # noqa: E402, I001  (before bpy)

import bpy  # noqa: E402
from scenes import tube_shape  # noqa: E402

# The options of export._gltf_export before issue 30 (every baked key a morph target).
OLD_OPTIONS = {
    "export_format": "GLB", "use_selection": True, "export_apply": False, "export_skins": False, "export_morph": True,
    "export_morph_normal": True, "export_animations": True, "export_morph_animation": True,
    "export_animation_mode": "ACTIONS", "export_frame_range": False, "export_anim_slide_to_zero": False,
    "export_negative_frame": "CROP", "export_force_sampling": True, "export_optimize_animation_size": False,
    "export_sampling_interpolation_fallback": "STEP",
}


def _cpu_seconds() -> float:
    """User + system CPU time of this process, all threads: on a shared machine steadier than wall time."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main(argv: list[str]) -> dict:
    vb = extension.install(linked=True)
    route, blend = argv[0], argv[1]
    if route == "build":
        frames, vertices = int(argv[2]), int(argv[3])
        bpy.ops.wm.read_homefile(use_empty=True)
        rings, sides = tube_shape(vertices)
        obj, _arm = vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=4, rings=rings, sides=sides,
                                                          frames=(1, frames))
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.vblend.bake_shape_keys(frame_start=1, frame_end=frames, frame_step=1) == {"FINISHED"}
        bpy.ops.wm.save_as_mainfile(filepath=blend)
        return {"vertices": len(obj.data.vertices), "frames": frames}
    bpy.ops.wm.open_mainfile(filepath=blend)
    obj = bpy.data.objects["Tube"]
    out = argv[2]
    fields = {}
    start, cpu = time.perf_counter(), _cpu_seconds()
    if route == "vblend":
        registry = vb.operators.verbs.registry
        export = registry.VERBS["export_frames"]
        values = registry.operator_values(export, filepath=out, format="GLB", overwrite=True,
                                          quantize_morphs=argv[3] if len(argv) > 3 else "NONE")
        fields["morphs"] = export.run(obj, bpy.context.scene, values)[1]["morphs"]
    else:
        for o in bpy.context.view_layer.objects:
            o.select_set(o == obj)
        options = vb.operators.compat.gltf_export_options(filepath=out, **OLD_OPTIONS)
        assert bpy.ops.export_scene.gltf(**options) == {"FINISHED"}
    seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu
    return {"seconds": seconds, "cpu_seconds": cpu, "maxrss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "bytes": Path(out).stat().st_size, **fields}


if __name__ == "__main__":
    print("MORPH_GLB_ROUTE " + json.dumps(main(sys.argv[1:])), flush=True)
    extension.exit_without_teardown(0)
