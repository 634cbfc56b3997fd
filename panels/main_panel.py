"""The "Scan2CAD" tab of the 3D view's sidebar: layout only, the work is in the operators."""
from __future__ import annotations

import bpy

from ..core.pruning import PruneSettings

MIN_SUPPORT = PruneSettings.min_support  # the pipeline's default, so the panel and the CLI agree


def _is_mesh(self, obj):
    return obj.type == "MESH"


def _devices(self, context):
    items = [("CPU", "CPU", "Run the network on the processor")]
    try:
        import torch

        if torch.cuda.is_available():
            items.append(("CUDA", "GPU (CUDA)", f"Run the network on {torch.cuda.get_device_name(0)}"))
    except ImportError:
        pass
    return items


class Scan2CADSettings(bpy.types.PropertyGroup):
    # Align CADs: the scan and the CAD source.
    scan_object: bpy.props.PointerProperty(
        name="Scan", type=bpy.types.Object, poll=_is_mesh,
        description="The scan mesh, in scan coordinates (metres, +Z up); empty: the active object")
    cad_source: bpy.props.EnumProperty(
        name="CAD Source", default="FOLDER",
        items=[("COLLECTION", "Collection", "The mesh objects of a collection"),
               ("FOLDER", "Folder", "A folder of models: ShapeNet layout, or model files grouped by subfolder"),
               ("POOL", "Random Pool", "N models drawn at random from a ShapeNet-layout library")])
    cad_collection: bpy.props.PointerProperty(name="Collection", type=bpy.types.Collection,
                                              description="The collection whose mesh objects are the CAD models")
    default_category: bpy.props.StringProperty(
        name="Category", default="other",
        description="Category of collection objects without a scan2cad_category custom property")
    cad_folder: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH", description="Folder of CAD models")
    library_folder: bpy.props.StringProperty(name="Library", subtype="DIR_PATH",
                                             description="ShapeNet-layout library to draw the random pool from")
    pool_size: bpy.props.IntProperty(name="Models", default=100, min=1, description="Models in the random pool")
    pool_seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="Seed of the random pool")
    cad_up: bpy.props.EnumProperty(
        name="Up", default="y",
        description="The axis that points up in the model files (any size is fine: models are normalised as ShapeNet's)",
        items=[("y", "+Y Up", "ShapeNet's convention, and OBJ and glTF files' usual one"),
               ("z", "+Z Up", "PLY and STL files from CAD tools often are")])
    # Align CADs: settings (the pipeline's defaults).
    max_keypoints: bpy.props.IntProperty(name="Keypoints", default=400, min=10, max=5000,
                                         description="Most Harris keypoints detected on the scan")
    min_compatibility: bpy.props.FloatProperty(
        name="Min Compatibility", default=0.5, min=0.0, max=1.0,
        description="Keypoint-model pairs below this compatibility are never used (Otsu's threshold also applies)")
    restarts: bpy.props.IntProperty(name="Restarts", default=24, min=1, max=200,
                                    description="Scan points each model's pose search starts from")
    min_observed: bpy.props.FloatProperty(
        name="Min Observed", default=0.3, min=0.0, max=1.0, subtype="FACTOR",
        description="Share of a placed model's surface that must fall in observed scan space")
    suppression_radius: bpy.props.FloatProperty(
        name="Spacing", default=0.3, min=0.0, unit="LENGTH",
        description="A placement closer than this to a better one is dropped")
    min_support: bpy.props.IntProperty(
        name="Min Support", default=MIN_SUPPORT, min=0,
        description="A model is placed only where it explains at least this many keypoint correspondences "
                    "(lower: more models, more of them wrong)")
    max_objects: bpy.props.IntProperty(name="Max Objects", default=0, min=0,
                                       description="Place at most this many models (0: no limit)")
    device: bpy.props.EnumProperty(name="Device", items=_devices, description="Where the network runs")
    weights_path: bpy.props.StringProperty(name="Weights", subtype="FILE_PATH",
                                           description="Network weights (empty: the shipped ones)")
    colour_by_confidence: bpy.props.BoolProperty(name="Colour by Confidence", default=True,
                                                 description="Colour placed models from red (doubtful) to green")
    scan_display: bpy.props.EnumProperty(
        name="Scan", default="KEEP",
        items=[("KEEP", "Keep", "Leave the scan as it is"), ("TRANSPARENT", "Transparent", "Show it semi-transparent"),
               ("HIDE", "Hide", "Hide it")])
    # Annotations and export.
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

        from ..blender.align import count_models
        from ..operators.align_ops import is_running

        box = layout.box()
        box.label(text="Scan", icon="MESH_DATA")
        box.prop(settings, "scan_object")
        box.operator("scan2cad.import_scan", icon="IMPORT")

        box = layout.box()
        box.label(text="CAD Models", icon="OUTLINER_OB_MESH")
        box.prop(settings, "cad_source", text="")
        if settings.cad_source == "COLLECTION":
            box.prop(settings, "cad_collection")
            box.prop(settings, "default_category")
        elif settings.cad_source == "FOLDER":
            box.prop(settings, "cad_folder")
            box.prop(settings, "cad_up")
        else:
            box.prop(settings, "library_folder")
            row = box.row()
            row.prop(settings, "pool_size")
            row.prop(settings, "pool_seed")
            box.prop(settings, "cad_up")
        count = count_models(settings)
        box.label(text=f"{count} models" if isinstance(count, int) else str(count), icon="INFO")

        box = layout.box()
        box.label(text="Align", icon="SNAP_ON")
        col = box.column(align=True)
        for name in ("max_keypoints", "min_compatibility", "restarts", "min_observed", "suppression_radius",
                     "min_support", "max_objects", "device", "weights_path", "colour_by_confidence", "scan_display"):
            col.prop(settings, name)
        if is_running():
            box.operator("scan2cad.cancel_align", icon="CANCEL")
        else:
            box.operator("scan2cad.align", icon="PLAY")

        box = layout.box()
        box.label(text="Keypoint Pairs", icon="EMPTY_AXIS")
        box.label(text='Empties "CAD 1", "Scan 1", ...')
        box.operator("scan2cad.align_pairs", icon="CON_TRACKTO")

        box = layout.box()
        box.label(text="Annotation", icon="OUTLINER_COLLECTION")
        box.prop(settings, "dataset_dir")
        box.prop(settings, "scan_id")
        box.operator("scan2cad.import_annotation", icon="IMPORT")

        box = layout.box()
        box.label(text="Export", icon="EXPORT")
        box.prop(settings, "export_with_scan")
        box.operator("scan2cad.export_scene", icon="EXPORT")
        box.operator("scan2cad.export_alignments", icon="FILE_TEXT")
        box.operator("scan2cad.export_annotation", icon="BOOKMARKS")
