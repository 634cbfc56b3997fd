"""Align CADs inside Blender: the scene's objects and folders in, a "Scan2CAD Result" collection out.

The bpy side of the pipeline, shared by the operator and the batch script. Inputs are read
from the scene on the main thread (:func:`gather_inputs`), the pipeline runs anywhere (a
worker thread under the UI, directly in background mode) through :class:`AlignJob`, and
only :func:`apply_result`, on the main thread again, touches the scene.

A CAD model given as a Blender object is used in its own local frame: Blender's +Z up is
turned to the ShapeNet frame's +Y up and the mesh scaled to a unit box diagonal and centred
on its box, the frame the network sees, as model files are (``core.meshes.cad_normaliser``);
the placed duplicate's ``matrix_world`` is the pose composed with that normalisation, so it
shows the object itself, at its own size units.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..core.cad_df import distance_field
from ..core.cad_sets import cads_from_files, cads_from_library, random_pool
from ..core.datasets import SHAPENET_MESH
from ..core.geometry import transform_points
from ..core.meshes import CAD_SUFFIXES, UNITS, MeshData, cad_box, cad_normaliser, scan_size_problem
from ..core.pipeline import Cancelled, CadModel, PipelineSettings, align_scene
from ..core.results import AlignmentResult
from ..core.scan_sdf import scan_sdf_from_mesh
from . import scene

RESULT_COLLECTION = "Scan2CAD Result"
PROP_CATEGORY = "scan2cad_category"


# --------------------------------------------------------------------------- reading the scene
def mesh_data_of(obj, world: bool) -> MeshData:
    """Triangles of a mesh object (modifiers applied), in world or local coordinates."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        verts = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
        mesh.vertices.foreach_get("co", verts)
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
    finally:
        evaluated.to_mesh_clear()
    verts = verts.reshape(-1, 3)
    if world:
        M = scene.matrix_world_array(obj)
        verts = verts @ M[:3, :3].T + M[:3, 3]
    if len(tris) == 0:
        raise ValueError(f"{obj.name}: the object has no faces")
    return MeshData(verts, tris.reshape(-1, 3))


@dataclass
class ObjectCad:
    """A CAD model that is a Blender object: what the pipeline sees, and how to place the object."""

    model: CadModel
    object_name: str
    normaliser: np.ndarray   # local frame -> the model's CAD frame


def cads_from_objects(objects, default_category: str) -> list[ObjectCad]:
    """Each mesh object as a CAD model; its category from its ``scan2cad_category`` custom
    property (a ShapeNet synset id or a name), else ``default_category``."""
    out = []
    for obj in objects:
        if obj.type != "MESH":
            continue
        data = mesh_data_of(obj, world=False)
        try:
            N = cad_normaliser(data.vertices, up="z")
        except ValueError as e:
            raise ValueError(f"{obj.name}: {e}") from None
        cad = MeshData(transform_points(N, data.vertices), data.faces)
        center, bbox = cad_box(cad.vertices)
        category = str(obj.get(PROP_CATEGORY, default_category) or "other")
        out.append(ObjectCad(CadModel(category, obj.name, distance_field(cad), center, bbox), obj.name, N))
    if not out:
        raise ValueError("the CAD collection holds no mesh objects")
    return out


def cads_from_folder(folder: str | Path, up: str = "y") -> list[CadModel]:
    """A ShapeNet-layout folder, or a flat folder of model files grouped by subfolder (= category);
    ``up``: the axis up in the files (see ``core.pipeline.load_cad_model``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    if any(folder.glob(f"*/*/{SHAPENET_MESH.as_posix()}")):
        return cads_from_library(folder, up=up)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in CAD_SUFFIXES and p.is_file())
    if not files:
        raise FileNotFoundError(f"{folder}: no CAD models (.obj, .glb, .ply, ...) in it or its subfolders")
    return cads_from_files(files, up=up)


def count_models(settings) -> int | str:
    """How many models the panel's CAD source holds (for the panel), or why it holds none."""
    try:
        if settings.cad_source == "COLLECTION":
            coll = settings.cad_collection
            return sum(1 for o in coll.all_objects if o.type == "MESH") if coll else "choose a collection"
        if settings.cad_source == "FOLDER":
            folder = Path(bpy.path.abspath(settings.cad_folder))
            if not settings.cad_folder or not folder.is_dir():
                return "choose a folder"
            shapenet = sum(1 for _ in folder.glob(f"*/*/{SHAPENET_MESH.as_posix()}"))
            return shapenet or sum(1 for p in folder.rglob("*") if p.suffix.lower() in CAD_SUFFIXES)
        return settings.pool_size
    except OSError as e:
        return str(e)


# --------------------------------------------------------------------------- the work
@dataclass
class AlignInputs:
    scan_name: str
    scan: MeshData
    cads: list[CadModel]
    object_cads: dict[str, ObjectCad] = field(default_factory=dict)   # model key -> its object
    settings: PipelineSettings = field(default_factory=PipelineSettings)
    weights: str | None = None
    device: str = "cpu"


def pipeline_settings(props) -> PipelineSettings:
    """The panel's settings as the plain settings object the pipeline takes."""
    settings = PipelineSettings()
    settings.keypoints = type(settings.keypoints)(**{**settings.keypoints.__dict__, "max_keypoints": props.max_keypoints})
    settings.align.max_restarts = props.restarts
    settings.min_compatibility = props.min_compatibility
    settings.prune.min_observed = props.min_observed
    settings.prune.suppression_radius = props.suppression_radius
    settings.prune.min_support = props.min_support
    settings.prune.max_objects = props.max_objects or None
    return settings


def gather_inputs(context) -> AlignInputs:
    """Everything the pipeline needs, read from the scene and the panel (main thread only)."""
    props = context.scene.scan2cad
    scan_obj = props.scan_object or context.active_object
    if scan_obj is None or scan_obj.type != "MESH":
        raise ValueError("choose the scan: a mesh object (Import Scan, or select it)")
    object_cads: dict[str, ObjectCad] = {}
    if props.cad_source == "COLLECTION":
        if props.cad_collection is None:
            raise ValueError("choose the collection that holds the CAD models")
        members = [o for o in props.cad_collection.all_objects if o != scan_obj]
        object_cads = {c.model.key: c for c in cads_from_objects(members, props.default_category)}
        cads = [c.model for c in object_cads.values()]
    elif props.cad_source == "FOLDER":
        if not props.cad_folder:
            raise ValueError("choose the folder of CAD models")
        cads = cads_from_folder(bpy.path.abspath(props.cad_folder), props.cad_up)
    else:
        if not props.library_folder:
            raise ValueError("choose the library folder to draw the random pool from")
        cads = random_pool(bpy.path.abspath(props.library_folder), props.pool_size, seed=props.pool_seed,
                           up=props.cad_up)
    scan = mesh_data_of(scan_obj, world=True)
    problem = scan_size_problem(scan.vertices)  # a scan in mm would be voxelised at 1000 times its size
    if problem is not None:
        message, unit = problem
        fix = (f": scale it by {UNITS[unit]:g} and apply the scale, or import it again with Import Scan's Units: {unit}"
               if unit else "")
        raise ValueError(f"{scan_obj.name}: {message}{fix}")
    device = props.device.lower() if props.device else "cpu"
    return AlignInputs(scan_obj.name, scan, cads, object_cads,
                       pipeline_settings(props), props.weights_path or None, device)


class AlignJob:
    """The pipeline on a worker thread: progress and the current stage to read, cancel() to stop.

    ``run()`` does the same work on the calling thread (background mode, tests)."""

    def __init__(self, inputs: AlignInputs, predictor=None):
        self.inputs, self.predictor = inputs, predictor
        self.progress, self.stage = 0.0, "starting"
        self.result: AlignmentResult | None = None
        self.error: BaseException | None = None
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._guarded, name="scan2cad-align", daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        return self._thread is not None and not self._thread.is_alive()

    def _guarded(self) -> None:
        try:
            self.run()
        except BaseException as e:  # handed to the main thread, which reports it
            self.error = e

    def _report(self, stage: str, fraction: float) -> None:
        self.stage, self.progress = stage, fraction

    def run(self) -> AlignmentResult:
        if self.predictor is None:
            from ..model.inference import Predictor

            self.stage = "loading the network"
            self.predictor = Predictor(weights=self.inputs.weights, device=self.inputs.device)
        self.stage = "voxelising the scan"
        scan = scan_sdf_from_mesh(self.inputs.scan)
        if self.cancelled:
            raise Cancelled("cancelled")
        self.result = align_scene(scan, self.inputs.cads, self.predictor, self.inputs.settings,
                                  id_scan=self.inputs.scan_name, progress=self._report, cancel=lambda: self.cancelled)
        return self.result


# --------------------------------------------------------------------------- writing the scene
def confidence_colour(confidence: float) -> tuple[float, float, float, float]:
    """Red (0.5 or less) through yellow to green (0.9 or more)."""
    x = float(np.clip((confidence - 0.5) / 0.4, 0, 1))
    return (min(1.0, 2 * (1 - x)), min(1.0, 2 * x), 0.15, 1.0)


def remove_result(context) -> None:
    """Remove the previous result collection with its objects (and meshes only it used)."""
    coll = bpy.data.collections.get(RESULT_COLLECTION)
    if coll is None:
        return
    meshes = {o.data for o in coll.objects if o.type == "MESH"}
    for obj in list(coll.objects):
        bpy.data.objects.remove(obj)
    bpy.data.collections.remove(coll)
    for mesh in meshes:
        if mesh.users == 0 and mesh.get(scene.PROP_KEY) is not None:
            bpy.data.meshes.remove(mesh)


def apply_result(context, inputs: AlignInputs, result: AlignmentResult, colour_by_confidence: bool = True,
                 scan_display: str = "KEEP") -> list:
    """The result as linked duplicates in the "Scan2CAD Result" collection (replacing the
    previous one); all or nothing. Models from files share one mesh per model; a model that is
    a Blender object is placed as a duplicate linked to that object's own mesh."""
    files = [a for a in result.alignments if a.key not in inputs.object_cads]
    loaded = scene._load_cads(files, None)  # reads every file before the scene is touched
    with scene.scene_transaction():
        remove_result(context)
        coll = bpy.data.collections.new(RESULT_COLLECTION)
        context.scene.collection.children.link(coll)
        placed = scene._add_cads(files, loaded, RESULT_COLLECTION, colour_by_category=not colour_by_confidence)
        for a in result.alignments:
            oc = inputs.object_cads.get(a.key)
            if oc is None:
                continue
            source = bpy.data.objects[oc.object_name]
            obj = bpy.data.objects.new(f"{source.name}.placed", source.data)
            obj.matrix_world = scene.matrix_of(a.pose.matrix() @ oc.normaliser)
            obj["scan2cad_normaliser"] = oc.normaliser.reshape(-1).tolist()
            for k, v in (("scan2cad_key", a.key), ("scan2cad_category", a.catid), ("scan2cad_catid", a.catid),
                         ("scan2cad_id_cad", a.id_cad), ("scan2cad_index", result.alignments.index(a))):
                obj[k] = v
            obj["scan2cad_center"] = [float(c) for c in a.center]
            obj["scan2cad_bbox"] = [float(c) for c in a.bbox]
            for name, value in a.scores.items():
                obj[f"scan2cad_{name}"] = float(value)
            coll.objects.link(obj)
            placed.append(obj)
        if colour_by_confidence:
            for obj in placed:
                obj.color = confidence_colour(float(obj.get("scan2cad_confidence", 0.0)))
        scan_obj = bpy.data.objects.get(inputs.scan_name)
        if scan_obj is not None and scan_display != "KEEP":
            scan_obj.hide_set(scan_display == "HIDE")
            if scan_display == "TRANSPARENT":
                scan_obj.color = (*scan_obj.color[:3], 0.35)
                scan_obj.display_type = "SOLID"
    return placed


# --------------------------------------------------------------------------- reading results back
def _placed_objects(context) -> list:
    """The scene's placed CAD models, best first."""
    return sorted(scene.cad_objects(context.scene), key=lambda o: o.get("scan2cad_index", 0))


def _alignment_of(obj):
    """A placed object as an alignment (pose = its CAD frame -> scan), where it now stands."""
    from ..core.geometry import Pose
    from ..core.results import Alignment

    M = scene.matrix_world_array(obj)
    if "scan2cad_normaliser" in obj:  # a Blender object: its CAD frame is the normalised local frame
        M = M @ np.linalg.inv(np.array(obj["scan2cad_normaliser"], dtype=np.float64).reshape(4, 4))
    scores = {k[len("scan2cad_"):]: float(obj[k]) for k in obj.keys()
              if k.startswith("scan2cad_") and isinstance(obj[k], float)}
    key = str(obj[scene.PROP_KEY])
    catid, id_cad = str(obj.get("scan2cad_catid", key.split("_", 1)[0])), str(obj.get("scan2cad_id_cad", key.split("_", 1)[-1]))
    center = np.array(obj.get("scan2cad_center", [0.0, 0.0, 0.0]), dtype=np.float64)
    bbox = np.array(obj.get("scan2cad_bbox", [0.5, 0.5, 0.5]), dtype=np.float64)
    return Alignment(catid, id_cad, Pose.from_matrix(M), center, bbox, str(obj.get("scan2cad_sym", "__SYM_NONE")), scores)


def scene_alignments(context) -> list:
    """The placed models of the scene as alignments, best first, so they can be written as a
    benchmark CSV or result JSON; a model moved by hand is written where it now is."""
    return [_alignment_of(obj) for obj in _placed_objects(context)]


def scene_annotation(context, id_scan: str):
    """The placed models of the scene as a Scan2CAD annotation of ``id_scan`` (scan frame =
    world frame), with the keypoint pairs of the models posed from hand-marked pairs."""
    from ..core.annotations import AnnotatedModel, ScanAnnotation
    from ..core.geometry import Pose

    models = []
    for obj in _placed_objects(context):
        a = _alignment_of(obj)
        model = AnnotatedModel(a.catid, a.id_cad, a.sym, a.pose, a.center, a.bbox)
        if "scan2cad_keypoints_cad" in obj and "scan2cad_keypoints_scan" in obj:
            local = np.array(obj["scan2cad_keypoints_cad"], dtype=np.float64).reshape(-1, 3)
            M = scene.matrix_world_array(obj)
            model.keypoints_cad = local @ M[:3, :3].T + M[:3, 3]  # the format keeps them in the world frame
            model.keypoints_scan = np.array(obj["scan2cad_keypoints_scan"], dtype=np.float64).reshape(-1, 3)
        models.append(model)
    return ScanAnnotation(id_scan, Pose(np.zeros(3), np.array([1.0, 0, 0, 0]), np.ones(3)), models)
