"""Hardware profiles: how many bone matrices one draw call can use.

The numbers are data, one `HardwareProfile` per row of `PROFILES`, each with
the source it comes from (see ../shared/REFERENCE.md, "Hardware numbers").

Three kinds of limit:

* Direct3D 8 non-indexed vertex blending: 2 to 4 world matrices per draw call
  (D3DTS_WORLD..WORLD3), so the palette *is* the per-vertex matrix count.
* Indexed vertex blending (D3DRS_INDEXEDVERTEXBLENDENABLE): a palette of
  MaxVertexBlendMatrixIndex + 1 matrices, at most 256, halved when normals are
  blended (the DirectX 9 SDK SkinnedMesh sample does so).
* Shader skinning: the palette lives in vertex shader constant registers. A
  4x3 matrix takes 3 registers; some registers hold other shader inputs.

Registers reserved for shader profiles (`SHADER_RESERVED_REGISTERS` = 9):
4 for the view-projection matrix, 4 for lighting (light direction, light
diffuse colour, ambient colour, material diffuse colour) and 1 for shader
constants (0, 0.5, 1 and the UBYTE4 index scale). A shader needing more
uniforms should use the CUSTOM profile.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .errors import InvalidRigError

__all__ = [
    "HardwareProfile",
    "PROFILES",
    "CUSTOM_ID",
    "REGISTERS_PER_MATRIX",
    "SHADER_RESERVED_REGISTERS",
    "MAX_INDEXED_PALETTE",
    "list_profiles",
    "get_profile",
    "effective_palette_size",
    "custom_profile",
    "resolve_profile",
]

CUSTOM_ID = "CUSTOM"
# A 4x3 affine matrix in float4 constant registers.
REGISTERS_PER_MATRIX = 3
SHADER_RESERVED_REGISTERS = 9
# D3D indexes the palette with a UBYTE4 component.
MAX_INDEXED_PALETTE = 256


@dataclass(frozen=True)
class HardwareProfile:
    """One target's skinning limits.

    id                    : stable identifier (UI enum item, report key)
    label                 : human-readable name
    palette_size          : bone matrices per draw call; None only for CUSTOM,
                            whose size the user gives
    max_influences        : bone influences per vertex the target blends
    normals_halve_palette : blending normals too halves the palette
    indexed               : vertices carry palette indices (False: every vertex
                            of a draw call uses the same matrices, in order)
    source                : where the numbers come from
    constant_registers    : shader profiles only: float4 constant registers
    reserved_registers    : shader profiles only: registers kept for non-bone
                            inputs; palette_size = (constant - reserved) // 3
    """

    id: str
    label: str
    palette_size: int | None
    max_influences: int
    normals_halve_palette: bool
    indexed: bool
    source: str
    constant_registers: int | None = None
    reserved_registers: int | None = None

    def __post_init__(self) -> None:
        if not self.id or not self.label or not self.source:
            raise ValueError(f"profile {self.id!r} needs an id, a label and a source.")
        if self.palette_size is None:
            if self.id != CUSTOM_ID:
                raise ValueError(f"profile {self.id!r}: only {CUSTOM_ID} may leave the palette size open.")
        elif not 1 <= self.palette_size <= MAX_INDEXED_PALETTE:
            raise ValueError(
                f"profile {self.id!r}: palette size {self.palette_size} is outside 1..{MAX_INDEXED_PALETTE}."
            )
        if self.max_influences < 1:
            raise ValueError(f"profile {self.id!r}: max influences must be at least 1, got {self.max_influences}.")
        if not self.indexed and self.palette_size is not None and self.max_influences > self.palette_size:
            # Non-indexed: a vertex can only use the draw call's matrices.
            raise ValueError(
                f"profile {self.id!r}: {self.max_influences} influences exceed the {self.palette_size} matrices."
            )
        shader = (self.constant_registers, self.reserved_registers)
        if (shader[0] is None) != (shader[1] is None):
            raise ValueError(f"profile {self.id!r}: give both constant and reserved registers, or neither.")
        if self.constant_registers is not None:
            expected = (self.constant_registers - self.reserved_registers) // REGISTERS_PER_MATRIX
            if self.palette_size != expected:
                raise ValueError(
                    f"profile {self.id!r}: {self.constant_registers} registers minus {self.reserved_registers} "
                    f"reserved hold {expected} matrices, not {self.palette_size}."
                )


def _shader_palette(registers: int) -> int:
    return (registers - SHADER_RESERVED_REGISTERS) // REGISTERS_PER_MATRIX


_D3D8_FIXED = (
    "Direct3D 8 fixed-function vertex blending: D3DTS_WORLD..WORLD3, D3DFVF_XYZB1..B5, caps MaxVertexBlendMatrices"
)
_D3D_INDEXED = (
    "D3DRS_INDEXEDVERTEXBLENDENABLE: palette of MaxVertexBlendMatrixIndex + 1 (at most 256), "
    "halved when normals are blended (DirectX 9 SDK SkinnedMesh sample)"
)

PROFILES: tuple[HardwareProfile, ...] = (
    HardwareProfile("D3D8_NONINDEXED_2", "D3D8 non-indexed, 2 matrices", 2, 2, False, False, _D3D8_FIXED),
    HardwareProfile("D3D8_NONINDEXED_3", "D3D8 non-indexed, 3 matrices", 3, 3, False, False, _D3D8_FIXED),
    HardwareProfile("D3D8_NONINDEXED_4", "D3D8 non-indexed, 4 matrices", 4, 4, False, False, _D3D8_FIXED),
    HardwareProfile(
        "D3D_INDEXED_58",
        "D3D8/9 indexed, 58 matrices (Radeon 8500)",
        58,
        4,
        True,
        True,
        _D3D_INDEXED + "; the seed tutorial's Radeon 8500 exposed slots 0-57",
    ),
    HardwareProfile(
        "D3D_INDEXED_SOFTWARE_256",
        "D3D8/9 indexed, software vertex processing, 256 matrices",
        256,
        4,
        False,
        True,
        "software vertex processing gives the full 256-entry palette (REFERENCE.md; dxvk#3461 reports 255 "
        "MaxVertexBlendMatrixIndex in software)",
    ),
    HardwareProfile(
        "VS_1_1",
        "Vertex shader 1.1",
        _shader_palette(96),
        4,
        False,
        True,
        "vs_1_1: 96 float4 constant registers, 3 per 4x3 matrix",
        constant_registers=96,
        reserved_registers=SHADER_RESERVED_REGISTERS,
    ),
    HardwareProfile(
        "VS_2_0",
        "Vertex shader 2.0",
        _shader_palette(256),
        4,
        False,
        True,
        "vs_2_0: 256 float4 constant registers, 3 per 4x3 matrix",
        constant_registers=256,
        reserved_registers=SHADER_RESERVED_REGISTERS,
    ),
    HardwareProfile(
        "GLES2_WEBGL1",
        "OpenGL ES 2.0 / WebGL 1",
        _shader_palette(128),
        4,
        False,
        True,
        "GLES2 / WebGL1 guarantee MAX_VERTEX_UNIFORM_VECTORS >= 128; 3 vec4 per 4x3 matrix",
        constant_registers=128,
        reserved_registers=SHADER_RESERVED_REGISTERS,
    ),
    HardwareProfile(
        CUSTOM_ID,
        "Custom",
        None,
        4,
        False,
        True,
        "set by the user: palette size, influences and the normals flag",
    ),
)

_BY_ID = {p.id: p for p in PROFILES}


def list_profiles() -> tuple[HardwareProfile, ...]:
    """All profiles, in display order."""
    return PROFILES


def get_profile(profile_id: str) -> HardwareProfile:
    """The profile with this id; `InvalidRigError` naming the known ids otherwise."""
    try:
        return _BY_ID[profile_id]
    except KeyError:
        raise InvalidRigError(f"unknown hardware profile {profile_id!r}; known: {', '.join(_BY_ID)}.") from None


def custom_profile(palette_size: int, max_influences: int = 4, normals_halve_palette: bool = False) -> HardwareProfile:
    """A CUSTOM profile with the user's numbers filled in."""
    try:
        return replace(
            _BY_ID[CUSTOM_ID],
            palette_size=int(palette_size),
            max_influences=int(max_influences),
            normals_halve_palette=bool(normals_halve_palette),
        )
    except ValueError as exc:
        raise InvalidRigError(f"custom profile: {exc}") from None


def effective_palette_size(profile: HardwareProfile, blend_normals: bool, custom_size: int | None = None) -> int:
    """Bone matrices a draw call may reference under ``profile``.

    custom_size : the user's palette size; required for CUSTOM, refused for
                  the others (their size is the hardware's)
    """
    if profile.palette_size is None:
        if custom_size is None:
            raise InvalidRigError(f"profile {profile.id} needs a palette size.")
        size = int(custom_size)
        if not 1 <= size <= MAX_INDEXED_PALETTE:
            raise InvalidRigError(f"palette size {size} is outside 1..{MAX_INDEXED_PALETTE}.")
    else:
        if custom_size is not None:
            raise InvalidRigError(
                f"profile {profile.id} has a fixed palette of {profile.palette_size}; use {CUSTOM_ID}."
            )
        size = profile.palette_size
    if blend_normals and profile.normals_halve_palette:
        # Fixed-function indexed blending spends a second matrix per bone on normals.
        size = max(size // 2, 1)
    return size


def resolve_profile(profile_id: str, palette_size: int, max_influences: int) -> HardwareProfile:
    """The profile the user's settings name, with the user's numbers for CUSTOM (0 = not given).

    palette_size   : required for CUSTOM (1..256); refused for a fixed profile, whose palette is the hardware's
    max_influences : CUSTOM's influences per vertex (4 when 0); for a fixed profile, refused unless its own
    """
    profile = get_profile(profile_id)
    if profile.id == CUSTOM_ID:
        if palette_size <= 0:
            raise InvalidRigError(f"Profile {CUSTOM_ID} needs a palette size (1..256).")
        return custom_profile(palette_size, max_influences or 4)
    if palette_size:
        # Refused by `effective_palette_size`: a fixed profile's palette is the hardware's.
        effective_palette_size(profile, False, palette_size)
    if max_influences and max_influences != profile.max_influences:
        raise InvalidRigError(
            f"Profile {profile.id} blends {profile.max_influences} influences per vertex; "
            f"use {CUSTOM_ID} for {max_influences}."
        )
    return profile
