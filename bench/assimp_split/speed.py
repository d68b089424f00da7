"""Time partition_palette on a 1M-triangle procedural rig (not a test).

usage: python bench/assimp_split/speed.py [QUADS] [BONE_GRID]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from procedural import grid_rig  # noqa: E402

from vblend_addon.palette import partition_palette  # noqa: E402


def main() -> None:
    quads = int(sys.argv[1]) if len(sys.argv) > 1 else 708
    bone_grid = int(sys.argv[2]) if len(sys.argv) > 2 else 16
    _, face_starts, corner_verts, influences, bones = grid_rig(quads, bone_grid)
    print(f"{face_starts.size - 1} triangles, {influences.vertex_count} vertices, {bones} bones")
    for palette, fit in ((256, False), (58, False), (26, False), (12, False), (4, True)):
        best = float("inf")
        for _ in range(3):
            start = time.perf_counter()
            part = partition_palette(face_starts, corner_verts, influences, palette, bone_count=bones, fit_faces=fit)
            best = min(best, time.perf_counter() - start)
        print(
            f"palette {palette:3d} fit={fit!s:5}: {best:.3f} s  subsets {part.subset_count}  "
            f"duplicated {part.duplicated_vertices}  fill max {part.max_fill} mean {part.mean_fill:.1f}  "
            f"fitted faces {part.fitted_faces.size}"
        )


if __name__ == "__main__":
    main()
