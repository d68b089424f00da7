"""Matrix palettes: split a mesh into subsets (draw calls) whose bones fit the hardware.

A face's bones are the union of the bones with a non-zero weight on its
vertices. Indexed blending and shader skinning load a palette of at most
``palette_size`` bone matrices per draw call, so the faces are partitioned
into subsets, each with its own palette, and the vertices of each subset are
re-indexed into that palette (D3DX's bone combination table; Assimp's
SplitByBoneCount). A vertex used by faces of several subsets is exported once
per subset: those extra copies are what the partition tries to keep few.

Algorithm
---------
1. Face bone sets. Gather the bones of each face's corners (one padded row per
   face, one numpy pass per distinct corner count), sort each row and blank
   out repeats: each face becomes a sorted row of distinct bone ids.
2. Unique sets. Faces with the same bone set always travel together, so the
   packing works on unique rows (found by hashing the rows, verified exactly),
   not on faces. A real rig has a few hundred to a few thousand unique sets
   even at millions of faces.
3. Greedy packing, a Python loop over unique sets and bones, never faces:
   * a subset is seeded with the unplaced set of most bones (hardest to place
     later; on a rig such sets sit at joints), ties to the lowest bone ids;
   * it then grows by the set that adds the fewest new bones, ties to the one
     sharing the most bones with the palette. Sets share bones when their
     faces share vertices or lie near the same bones, so the subset grows as
     one connected region of the skeleton and few vertices sit on its border;
   * every set whose bones are all in the palette joins for free;
   * when no set touching the palette fits the remaining room, the largest
     unplaced set that fits is taken (fewer draw calls before fewer copies);
   * the subset closes when the palette is full or nothing fits.
   Each step only revisits the sets that contain a newly added bone.
4. Border refinement. The greedy order knows bones, not vertices, so a set
   may sit in one subset while most of the faces around its vertices sit in
   another. Each pass visits the sets with a vertex on a subset border and
   moves a set to a neighbouring subset when that subset's palette can take
   the set's bones and the move removes more vertex copies than it creates
   (counted exactly from the vertex-set incidence). Moves only ever lower the
   copy count; the passes end when none is found, after 8 passes or after
   20,000 set visits (`_REFINE_VISITS`, which bounds the cost on weights with
   no spatial order). The subset count never grows, and a subset left empty
   is dropped. Palettes are then the bones their sets still use.
5. Export layout. Corners are keyed by (subset, vertex, weight variant); the
   unique keys are the exported vertices, in subset order, and the key of
   each corner is its index into them (the index buffer).

Faces that need more bones than the palette raise `PaletteFitError`, unless
``fit_faces`` is set: such a face then keeps a bone set of exactly
``palette_size`` bones (first the strongest bone of each of its vertices,
then the bones of largest summed normalized weight over its vertices), and
inside that face its vertices' influences are restricted to that set and
rescaled to their original total (so Blender's "total <= 1e-4 stays put" rule
is unchanged). Where a vertex's weights then differ between its faces, it is
exported once per distinct weight set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidRigError, PaletteFitError
from .influences import UNUSED_SLOT, Influences, slot_sums
from .metrics import finite_or_none, relative_error
from .parallel import stop_point
from .profiles import HardwareProfile
from .skinning import normalized_blend_weights, skin_linear

__all__ = [
    "PalettePartition",
    "face_bone_counts",
    "require_drawn_influences_fit",
    "partition_palette",
    "skin_by_subset",
    "FittingErrorMeter",
    "FittingError",
    "PaletteReport",
    "subset_colors",
]

# Fixed odd multipliers for the row hash; fixed so the output is deterministic.
_HASH_SEED = 0x5EED_0B0E


@dataclass(frozen=True, eq=False)
class PalettePartition:
    """Faces split into subsets whose bones fit one palette each.

    palette_size          : the limit the partition was built for
    face_subset           : (F,) int32, subset of each face
    palettes              : S arrays (n_s,) int32, global bone id of each palette
                            slot, ascending
    remap                 : (S, B) int32, palette slot of global bone b in subset s,
                            -1 where the bone is not in the palette
    subset_vertex_starts  : (S + 1,) int64, subset s exports vertices
                            ``subset_vertex_starts[s]:subset_vertex_starts[s+1]``
    subset_vertices       : (E,) int32, mesh vertex of each exported vertex
    corner_subset_vertex  : (C,) int32, exported vertex of each face corner
                            (the index buffer, in global exported numbering)
    vertex_influences     : (E, K) global bone ids int32 and weights float32 of
                            each exported vertex (restricted where faces were fitted)
    fitted_faces          : (n,) int32, the faces whose bones were reduced to the palette
    used_vertex_count     : distinct mesh vertices referenced by any face
    """

    palette_size: int
    face_subset: np.ndarray
    palettes: tuple[np.ndarray, ...]
    remap: np.ndarray
    subset_vertex_starts: np.ndarray
    subset_vertices: np.ndarray
    corner_subset_vertex: np.ndarray
    vertex_influences: Influences
    fitted_faces: np.ndarray
    used_vertex_count: int
    _fills: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        s = len(self.palettes)
        if self.remap.ndim != 2 or self.remap.shape[0] != s or self.remap.dtype != np.int32:
            raise ValueError(f"remap must be ({s}, B) int32, got {self.remap.shape} {self.remap.dtype}.")
        if self.face_subset.dtype != np.int32 or self.face_subset.ndim != 1:
            raise ValueError(f"face_subset must be (F,) int32, got {self.face_subset.shape} {self.face_subset.dtype}.")
        if self.face_subset.size and not (0 <= self.face_subset.min() and self.face_subset.max() < s):
            raise ValueError(f"face_subset holds subsets outside 0..{s - 1}.")
        fills = np.array([p.size for p in self.palettes], np.int64)
        if fills.size and fills.max() > self.palette_size:
            raise ValueError(f"a palette holds {int(fills.max())} bones, more than {self.palette_size}.")
        starts = self.subset_vertex_starts
        n = self.subset_vertices.shape[0]
        if starts.shape != (s + 1,) or starts[0] != 0 or starts[-1] != n or np.any(np.diff(starts) < 0):
            raise ValueError(f"subset_vertex_starts must be ({s + 1},) rising from 0 to {n}.")
        if self.vertex_influences.vertex_count != n:
            raise ValueError(
                f"vertex_influences has {self.vertex_influences.vertex_count} rows for {n} exported vertices."
            )
        object.__setattr__(self, "_fills", fills)

    @property
    def subset_count(self) -> int:
        """S, the number of draw calls."""
        return len(self.palettes)

    @property
    def exported_vertex_count(self) -> int:
        """N, vertices over all subsets' vertex buffers."""
        return int(self.subset_vertices.shape[0])

    @property
    def duplicated_vertices(self) -> int:
        """Extra vertex copies: exported vertices minus the distinct mesh vertices used."""
        return self.exported_vertex_count - self.used_vertex_count

    @property
    def max_fill(self) -> int:
        """Bones in the fullest palette."""
        return int(self._fills.max(initial=0))

    @property
    def mean_fill(self) -> float:
        """Mean bones per palette."""
        return float(self._fills.mean()) if self._fills.size else 0.0

    def subset_faces(self, subset: int) -> np.ndarray:
        """(n,) int64, the faces of one subset, ascending."""
        return np.flatnonzero(self.face_subset == subset)

    def local_influences(self, subset: int) -> Influences:
        """Palette-local influences of one subset's exported vertices.

        returns : (n_s, K) int32 indices into ``palettes[subset]`` (-1 unused),
                  float32 weights; what the vertex buffer of that draw call holds
        """
        lo, hi = int(self.subset_vertex_starts[subset]), int(self.subset_vertex_starts[subset + 1])
        glob = self.vertex_influences.bone_indices[lo:hi]
        local = np.where(glob >= 0, self.remap[subset][np.maximum(glob, 0)], UNUSED_SLOT).astype(np.int32)
        return Influences(local, self.vertex_influences.weights[lo:hi])


def _validate_faces(face_starts: np.ndarray, corner_verts: np.ndarray, vertex_count: int) -> None:
    if face_starts.ndim != 1 or face_starts.size == 0:
        raise InvalidRigError(f"face_starts must be (F + 1,), got shape {face_starts.shape}.")
    if face_starts[0] != 0 or face_starts[-1] != corner_verts.size:
        raise InvalidRigError(
            f"face_starts must run from 0 to the corner count {corner_verts.size}, "
            f"got {int(face_starts[0])}..{int(face_starts[-1])}."
        )
    sizes = np.diff(face_starts)
    if sizes.size and sizes.min() < 1:
        raise InvalidRigError(f"face {int(np.argmin(sizes))} has no corners.")
    if corner_verts.ndim != 1:
        raise InvalidRigError(f"corner_verts must be (C,), got shape {corner_verts.shape}.")
    if corner_verts.size and (corner_verts.min() < 0 or corner_verts.max() >= vertex_count):
        bad = int(np.flatnonzero((corner_verts < 0) | (corner_verts >= vertex_count))[0])
        raise InvalidRigError(f"corner {bad} names vertex {int(corner_verts[bad])}, outside 0..{vertex_count - 1}.")


def _face_bone_rows(
    face_starts: np.ndarray, corner_verts: np.ndarray, vertex_bones: np.ndarray, sentinel: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each face's distinct bones, sorted, padded with ``sentinel``.

    vertex_bones : (V, K) int32, bone of each slot, ``sentinel`` where the weight is 0
    returns      : rows (F, M) int32 and counts (F,) int64
    """
    face_count = face_starts.size - 1
    sizes = np.diff(face_starts)
    k = vertex_bones.shape[1]
    groups = []
    width = 1
    # One vectorized pass per distinct corner count (triangles, quads, ...).
    for n in np.unique(sizes):
        faces = np.flatnonzero(sizes == n)
        corners = face_starts[faces][:, None] + np.arange(n)
        rows = vertex_bones[corner_verts[corners.ravel()]].reshape(faces.size, int(n) * k)
        rows.sort(axis=1)
        rows[:, 1:][rows[:, 1:] == rows[:, :-1]] = sentinel
        rows.sort(axis=1)
        width = max(width, int((rows != sentinel).sum(axis=1).max(initial=0)))
        groups.append((faces, rows))
    out = np.full((face_count, width), sentinel, np.int32)
    for faces, rows in groups:
        w = min(width, rows.shape[1])
        out[faces, :w] = rows[:, :w]
    return out, (out != sentinel).sum(axis=1)


def face_bone_counts(face_starts: np.ndarray, corner_verts: np.ndarray, influences: Influences) -> np.ndarray:
    """How many distinct bones each face's vertices have a non-zero weight on (what a palette must hold).

    face_starts  : (F + 1,) int64, face f's corners are ``face_starts[f]:face_starts[f+1]``
    corner_verts : (C,) int32, the vertex of each corner
    influences   : (V, K) bone indices and weights
    returns      : (F,) int64
    """
    face_starts = np.asarray(face_starts, np.int64)
    corner_verts = np.asarray(corner_verts, np.int32)
    _validate_faces(face_starts, corner_verts, influences.vertex_count)
    idx, w = influences.bone_indices, influences.weights
    sentinel = int(idx.max(initial=-1)) + 1
    vertex_bones = np.where((idx >= 0) & (w != 0), idx, sentinel).astype(np.int32)
    return _face_bone_rows(face_starts, corner_verts, vertex_bones, sentinel)[1]


def require_drawn_influences_fit(
    mesh_name: str,
    influences: Influences,
    corner_verts: np.ndarray,
    bone_names: Sequence[str],
    profile: HardwareProfile,
    fit_faces: bool,
) -> None:
    """InvalidRigError naming the first vertex a face uses with more influences than ``profile`` blends.

    Vertices no face uses are not drawn, so they are not counted. With ``fit_faces`` on a
    non-indexed profile nothing is refused: fitting reduces those vertices inside each face.

    influences   : (V, K) bone indices and weights
    corner_verts : (C,) int, the vertex of each corner
    bone_names   : each bone index's name, for the message
    """
    if fit_faces and not profile.indexed:
        return
    counts = influences.counts()
    drawn = np.zeros(influences.vertex_count, bool)
    drawn[corner_verts] = True
    over = np.flatnonzero(drawn & (counts > profile.max_influences))
    if over.size:
        v = int(over[0])
        names = [bone_names[b] for b, x in zip(influences.bone_indices[v], influences.weights[v], strict=True) if x]
        fit_hint = " (or Fit Faces, which reduces them inside each face)" if not profile.indexed else ""
        raise InvalidRigError(
            f"Mesh '{mesh_name}': vertex {v} has {int(counts[v])} bone influences ({', '.join(names)}) but "
            f"profile {profile.id} blends at most {profile.max_influences} per vertex ({over.size} vertices in all); "
            f"cap them first with Limit Influences (vblend.limit_influences){fit_hint}."
        )


def _unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique rows in lexicographic order and each row's index into them.

    rows    : (F, M) int32
    returns : unique (U, M) int32, inverse (F,) int64
    """
    if rows.shape[0] == 0:
        return rows[:0], np.zeros(0, np.int64)
    # A random linear hash finds the groups in one 1-D sort; the exact
    # comparison below guards against the (unlikely) collision.
    mult = np.random.default_rng(_HASH_SEED).integers(1, 2**63, rows.shape[1], dtype=np.uint64) | np.uint64(1)
    with np.errstate(over="ignore"):
        h = (rows.astype(np.uint64) * mult).sum(axis=1, dtype=np.uint64)
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    if not np.array_equal(rows[first][inverse], rows):
        _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    unique = rows[first]
    # Lexicographic order of the sets, so the seed tie-break is by bone ids.
    order = np.lexsort(unique.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return unique[order], rank[inverse.ravel()]


def _pack_sets(
    set_rows: np.ndarray, set_sizes: np.ndarray, sentinel: int, palette_size: int
) -> tuple[np.ndarray, list]:
    """Greedy packing of unique bone sets into palettes (module docstring, step 3).

    set_rows  : (U, M) int32 sorted bone ids, ``sentinel`` padded
    set_sizes : (U,) int64, bones in each set, all <= palette_size
    returns   : subset of each set (U,) int32, and the palettes' bone lists
    """
    packer = _Packer(set_rows, set_sizes, sentinel, palette_size)
    palettes: list[np.ndarray] = []
    if set_rows.shape[0] == 0:
        return packer.assigned, palettes
    # Bone-less faces fit anywhere: they join the first subset.
    empty = set_sizes == 0
    while True:
        stop_point()  # one subset per turn: a cancel from the UI stops here
        seed = packer.largest_unplaced(palette_size)
        if seed < 0:
            break
        palettes.append(packer.fill(len(palettes), seed))
        if len(palettes) == 1:
            packer.assigned[empty] = 0
    if not palettes:
        # Only bone-less faces: one draw call with an empty palette.
        packer.assigned[:] = 0
        palettes.append(np.zeros(0, np.int32))
    return packer.assigned, palettes


class _Packer:
    """The greedy packing's state: which set went where, and how many bones each still misses.

    assigned : (U,) int32, each set's subset (-1: not placed yet)
    missing  : (U,) int64, the bones of each set not in the palette being filled

    The arguments are `_pack_sets`'s.
    """

    def __init__(self, set_rows: np.ndarray, set_sizes: np.ndarray, sentinel: int, palette_size: int):
        u = set_rows.shape[0]
        self.set_rows, self.set_sizes, self.sentinel, self.palette_size = set_rows, set_sizes, sentinel, palette_size
        self.assigned = np.full(u, -1, np.int32)
        # bone -> sets containing it, as CSR.
        set_ids, cols = np.nonzero(set_rows != sentinel)
        bones = set_rows[set_ids, cols]
        order = np.argsort(bones, kind="stable")
        self.sets_by_bone = set_ids[order]
        self.bone_starts = np.searchsorted(bones[order], np.arange(sentinel + 1))
        self.missing = set_sizes.astype(np.int64).copy()
        self.touched = np.zeros(u, bool)
        # Seeds and fallbacks: by size descending, then lexicographic (index) order.
        self.by_size = [np.flatnonzero(set_sizes == n) for n in range(palette_size + 1)]
        self.cursor = [0] * (palette_size + 1)

    def largest_unplaced(self, room: int) -> int:
        """The first unplaced set of the largest size up to ``room``, or -1."""
        for n in range(room, 0, -1):
            bucket, c = self.by_size[n], self.cursor[n]
            while c < bucket.size and self.assigned[bucket[c]] >= 0:
                c += 1
            self.cursor[n] = c
            if c < bucket.size:
                return int(bucket[c])
        return -1

    def fill(self, subset: int, chosen: int) -> np.ndarray:
        """Fill palette ``subset`` from the seed set ``chosen``; returns its bones (n,) int32, ascending."""
        set_rows, set_sizes, sentinel, palette_size = self.set_rows, self.set_sizes, self.sentinel, self.palette_size
        assigned, missing, touched = self.assigned, self.missing, self.touched
        in_palette = np.zeros(sentinel + 1, bool)
        fill = 0
        pool = np.zeros(0, np.int64)
        seen: list[np.ndarray] = []
        while chosen >= 0:
            row = set_rows[chosen]
            new = row[(row != sentinel) & ~in_palette[row]]
            in_palette[new] = True
            fill += new.size
            for b in new:
                sets_b = self.sets_by_bone[self.bone_starts[b] : self.bone_starts[b + 1]]
                missing[sets_b] -= 1
                fresh = sets_b[~touched[sets_b]]
                touched[fresh] = True
                seen.append(fresh)
                pool = np.concatenate((pool, fresh))
            pool = pool[assigned[pool] < 0]
            free = missing[pool] == 0
            assigned[pool[free]] = subset
            pool = pool[~free]
            room = palette_size - fill
            chosen = -1
            if room == 0:
                break
            fits = pool[missing[pool] <= room]
            if fits.size:
                # Fewest new bones first, then most bones shared with the palette.
                score = missing[fits] * (palette_size + 1) - (set_sizes[fits] - missing[fits])
                chosen = int(fits[np.argmin(score)])
            else:
                chosen = self.largest_unplaced(room)
        # Undo this subset's bookkeeping for the sets still unplaced.
        if seen:
            done = np.concatenate(seen)
            missing[done] = set_sizes[done]
            touched[done] = False
        return np.flatnonzero(in_palette[:sentinel]).astype(np.int32)


# Border refinement stops after this many passes or set visits, whichever
# comes first. Painted weights need few: the 1M-triangle grid visits at most
# 17k sets in all (palette 6, 1247 subsets). Random bones on every vertex make
# nearly every set a border set; the budget bounds what they cost (about 1 s).
_REFINE_PASSES = 8
_REFINE_VISITS = 20_000


def _shared_vertex_sets(
    face_set: np.ndarray, face_starts: np.ndarray, corner_verts: np.ndarray, set_count: int
) -> tuple[np.ndarray, np.ndarray]:
    """The (vertex, set) incidence of the vertices that two or more sets touch.

    returns : vertices (E,) int64 ascending and their sets (E,) int64, one
              pair per distinct (vertex, set); a vertex only one set touches
              can never be copied, so it is left out
    """
    corner_set = np.repeat(face_set, np.diff(face_starts))
    # A vertex is shared when one of its corners disagrees with the set
    # scattered last onto it: no sort over all corners.
    last = np.full(int(corner_verts.max(initial=-1)) + 1, -1, np.int64)
    last[corner_verts] = corner_set
    shared = np.zeros(last.size, bool)
    shared[corner_verts[corner_set != last[corner_verts]]] = True
    on_shared = shared[corner_verts]
    pairs = np.unique(corner_verts[on_shared].astype(np.int64) * set_count + corner_set[on_shared])
    return pairs // set_count, pairs % set_count


def _refine_borders(
    set_rows: np.ndarray,
    set_sizes: np.ndarray,
    sentinel: int,
    palette_size: int,
    set_subset: np.ndarray,
    palettes: list,
    face_set: np.ndarray,
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
) -> tuple[np.ndarray, list]:
    """Move sets across subset borders where that removes vertex copies (module docstring, step 4).

    set_rows   : (U, M) int32 sorted bone ids, ``sentinel`` padded
    set_sizes  : (U,) int64, bones in each set
    set_subset : (U,) int32, the packing's subset of each set (not modified)
    palettes   : the packing's palettes, returned as they are when nothing can move
    face_set   : (F,) int64, unique set of each face
    returns    : subset of each set (U,) int32 and the palettes' bone lists,
                 empty subsets dropped
    """
    vert, vert_set = _shared_vertex_sets(face_set, face_starts, corner_verts, set_rows.shape[0])
    if vert.size == 0:
        return set_subset, palettes
    borders = _Borders(set_rows, set_sizes, sentinel, palette_size, set_subset, len(palettes), vert, vert_set)
    visits_left = _REFINE_VISITS
    for _ in range(_REFINE_PASSES):
        stop_point()
        visits = borders.border_sets()[:visits_left]
        visits_left -= visits.size
        moved = 0
        for u in visits:
            target = borders.best_target(int(u))
            if target >= 0:
                borders.move(int(u), target)
                moved += 1
        if moved == 0 or visits_left == 0:
            break
    return borders.result()


class _Borders:
    """Border refinement's state: the (vertex, set) pairs of shared vertices, and each subset's bone use.

    vert, vert_set : (N,) int64, the pairs, sorted by vertex
    assigned       : (U,) int64, each set's subset now
    bone_use       : (S, B + 1) int32, how many sets of each subset use each bone
    fill           : (S,) int64, the bones each subset's palette holds

    The other arguments are `_refine_borders`'s.
    """

    def __init__(self, set_rows, set_sizes, sentinel, palette_size, set_subset, subset_count, vert, vert_set):
        self.set_rows, self.set_sizes, self.sentinel, self.palette_size = set_rows, set_sizes, sentinel, palette_size
        self.vert, self.vert_set = vert, vert_set
        self.assigned = set_subset.astype(np.int64)
        self.subset_count = subset_count
        # Pair ranges per vertex (pairs are sorted by vertex) and per set.
        self.vertex_ids, self.vertex_first = np.unique(vert, return_index=True)
        self.vertex_end = np.append(self.vertex_first[1:], vert.size)
        self.pair_vertex = np.searchsorted(self.vertex_ids, vert)  # compact vertex index of each pair
        self.by_set = np.argsort(vert_set, kind="stable")
        self.set_first = np.searchsorted(vert_set[self.by_set], np.arange(set_rows.shape[0] + 1))
        # A palette is the bones in use.
        self.bone_use = np.zeros((subset_count, sentinel + 1), np.int32)
        set_ids, cols = np.nonzero(set_rows != sentinel)
        np.add.at(self.bone_use, (self.assigned[set_ids], set_rows[set_ids, cols]), 1)
        self.bone_use[:, sentinel] = 0
        self.fill = (self.bone_use[:, :sentinel] > 0).sum(axis=1)

    def border_sets(self) -> np.ndarray:
        """(n,) int64 ascending: the sets touching a vertex whose sets lie in more than one subset."""
        pair_subset = self.assigned[self.vert_set]
        low = np.minimum.reduceat(pair_subset, self.vertex_first)
        high = np.maximum.reduceat(pair_subset, self.vertex_first)
        return np.unique(self.vert_set[(low != high)[self.pair_vertex]])

    def best_target(self, u: int) -> int:
        """The neighbouring subset set ``u`` saves most vertex copies in by moving there (it must fit), or -1."""
        # Every pair of every shared vertex of u: which subsets sit around it.
        mine = self.vertex_ids.searchsorted(self.vert[self.by_set[self.set_first[u] : self.set_first[u + 1]]])
        lengths = self.vertex_end[mine] - self.vertex_first[mine]
        around = np.repeat(self.vertex_first[mine] - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
        local = np.repeat(np.arange(mine.size), lengths)
        around_subset = self.assigned[self.vert_set[around]]
        home = self.assigned[u]
        at_home = np.bincount(local[around_subset == home], minlength=mine.size)
        # Vertices whose only set at home is u stop being copied there.
        freed = int((at_home == 1).sum())
        if freed == 0:
            return -1
        row = self.set_rows[u, : self.set_sizes[u]]
        best, best_gain = -1, 0
        for target in np.unique(around_subset[around_subset != home]):
            if self.fill[target] + int((self.bone_use[target, row] == 0).sum()) > self.palette_size:
                continue
            present = np.bincount(local[around_subset == target], minlength=mine.size)
            gain = freed - int((present == 0).sum())
            if gain > best_gain:
                best, best_gain = int(target), gain
        return best

    def move(self, u: int, target: int) -> None:
        home, row, sentinel = self.assigned[u], self.set_rows[u, : self.set_sizes[u]], self.sentinel
        self.bone_use[home, row] -= 1
        self.bone_use[target, row] += 1
        self.fill[home] = int((self.bone_use[home, :sentinel] > 0).sum())
        self.fill[target] = int((self.bone_use[target, :sentinel] > 0).sum())
        self.assigned[u] = target

    def result(self) -> tuple[np.ndarray, list]:
        """Subsets that still hold a set, renumbered in order; each palette is the bones its sets use."""
        keep = np.bincount(self.assigned, minlength=self.subset_count) > 0
        renumber = np.cumsum(keep) - 1
        in_use = self.bone_use[:, : self.sentinel] > 0
        refined = [np.flatnonzero(in_use[s]).astype(np.int32) for s in np.flatnonzero(keep)]
        return renumber[self.assigned].astype(np.int32), refined


def _fit_rows(
    fit: np.ndarray,
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    influences: Influences,
    shares: np.ndarray,
    sentinel: int,
    palette_size: int,
    bone_names: Sequence[str] | None = None,
) -> np.ndarray:
    """Bone sets of exactly ``palette_size`` bones for the faces in ``fit``.

    fit        : (n,) int64 face ids
    shares     : (V, K) float64, normalized blend weight of each slot
    bone_names : (B,) names used in the error message, else bone indices
    returns    : (Ff, palette_size) int32 sorted bone ids
    """
    sizes = np.diff(face_starts)[fit]
    corner = np.repeat(face_starts[fit], sizes) + (np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes))
    local_face = np.repeat(np.arange(fit.size), sizes)
    verts = corner_verts[corner]
    k = influences.slot_count
    bone = influences.bone_indices[verts].ravel().astype(np.int64)
    weight = influences.weights[verts].ravel()
    share = shares[verts].ravel()
    entry_face = np.repeat(local_face, k)
    # Slot 0 holds each vertex's strongest bone (influences are sorted).
    top = np.tile(np.arange(k) == 0, verts.size)
    used = (bone >= 0) & (weight != 0)
    entry_face, bone, share, top = entry_face[used], bone[used], share[used], top[used]
    key = entry_face * (sentinel + 1) + bone
    pair, inverse = np.unique(key, return_inverse=True)
    total = np.bincount(inverse, weights=share, minlength=pair.size)
    priority = np.bincount(inverse, weights=top, minlength=pair.size) > 0
    pair_face, pair_bone = pair // (sentinel + 1), pair % (sentinel + 1)
    forced = np.bincount(pair_face, weights=priority, minlength=fit.size)
    if forced.max(initial=0) > palette_size:
        f = int(np.flatnonzero(forced > palette_size)[0])
        tops = pair_bone[(pair_face == f) & priority]
        names = [str(int(b)) if bone_names is None else bone_names[b] for b in tops]
        corners = int(sizes[f])
        hint = "split it into triangles or use a larger palette" if corners > 3 else "use a larger palette"
        raise PaletteFitError(
            f"face {int(fit[f])} cannot be fitted: its {corners} vertices' strongest bones ({', '.join(names)}) "
            f"alone exceed the palette of {palette_size}, and fitting never takes a vertex's strongest bone; "
            f"{hint}."
        )
    rank_order = np.lexsort((pair_bone, -total, ~priority, pair_face))
    face_of = pair_face[rank_order]
    first = np.searchsorted(face_of, np.arange(fit.size))
    rank = np.arange(rank_order.size) - first[face_of]
    keep = rank_order[rank < palette_size]
    rows = pair_bone[keep].reshape(fit.size, palette_size)
    return np.sort(rows, axis=1).astype(np.int32)


def _restrict_corners(
    fit: np.ndarray,
    fit_rows: np.ndarray,
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    influences: Influences,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Corner influences of fitted faces restricted to their face's bone set.

    returns : corners (n,) int64, bone indices (n, K) int32, weights (n, K) float32,
              kept-slot bit mask (n,) int64 (0 where nothing was dropped)
    """
    sizes = np.diff(face_starts)[fit]
    corners = np.repeat(face_starts[fit], sizes) + (np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes))
    rows = np.repeat(fit_rows, sizes, axis=0)
    verts = corner_verts[corners]
    idx = influences.bone_indices[verts]
    w = influences.weights[verts]
    present = (idx >= 0) & (w != 0)
    keep = present & (idx[:, :, None] == rows[:, None, :]).any(axis=2)
    kept_w = np.where(keep, w, np.float32(0))
    # Rescale to the original total, so Blender's division gives the renormalized blend.
    total = slot_sums(w)
    kept_total = slot_sums(kept_w)
    scale = np.divide(total, kept_total, out=np.ones_like(total), where=kept_total != 0)
    kept_w = (kept_w * scale[:, None]).astype(np.float32)
    order = np.argsort(~keep, axis=1, kind="stable")
    new_idx = np.where(np.take_along_axis(keep, order, axis=1), np.take_along_axis(idx, order, axis=1), UNUSED_SLOT)
    new_w = np.take_along_axis(kept_w, order, axis=1)
    changed = (keep != present).any(axis=1)
    bits = (keep.astype(np.int64) << np.arange(idx.shape[1], dtype=np.int64)).sum(axis=1)
    mask = np.where(changed, bits, 0)
    return corners, new_idx.astype(np.int32), new_w.astype(np.float32), mask


def partition_palette(
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    influences: Influences,
    palette_size: int,
    *,
    bone_count: int | None = None,
    fit_faces: bool = False,
    bone_names: Sequence[str] | None = None,
    refine_borders: bool = True,
) -> PalettePartition:
    """Split the faces into subsets whose bones fit a palette of ``palette_size``.

    face_starts  : (F + 1,) int64, face f's corners are ``face_starts[f]:face_starts[f+1]``
    corner_verts : (C,) int32, vertex of each face corner
    influences   : (V, K) bone indices int32 and weights float32; a weight of
                   exactly 0 does not count as an influence
    palette_size : bone matrices per draw call (see profiles.effective_palette_size)
    bone_count   : B, width of ``remap``; defaults to the largest bone index + 1
    fit_faces    : reduce faces needing more bones than the palette (module
                   docstring) instead of raising `PaletteFitError`
    bone_names   : (B,) names used in error messages, else bone indices
    refine_borders : run step 4 of the module docstring (off: the greedy
                   packing alone, for comparison)
    returns      : `PalettePartition`
    """
    face_starts = np.asarray(face_starts, np.int64)
    corner_verts = np.asarray(corner_verts, np.int32)
    palette_size = int(palette_size)
    bones = _checked_bone_count(face_starts, corner_verts, influences, palette_size, bone_count)
    rows, fit = _face_bone_sets(face_starts, corner_verts, influences, palette_size, bones, fit_faces, bone_names)
    face_subset, palette_list = _subsets(rows, bones, palette_size, face_starts, corner_verts, refine_borders)
    remap = np.full((len(palette_list), bones), UNUSED_SLOT, np.int32)
    for s, pal in enumerate(palette_list):
        remap[s, pal] = np.arange(pal.size, dtype=np.int32)
    starts, subset_vertices, corner_exported, vertex_influences = _export_layout(
        face_starts, corner_verts, influences, face_subset, len(palette_list), rows, fit
    )
    used = np.zeros(influences.vertex_count, bool)
    used[corner_verts] = True
    return PalettePartition(
        palette_size=palette_size,
        face_subset=face_subset,
        palettes=tuple(palette_list),
        remap=remap,
        subset_vertex_starts=starts,
        subset_vertices=subset_vertices,
        corner_subset_vertex=corner_exported,
        vertex_influences=vertex_influences,
        fitted_faces=fit.astype(np.int32),
        used_vertex_count=int(used.sum()),
    )


def _checked_bone_count(
    face_starts: np.ndarray, corner_verts: np.ndarray, influences: Influences, palette_size: int, bone_count: int | None
) -> int:
    """B, the bones the influences index (``bone_count``, else the largest index + 1); InvalidRigError for bad input."""
    if palette_size < 1:
        raise InvalidRigError(f"palette size must be at least 1, got {palette_size}.")
    _validate_faces(face_starts, corner_verts, influences.vertex_count)
    idx = influences.bone_indices
    largest = int(idx.max(initial=-1))
    bones = largest + 1 if bone_count is None else int(bone_count)
    if largest >= bones:
        raise InvalidRigError(f"bone index {largest} is out of range for {bones} bones.")
    if idx.size and idx.min() < UNUSED_SLOT:
        raise InvalidRigError(f"bone index {int(idx.min())} is negative (only {UNUSED_SLOT} marks an unused slot).")
    return bones


def _face_bone_sets(
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    influences: Influences,
    palette_size: int,
    bones: int,
    fit_faces: bool,
    bone_names: Sequence[str] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: each face's bone set, fitted where it exceeds the palette.

    returns : rows (F, M) int32, each face's bones ascending, padded with B
              (M = palette_size once faces were fitted); fit (n,) int64, the
              fitted faces
    PaletteFitError naming the first face over the palette without ``fit_faces``.
    """
    idx, w = influences.bone_indices, influences.weights
    sentinel = bones
    vertex_bones = np.where((idx >= 0) & (w != 0), idx, sentinel).astype(np.int32)
    rows, counts = _face_bone_rows(face_starts, corner_verts, vertex_bones, sentinel)
    over = np.flatnonzero(counts > palette_size)
    if not over.size:
        return rows, np.zeros(0, np.int64)
    if not fit_faces:
        f = int(over[0])
        names = [str(b) if bone_names is None else bone_names[b] for b in rows[f, : counts[f]]]
        raise PaletteFitError(
            f"face {f} needs {int(counts[f])} bones ({', '.join(names)}) but the palette holds {palette_size}; "
            f"{over.size} faces exceed it. Enable face fitting or use a larger palette."
        )
    shares = normalized_blend_weights(influences)
    fitted = _fit_rows(over, face_starts, corner_verts, influences, shares, sentinel, palette_size, bone_names)
    # Every other face has at most palette_size bones: the rows narrow to it.
    rows = np.ascontiguousarray(rows[:, :palette_size])
    rows[over] = fitted
    return rows, over


def _subsets(
    rows: np.ndarray,
    bones: int,
    palette_size: int,
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    refine_borders: bool,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Steps 2 to 4: unique bone sets, packed into palettes, borders refined.

    rows    : (F, M) int32 from `_face_bone_sets`
    returns : face_subset (F,) int32; the S palettes, each (n,) int32 bone ids ascending
    """
    if face_starts.size == 1:
        return np.zeros(0, np.int32), []
    sentinel = bones
    set_rows, face_set = _unique_rows(rows)
    set_sizes = (set_rows != sentinel).sum(axis=1)
    set_subset, palette_list = _pack_sets(set_rows, set_sizes, sentinel, palette_size)
    if refine_borders and len(palette_list) > 1:
        set_subset, palette_list = _refine_borders(
            set_rows, set_sizes, sentinel, palette_size, set_subset, palette_list, face_set, face_starts, corner_verts
        )
    return set_subset[face_set].astype(np.int32), palette_list


def _export_layout(
    face_starts: np.ndarray,
    corner_verts: np.ndarray,
    influences: Influences,
    face_subset: np.ndarray,
    subset_count: int,
    rows: np.ndarray,
    fit: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Influences]:
    """Step 5: one exported vertex per (subset, vertex, weight variant).

    Variant 0 is the vertex's own weights; 1.. one per distinct kept-slot mask
    of a fitted face's corner.
    face_subset : (F,) int32, each face's subset; rows : (F, M) int32 and
    fit : (n,) int64 from `_face_bone_sets`
    returns : subset_vertex_starts (S + 1,) int64; subset_vertices (E,) int32;
              corner_subset_vertex (C,) int32; the exported vertices' (E, K) influences
    """
    idx, w = influences.bone_indices, influences.weights
    face_count = face_starts.size - 1
    corner_subset = face_subset[np.repeat(np.arange(face_count), np.diff(face_starts))].astype(np.int64)
    vertex_count = influences.vertex_count
    variant_rank = np.zeros(corner_verts.size, np.int64)
    variants = 1
    if fit.size:
        fit_corners, fit_idx, fit_w, fit_mask = _restrict_corners(fit, rows[fit], face_starts, corner_verts, influences)
        # Ranked on the fitted corners only: a sort of millions of equal zeros is slow.
        masks, mask_rank = np.unique(fit_mask, return_inverse=True)
        has_zero = masks.size and masks[0] == 0
        variant_rank[fit_corners] = mask_rank.ravel() + (0 if has_zero else 1)
        variants = masks.size + (0 if has_zero else 1)
    if subset_count * max(vertex_count, 1) * variants >= 2**62:
        raise InvalidRigError(
            f"{subset_count} subsets x {vertex_count} vertices x {variants} weight variants is too large to index."
        )
    key = (corner_subset * vertex_count + corner_verts) * variants + variant_rank
    exported, first_corner, corner_exported = np.unique(key, return_index=True, return_inverse=True)
    subset_vertices = ((exported // variants) % max(vertex_count, 1)).astype(np.int32)
    exported_subset = exported // variants // max(vertex_count, 1)
    starts = np.searchsorted(exported_subset, np.arange(subset_count + 1)).astype(np.int64)
    if fit.size:
        corner_idx = idx[corner_verts]
        corner_w = w[corner_verts]
        corner_idx[fit_corners] = fit_idx
        corner_w[fit_corners] = fit_w
        vertex_influences = Influences(
            np.ascontiguousarray(corner_idx[first_corner]), np.ascontiguousarray(corner_w[first_corner])
        )
    else:
        vertex_influences = Influences(idx[subset_vertices], w[subset_vertices])
    return starts, subset_vertices, corner_exported.ravel().astype(np.int32), vertex_influences


def skin_by_subset(
    positions: np.ndarray,
    influences: Influences,
    deform_matrices: np.ndarray,
    partition: PalettePartition,
) -> np.ndarray:
    """Skin each subset on its own, with palette-local indices, as the hardware would.

    positions       : (V, 3) float32 rest positions of the mesh vertices
    influences      : (V, K) the mesh's influences (global bone ids); only its
                      vertex count is checked, the blend uses the partition's
                      ``vertex_influences`` (identical unless faces were fitted)
    deform_matrices : (B, 3, 4) or (B, 4, 4) float, deform matrix of each global bone
    partition       : from `partition_palette` on the same mesh
    returns         : (N, 3) float32, each exported vertex's skinned position;
                      ``result[partition.corner_subset_vertex]`` gives corners
    """
    p = np.asarray(positions)
    if p.shape != (influences.vertex_count, 3):
        raise ValueError(f"positions must be ({influences.vertex_count}, 3), got {p.shape}.")
    mats = np.asarray(deform_matrices)
    out = np.empty((partition.exported_vertex_count, 3), np.float32)
    for s, pal in enumerate(partition.palettes):
        lo, hi = int(partition.subset_vertex_starts[s]), int(partition.subset_vertex_starts[s + 1])
        verts = partition.subset_vertices[lo:hi]
        # Only this draw call's palette is uploaded: matrices indexed by slot.
        out[lo:hi] = skin_linear(p[verts], partition.local_influences(s), mats[pal])
    return out


class FittingErrorMeter:
    """Fit Faces' error, frame by frame: the fitted against the unfitted linear blend of the exported vertices.

    influences : (V, K) the mesh's influences, slots by weight (what the partition was built from)
    partition  : the partition whose ``vertex_influences`` may be fitted
    diagonal   : float >= 0, what relative errors divide by (the mesh's bounding diagonal)

    Only the exported vertices whose influences fitting changed are blended.
    Feed each frame with `add`; `result` gives the `FittingError`.
    """

    def __init__(self, influences: Influences, partition: PalettePartition, diagonal: float):
        original_idx = influences.bone_indices[partition.subset_vertices]
        original_w = influences.weights[partition.subset_vertices]
        fitted = partition.vertex_influences
        changed = np.flatnonzero(
            (fitted.bone_indices != original_idx).any(axis=1) | (fitted.weights != original_w).any(axis=1)
        )
        self.partition = partition
        self.diagonal = float(diagonal)
        self.changed_count = int(changed.size)
        # (N_changed,) int32: the mesh vertex of each changed exported vertex.
        self.vertices = partition.subset_vertices[changed]
        self._before = Influences(original_idx[changed], original_w[changed])
        self._after = Influences(fitted.bone_indices[changed], fitted.weights[changed])
        self._worst: tuple[float, int | None, int | None] = (0.0, None, None)

    def add(self, frame: int, positions: np.ndarray, deform_matrices: np.ndarray, mask: np.ndarray | None) -> None:
        """One frame.

        positions       : (V, 3) float32, the modifier's input coordinates of every mesh vertex
        deform_matrices : (B, 4, 4) float64, each bone's deform matrix in the space of ``positions``
        mask            : (V,) float32 or None, the modifier's vertex group weight of every mesh vertex
        """
        if self.changed_count == 0:
            return
        p = positions[self.vertices]
        m = mask[self.vertices] if mask is not None else None
        d = np.linalg.norm(
            skin_linear(p, self._after, deform_matrices, m).astype(np.float64)
            - skin_linear(p, self._before, deform_matrices, m),
            axis=1,
        )
        i = int(np.argmax(d))  # the first NaN, if any: an infinite error, never a perfect fit
        value = float(d[i]) if not np.isnan(d[i]) else math.inf
        if self._worst[1] is None or value > self._worst[0]:
            self._worst = (value, int(frame), int(self.vertices[i]))

    def result(self, frames: Sequence[int]) -> FittingError:
        """frames : the frames fed to `add`, in order (the report gives the first and last)."""
        value, frame, vertex = self._worst
        return FittingError(
            fitted_faces=int(self.partition.fitted_faces.size),
            fitted_face_ids=tuple(self.partition.fitted_faces[:100].tolist()),
            changed_exported_vertices=self.changed_count,
            frames=(int(frames[0]), int(frames[-1])) if len(frames) else (),
            max_error=value,
            diagonal=self.diagonal,
            worst_frame=frame,
            worst_vertex=vertex,
        )


@dataclass(frozen=True)
class FittingError:
    """Fit Faces' displacement error over the frames (`FittingErrorMeter`).

    fitted_face_ids : the first 100 fitted faces
    frames          : (first, last) frame measured, () without frames
    max_error       : the worst displacement (inf when a position was NaN); 0 when nothing changed
    worst_frame, worst_vertex : where the max is, None when nothing changed
    """

    fitted_faces: int
    fitted_face_ids: tuple[int, ...]
    changed_exported_vertices: int
    frames: tuple[int, ...]
    max_error: float
    diagonal: float
    worst_frame: int | None
    worst_vertex: int | None

    def to_dict(self) -> dict:
        """Strict-JSON values: a non-finite error becomes None, and relative_error_undefined says why."""
        relative, undefined = relative_error(self.max_error, self.diagonal)
        return {
            "fitted_faces": self.fitted_faces,
            "fitted_face_ids": list(self.fitted_face_ids),
            "changed_exported_vertices": self.changed_exported_vertices,
            "frames": list(self.frames),
            "max_error": finite_or_none(self.max_error),
            "max_error_relative": relative,
            "relative_error_undefined": undefined,
            "worst_frame": self.worst_frame,
            "worst_vertex": self.worst_vertex,
            "blend": "linear (the fixed-function hardware blend), the modifier's vertex group applied",
        }


# Hue steps of the golden ratio's conjugate (1 / phi): each new subset's hue lands in
# the largest gap left by the earlier ones, so neighbours in index differ for any count.
GOLDEN_RATIO_CONJUGATE = 0.618033988749895
# Saturation and value of every subset colour: light enough to show shading, saturated enough to tell apart.
SUBSET_SATURATION = 0.65
SUBSET_VALUE = 0.95


def subset_colors(face_subset: np.ndarray, face_starts: np.ndarray) -> np.ndarray:
    """One colour per subset, flat over each face's corners.

    face_subset : (F,) int, subset of each face
    face_starts : (F + 1,) int, face f's corners are ``face_starts[f]:face_starts[f + 1]``
    returns     : (C, 4) float32 linear RGBA per corner; subset s has hue
                  ``s * GOLDEN_RATIO_CONJUGATE mod 1`` at `SUBSET_SATURATION` and `SUBSET_VALUE`
    """
    subsets = int(face_subset.max(initial=-1)) + 1
    hue = (np.arange(subsets) * GOLDEN_RATIO_CONJUGATE) % 1.0
    # HSV to RGB, vectorized over subsets.
    k = (np.array([5.0, 3.0, 1.0])[None, :] + hue[:, None] * 6.0) % 6.0
    rgb = SUBSET_VALUE - SUBSET_VALUE * SUBSET_SATURATION * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    palette = np.concatenate([rgb, np.ones((subsets, 1))], axis=1).astype(np.float32)
    corner_subset = np.repeat(face_subset, np.diff(face_starts))
    return palette[corner_subset] if subsets else np.zeros((0, 4), np.float32)


@dataclass(frozen=True, eq=False)
class PaletteReport:
    """What `vblend.build_palette` found, for its message and the JSON report.

    bones        : the skeleton's bone names, by global bone id
    vertex_count : the mesh's vertices
    shared_with  : the other objects using the mesh (linked duplicates): they get the subsets too
    written      : what the operator writes where (names of the attribute, property and colours)
    """

    object_name: str
    mesh_name: str
    modifier: str
    armature: str | None
    profile: HardwareProfile
    blend_normals: bool
    palette_size: int
    fit_faces: bool
    bones: tuple[str, ...]
    partition: PalettePartition
    vertex_count: int
    fitting: FittingError
    shared_with: tuple[str, ...]
    written: dict

    def subsets(self) -> list[dict]:
        """Per subset: its faces, exported vertices, fill, palette (names and ids) and the bone -> slot remap."""
        part = self.partition
        face_counts = np.bincount(part.face_subset, minlength=part.subset_count)
        found = []
        for s, pal in enumerate(part.palettes):
            ids = pal.tolist()
            found.append(
                {
                    "index": s,
                    "faces": int(face_counts[s]),
                    "vertices": int(part.subset_vertex_starts[s + 1] - part.subset_vertex_starts[s]),
                    "fill": int(pal.size),
                    "palette": [self.bones[b] for b in ids],
                    "palette_bone_ids": ids,
                    "remap": {self.bones[b]: slot for slot, b in enumerate(ids)},
                }
            )
        return found

    def to_dict(self) -> dict:
        """Plain JSON-ready values (strict JSON: no NaN or Infinity)."""
        part, profile = self.partition, self.profile
        return {
            "object": self.object_name,
            "mesh": self.mesh_name,
            "modifier": self.modifier,
            "armature": self.armature,
            "profile": {
                "id": profile.id,
                "label": profile.label,
                "source": profile.source,
                "indexed": profile.indexed,
                "max_influences": profile.max_influences,
                "normals_halve_palette": profile.normals_halve_palette,
            },
            "blend_normals": bool(self.blend_normals),
            "palette_size": self.palette_size,
            "fit_faces": bool(self.fit_faces),
            "bones": list(self.bones),
            "face_count": int(part.face_subset.size),
            "vertex_count": self.vertex_count,
            "used_vertices": part.used_vertex_count,
            "exported_vertices": part.exported_vertex_count,
            "duplicated_vertices": part.duplicated_vertices,
            "subset_count": part.subset_count,
            "max_fill": part.max_fill,
            "mean_fill": part.mean_fill,
            "subsets": self.subsets(),
            "fitting": self.fitting.to_dict(),
            "shared_with": list(self.shared_with),
            "written": dict(self.written),
        }
