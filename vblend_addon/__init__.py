"""vblend's engine: pure numpy, no bpy, mathutils or bmesh.

Arrays in, arrays and report dataclasses out. The Blender side lives in
``operators/`` and crosses into Blender only through ``operators/bridge.py``.
"""
