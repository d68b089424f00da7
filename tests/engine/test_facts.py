"""The panel's weight facts and subsets per profile, from arrays (vblend_addon.facts)."""

import numpy as np

from vblend_addon.facts import TOO_BIG_FACES, subsets_per_profile, weight_facts
from vblend_addon.influences import influences_from_dense
from vblend_addon.palette import face_bone_counts, partition_palette
from vblend_addon.profiles import CUSTOM_ID, effective_palette_size, list_profiles


def test_weight_facts_counts():
    weights = np.array(
        [
            [0.5, 0.5, 0.0],  # normalized, 2 influences
            [0.2, 0.2, 0.2],  # unnormalized, 3
            [0.0, 0.0, 0.0],  # no weight: undeformed
            [0.00005, 0.0, 0.0],  # total below 1e-4: undeformed and unnormalized
            [np.nan, 1.0, 0.0],  # invalid
            [-0.5, 1.5, 0.0],  # invalid
            [3.4e38, 0.0, 0.0],  # invalid: above MAX_WEIGHT (Blender's float32 blend overflows)
            [1e30, 0.0, 0.0],  # large but usable: unnormalized
        ],
        np.float32,
    )
    histogram, unnormalized, undeformed, invalid = weight_facts(weights)
    assert histogram == (1, 3, 3, 1)
    assert (unnormalized, undeformed, invalid) == (3, 2, 3)
    assert weight_facts(np.zeros((0, 2), np.float32))[0] == (0,)


def test_subsets_per_profile_names_every_fixed_profile():
    # A strip of quads along 10 bones, each corner vertex weighted to its two nearest bones.
    bones, segments = 10, 40
    x = np.repeat(np.linspace(0.0, bones, segments + 1), 2)
    weights = np.maximum(0.0, 1.0 - np.abs(x[:, None] - (np.arange(bones) + 0.5)) / 1.2).astype(np.float32)
    a = 2 * np.arange(segments)
    corner_verts = np.stack([a, a + 2, a + 3, a + 1], axis=1).ravel().astype(np.int32)
    face_starts = np.arange(0, corner_verts.size + 1, 4, dtype=np.int64)
    found = dict(subsets_per_profile(face_starts, corner_verts, weights))
    fixed = [p for p in list_profiles() if p.id != CUSTOM_ID]
    assert list(found) == [p.id for p in fixed]
    influences = influences_from_dense(weights)
    widest = int(face_bone_counts(face_starts, corner_verts, influences).max())
    assert found[fixed[0].id] == TOO_BIG_FACES  # a 2-matrix palette: some quads blend more bones
    for profile in fixed:
        size = effective_palette_size(profile, blend_normals=False)
        if size < widest:
            assert found[profile.id] == TOO_BIG_FACES
        else:
            expected = partition_palette(face_starts, corner_verts, influences, size, bone_count=bones)
            assert found[profile.id] == expected.subset_count
