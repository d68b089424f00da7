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

QUADS = 708  # 2 * 708**2 = 1,002,528 triangles
BONE_GRID = 16  # 256 bones
PALETTES = ((256, False), (58, False), (26, False), (12, False), (4, True))


def time_partition(face_starts, corner_verts, influences, bones: int, palette: int, fit: bool, repeats: int = 3):
    """(seconds of each repeat, the last partition) of partition_palette on one rig."""
    times = []
    part = None
    for _ in range(repeats):
        start = time.perf_counter()
        part = partition_palette(face_starts, corner_verts, influences, palette, bone_count=bones, fit_faces=fit)
        times.append(time.perf_counter() - start)
    return times, part


def main() -> None:
    quads = int(sys.argv[1]) if len(sys.argv) > 1 else QUADS
    bone_grid = int(sys.argv[2]) if len(sys.argv) > 2 else BONE_GRID
    _, face_starts, corner_verts, influences, bones = grid_rig(quads, bone_grid)
    print(f"{face_starts.size - 1} triangles, {influences.vertex_count} vertices, {bones} bones")
    for palette, fit in PALETTES:
        times, part = time_partition(face_starts, corner_verts, influences, bones, palette, fit)
        best = min(times)
        print(
            f"palette {palette:3d} fit={fit!s:5}: {best:.3f} s  subsets {part.subset_count}  "
            f"duplicated {part.duplicated_vertices}  fill max {part.max_fill} mean {part.mean_fill:.1f}  "
            f"fitted faces {part.fitted_faces.size}"
        )


if __name__ == "__main__":
    main()
