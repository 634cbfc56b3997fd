"""A complete synthetic Scan2CAD dataset, in the real release's layout and formats::

    DIR/synth.json                 the parameters it was made with (a rerun resumes from it)
    DIR/full_annotations.json      Scan2CAD annotations (scan trs, per object catid/id/sym/trs/center/bbox/keypoints)
    DIR/cad_appearances.json
    DIR/splits/{train,val,test}.txt
    DIR/library.json               every CAD model: family, style, symmetry, split, real size
    DIR/shapenet/<catid>/<id>/models/model_normalized.obj
    DIR/scans/<id>/<id>_vh_clean_2.ply   the scan mesh (ScanNet frame: metres, +Z up): fused from the
                                         simulated sensor, or the scene's own surfaces (scan style clean)
    DIR/scans/<id>/<id>.vox              its SDF (3 cm, 15 cm truncation, unknown = -0.15)
    DIR/scans/<id>/scene.json            that scene's annotation entry and realism figures
    DIR/realism.json, realism.md         how partial and noisy the scans are, by class

Scenes are generated in parallel; each is written to a temporary folder and renamed
when complete, and the annotation files are written last, so an interrupted run leaves
nothing a later step could take for whole. The same parameters give the same bytes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..core.annotations import AnnotatedModel, ScanAnnotation, derive_appearances, parse_annotations, \
    annotations_to_json
from ..core.categories import benchmark_class
from ..core.fileio import write_json
from ..core.fusion import VOXEL
from ..core.geometry import Pose, Z_UP_TO_Y_UP, axis_angle_to_quat, matrix_to_quat, transform_points
from ..core.meshes import MeshData, cad_box
from ..core.progress import Progress
from ..core.scan_sdf import ScanSDF, scan_sdf_from_mesh
from ..core.voxels import VoxelGrid, write_voxel_grid
from .cad_library import FAMILIES, CadModel, make_model
from .rooms import ALL_KINDS, ROOM_KINDS, Room, make_room, shell_mesh
from .scanning import Camera, SceneGeometry, scan_room

SPLITS = ("train", "val", "test")
# sensor: a simulated hand-held RGB-D scan, fused (noise, holes, drift), as ScanNet's scans are;
# clean: the scene's own surfaces, as a finished reconstruction or a model set on a floor by hand is.
SCAN_STYLES = ("sensor", "clean")


@dataclass
class SynthSettings:
    scenes: int = 20
    seed: int = 0
    models_per_family: int = 24
    frames: int = 200
    kinds: list[str] = field(default_factory=lambda: list(ROOM_KINDS))
    max_objects: int = 30
    write_vox: bool = True
    image_width: int = 160
    scan_style: str = "sensor"

    def check(self) -> None:
        if self.scenes < 1:
            raise ValueError(f"--scenes must be at least 1, got {self.scenes}")
        if self.models_per_family < 3:
            raise ValueError(f"--models-per-family must be at least 3 (one per split), got {self.models_per_family}")
        if self.frames < 10:
            raise ValueError(f"--frames must be at least 10, got {self.frames}")
        unknown = [k for k in self.kinds if k not in ALL_KINDS]
        if unknown or not self.kinds:
            raise ValueError(f"unknown room kinds {unknown}; choose from {', '.join(ALL_KINDS)}")
        if self.scan_style not in SCAN_STYLES:
            raise ValueError(f"unknown scan style {self.scan_style!r}; choose from {', '.join(SCAN_STYLES)}")
        if not 4 <= self.max_objects <= 60:
            raise ValueError(f"--max-objects must be between 4 and 60, got {self.max_objects}")


# --------------------------------------------------------------------------- splits
def model_split(index: int, count: int) -> str:
    """Models of a family are split 70/15/15 by index, so train and test never share a model."""
    n_test = max(1, round(0.15 * count))
    n_val = max(1, round(0.15 * count))
    return "test" if index < n_test else "val" if index < n_test + n_val else "train"


def scene_splits(n: int, seed: int) -> dict[int, str]:
    n_test = max(1, round(0.15 * n))
    n_val = round(0.15 * n) if n >= 3 else 0
    order = np.random.default_rng([seed, 7]).permutation(n)
    return {int(i): ("test" if k < n_test else "val" if k < n_test + n_val else "train") for k, i in enumerate(order)}


def scene_id(index: int) -> str:
    return f"scene{index:04d}_00"


# --------------------------------------------------------------------------- colours
_FAMILY_COLOURS = {
    "chair": [(0.45, 0.28, 0.16), (0.15, 0.15, 0.17), (0.55, 0.12, 0.1), (0.7, 0.68, 0.62)],
    "table": [(0.62, 0.45, 0.3), (0.85, 0.83, 0.8), (0.3, 0.22, 0.15)],
    "sofa": [(0.35, 0.38, 0.45), (0.55, 0.5, 0.42), (0.2, 0.3, 0.25)],
    "cabinet": [(0.9, 0.88, 0.84), (0.55, 0.4, 0.28), (0.4, 0.42, 0.45)],
    "bookshelf": [(0.6, 0.45, 0.3), (0.9, 0.9, 0.88)],
    "display": [(0.08, 0.08, 0.09)], "bathtub": [(0.95, 0.95, 0.95)], "trash bin": [(0.3, 0.3, 0.32), (0.8, 0.8, 0.8)],
    "bed": [(0.85, 0.85, 0.9), (0.6, 0.7, 0.8)], "lamp": [(0.9, 0.85, 0.7)], "plant": [(0.25, 0.45, 0.2)],
    "piano": [(0.1, 0.08, 0.07)],
}


def scene_geometry(room: Room, rng) -> SceneGeometry:
    """Everything visible in one mesh, with the instance of every face and a colour per instance."""
    meshes, colours = [shell_mesh(room)], [rng.uniform([0.75, 0.72, 0.65], [0.92, 0.9, 0.86])]
    for p in room.placements:
        m = p.model.mesh.copy()
        m.apply_transform(p.pose.matrix())
        meshes.append(m)
        options = _FAMILY_COLOURS.get(p.model.family, [(0.6, 0.6, 0.6)])
        colours.append(np.clip(np.asarray(options[rng.integers(len(options))]) + rng.normal(0, 0.04, 3), 0, 1))
    for c in room.clutter:
        meshes.append(c)
        colours.append(rng.uniform(0.2, 0.9, 3))
    instance = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
    return SceneGeometry(trimesh.util.concatenate(meshes), instance, np.asarray(colours))


def clean_scan(geometry: SceneGeometry) -> tuple[trimesh.Trimesh, ScanSDF]:
    """The scene's surfaces as the scan mesh, coloured by instance, and its SDF as the pipeline
    voxelises any scan mesh (observed from virtual viewpoints).

    The faces are split to edges of at most a voxel, as dense as a reconstruction's at that
    resolution, so that vertices and face centres sample the surface as a fused mesh's do."""
    vertices, faces, source = trimesh.remesh.subdivide_to_size(geometry.mesh.vertices, geometry.mesh.faces,
                                                               max_edge=VOXEL, return_index=True)
    # Instances share no vertex, so each vertex takes the colour of its faces' instance.
    instance = np.zeros(len(vertices), dtype=np.int64)
    instance[faces.ravel()] = np.repeat(geometry.face_instance[source], 3)
    colours = np.round(255 * geometry.colours[instance]).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
    return mesh, scan_sdf_from_mesh(MeshData(np.asarray(mesh.vertices), np.asarray(mesh.faces)))


# --------------------------------------------------------------------------- annotation
def _farthest_points(points: np.ndarray, k: int, rng) -> np.ndarray:
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < min(k, len(points)):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen)


def _surface_tree(mesh: trimesh.Trimesh) -> cKDTree:
    """Vertices and face centres of a mesh: about a centimetre apart for a 3 cm scan mesh."""
    return cKDTree(np.vstack([mesh.vertices, mesh.triangles_center]))


def annotate_scene(room: Room, scan: trimesh.Trimesh, rng, min_completeness: float = 0.1):
    """Annotations of the objects the scan shows (as annotators only annotate what they see),
    with keypoint pairs clicked on visible, salient spots; and each object's completeness."""
    tree = _surface_tree(scan)
    models, figures = [], []
    for p in room.placements:
        true_pts, _ = trimesh.sample.sample_surface(p.model.mesh, 3000, seed=int(rng.integers(1 << 31)))
        true_scan = transform_points(p.pose.matrix(), true_pts)
        dist, _ = tree.query(true_scan, k=1)
        completeness = float(np.mean(dist <= 0.03))
        figures.append({"family": p.model.family, "class": benchmark_class(p.model.catid),
                        "completeness": completeness, "annotated": completeness >= min_completeness})
        if completeness < min_completeness:
            continue
        # Annotators click corners and edges that they can see in the scan.
        corners = np.asarray(p.model.mesh.vertices)
        candidates = np.vstack([corners, true_pts[:500]])
        cand_scan = transform_points(p.pose.matrix(), candidates)
        d, nearest = tree.query(cand_scan, k=1)
        visible = np.flatnonzero(d <= 0.03)
        if len(visible) < 4:
            figures[-1]["annotated"] = False
            continue
        pick = visible[_farthest_points(cand_scan[visible], int(rng.integers(6, 11)), rng)]
        kp_cad = cand_scan[pick]
        kp_scan = tree.data[nearest[pick]] + rng.normal(0, 0.01, (len(pick), 3))  # a click is never exact
        center, half = cad_box(np.asarray(p.model.mesh.vertices))
        models.append((p, center, half, kp_scan, kp_cad))
    return models, figures


def scan_accuracy(scan: trimesh.Trimesh, geometry: SceneGeometry, rng) -> dict:
    """Distances from the scan's vertices to the true surfaces (cm)."""
    truth, _ = trimesh.sample.sample_surface(geometry.mesh, 600_000, seed=int(rng.integers(1 << 31)))
    dist, _ = cKDTree(truth).query(np.asarray(scan.vertices), k=1)
    return {"median_cm": float(100 * np.median(dist)), "p90_cm": float(100 * np.percentile(dist, 90)),
            "mean_cm": float(100 * dist.mean())}


# --------------------------------------------------------------------------- one scene
_WORKER_MODELS: dict[str, list[CadModel]] = {}


def _init_worker(models_by_split):
    _WORKER_MODELS.clear()
    _WORKER_MODELS.update(models_by_split)


def generate_scene(out: str, index: int, split: str, settings: dict) -> dict:
    """Make, scan and annotate scene ``index``; write it to ``scans/<id>/`` atomically."""
    s = SynthSettings(**settings)
    rng = np.random.default_rng([s.seed, index, 11])
    id_scan = scene_id(index)
    started = time.perf_counter()
    kinds = list(s.kinds)
    weights = np.array([ALL_KINDS[k] for k in kinds])
    room = make_room(_WORKER_MODELS[split], rng, kind=str(rng.choice(kinds, p=weights / weights.sum())),
                     max_objects=s.max_objects)
    geometry = scene_geometry(room, rng)
    camera = Camera(width=s.image_width, height=s.image_width * 3 // 4)
    if s.scan_style == "clean":
        scan, sdf = clean_scan(geometry)
        grid, known, n_frames = sdf.to_voxel_grid(), sdf.known, 0
    else:
        volume, scan, n_frames = scan_room(geometry, room, rng, s.frames, camera)
        grid = VoxelGrid(volume.release_sdf(), volume.voxel, volume.grid2world())
        known = volume.weight > 0
    models, figures = annotate_scene(room, scan, rng)

    # As in the release, annotations live in a world frame: the scan turned about its up
    # axis, moved, and made +Y up.
    yaw = axis_angle_to_quat(np.array([0, 0, 1.0]), rng.uniform(0, 2 * np.pi))
    to_world = Pose(rng.uniform(-2, 2, 3), matrix_to_quat(Z_UP_TO_Y_UP[:3, :3] @ Pose([0, 0, 0], yaw, [1, 1, 1]).R),
                    [1, 1, 1])
    W = to_world.matrix()
    annotated = [AnnotatedModel(p.model.catid, p.model.id_cad, p.model.sym, Pose.from_matrix(W @ p.pose.matrix()),
                                center, half, transform_points(W, kp_scan), transform_points(W, kp_cad))
                 for p, center, half, kp_scan, kp_cad in models]
    annotation = ScanAnnotation(id_scan, to_world, annotated,
                                id_alignment=hashlib.md5(f"{s.seed}/{index}".encode()).hexdigest()[:24])
    realism = {"id_scan": id_scan, "kind": room.kind, "split": split, "scan_style": s.scan_style, "objects": figures,
               "accuracy": scan_accuracy(scan, geometry, rng), "unknown_share": float(1 - known.mean()),
               "frames": n_frames, "room_m": [float(v) for v in room.bounds[1]] + [float(room.height)],
               "scan_vertices": int(len(scan.vertices)), "clutter": len(room.clutter)}

    final = Path(out) / "scans" / id_scan
    tmp = Path(out) / "scans" / f".tmp-{id_scan}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    scan.export(tmp / f"{id_scan}_vh_clean_2.ply", encoding="binary")
    if s.write_vox:
        write_voxel_grid(tmp / f"{id_scan}.vox", grid)
    write_json(tmp / "scene.json", {"annotation": annotations_to_json([annotation])[0], "realism": realism}, indent=1)
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return {"id_scan": id_scan, "seconds": time.perf_counter() - started, "objects": len(annotated)}


# --------------------------------------------------------------------------- the dataset
def build_library(out: Path, settings: SynthSettings, workers: int = 1) -> dict[str, list[CadModel]]:
    by_split: dict[str, list[CadModel]] = {s: [] for s in SPLITS}
    records = []
    draws = [(fam.name, settings.seed, i) for fam in FAMILIES for i in range(settings.models_per_family)]
    # Each model is drawn from its own seeded generator, so workers change only the time (the
    # symmetry probe makes a 576-model library take about 90 s on one core).
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            models = list(pool.map(make_model, *zip(*draws), chunksize=8))
    else:
        models = [make_model(*d) for d in draws]
    for (_, _, i), m in zip(draws, models):
        split = model_split(i, settings.models_per_family)
        by_split[split].append(m)
        path = out / "shapenet" / m.catid / m.id_cad / "models" / "model_normalized.obj"
        if not path.is_file():
            with_tmp = path.with_name(path.name + ".tmp")
            path.parent.mkdir(parents=True, exist_ok=True)
            m.mesh.export(with_tmp, file_type="obj", include_normals=False, include_texture=False)
            with_tmp.rename(path)
        records.append({"catid_cad": m.catid, "id_cad": m.id_cad, "family": m.family, "style": m.style,
                        "sym": m.sym, "split": split, "real_size_m": [float(v) for v in m.real_size]})
    write_json(out / "library.json", records, indent=1)
    return by_split


def make_dataset(out: str | Path, settings: SynthSettings, workers: int | None = None, overwrite: bool = False,
                 progress: bool = True) -> Path:
    settings.check()
    out = Path(out)
    params = asdict(settings)
    marker = out / "synth.json"
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file, not a folder")
    if out.exists() and any(out.iterdir()):
        previous = json.loads(marker.read_text()) if marker.is_file() else None
        if previous is None:  # never delete what this command did not make, --overwrite or not
            raise ValueError(f"{out} is not empty and is not a dataset this command made; choose another folder")
        previous.setdefault("scan_style", "sensor")  # datasets from before the setting were all sensor scans
        if overwrite:
            shutil.rmtree(out)
        elif previous != params:
            raise ValueError(f"{out} holds a dataset made with other parameters; choose another folder or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    write_json(marker, params, indent=1)

    cores = max(1, workers or os.cpu_count() or 1)
    models = build_library(out, settings, cores)
    splits = scene_splits(settings.scenes, settings.seed)
    todo = [i for i in range(settings.scenes) if not (out / "scans" / scene_id(i) / "scene.json").is_file()]
    workers = min(cores, len(todo) or 1)
    bar = Progress(len(todo), "synth") if progress and todo else None

    def report(done):
        if bar:
            bar.update(note=f"{done['id_scan']}: {done['objects']} objects, {done['seconds']:.0f} s")

    if workers == 1:  # in this process: no start-up cost, and easy to debug
        _init_worker(models)
        for i in todo:
            report(generate_scene(str(out), i, splits[i], params))
    elif todo:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(models,)) as pool:
            for f in [pool.submit(generate_scene, str(out), i, splits[i], params) for i in todo]:
                report(f.result())
    for tmp in (out / "scans").glob(".tmp-*"):
        shutil.rmtree(tmp)

    # The dataset files, from the finished scenes, in scene order.
    records = [json.loads((out / "scans" / scene_id(i) / "scene.json").read_text()) for i in range(settings.scenes)]
    scans = parse_annotations([r["annotation"] for r in records], out / "scans")
    write_json(out / "full_annotations.json", annotations_to_json(scans))
    write_json(out / "cad_appearances.json", derive_appearances(scans))
    for split in SPLITS:
        ids = [scene_id(i) for i in range(settings.scenes) if splits[i] == split]
        path = out / "splits" / f"{split}.txt"
        path.parent.mkdir(exist_ok=True)
        path.write_text("".join(f"{i}\n" for i in ids))
    from .realism import write_realism_report

    write_realism_report(out, [r["realism"] for r in records])
    return out
