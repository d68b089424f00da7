"""Hardware profiles: the table's numbers and the palette-size rule."""

import dataclasses

import pytest

from vblend_addon.errors import InvalidRigError
from vblend_addon.profiles import (
    CUSTOM_ID,
    REGISTERS_PER_MATRIX,
    HardwareProfile,
    custom_profile,
    effective_palette_size,
    get_profile,
    list_profiles,
)


def test_ids_are_unique_and_every_row_cites_a_source():
    ids = [p.id for p in list_profiles()]
    assert len(ids) == len(set(ids))
    assert all(p.source and p.label for p in list_profiles())


@pytest.mark.parametrize(
    ("profile_id", "palette", "influences", "indexed"),
    [
        ("D3D8_NONINDEXED_2", 2, 2, False),
        ("D3D8_NONINDEXED_3", 3, 3, False),
        ("D3D8_NONINDEXED_4", 4, 4, False),
        ("D3D_INDEXED_58", 58, 4, True),
        ("D3D_INDEXED_SOFTWARE_256", 256, 4, True),
        ("VS_1_1", 29, 4, True),
        ("VS_2_0", 82, 4, True),
        ("GLES2_WEBGL1", 39, 4, True),
    ],
)
def test_table_numbers(profile_id, palette, influences, indexed):
    p = get_profile(profile_id)
    assert (p.palette_size, p.max_influences, p.indexed) == (palette, influences, indexed)
    assert effective_palette_size(p, blend_normals=False) == palette


@pytest.mark.parametrize(("profile_id", "registers"), [("VS_1_1", 96), ("VS_2_0", 256), ("GLES2_WEBGL1", 128)])
def test_shader_palettes_come_from_registers(profile_id, registers):
    p = get_profile(profile_id)
    assert p.constant_registers == registers
    assert p.reserved_registers is not None and p.reserved_registers > 0
    assert p.palette_size * REGISTERS_PER_MATRIX + p.reserved_registers <= registers


def test_blended_normals_halve_only_the_fixed_function_indexed_palette():
    assert effective_palette_size(get_profile("D3D_INDEXED_58"), blend_normals=True) == 29
    assert effective_palette_size(get_profile("VS_1_1"), blend_normals=True) == 29
    assert effective_palette_size(get_profile("D3D8_NONINDEXED_4"), blend_normals=True) == 4


def test_custom_needs_a_size_and_others_refuse_one():
    custom = get_profile(CUSTOM_ID)
    with pytest.raises(InvalidRigError, match="needs a palette size"):
        effective_palette_size(custom, blend_normals=False)
    assert effective_palette_size(custom, blend_normals=False, custom_size=40) == 40
    with pytest.raises(InvalidRigError, match="outside"):
        effective_palette_size(custom, blend_normals=False, custom_size=0)
    with pytest.raises(InvalidRigError, match="fixed palette"):
        effective_palette_size(get_profile("VS_2_0"), blend_normals=False, custom_size=40)


def test_custom_profile_carries_the_users_numbers():
    p = custom_profile(40, max_influences=3, normals_halve_palette=True)
    assert p.id == CUSTOM_ID and p.max_influences == 3
    assert effective_palette_size(p, blend_normals=True) == 20
    with pytest.raises(InvalidRigError):
        custom_profile(300)


def test_unknown_id_names_the_known_ones():
    with pytest.raises(InvalidRigError, match="D3D_INDEXED_58"):
        get_profile("NOPE")


def test_profiles_are_frozen_and_validated():
    p = get_profile("VS_1_1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.palette_size = 3
    with pytest.raises(ValueError, match="hold"):
        dataclasses.replace(p, palette_size=30)
    with pytest.raises(ValueError, match="exceed"):
        HardwareProfile("X", "x", 2, 3, False, False, "test")
    with pytest.raises(ValueError, match="only CUSTOM"):
        HardwareProfile("X", "x", None, 4, False, True, "test")
