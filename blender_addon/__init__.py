"""Shape Space: fit, train and sample statistical 3D face models in Blender.

A thin layer over the ``shapespace`` core (bundled as a wheel): ``props`` holds
the settings, ``ops`` the operators, ``ui`` the sidebar panel and ``convert``
the bpy-free conversions. This file only registers them.
"""
if "bpy" in locals():                     # "Reload Scripts"
    import importlib
    convert = importlib.reload(convert)   # noqa: F821
    props = importlib.reload(props)       # noqa: F821
    ops = importlib.reload(ops)           # noqa: F821
    ui = importlib.reload(ui)             # noqa: F821
else:
    from . import convert, ops, props, ui

import bpy

CLASSES = props.CLASSES + ops.CLASSES + ui.CLASSES


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.shapespace = bpy.props.PointerProperty(type=props.ShapespaceSettings)


def unregister():
    ops.cancel_running_jobs()
    del bpy.types.Scene.shapespace
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
