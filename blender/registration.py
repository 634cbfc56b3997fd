"""The one list of classes Blender registers, and the add-on's scene properties."""
from __future__ import annotations

import bpy

from ..operators import align_ops, pairs_ops, scene_ops
from ..panels import main_panel

CLASSES = (
    main_panel.Scan2CADSettings,
    scene_ops.SCAN2CAD_OT_import_scan,
    scene_ops.SCAN2CAD_OT_import_annotation,
    scene_ops.SCAN2CAD_OT_export_scene,
    scene_ops.SCAN2CAD_OT_export_alignments,
    scene_ops.SCAN2CAD_OT_export_annotation,
    align_ops.SCAN2CAD_OT_align,
    align_ops.SCAN2CAD_OT_cancel_align,
    pairs_ops.SCAN2CAD_OT_align_pairs,
    main_panel.SCAN2CAD_PT_main,
)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.scan2cad = bpy.props.PointerProperty(type=main_panel.Scan2CADSettings)


def unregister():
    del bpy.types.Scene.scan2cad
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
