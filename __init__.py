"""scan2cad: align CAD models to RGB-D scans of rooms (Scan2CAD, CVPR 2019).

This folder is both a Blender extension and the Python package ``scan2cad``. Importing
it needs no Blender: bpy is imported only when Blender calls :func:`register`.
"""
__version__ = "0.1.0"


def register():
    from .blender import registration

    registration.register()


def unregister():
    from .blender import registration

    registration.unregister()
