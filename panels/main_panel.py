"""The "Scan2CAD" tab of the 3D view's sidebar: layout only, the work is in the operators."""
from __future__ import annotations

import bpy


class Scan2CADSettings(bpy.types.PropertyGroup):
    dataset_dir: bpy.props.StringProperty(
        name="Dataset", subtype="DIR_PATH",
        description="Scan2CAD dataset folder: full_annotations.json, scans/ (ScanNet layout), shapenet/ (ShapeNet layout)")
    scan_id: bpy.props.StringProperty(name="Scan ID", description="Scan to import, e.g. scene0470_00")
    export_with_scan: bpy.props.BoolProperty(
        name="Include Scan", default=False, description="Export the scan mesh together with the CAD models")


class SCAN2CAD_PT_main(bpy.types.Panel):
    bl_label = "Scan2CAD"
    bl_idname = "SCAN2CAD_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Scan2CAD"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.scan2cad

        box = layout.box()
        box.label(text="Scan", icon="MESH_DATA")
        box.operator("scan2cad.import_scan", icon="IMPORT")

        box = layout.box()
        box.label(text="Annotation", icon="OUTLINER_COLLECTION")
        box.prop(settings, "dataset_dir")
        box.prop(settings, "scan_id")
        box.operator("scan2cad.import_annotation", icon="IMPORT")

        box = layout.box()
        box.label(text="Export", icon="EXPORT")
        box.prop(settings, "export_with_scan")
        box.operator("scan2cad.export_scene", icon="EXPORT")
