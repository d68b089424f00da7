"""Every name vblend writes on a mesh or an object, in one place.

Attributes, custom properties, shape keys and the temporary names vblend
uses while it reads: every other module imports them from here, so a name
is spelled once. The user sees these names in the Properties editor and in
exported files; changing one changes what older .blend files are read as.
"""

from __future__ import annotations

import re

__all__ = [
    "BACKUP_EDITED",
    "BACKUP_GROUPS",
    "BACKUP_GROUP_ATTR",
    "BACKUP_VERTICES",
    "BACKUP_WEIGHT_ATTR",
    "BACKUP_WRITTEN",
    "BAKED_ARMATURES_PROPERTY",
    "BAKED_BASIS_PROPERTY",
    "BAKED_BONES_PROPERTY",
    "BAKED_VERTICES_PROPERTY",
    "BAKED_MOVED_BY_PROPERTY",
    "BAKED_PREFIX",
    "BAKED_REST_ATTRIBUTE",
    "BAKED_WEIGHTS_PROPERTY",
    "CAPPING_HEATMAP",
    "LIMIT_PROPERTIES",
    "PALETTES_PROPERTY",
    "PICTURE_DATABLOCK",
    "PALETTE_FIT_FACES_PROPERTY",
    "PALETTE_INFLUENCES_PROPERTY",
    "PALETTE_PROFILE_PROPERTY",
    "PALETTE_PROPERTIES",
    "PALETTE_SIZE_PROPERTY",
    "PALETTE_SOURCE_PROPERTY",
    "READ_RENAME_PREFIX",
    "REFERENCE_KEY",
    "STAGING_PREFIX",
    "STREAM_BONES",
    "STREAM_INDICES",
    "STREAM_MAX_INFLUENCES",
    "STREAM_SOURCE",
    "STREAM_WEIGHTS",
    "SUBSET_ATTRIBUTE",
    "SUBSET_COLOR_ATTRIBUTE",
    "TEMP_PREFIX",
    "GROUP_REWRITE_NAME",
    "GROUP_SORT_PREFIX",
    "VERIFY_HEATMAP",
    "baked_frame",
    "baked_key_name",
    "is_baked_key_name",
]

# Limit Influences (influences.py): the D3D blend stream.
STREAM_INDICES = "vblend_blend_indices"  # POINT INT: 4 packed bone indices
STREAM_WEIGHTS = "vblend_blend_weights"  # POINT FLOAT_VECTOR: the K - 1 explicit weights
STREAM_BONES = "vblend_blend_bones"  # custom property: the bone name of each index
STREAM_MAX_INFLUENCES = "vblend_blend_max_influences"
# Fingerprint of the capped weights and faces the stream describes (vblend_addon.provenance).
STREAM_SOURCE = "vblend_blend_source"

# Limit Influences: the original weights, for Restore Influences.
BACKUP_GROUPS = "vblend_backup_groups"  # custom property: the group names
BACKUP_GROUP_ATTR = ".vblend_backup_group_{}"  # hidden POINT INT attribute per slot
BACKUP_WEIGHT_ATTR = ".vblend_backup_weight_{}"  # hidden POINT FLOAT attribute per slot
# Fingerprint of what Limit last wrote into each backed-up group, in BACKUP_GROUPS order.
BACKUP_WRITTEN = "vblend_backup_written"
# Backed-up groups found edited when a later Limit ran (Restore warns about them).
BACKUP_EDITED = "vblend_backup_edited"
# The vertex count when Limit wrote the fingerprints (they only compare on the same vertices).
BACKUP_VERTICES = "vblend_backup_vertex_count"
# The backup's custom properties (without BACKUP_GROUPS the hidden attributes are unused).
BACKUP_PROPERTIES = (BACKUP_GROUPS, BACKUP_WRITTEN, BACKUP_EDITED, BACKUP_VERTICES)
# Custom properties limit_influences writes (restore_influences removes them).
LIMIT_PROPERTIES = (*BACKUP_PROPERTIES, STREAM_BONES, STREAM_MAX_INFLUENCES, STREAM_SOURCE)

# Build Palette (palette.py).
SUBSET_ATTRIBUTE = "vblend_subset"  # FACE INT: the subset (draw call) of each face
SUBSET_COLOR_ATTRIBUTE = "vblend_subset_color"  # CORNER BYTE_COLOR, with Show Colors
PALETTES_PROPERTY = "vblend_palettes"  # one list of bone names per subset, in slot order
PALETTE_PROFILE_PROPERTY = "vblend_palette_profile"
PALETTE_SIZE_PROPERTY = "vblend_palette_size"
PALETTE_INFLUENCES_PROPERTY = "vblend_palette_max_influences"
PALETTE_FIT_FACES_PROPERTY = "vblend_palette_fit_faces"
# Fingerprint of the weights and faces the subsets were built from (vblend_addon.provenance).
PALETTE_SOURCE_PROPERTY = "vblend_palette_source"
PALETTE_PROPERTIES = (
    PALETTES_PROPERTY,
    PALETTE_PROFILE_PROPERTY,
    PALETTE_SIZE_PROPERTY,
    PALETTE_INFLUENCES_PROPERTY,
    PALETTE_FIT_FACES_PROPERTY,
    PALETTE_SOURCE_PROPERTY,
)

# Heatmaps (POINT FLOAT_COLOR attributes).
CAPPING_HEATMAP = "vblend_capping_error"
VERIFY_HEATMAP = "vblend_verify_error"

# Bake Shape Keys (bake.py): one key per frame, staged under a hidden name until every frame is read.
BAKED_PREFIX = "vblend_"
REFERENCE_KEY = "Basis"  # the reference key the bake adds to a mesh without shape keys (Blender's own name)
STAGING_PREFIX = ".vblend_staging_"
# Custom property of the mesh's Key: the names of the keys the latest bake wrote (the others are the user's).
BAKED_KEYS_PROPERTY = "vblend_baked_keys"
# Custom properties of the Key: what the latest bake's frames were deformed from (bake.py's BakeRecord),
# so that the export can refuse frames the mesh no longer matches (a Limit after the bake).
BAKED_ARMATURES_PROPERTY = "vblend_baked_armatures"  # the armatures that deformed the frames, in stack order
BAKED_WEIGHTS_PROPERTY = "vblend_baked_weights"  # per armature, the fingerprint of its weights and the faces
BAKED_BASIS_PROPERTY = "vblend_baked_basis"  # SHA-256 of the Basis positions
BAKED_MOVED_BY_PROPERTY = "vblend_baked_moved_by"  # what moved vertices before the armature ("modifier 'X'")
BAKED_VERTICES_PROPERTY = "vblend_baked_vertices"  # the mesh's vertex count at the bake
BAKED_BONES_PROPERTY = "vblend_baked_bones"  # SHA-256 of the deform bones' matrices on each baked frame
# POINT FLOAT_VECTOR: the armature's input when the bake found it the same on every frame and something moved it.
BAKED_REST_ATTRIBUTE = ".vblend_baked_rest"
_BAKED_NAME = re.compile(rf"^{BAKED_PREFIX}(-?\d+)$")

# Temporary names while reading (bridge.py): objects, node groups, modifiers, groups and attributes.
TEMP_PREFIX = ".vblend_tmp"
# The group (and float attribute) a vertex-group rewrite converts through, and the names it sorts groups by.
GROUP_REWRITE_NAME = TEMP_PREFIX + "_group"
GROUP_SORT_PREFIX = TEMP_PREFIX + "_sort_"
# The scene, mesh copy, camera, world and material `demo.render_pictures` makes and removes again.
PICTURE_DATABLOCK = ".vblend_picture"
# A vertex group renamed for the read because an attribute has its name.
READ_RENAME_PREFIX = "vblend_read_"


def baked_key_name(frame: int) -> str:
    """``vblend_0001`` for frame 1: the frame zero-padded to 4 digits."""
    return f"{BAKED_PREFIX}{frame:04d}"


def baked_frame(name: str) -> int | None:
    """The frame a baked key's name encodes, or None for any other key."""
    match = _BAKED_NAME.match(name)
    if match is None:
        return None
    frame = int(match.group(1))
    # Only the exact spelling vblend writes (vblend_0001, vblend_-001, vblend_12345).
    return frame if baked_key_name(frame) == name else None


def is_baked_key_name(name: str) -> bool:
    """A ``vblend_<frame>`` key written by vblend.bake_shape_keys."""
    return baked_frame(name) is not None
