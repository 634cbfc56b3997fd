"""Operators that build and export scenes: thin wrappers over ``blender.scene``."""
from __future__ import annotations

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..blender import scene

# What a user can get wrong in a file or a folder: reported in the status bar, scene untouched.
USER_ERRORS = (ValueError, FileNotFoundError, KeyError, OSError)


def _report_error(op, error: Exception) -> set[str]:
    message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    op.report({"ERROR"}, message)
    return {"CANCELLED"}


class SCAN2CAD_OT_import_scan(bpy.types.Operator, ImportHelper):
    """Import a scan mesh (.ply, .obj, .glb) into the "Scan" collection, in scan coordinates"""

    bl_idname = "scan2cad.import_scan"
    bl_label = "Import Scan"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.ply;*.obj;*.glb;*.gltf", options={"HIDDEN"})
    units: bpy.props.EnumProperty(
        name="Units", default="m", description="What the file's numbers are in (converted to metres)",
        items=[("m", "Metres (m)", ""), ("cm", "Centimetres (cm)", ""), ("mm", "Millimetres (mm)", "")])
    up_axis: bpy.props.EnumProperty(
        name="Up", default="FILE", description="The axis that points up in the file's numbers",
        items=[("FILE", "File Type's", "+Y for glTF (its specification), +Z for PLY and OBJ (ScanNet's)"),
               ("Z", "+Z", "Z up, as ScanNet's scans"), ("Y", "+Y", "Y up, as Blender's OBJ exports by default")])

    def execute(self, context):
        up = None if self.up_axis == "FILE" else self.up_axis.lower()
        try:
            obj = scene.import_scan(self.filepath, units=self.units, unit_hint="Import Scan's Units: {unit}", up=up)
        except USER_ERRORS as e:
            return _report_error(self, e)
        self.report({"INFO"}, f"Imported scan {obj.name} ({len(obj.data.vertices)} vertices)")
        return {"FINISHED"}


class SCAN2CAD_OT_import_annotation(bpy.types.Operator):
    """Import an annotated scan and place its CAD models with their exact poses"""

    bl_idname = "scan2cad.import_annotation"
    bl_label = "Import Scan2CAD Annotation"
    bl_options = {"REGISTER", "UNDO"}

    dataset_dir: bpy.props.StringProperty(name="Dataset", subtype="DIR_PATH",
                                          description="Dataset folder (defaults to the panel's)")
    scan_id: bpy.props.StringProperty(name="Scan ID", description="Scan id (defaults to the panel's)")
    with_scan: bpy.props.BoolProperty(name="Import Scan", default=True, description="Import the scan mesh too")

    def execute(self, context):
        settings = context.scene.scan2cad
        dataset_dir = self.dataset_dir or bpy.path.abspath(settings.dataset_dir)
        scan_id = self.scan_id or settings.scan_id
        if not dataset_dir or not scan_id:
            self.report({"ERROR"}, "Choose a dataset folder and a scan id first")
            return {"CANCELLED"}
        try:
            created = scene.import_annotation(dataset_dir, scan_id, with_scan=self.with_scan)
        except USER_ERRORS as e:
            return _report_error(self, e)
        n_cad = sum(1 for o in created if scene.PROP_KEY in o)
        self.report({"INFO"}, f"Placed {n_cad} CAD models of {scan_id}")
        return {"FINISHED"}


class SCAN2CAD_OT_export_scene(bpy.types.Operator, ExportHelper):
    """Export the placed CAD models (optionally with the scan) to a .glb file"""

    bl_idname = "scan2cad.export_scene"
    bl_label = "Export Clean Scene"
    bl_options = {"REGISTER"}

    filename_ext = ".glb"
    filter_glob: bpy.props.StringProperty(default="*.glb", options={"HIDDEN"})
    with_scan: bpy.props.BoolProperty(name="Include Scan", default=False,
                                      description="Export the scan mesh together with the CAD models")

    def invoke(self, context, event):
        self.with_scan = context.scene.scan2cad.export_with_scan
        return ExportHelper.invoke(self, context, event)

    def execute(self, context):
        try:
            path = scene.export_glb(self.filepath, with_scan=self.with_scan)
        except USER_ERRORS as e:
            return _report_error(self, e)
        self.report({"INFO"}, f"Wrote {path}")
        return {"FINISHED"}


class SCAN2CAD_OT_export_alignments(bpy.types.Operator, ExportHelper):
    """Write the placed CAD models as a Scan2CAD benchmark CSV and a result JSON beside it"""

    bl_idname = "scan2cad.export_alignments"
    bl_label = "Export Alignments (CSV + JSON)"
    bl_options = {"REGISTER"}

    filename_ext = ".csv"
    filter_glob: bpy.props.StringProperty(default="*.csv", options={"HIDDEN"})

    def execute(self, context):
        from pathlib import Path

        from ..blender.align import scene_alignments
        from ..core.results import AlignmentResult, write_predictions_csv, write_result_json

        alignments = scene_alignments(context)
        if not alignments:
            self.report({"ERROR"}, "Nothing to export: no placed CAD models in the scene (Align CADs first)")
            return {"CANCELLED"}
        path = Path(self.filepath)
        scan = scene.scan_objects(context.scene)
        try:
            write_predictions_csv(path, alignments)
            write_result_json(path.with_suffix(".json"), AlignmentResult(scan[0].name if scan else path.stem, alignments))
        except USER_ERRORS as e:
            return _report_error(self, e)
        self.report({"INFO"}, f"Wrote {len(alignments)} alignments to {path} and {path.with_suffix('.json').name}")
        return {"FINISHED"}


class SCAN2CAD_OT_export_annotation(bpy.types.Operator, ExportHelper):
    """Add the placed CAD models (with their hand-marked keypoint pairs) to a full_annotations.json as the scan's annotation"""

    bl_idname = "scan2cad.export_annotation"
    bl_label = "Export Annotation (full_annotations.json)"
    bl_options = {"REGISTER"}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})
    scan_id: bpy.props.StringProperty(name="Scan ID", description="Id of the scan (default: the scan object's name)")

    def invoke(self, context, event):
        self.filepath = "full_annotations.json"
        return super().invoke(context, event)

    def execute(self, context):
        from ..blender.align import scene_annotation
        from ..core.annotations import merge_into_annotations

        scan = scene.scan_objects(context.scene)
        id_scan = self.scan_id or (scan[0].name if scan else "")
        if not id_scan:
            self.report({"ERROR"}, "No scan in the scene to annotate: import the scan, or give its Scan ID")
            return {"CANCELLED"}
        annotation = scene_annotation(context, id_scan)
        if not annotation.models:
            self.report({"ERROR"}, "Nothing to export: no placed CAD models in the scene")
            return {"CANCELLED"}
        try:
            n = merge_into_annotations(self.filepath, annotation)
        except USER_ERRORS as e:
            return _report_error(self, e)
        self.report({"INFO"}, f"Wrote {len(annotation.models)} models of {id_scan} to {self.filepath} ({n} scans)")
        return {"FINISHED"}
