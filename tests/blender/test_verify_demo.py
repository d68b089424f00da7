import bpy


def test_demo_tube_verifies(vb, empty_scene):
    obj, arm = vb.operators.demo.build_tube_rig(empty_scene)
    bpy.context.view_layer.objects.active = obj
    result = bpy.ops.vblend.verify()
    assert result == {"FINISHED"}
