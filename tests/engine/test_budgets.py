"""vblend_addon/budgets.py: the morph-target budget of a GLB and the engine limits, on plain counts."""

from __future__ import annotations

import numpy as np
import pytest

from vblend_addon.budgets import LIMITS, PrimitiveCounts, morph_budget, require_max_targets, weighted_at_once
from vblend_addon.errors import InvalidRigError

BOTH = ("NORMAL", "POSITION")


def broken(budget: dict) -> list[str]:
    return [limit["name"] for limit in budget["limits"] if not limit["passed"]]


@pytest.mark.parametrize(
    ("targets", "attributes", "active", "expected"),
    [
        (8, ("POSITION",), None, []),
        (9, ("POSITION",), None, ["gltf_morphed_attributes"]),
        (4, BOTH, None, []),
        (5, BOTH, None, ["gltf_morphed_attributes"]),
        (5, BOTH, 4, []),
        (5, BOTH, 5, ["gltf_morphed_attributes"]),
        (241, BOTH, 2, []),
        (242, BOTH, 2, ["threejs_mobile_targets"]),
        (256, BOTH, 1, ["threejs_mobile_targets"]),
        (257, BOTH, 1, ["threejs_mobile_targets", "gles3_array_layers"]),
        (257, BOTH, None, ["gltf_morphed_attributes", "threejs_mobile_targets", "gles3_array_layers"]),
    ],
)
def test_each_limit_breaks_exactly_past_its_maximum(targets, attributes, active, expected):
    budget = morph_budget([PrimitiveCounts(0, 0, 10, targets, attributes, active)])
    assert broken(budget) == expected
    assert [w.split(":", 1)[0] for w in budget["warnings"]] == expected


def test_glTFs_guarantee_counts_the_targets_weighted_at_once():
    (row,) = morph_budget([PrimitiveCounts(0, 0, 10, 6, BOTH, 2)])["primitives"]
    assert (row["morphed_attributes"], row["active_targets"], row["active_morphed_attributes"]) == (12, 2, 4)
    (warning,) = morph_budget([PrimitiveCounts(0, 0, 10, 6, BOTH, 5)])["warnings"]
    assert warning.startswith("gltf_morphed_attributes: 10 morphed attributes weighted at once on one primitive, over 8")


@pytest.mark.parametrize(
    ("interpolation", "expected"),
    [("STEP", 1), ("LINEAR", 2), ("CUBICSPLINE", 2)],
)
def test_weighted_at_once_of_one_frame_per_key(interpolation, expected):
    keys = np.eye(5, dtype=np.float32)  # key k weights target k alone: vblend's baked-frame animation
    if interpolation == "CUBICSPLINE":
        tangents = np.full_like(keys, 3.0)  # tangents are not weights
        keys = np.stack([tangents, keys, tangents], axis=1).reshape(-1, 5)
    assert weighted_at_once(keys.ravel(), interpolation, 5) == expected


def test_weighted_at_once_counts_every_target_a_key_weights():
    keys = np.array([[0.5, 0.5, 0.0, 0.0], [0.0, 0.2, 0.3, 0.5]], np.float32)
    assert weighted_at_once(keys, "STEP", 4) == 3
    assert weighted_at_once(keys, "LINEAR", 4) == 4
    assert weighted_at_once(np.zeros(0, np.float32), "STEP", 4) == 0


def test_bytes_and_gpu_memory_follow_the_reference_numbers():
    # The character: 34,159 vertices, 838 targets of POSITION only -> 458 MB in three.js (16 B per texel).
    budget = morph_budget([PrimitiveCounts(0, 0, 34159, 838, ("POSITION",))])
    assert budget["gpu_bytes"] == 34159 * 838 * 16
    assert round(budget["gpu_bytes"] / 1e6) == 458
    assert budget["morph_bytes"] == 34159 * 838 * 12
    two = morph_budget([PrimitiveCounts(0, 0, 100, 3, BOTH), PrimitiveCounts(0, 1, 50, 3, BOTH)])
    assert two["gpu_bytes"] == (100 + 50) * 3 * 2 * 16
    assert two["morph_targets"] == 3
    assert [row["morphed_attributes"] for row in two["primitives"]] == [6, 6]


def test_the_warning_names_the_limit_the_value_and_its_source():
    (warning,) = morph_budget([PrimitiveCounts(0, 0, 1, 242, ("POSITION",))])["warnings"][1:]
    assert warning.startswith("threejs_mobile_targets: 242 targets on one primitive, over 241")
    assert "three.js #24545" in warning


def test_limits_are_data_with_sources():
    assert {limit.name: limit.maximum for limit in LIMITS} == {
        "gltf_morphed_attributes": 8, "threejs_mobile_targets": 241, "gles3_array_layers": 256,
    }
    assert all(limit.source for limit in LIMITS)


def test_no_mesh_breaks_nothing():
    budget = morph_budget([])
    assert budget["morph_targets"] == 0 and budget["warnings"] == [] and all(limit["passed"] for limit in budget["limits"])


def test_max_targets_refuses_past_the_maximum_only():
    require_max_targets("Tube", 10, 10)
    require_max_targets("Tube", 10_000, 0)  # 0: no maximum
    with pytest.raises(InvalidRigError, match=r"'Tube'.*11 morph targets, more than --max-targets 10"):
        require_max_targets("Tube", 11, 10)


def test_clip_ranges_hold_every_frame_once_in_order():
    from vblend_addon.budgets import clip_ranges

    assert clip_ranges(list(range(1, 11)), 4) == [(1, 4), (5, 8), (9, 10)]
    assert clip_ranges([0, 2, 4, 6], 2) == [(0, 2), (4, 6)]  # a frame step: ranges of the baked frames
    assert clip_ranges([3, 1, 2], 0) == [(1, 3)]  # 0: one clip
    assert clip_ranges([1, 2], 5) == [(1, 2)]
    assert clip_ranges([], 4) == []
