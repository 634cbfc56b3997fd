"""Scenes in Blender: scans and posed CAD models in, .glb and preview pictures out.

The bpy-side helper the operators and the batch script share. Every file is read and
checked (by ``core``, without bpy) before the scene is touched, and whatever a failing
call had created is removed again, so a bad input leaves the user's scene as it was.

Conventions: the scan object sits in scan coordinates (metres, +Z up) with an identity
transform; a CAD object's mesh holds the raw CAD vertices (ShapeNet frame, +Y up) and
its ``matrix_world`` is the pose, so ``x_scan = matrix_world @ x_cad`` exactly as in the
annotations. Mesh files are read by ``core.meshes``, not by Blender's importers, whose
axis conversions would otherwise move the model out of its raw frame.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core.categories import category_name
from ..core.scene_glb import mesh_name, node_name
from ..core.datasets import Dataset, ShapeNetLibrary
from ..core.geometry import Pose
from ..core.meshes import MeshData, cad_box, load_cad_mesh, load_scan_mesh
from ..core.results import Alignment

SCAN_COLLECTION = "Scan"
CAD_COLLECTION = "CAD"
# Custom properties that mark what this add-on made; glTF export carries them as node extras.
PROP_SCAN = "scan2cad_scan"
PROP_KEY = "scan2cad_key"
CATEGORY_COLOURS = {
    "chair": (0.90, 0.45, 0.20), "table": (0.25, 0.55, 0.85), "cabinet": (0.55, 0.75, 0.30),
    "bookshelf": (0.70, 0.40, 0.70), "sofa": (0.85, 0.30, 0.40), "display": (0.30, 0.80, 0.80),
    "bathtub": (0.60, 0.60, 0.95), "trash bin": (0.85, 0.80, 0.25),
}


# --------------------------------------------------------------------------- safety
@contextlib.contextmanager
def scene_transaction():
    """Remove every object, mesh, material and collection created inside the block if it raises."""
    kinds = ("objects", "meshes", "materials", "collections", "cameras", "lights", "worlds")
    before = {k: set(getattr(bpy.data, k)) for k in kinds}
    try:
        yield
    except BaseException:
        for kind in kinds:  # objects first, so no mesh is still in use when it goes
            data = getattr(bpy.data, kind)
            for item in [i for i in data if i not in before[kind]]:
                data.remove(item)
        raise


@contextlib.contextmanager
def quiet_output(fds: tuple[int, ...] = (1,)):
    """Silence what Blender's C code and exporters print to these file descriptors;
    failures still surface, as the Python exceptions the operators raise."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    null = os.open(os.devnull, os.O_WRONLY)
    for fd in fds:
        os.dup2(null, fd)
    os.close(null)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, copy in zip(fds, saved):
            os.dup2(copy, fd)
            os.close(copy)


# --------------------------------------------------------------------------- building blocks
def ensure_collection(name: str, scene=None) -> bpy.types.Collection:
    scene = scene or bpy.context.scene
    coll = scene.collection.children.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
        scene.collection.children.link(coll)
    return coll


def mesh_from_arrays(name: str, data: MeshData) -> bpy.types.Mesh:
    """A Blender mesh from triangle arrays (with sRGB vertex colours when present)."""
    mesh = bpy.data.meshes.new(name)
    n_v, n_f = len(data.vertices), len(data.faces)
    mesh.vertices.add(n_v)
    mesh.loops.add(3 * n_f)
    mesh.polygons.add(n_f)
    mesh.attributes["position"].data.foreach_set("vector", data.vertices.astype(np.float32).ravel())
    mesh.attributes[".corner_vert"].data.foreach_set("value", data.faces.astype(np.int32).ravel())
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n_f, 3, dtype=np.int32))
    if data.colors is not None:
        colors = mesh.color_attributes.new(name="Col", type="BYTE_COLOR", domain="POINT")
        colors.data.foreach_set("color_srgb", (data.colors.astype(np.float32) / 255.0).ravel())
    mesh.update()
    if mesh.validate(verbose=False):  # True means it had to drop broken faces
        print(f"scan2cad: mesh {name!r} had degenerate faces; Blender removed them", file=sys.stderr)
    return mesh


def matrix_of(M: np.ndarray) -> Matrix:
    return Matrix([list(map(float, row)) for row in np.asarray(M, dtype=np.float64)])


def matrix_world_array(obj) -> np.ndarray:
    return np.array([list(row) for row in obj.matrix_world], dtype=np.float64)


# --------------------------------------------------------------------------- scans
def import_scan(path: str | Path, name: str | None = None, units: str = "m",
                unit_hint: str = "--units {unit}", up: str | None = None) -> bpy.types.Object:
    """Import a scan mesh (.ply/.obj/.glb) into the "Scan" collection, in scan coordinates
    (metres, +Z up: ``units`` and ``up`` say how the file's numbers are to be read; see
    ``load_scan_mesh``)."""
    path = Path(path)
    data = load_scan_mesh(path, units, unit_hint, up)  # reads and checks before the scene is touched
    with scene_transaction():
        return _add_scan(data, path, name)


def _add_scan(data: MeshData, path: Path, name: str | None) -> bpy.types.Object:
    name = name or path.stem.replace("_vh_clean_2", "")
    obj = bpy.data.objects.new(name, mesh_from_arrays(name, data))
    obj[PROP_SCAN] = str(path)
    obj.color = (0.82, 0.80, 0.76, 1.0)  # a quiet grey behind the coloured models in previews
    ensure_collection(SCAN_COLLECTION).objects.link(obj)
    return obj


# --------------------------------------------------------------------------- CAD models
@dataclass
class _LoadedCad:
    data: MeshData
    center: np.ndarray
    bbox: np.ndarray
    path: Path


def _load_cads(alignments: list[Alignment], library: ShapeNetLibrary | None) -> dict[str, _LoadedCad]:
    """Every distinct CAD mesh the alignments need, read once; raises before anything is built."""
    loaded: dict[str, _LoadedCad] = {}
    for a in alignments:
        if a.key in loaded:
            continue
        if a.cad_path and Path(a.cad_path).is_file():
            path = Path(a.cad_path)
        elif library is not None:
            path = library.get(a.catid, a.id_cad).path
        else:
            raise FileNotFoundError(f"CAD model {a.catid}/{a.id_cad}: no file and no CAD library to look it up in")
        data = load_cad_mesh(path)
        center, bbox = cad_box(data.vertices)
        loaded[a.key] = _LoadedCad(data, center, bbox, path)
    return loaded


def place_alignments(alignments: list[Alignment], library: ShapeNetLibrary | None = None,
                     collection: str = CAD_COLLECTION, colour_by_category: bool = True) -> list[bpy.types.Object]:
    """One object per alignment in ``collection``, ``matrix_world`` = its pose; instances of a
    model share one mesh. Custom properties carry category, model id, symmetry and scores."""
    cads = _load_cads(alignments, library)
    with scene_transaction():
        return _add_cads(alignments, cads, collection, colour_by_category)


def _add_cads(alignments: list[Alignment], cads: dict[str, _LoadedCad], collection: str,
              colour_by_category: bool) -> list[bpy.types.Object]:
    objects = []
    coll = ensure_collection(collection)
    meshes: dict[str, bpy.types.Mesh] = {}
    for i, a in enumerate(alignments):
        cad = cads[a.key]
        category = category_name(a.catid)
        if a.key not in meshes:
            meshes[a.key] = mesh_from_arrays(mesh_name(a), cad.data)
            meshes[a.key][PROP_KEY] = a.key
        obj = bpy.data.objects.new(node_name(a, i), meshes[a.key])
        obj.matrix_world = matrix_of(a.pose.matrix())
        obj[PROP_KEY] = a.key
        obj["scan2cad_index"] = i  # position in the result: best first, or annotation order
        obj["scan2cad_category"] = category
        obj["scan2cad_catid"] = a.catid
        obj["scan2cad_id_cad"] = a.id_cad
        obj["scan2cad_sym"] = a.sym
        obj["scan2cad_center"] = [float(c) for c in cad.center]
        obj["scan2cad_bbox"] = [float(c) for c in cad.bbox]
        for score, value in a.scores.items():
            obj[f"scan2cad_{score}"] = float(value)
        if colour_by_category:
            obj.color = (*CATEGORY_COLOURS.get(category, (0.6, 0.6, 0.6)), 1.0)
        coll.objects.link(obj)
        objects.append(obj)
    return objects


def annotation_alignments(dataset: Dataset, id_scan: str) -> list[Alignment]:
    """The annotated models of a scan as alignments in scan coordinates, in annotation order."""
    scan = dataset.annotation(id_scan)
    return [Alignment(m.catid, m.id_cad, Pose.from_matrix(scan.cad_to_scan(m)), m.center, m.bbox, m.sym)
            for m in scan.models]


def import_annotation(dataset_dir: str | Path, id_scan: str, with_scan: bool = True,
                      shapenet: str | Path | None = None, scans: str | Path | None = None) -> list[bpy.types.Object]:
    """Import a scan and place each of its annotated CAD models with its exact pose."""
    dataset = Dataset(dataset_dir, scans=scans, shapenet=shapenet)
    alignments = annotation_alignments(dataset, id_scan)
    # Read everything first: a missing or corrupt file fails before the scene is touched.
    scan_path = dataset.scan_mesh_path(id_scan) if with_scan else None
    scan_data = load_scan_mesh(scan_path) if scan_path else None
    cads = _load_cads(alignments, dataset.library())
    with scene_transaction():
        created = [_add_scan(scan_data, scan_path, id_scan)] if scan_data else []
        return created + _add_cads(alignments, cads, CAD_COLLECTION, True)


# --------------------------------------------------------------------------- export
def cad_objects(scene=None) -> list[bpy.types.Object]:
    scene = scene or bpy.context.scene
    return [o for o in scene.objects if PROP_KEY in o]


def scan_objects(scene=None) -> list[bpy.types.Object]:
    scene = scene or bpy.context.scene
    return [o for o in scene.objects if PROP_SCAN in o]


@contextlib.contextmanager
def _selection(objects):
    """Select exactly ``objects`` for the block, then restore the user's selection and active object."""
    view_layer = bpy.context.view_layer
    before = {o: o.select_get() for o in view_layer.objects}
    active = view_layer.objects.active
    try:
        for o in view_layer.objects:
            o.select_set(o in objects)
        yield
    finally:
        for o, selected in before.items():
            o.select_set(selected)
        view_layer.objects.active = active


def export_glb(path: str | Path, with_scan: bool = False) -> Path:
    """Write the CAD objects (and the scan, if asked) to .glb with Blender's glTF exporter.

    glTF is +Y up: the exporter turns each transform M into C M C^-1 (C: (x, y, z) -> (x, z, -y)).
    Custom properties go to node extras, so category, model id and scores travel with the file.
    """
    path = Path(path)
    objects = cad_objects() + (scan_objects() if with_scan else [])
    if not objects:
        raise ValueError("nothing to export: the scene has no Scan2CAD objects (import an annotation or align first)")
    if path.suffix.lower() != ".glb":
        raise ValueError(f"{path}: the export file must end in .glb")
    path.parent.mkdir(parents=True, exist_ok=True)
    with _selection(objects), quiet_output():
        result = bpy.ops.export_scene.gltf(
            filepath=str(path), export_format="GLB", use_selection=True, export_extras=True, export_yup=True,
            export_apply=False, export_cameras=False, export_lights=False, export_animations=False)
    if "FINISHED" not in result or not path.is_file():
        raise RuntimeError(f"{path}: Blender's glTF exporter did not write the file ({result})")
    return path


# --------------------------------------------------------------------------- preview
def render_preview(path: str | Path, width: int = 960, height: int = 720) -> Path:
    """Render the Scan2CAD objects from above at an angle with Workbench, to a PNG.

    The camera and every render setting are restored afterwards, so the user's scene keeps
    its own camera, engine and shading.
    """
    path = Path(path)
    objects = cad_objects() + scan_objects()
    if not objects:
        raise ValueError("nothing to render: the scene has no Scan2CAD objects")
    corners = np.array([list(o.matrix_world @ Vector(c)) for o in objects for c in o.bound_box])
    lo, hi = corners.min(0), corners.max(0)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 0.5)

    scene = bpy.context.scene
    render, shading = scene.render, scene.display.shading
    saved = dict(camera=scene.camera, engine=render.engine, x=render.resolution_x, y=render.resolution_y,
                 pct=render.resolution_percentage, filepath=render.filepath, fmt=render.image_settings.file_format,
                 mode=render.image_settings.color_mode, light=shading.light, color=shading.color_type,
                 cull=shading.show_backface_culling, cavity=shading.show_cavity)
    camera_data = bpy.data.cameras.new("scan2cad_preview")
    camera = bpy.data.objects.new("scan2cad_preview", camera_data)
    scene.collection.objects.link(camera)
    world = None
    if scene.world is None:  # Workbench renders the world colour as background
        world = scene.world = bpy.data.worlds.new("scan2cad_preview")
        world.color = (0.9, 0.9, 0.92)
    # The scan holds the very surfaces the models sit on; sinking it 1 cm along its
    # normals (which face the sensor) keeps it from flickering through the models.
    sinks = []
    for obj in scan_objects():
        mod = obj.modifiers.new("scan2cad_preview", "DISPLACE")
        mod.strength, mod.mid_level = -0.01, 0.0
        sinks.append((obj, mod))
    try:
        # From the -Y side, 35 degrees left, 55 degrees above the horizon, framing the bounding sphere.
        azimuth, elevation = math.radians(-125), math.radians(55)
        direction = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                              math.sin(elevation)])
        fov = 2 * math.atan(math.tan(camera_data.angle / 2) * min(width, height) / max(width, height))
        camera.location = Vector(centre + direction * radius / math.sin(fov / 2) * 1.05)
        camera.rotation_euler = Vector(-direction).to_track_quat("-Z", "Y").to_euler()
        camera_data.clip_end = radius * 10
        scene.camera = camera
        render.engine = "BLENDER_WORKBENCH"
        render.resolution_x, render.resolution_y, render.resolution_percentage = width, height, 100
        render.image_settings.file_format, render.image_settings.color_mode = "PNG", "RGB"
        render.filepath = str(path)
        # Object colours show categories; culling hides the room's near walls, whose
        # scanned faces point into the room, away from the camera.
        shading.light, shading.color_type = "STUDIO", "OBJECT"
        shading.show_backface_culling, shading.show_cavity = True, True
        path.parent.mkdir(parents=True, exist_ok=True)
        with quiet_output((1, 2)):  # GL start-up chatter on stderr is harmless
            bpy.ops.render.render(write_still=True)
    finally:
        for obj, mod in sinks:
            obj.modifiers.remove(mod)
        if world is not None:
            scene.world = None
            bpy.data.worlds.remove(world)
        scene.camera = saved["camera"]
        render.engine = saved["engine"]
        render.resolution_x, render.resolution_y, render.resolution_percentage = saved["x"], saved["y"], saved["pct"]
        render.filepath = saved["filepath"]
        render.image_settings.file_format, render.image_settings.color_mode = saved["fmt"], saved["mode"]
        shading.light, shading.color_type = saved["light"], saved["color"]
        shading.show_backface_culling, shading.show_cavity = saved["cull"], saved["cavity"]
        bpy.data.objects.remove(camera)
        bpy.data.cameras.remove(camera_data)
    if not path.is_file():
        raise RuntimeError(f"{path}: the preview render wrote no file")
    return path
