"""Reading the scene: a mesh's armature deformation into engine arrays, with Blender's semantics, and the refusals."""
