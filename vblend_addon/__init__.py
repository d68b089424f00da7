"""vblend's engine: pure numpy, no bpy, mathutils or bmesh.

Arrays in, arrays and report dataclasses out. The Blender side lives in
``operators/`` and crosses into Blender only through ``operators/bridge.py``.

Letters in array shapes mean one thing each, across the engine:

V vertices; K influence slots per vertex; B bones; G vertex groups;
P poses of a pose set (frames or sampled rotations); F faces; C face corners;
S palette subsets (draw calls); L palette slots (the bones one draw call holds);
U unique face bone sets; M bones of one face's set (a row's width);
E exported vertices (one per subset, vertex and weight variant); J B-Bone joints;
N a number of items the docstring names (frames in ``frames.py``, B-Bones in ``bbone.py``).
"""
