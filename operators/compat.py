"""Every difference between the Blender versions vblend supports (4.2 LTS to 5.x), in one place.

Each function detects the feature it needs (``hasattr`` on the API, the
operator's RNA properties), not a version number, and says which versions
differ and how. The rest of vblend calls these and never checks a version.

Measured with the PyPI wheels bpy 4.2.23, 4.5.18, 5.0.1 and 5.2.3:

- Actions: 4.4 brought layered, slotted actions (``Action.slots``,
  ``AnimData.action_slot``, channelbags holding the F-Curves); 4.2 and 4.3
  have only the legacy ``Action.fcurves``, and 5.0 removed it.
  ``bpy_extras.anim_utils.action_ensure_channelbag_for_slot`` exists from 5.0
  (4.5 has only ``action_get_channelbag_for_slot``).
- glTF exporter: ``export_sampling_interpolation_fallback`` does not exist
  on 4.2 (its exporter then samples with LINEAR interpolation).
- StringProperty option ``PATH_SUPPORTS_BLEND_RELATIVE`` exists from 4.5
  (4.2 refuses to register a property that names it).
- Removing a color attribute: up to 5.0 the mesh's active and render color
  names then name no attribute (''); 5.2 keeps the removed name.
- Edge selection: bpy 5.0.1 gives meshes built with ``from_pydata`` or
  ``update(calc_edges=True)`` a ``.select_edge`` layer typed INT32_2D, and
  writing edge selection through it (``edges.foreach_set('select')``,
  ``edge.select``) crashes Blender; 4.2, 4.5 and 5.2 type it BOOLEAN.
  Any selection layer of another type or domain (a file or script can make
  one with ``attributes.new``) crashes ``foreach_set('select')`` the same
  way (measured on 5.0.1 for ``.select_vert`` INT and on the FACE domain,
  ``.select_poly`` FLOAT).
- Selection and hiding are BOOLEAN attributes ``.select_vert``,
  ``.select_edge``, ``.select_poly``, ``.hide_vert``, ``.hide_poly`` on every
  supported version (since 3.4/4.0); an absent one means nothing selected or
  hidden. Writing the selection through them is a memory copy (5.0.1, 300k
  vertices with 256 vertex groups: microseconds, against 1.6 s for
  ``vertices.foreach_set('select')`` alone); `selection_attribute` creates a missing one,
  and says None where the attribute API refuses (measured on 5.0.1 only: it
  takes the leading dot there), so the caller falls back to ``foreach_set``.
  Topology too: ``.corner_vert``, ``.corner_edge`` (INT, CORNER) and
  ``.edge_verts`` (INT32_2D, EDGE), read by `topology_attribute`.
- The bpy 4.2.23 wheel crashes in Python's teardown once the glTF exporter
  was imported: tools/extension.py's ``exit_without_teardown`` (outside the
  extension) is how the tests and tools/vblend.py end.
- The rest vblend uses is the same on all of them: Geometry Nodes'
  ``NodeTree.interface`` (4.0+), Store Named Attribute's single ``Value``
  socket, B-Bone ``bbone_segment_matrix``/``bbone_mapping_mode``,
  ``bpy.utils.register_cli_command`` (4.2+) and
  ``bpy.ops.extensions.package_install_files``. (Geometry Nodes' Compare
  node lists only its enabled sockets in 5.2, hidden ones of every type
  before; vblend does not use it, a test helper does.)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import bpy

from .names import TEMP_PREFIX

__all__ = [
    "has_slotted_actions",
    "CreatedAnimation",
    "assigned_slot",
    "assigned_fcurves_owner",
    "animated_data_paths",
    "ensure_fcurves_owner",
    "remove_created_animation",
    "GltfOptions",
    "gltf_export_options",
    "assign_action",
    "remove_attribute",
    "edge_selection_writable",
    "selection_attribute",
    "hidden_attribute",
    "topology_attribute",
    "blend_relative_path_options",
    "save_image_linear",
]


def has_slotted_actions() -> bool:
    """True on 4.4 and later (layered actions with slots); False on 4.2 and 4.3 (legacy ``Action.fcurves``)."""
    return "action_slot" in bpy.types.AnimData.bl_rna.properties


def _channelbag(action: bpy.types.Action, slot) -> object | None:
    """The first channelbag of ``slot`` in ``action`` (4.4+), or None.

    ``anim_utils.action_get_channelbag_for_slot`` is in 4.5 and 5.x; the loop
    is what it does, so 4.4 needs nothing else.
    """
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    return None


def assigned_slot(anim: bpy.types.AnimData) -> object | None:
    """The action slot the animation data plays (4.4+), or None; 4.2 and 4.3 have no slots (the action is all)."""
    return anim.action_slot if has_slotted_actions() else None


def assigned_fcurves_owner(anim: bpy.types.AnimData | None) -> object | None:
    """What holds the F-Curves the ID's animation plays (its ``.fcurves``), or None where there is none.

    4.4 and later: the channelbag of the assigned action slot (None without a
    slot or a channelbag). 4.2 and 4.3: the assigned action itself.
    """
    if anim is None or anim.action is None:
        return None
    if not has_slotted_actions():
        return anim.action
    if anim.action_slot is None:
        return None
    return _channelbag(anim.action, anim.action_slot)


def animated_data_paths(id_block: bpy.types.ID) -> set[str]:
    """The data paths of ``id_block`` that change over time: its assigned action's F-Curves, its NLA strips' and its drivers."""
    anim = getattr(id_block, "animation_data", None)
    if anim is None:
        return set()
    owners = [assigned_fcurves_owner(anim)]
    tracks = list(anim.nla_tracks) if anim.use_nla else []
    if any(track.is_solo for track in tracks):
        tracks = [track for track in tracks if track.is_solo]  # Blender evaluates the solo track alone
    strips = [strip for track in tracks if not track.mute for strip in track.strips]
    while strips:
        strip = strips.pop()
        if strip.mute:
            continue
        strips.extend(strip.strips)  # a meta strip's own
        if strip.action is None:
            continue
        if not has_slotted_actions():
            owners.append(strip.action)
        elif strip.action_slot is not None:
            owners.append(_channelbag(strip.action, strip.action_slot))
    paths = {fcurve.data_path for owner in owners if owner is not None for fcurve in owner.fcurves if not fcurve.mute}
    paths.update(fcurve.data_path for fcurve in anim.drivers if not fcurve.mute)
    return paths


@dataclass
class CreatedAnimation:
    """What `ensure_fcurves_owner` created, so that `remove_created_animation` can undo exactly that."""

    animation_data: bool = False
    action: bpy.types.Action | None = None
    slot: object | None = None  # ActionSlot, 4.4+
    layer: object | None = None  # ActionLayer, 4.4+
    strip: object | None = None  # ActionStrip, 4.4+ (in a layer that existed)
    channelbag: object | None = None  # ActionChannelbag, 4.4+ (in a strip that existed)
    fcurves: list = field(default_factory=list)  # added by the caller, removed first


def ensure_fcurves_owner(id_block: bpy.types.ID, id_type: str, created: CreatedAnimation) -> object:
    """What new F-Curves of ``id_block`` go into (``.fcurves.new(path)``), created where missing.

    id_type : the ID's type for a new action slot, e.g. 'KEY'
    created : filled with everything this made (animation data, action, and on 4.4+ slot, layer, strip, channelbag)

    4.4 and later: the channelbag of the assigned slot in the assigned action
    (the first layer's first keyframe strip, as Blender's own
    ``action_ensure_channelbag_for_slot`` of 5.0 makes it). 4.2 and 4.3: the action.
    """
    anim = id_block.animation_data
    if anim is None:
        anim = id_block.animation_data_create()
        created.animation_data = True
    if anim.action is None:
        action = bpy.data.actions.new(f"{id_block.name}Action")
        created.action = action
        anim.action = action
    action = anim.action
    if not has_slotted_actions():
        return action
    slot = anim.action_slot
    if slot is None:
        slot = action.slots.new(id_type=id_type, name=id_block.name)
        created.slot = slot
        anim.action_slot = slot
    bag = _channelbag(action, slot)
    if bag is not None:
        return bag
    if len(action.layers) == 0:
        created.layer = action.layers.new("Layer")
    layer = action.layers[0]
    if len(layer.strips) == 0:
        strip = layer.strips.new(type="KEYFRAME")
        if created.layer is None:
            created.strip = strip
    strip = layer.strips[0]
    bag = strip.channelbag(slot, ensure=True)
    if created.layer is None and created.strip is None:
        created.channelbag = bag
    return bag


def remove_created_animation(id_block: bpy.types.ID, owner: object | None, created: CreatedAnimation) -> None:
    """Undo `ensure_fcurves_owner` and the F-Curves added to ``owner`` since: the ID's animation is as before.

    owner : what `ensure_fcurves_owner` returned, or None if it never ran
    """
    if owner is not None:
        for fcurve in created.fcurves:
            owner.fcurves.remove(fcurve)
    created.fcurves.clear()
    anim = id_block.animation_data
    if anim is None:
        return
    action = anim.action
    if action is not None and has_slotted_actions():
        if created.channelbag is not None:
            for layer in action.layers:
                for strip in layer.strips:
                    if strip.channelbag(created.channelbag.slot) == created.channelbag:
                        strip.channelbags.remove(created.channelbag)
        if created.strip is not None:
            action.layers[0].strips.remove(created.strip)
        if created.layer is not None:
            action.layers.remove(created.layer)
        if created.slot is not None:
            anim.action_slot = None
            action.slots.remove(created.slot)
    if created.action is not None:
        anim.action = None
        bpy.data.actions.remove(created.action)
    if created.animation_data:
        id_block.animation_data_clear()


class GltfOptions(dict):
    """Keyword arguments for ``bpy.ops.export_scene.gltf``; ``missing`` names the wanted ones left out."""

    missing: tuple[str, ...] = ()


def assign_action(anim: bpy.types.AnimData, action: bpy.types.Action, slot) -> None:
    """Play ``action`` (and, on 4.4 and later, its ``slot``, as `assigned_slot` gives it) on another ID's animation."""
    anim.action = action
    if slot is not None and has_slotted_actions():
        anim.action_slot = slot


def gltf_export_options(**wanted) -> GltfOptions:
    """The options of ``wanted`` the installed glTF exporter has; a console warning names the others.

    Blender's glTF exporter gains options between versions, and an unknown
    keyword makes ``bpy.ops.export_scene.gltf`` raise TypeError. Measured:
    4.2's exporter has no ``export_sampling_interpolation_fallback`` (4.5 and
    5.x have it) and always writes sampled shape-key weights as LINEAR
    (io_scene_gltf2's gltf2_blender_gather_sk_sampler), exact at each frame.
    """
    known = bpy.ops.export_scene.gltf.get_rna_type().properties
    options = GltfOptions((name, value) for name, value in wanted.items() if name in known)
    options.missing = tuple(name for name in wanted if name not in known)
    if options.missing:
        print(
            f"vblend: WARNING: Blender {bpy.app.version_string}'s glTF exporter has no option "
            f"{', '.join(options.missing)}; exporting without it.",
            file=sys.stderr,
        )
    return options


def remove_attribute(mesh: bpy.types.Mesh, attribute: bpy.types.Attribute) -> None:
    """Remove a mesh attribute; the active and render color names never name it afterwards.

    4.2 to 5.0 clear ``color_attributes.active_color_name`` and
    ``default_color_name`` when the attribute they name is removed; 5.2
    keeps the removed name (measured with bpy 5.2.3), so a removed heatmap
    would still read as the active color. Both are cleared here where stale.
    """
    mesh.attributes.remove(attribute)
    colors = mesh.color_attributes
    if colors.active_color_name and colors.active_color_name not in colors:
        colors.active_color_name = ""
    if colors.default_color_name and colors.default_color_name not in colors:
        colors.default_color_name = ""


def edge_selection_writable(mesh: bpy.types.Mesh) -> None:
    """Make ``mesh.edges.foreach_set('select', ...)`` safe: drop a malformed edge-selection layer.

    bpy 5.0.1 types the layer of a mesh built with ``from_pydata`` or
    ``calc_edges`` INT32_2D, and a write through it crashes Blender. The layer
    holds no real selection; without it, the write makes a BOOLEAN one, as
    every other version has from the start.
    """
    layer = mesh.attributes.get(".select_edge")
    if layer is not None and layer.data_type != "BOOLEAN":
        mesh.attributes.remove(layer)


# domain -> the BOOLEAN attribute Blender keeps that domain's selection in, and its hiding in.
_SELECTION_NAMES = {"POINT": ".select_vert", "EDGE": ".select_edge", "FACE": ".select_poly"}
_HIDDEN_NAMES = {"POINT": ".hide_vert", "EDGE": ".hide_edge", "FACE": ".hide_poly"}


def _is_flag_layer(layer, domain: str, size: int) -> bool:
    return layer.data_type == "BOOLEAN" and layer.domain == domain and len(layer.data) == size


def selection_attribute(mesh: bpy.types.Mesh, domain: str, size: int) -> bpy.types.Attribute | None:
    """The BOOLEAN attribute holding the selection of ``domain`` ('POINT', 'EDGE', 'FACE'), made where missing.

    size : the domain's element count (the attribute's length is checked against it)

    A layer of that name with another type or domain holds no selection
    Blender reads, and would crash ``foreach_set('select')``: it is removed.
    None where the attribute API refuses the internal name or gives something
    else (untested outside 5.0.1): the caller then writes through
    ``foreach_set('select')``, which makes the layer itself.
    """
    name = _SELECTION_NAMES[domain]
    layer = mesh.attributes.get(name)
    if layer is not None and not _is_flag_layer(layer, domain, size):
        mesh.attributes.remove(layer)
        layer = None
    if layer is None:
        try:
            layer = mesh.attributes.new(name, "BOOLEAN", domain)
        except (RuntimeError, TypeError, ValueError):
            return None
    if layer is None or layer.name != name or not _is_flag_layer(layer, domain, size):
        return None
    return layer


def hidden_attribute(mesh: bpy.types.Mesh, domain: str, size: int) -> tuple[bool, bpy.types.Attribute | None]:
    """(readable, attribute): the BOOLEAN attribute holding what ``domain`` hides, or None where nothing is hidden.

    readable is False when a layer of that name has another type or domain
    (Blender ignores it): the caller then asks ``foreach_get('hide')``.
    """
    layer = mesh.attributes.get(_HIDDEN_NAMES[domain])
    if layer is None:
        return True, None
    if not _is_flag_layer(layer, domain, size):
        return False, None
    return True, layer


# Topology as internal attributes (since 3.6/4.0): (name, domain, data type) per what vblend reads.
_TOPOLOGY_LAYERS = {
    "corner_vert": (".corner_vert", "CORNER", "INT"),
    "corner_edge": (".corner_edge", "CORNER", "INT"),
    "edge_verts": (".edge_verts", "EDGE", "INT32_2D"),
}


def topology_attribute(mesh: bpy.types.Mesh, what: str, size: int) -> bpy.types.Attribute | None:
    """The internal attribute holding ``what`` ('corner_vert', 'corner_edge', 'edge_verts'), or None.

    size : the domain's element count

    Reading it is a memory copy (0.2 ms for 1.2M corners in bpy 5.0.1, against
    110 ms for ``loops.foreach_get('vertex_index')``). None where the mesh
    does not hold it as expected (the caller then asks the element API).
    """
    name, domain, data_type = _TOPOLOGY_LAYERS[what]
    layer = mesh.attributes.get(name)
    if layer is None or layer.domain != domain or layer.data_type != data_type or len(layer.data) != size:
        return None
    return layer


def blend_relative_path_options() -> set[str]:
    """A path StringProperty's ``options`` saying it takes ``//`` (blend-relative) paths, where Blender has that.

    ``PATH_SUPPORTS_BLEND_RELATIVE`` exists from 4.5 (it silences the "does not
    support blend relative" warning); on 4.2 naming it makes the class fail to
    register.
    """
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties:
        return {"PATH_SUPPORTS_BLEND_RELATIVE"}
    return set()


def save_image_linear(image: bpy.types.Image, filepath: str, file_format: str) -> None:
    """Save ``image`` (a Non-Color float image) as a 16-bit RGB PNG or a half-float RGB OpenEXR, values unchanged.

    ``Image.save_render`` with a temporary scene's image settings (the user's render settings stay
    as they are). Measured on 4.2, 5.0 and 5.2: a Non-Color image's k / 65535 is stored as exactly k
    in the PNG (all 65536 levels) and a half value as itself in the EXR, whatever the scene's view
    transform (Standard, Filmic, AgX, Raw), exposure and gamma (a Linear Rec.709 image is not: up to
    34402 levels off). 5.0 and later choose the file format within ``media_type``; every supported
    version has ``image_settings.color_management``, set to follow the (temporary) scene.
    """
    scene = bpy.data.scenes.new(TEMP_PREFIX + "_image")
    try:
        settings = scene.render.image_settings
        if hasattr(settings, "media_type"):  # 5.0 and later: the file format is chosen within a media type
            settings.media_type = "IMAGE"
        settings.file_format = file_format
        settings.color_mode = "RGB"
        settings.color_depth = "16"
        if file_format == "OPEN_EXR":
            settings.exr_codec = "ZIP"
        else:
            settings.compression = 15
        if hasattr(settings, "color_management"):
            settings.color_management = "FOLLOW_SCENE"
        image.save_render(filepath, scene=scene)
    finally:
        bpy.data.scenes.remove(scene)
