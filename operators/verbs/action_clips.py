"""`{action}` in the CLI's ``--output``: one export file per action or NLA strip whose frames were baked.

Which frames go to which file (docs/cli.md says the same):

- The animation is the armature's that gives the bake its frames: the first
  armature of the mesh's modifier stack (operators/scene/discovery.py, the action range's
  armature).
- With NLA on (``use_nla``) and at least one strip that plays (an action
  strip, not muted, on a track not muted; only the solo track when one is
  solo; the strips inside a meta strip count as strips): each strip maps
  the scene frames ``frame_start`` to ``frame_end`` (both included) to its
  action. The baked frames in that range go to that strip's file, named
  after the strip's action. The active action, if any, plays on top of the
  strips in Blender and gets no file of its own. A strip's extrapolation
  (Hold, Hold Forward) poses frames outside its range too, and on an upper
  track replaces the lower tracks' strips there: the files follow each
  strip's own range, whatever its hold did to the frames baked there.
- Without such strips: one file, named after the armature's active action,
  holding every baked frame. Neither strips nor an action: refused.
- Overlapping strips: a baked frame inside two strips is in both files (each
  file holds its strip's whole range: Blender blends the strips there).
- Baked frames inside no strip are in no file: the report of the first file of each --output warns
  (``frames_in_no_strip``, also said on stderr), naming them. A strip with no
  baked frame writes no file (``strip_without_frames`` warns).
- ``{action}`` is the action's name as Blender's ``bpy.path.clean_name``
  makes it safe for a file name (ASCII punctuation and spaces but ``_`` and
  ``-``, and the characters 128 to 255, become ``_``; letters past 255 are
  kept: ``Walk.L`` is ``Walk_L``, ``Café`` is ``Caf_``, ``走る`` stays). Two strips whose names come out the same,
  ignoring case (one action in two strips; ``Walk.L`` and ``Walk_L``; ``Run``
  and ``run`` on a case-insensitive disk), are refused, naming both, before
  anything is written.
- Each file plays its own frames from time 0 (the ``--clip-frames``
  machinery: operators/verbs/export.py ``_only_clip``); with ``--clip-frames N`` too,
  each action's frames are split again into files of at most N, ``{clip}``
  numbering them within the action.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from ...vblend_addon.budgets import clip_ranges
from ...vblend_addon.errors import InvalidRigError, OutputPathError
from ..scene.baked import baked_keys
from ..scene.discovery import deforming_armatures

__all__ = ["ActionClip", "action_clips", "action_outputs", "PLACEHOLDER"]

PLACEHOLDER = "{action}"


@dataclass(frozen=True)
class ActionClip:
    """One action's part of the baked frames: what ``{action}`` names and the frames its file holds."""

    action: str  # the action's own name
    strip: str | None  # the NLA strip's name (None: the armature's active action, no NLA)
    track: str | None  # its NLA track's name
    scene_range: tuple[float, float]  # the strip's frame_start, frame_end (the active action: the baked frames')
    frames: tuple[int, ...]  # the baked frames inside it, ascending

    @property
    def file_name(self) -> str:
        return bpy.path.clean_name(self.action)

    def label(self) -> str:
        start, end = (f"{value:g}" for value in self.scene_range)
        if self.strip is None:
            return f"active action '{self.action}'"
        return f"NLA strip '{self.strip}' (track '{self.track}', action '{self.action}', frames {start} to {end})"


def _playing_strips(anim) -> list[tuple[bpy.types.NlaTrack, bpy.types.NlaStrip]]:
    """The action strips Blender plays from ``anim`` (its NLA on), in track order, each meta strip's own strips."""
    if anim is None or not anim.use_nla:
        return []
    tracks = [track for track in anim.nla_tracks if not track.mute]
    if any(track.is_solo for track in tracks):
        tracks = [track for track in tracks if track.is_solo]
    found = []

    def walk(track, strips) -> None:
        for strip in strips:
            if strip.mute:
                continue
            if strip.type == "META":
                walk(track, strip.strips)
            elif strip.type == "CLIP" and strip.action is not None:
                found.append((track, strip))

    for track in tracks:
        walk(track, track.strips)
    return found


def action_clips(obj: bpy.types.Object) -> tuple[list[ActionClip], list[str]]:
    """The files ``{action}`` makes of ``obj``'s baked frames, in frame order, and the warnings (module docstring).

    InvalidRigError when no armature deforms the mesh, its armature has neither NLA strips nor an action,
    or two clips would have one file name.
    """
    frames = [frame for frame, _block in baked_keys(obj)]
    armature = next((d.armature for d in deforming_armatures(obj, include_disabled=True) if d.armature is not None), None)
    if armature is None:
        raise InvalidRigError(f"Mesh '{obj.name}': {PLACEHOLDER} in --output needs an armature whose action or NLA strips "
                              "name the files, and no armature deforms it.")
    anim = armature.animation_data
    strips = _playing_strips(anim)
    warnings: list[str] = []
    if not strips:
        if anim is None or anim.action is None:
            raise InvalidRigError(
                f"Mesh '{obj.name}': {PLACEHOLDER} in --output names each file after an action, but armature "
                f"'{armature.name}' has no active action and no NLA strip that plays: give it an action (or NLA strips), "
                "or take {action} out of --output."
            )
        span = (float(frames[0]), float(frames[-1])) if frames else (0.0, 0.0)
        clips = [ActionClip(anim.action.name, None, None, span, tuple(frames))]
    else:
        clips = []
        ordered = sorted(enumerate(strips), key=lambda item: (item[1][1].frame_start, item[0]))
        for _index, (track, strip) in ordered:
            held = tuple(f for f in frames if strip.frame_start <= f <= strip.frame_end)
            clip = ActionClip(strip.action.name, strip.name, track.name, (strip.frame_start, strip.frame_end), held)
            if held:
                clips.append(clip)
            else:
                warnings.append(f"strip_without_frames: {clip.label()} holds no baked frame, so it has no file")
        covered = {f for clip in clips for f in clip.frames}
        outside = [f for f in frames if f not in covered]
        if outside:
            warnings.insert(0, (
                f"frames_in_no_strip: {len(outside)} baked frame{'s' if len(outside) > 1 else ''} "
                f"({_frame_list(outside)}) lie in no NLA strip of armature '{armature.name}', so no {PLACEHOLDER} "
                "file holds them: bake only the strips' frames, or add a strip over them"
            ))
    _require_distinct_names(obj, clips)
    return clips, warnings


def _frame_list(frames: list[int]) -> str:
    """The frames as runs: '31 to 40, 61', at most six runs shown."""
    runs: list[list[int]] = []
    for frame in frames:
        if runs and frame == runs[-1][1] + 1:
            runs[-1][1] = frame
        else:
            runs.append([frame, frame])
    shown = [str(a) if a == b else f"{a} to {b}" for a, b in runs[:6]]
    return ", ".join(shown) + (f" and {len(runs) - 6} more runs" if len(runs) > 6 else "")


def _require_distinct_names(obj: bpy.types.Object, clips: list[ActionClip]) -> None:
    seen: dict[str, ActionClip] = {}
    for clip in clips:
        key = clip.file_name.casefold()
        if key in seen:
            first = seen[key]
            same = first.action == clip.action
            raise OutputPathError(
                f"Mesh '{obj.name}': {first.label()} and {clip.label()} would both write the {PLACEHOLDER} file "
                f"'{clip.file_name}'" + (
                    " (one action in two strips)" if same else " (their names are the same once made safe for a "
                    "file name, ignoring case)"
                ) + ": give each strip its own action name (Blender: the action's name field; a copy for a second "
                "use), or take {action} out of --output; nothing was written."
            )
        seen[key] = clip


def action_outputs(obj: bpy.types.Object, filled: str, format: str, clip_frames: int) -> list[tuple]:
    """Per file one ``--output`` template with ``{action}`` makes of ``obj``: (clip, number, path, source).

    clip   : (first, last) Blender frame it holds; number : its {clip} number within the action (0: not split)
    source : {"action", "strip", "warnings"} for the export's report (`operators/verbs/export.py`); the
             warnings on the first file only
    OutputPathError as the runner's ``_clips`` for several files of one action without ``{clip}``.
    """
    clips, warnings = action_clips(obj)
    outputs = []
    for clip in clips:
        named = filled.replace(PLACEHOLDER, clip.file_name)
        # --clip-frames splits a GLB's frames; an NPZ holds the action's frames in one file.
        parts = clip_ranges(list(clip.frames), clip_frames) if clip_frames and format == "GLB" else [(clip.frames[0], clip.frames[-1])]
        if len(parts) > 1 and "{clip}" not in named:
            raise OutputPathError(
                f"--clip-frames {clip_frames} splits the {len(clip.frames)} baked frames of {clip.label()} of mesh "
                f"'{obj.name}' into {len(parts)} files, but --output '{named}' has no {{clip}} to number them: put "
                "{clip} in it (1, 2, ... within each action); nothing was written."
            )
        width = len(str(len(parts)))
        for number, part in enumerate(parts, start=1):
            path = named.replace("{clip}", f"{number:0{width}d}")
            source = {"action": clip.action, "strip": clip.strip, "warnings": warnings if not outputs else []}
            outputs.append((part, number, path, source))
    return outputs
