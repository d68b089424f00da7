"""`resolve_profile`: the profile the user's settings name (the panel's, the operator's and the CLI's)."""

import pytest

from vblend_addon.errors import InvalidRigError
from vblend_addon.profiles import CUSTOM_ID, custom_profile, get_profile, resolve_profile


def test_a_fixed_profile_with_nothing_given_is_itself():
    assert resolve_profile("D3D_INDEXED_58", 0, 0) == get_profile("D3D_INDEXED_58")


def test_a_fixed_profile_takes_its_own_influence_count():
    assert resolve_profile("D3D8_NONINDEXED_3", 0, 3) == get_profile("D3D8_NONINDEXED_3")


def test_custom_takes_the_users_size_and_influences():
    assert resolve_profile(CUSTOM_ID, 12, 2) == custom_profile(12, 2)
    assert resolve_profile(CUSTOM_ID, 12, 0) == custom_profile(12, 4)  # 0: not given


@pytest.mark.parametrize("size", [0, -1])
def test_custom_without_a_size_is_refused(size):
    with pytest.raises(InvalidRigError, match=r"Profile CUSTOM needs a palette size \(1\.\.256\)"):
        resolve_profile(CUSTOM_ID, size, 4)


def test_custom_with_a_size_out_of_range_is_refused():
    with pytest.raises(InvalidRigError, match="outside 1..256"):
        resolve_profile(CUSTOM_ID, 257, 4)


def test_a_fixed_profile_refuses_a_palette_size():
    with pytest.raises(InvalidRigError, match="fixed palette of 58; use CUSTOM"):
        resolve_profile("D3D_INDEXED_58", 58, 0)


def test_a_fixed_profile_refuses_another_influence_count():
    with pytest.raises(InvalidRigError, match="Profile VS_1_1 blends 4 influences per vertex; use CUSTOM for 2"):
        resolve_profile("VS_1_1", 0, 2)


def test_an_unknown_profile_is_refused_naming_the_known_ones():
    with pytest.raises(InvalidRigError, match="unknown hardware profile 'D3D12'.*D3D_INDEXED_58"):
        resolve_profile("D3D12", 0, 0)
