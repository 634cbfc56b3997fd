"""The small embedded demo dataset: one furnished room, a handful of simple CAD models.

Written in the real datasets' layouts (ShapeNet models, a ScanNet-style scan mesh, a
Scan2CAD ``full_annotations.json``) so the demo exercises the same readers real data
does. The scan is the room's surfaces with the placed models, with sensor-like noise
and holes; the full synthetic data generator (scanning simulation, SDF fusion) is a
separate, larger stage.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.annotations import AnnotatedModel, ScanAnnotation, write_annotations, write_appearances, derive_appearances
from ..core.geometry import SYM_NONE, SYM_ROTATE_UP_2, SYM_ROTATE_UP_INF, Pose, Z_UP_TO_Y_UP, axis_angle_to_quat, \
    matrix_to_quat, quat_multiply, trs_to_matrix, transform_points
from ..core.meshes import cad_box

DEMO_SCAN_ID = "scene_demo_00"


@dataclass
class DemoModel:
    name: str
    catid: str
    sym: str
    size: tuple[float, float, float]   # real-world width (x), height (y), depth (z) in metres
    parts: list                        # trimesh meshes in a metre-scale, +Y-up, front -Z frame

    @property
    def id_cad(self) -> str:
        return hashlib.md5(f"scan2cad-demo-{self.name}".encode()).hexdigest()


def _box(extents, center):
    import trimesh

    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _cylinder(radius, height, center, sections=32):
    import trimesh

    # trimesh cylinders run along +Z; turn them to stand on +Y.
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    m.apply_translation(center)
    return m


def demo_models() -> list[DemoModel]:
    leg = 0.05
    table = [_box((1.4, 0.04, 0.8), (0, 0.73, 0))] + [
        _box((leg, 0.71, leg), (sx * 0.62, 0.355, sz * 0.33)) for sx in (-1, 1) for sz in (-1, 1)]
    chair = [_box((0.45, 0.05, 0.45), (0, 0.45, 0)), _box((0.45, 0.45, 0.04), (0, 0.7, 0.205))] + [
        _box((0.04, 0.43, 0.04), (sx * 0.2, 0.215, sz * 0.2)) for sx in (-1, 1) for sz in (-1, 1)]
    cabinet = [_box((0.8, 0.95, 0.45), (0, 0.525, 0)), _box((0.76, 0.05, 0.42), (0, 0.025, 0.0)),
               _box((0.02, 0.15, 0.03), (0.3, 0.6, -0.235))]
    bin_ = [_cylinder(0.15, 0.4, (0, 0.2, 0))]
    display = [_box((0.55, 0.33, 0.03), (0, 0.28, 0)), _box((0.05, 0.12, 0.03), (0, 0.06, 0.02)),
               _box((0.22, 0.015, 0.16), (0, 0.0075, 0.02))]
    return [
        DemoModel("table", "04379243", SYM_ROTATE_UP_2, (1.4, 0.75, 0.8), table),
        DemoModel("chair", "03001627", SYM_NONE, (0.45, 0.92, 0.45), chair),
        DemoModel("cabinet", "02933112", SYM_NONE, (0.8, 1.0, 0.45), cabinet),
        DemoModel("trashbin", "02747177", SYM_ROTATE_UP_INF, (0.3, 0.4, 0.3), bin_),
        DemoModel("display", "03211117", SYM_NONE, (0.55, 0.445, 0.16), display),
    ]


def normalised_cad(model: DemoModel, origin_offset: np.ndarray):
    """The model in the ShapeNet v2 convention: box diagonal 1, origin left off-centre."""
    import trimesh

    mesh = trimesh.util.concatenate(model.parts)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / np.linalg.norm(hi - lo))
    mesh.apply_translation(origin_offset)  # ShapeNet origins sit wherever the modeller left them
    return mesh


# Scan frame (+Z up) from CAD frame (+Y up, front -Z): the CAD's front then faces +Y.
_CAD_TO_Z_UP = axis_angle_to_quat(np.array([1.0, 0, 0]), np.pi / 2)


def _placement(yaw_deg: float, xy, cad_vertices: np.ndarray, scale: np.ndarray) -> Pose:
    q = quat_multiply(axis_angle_to_quat(np.array([0, 0, 1.0]), np.radians(yaw_deg)), _CAD_TO_Z_UP)
    floor_offset = -scale[1] * cad_vertices[:, 1].min()  # rest the lowest point on the floor (z = 0)
    return Pose([xy[0], xy[1], floor_offset], q, scale)


def _quad(corner, u, v):
    """A rectangle from ``corner`` spanned by u and v, facing u x v (into the room)."""
    import trimesh

    c, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, u, v))
    return trimesh.Trimesh([c, c + u, c + u + v, c + v], [[0, 1, 2], [0, 2, 3]], process=False)


def _room_surfaces(width: float, depth: float, height: float):
    """Floor and four walls as single-sided surfaces facing inwards, as a scan sees them."""
    import trimesh

    return trimesh.util.concatenate([
        _quad((0, 0, 0), (width, 0, 0), (0, depth, 0)),
        _quad((0, 0, 0), (0, depth, 0), (0, 0, height)),
        _quad((width, 0, 0), (0, 0, height), (0, depth, 0)),
        _quad((0, 0, 0), (0, 0, height), (width, 0, 0)),
        _quad((0, depth, 0), (width, 0, 0), (0, 0, height)),
    ])


def make_demo_dataset(out_dir: str | Path, seed: int = 0) -> Path:
    """Write the demo dataset (ShapeNet models, a scan, annotations) into ``out_dir``."""
    import trimesh

    rng = np.random.default_rng(seed)
    out = Path(out_dir)
    models = {m.name: m for m in demo_models()}
    cads = {}
    for m in models.values():
        cad = normalised_cad(m, origin_offset=rng.uniform(-0.08, 0.08, 3) * np.array([1, 0, 1]) + [0, 0.12, 0])
        path = out / "shapenet" / m.catid / m.id_cad / "models" / "model_normalized.obj"
        path.parent.mkdir(parents=True, exist_ok=True)
        cad.export(path, include_normals=False, include_texture=False)
        cads[m.name] = cad

    width, depth, height = 5.0, 4.0, 2.6
    layout = [  # (model, yaw in degrees, x, y): front faces +Y at yaw 0
        ("table", 0.0, 2.5, 2.0), ("chair", 0.0, 2.1, 1.35), ("chair", 0.0, 2.9, 1.35),
        ("chair", 180.0, 2.5, 2.65), ("cabinet", 90.0, 4.72, 3.2), ("trashbin", 0.0, 0.3, 0.3),
        ("display", 180.0, 2.5, 2.15),
    ]
    scan_parts = [_room_surfaces(width, depth, height)]
    annotated = []
    for name, yaw, x, y in layout:
        m, cad = models[name], cads[name]
        ext = cad.bounds[1] - cad.bounds[0]
        scale = np.asarray(m.size) / ext * rng.uniform(0.97, 1.03, 3)
        pose = _placement(yaw, (x, y), np.asarray(cad.vertices), scale)
        if name == "display":  # stands on the table top
            table_top = models["table"].size[1]
            pose = Pose(pose.t + [0, 0, table_top], pose.q, pose.s)
        placed = cad.copy()
        placed.apply_transform(pose.matrix())
        scan_parts.append(placed)
        center, half = cad_box(np.asarray(cad.vertices))
        kp_cad = trimesh.sample.sample_surface(cad, 8, seed=int(rng.integers(1 << 31)))[0]
        kp_scan = transform_points(pose.matrix(), kp_cad) + rng.normal(0, 0.01, (8, 3))
        annotated.append((m, pose, center, half, transform_points(pose.matrix(), kp_cad), kp_scan))

    scan = trimesh.util.concatenate(scan_parts)
    v, f = trimesh.remesh.subdivide_to_size(scan.vertices, scan.faces, max_edge=0.08, max_iter=12)
    scan = trimesh.Trimesh(v, f, process=False)
    # A sensor sees surfaces with noise and misses parts of them: jitter, drop patches.
    centers = scan.triangles_center
    holes = rng.uniform([0, 0, 0], [width, depth, height], (25, 3))
    keep = np.min(np.linalg.norm(centers[:, None, :] - holes[None], axis=2), axis=1) > 0.25
    scan.update_faces(keep)
    scan.remove_unreferenced_vertices()
    scan.vertices = scan.vertices + rng.normal(0, 0.004, scan.vertices.shape)
    shade = 0.55 + 0.35 * (scan.vertices[:, 2:3] / height)
    base = np.array([[205, 190, 170]]) * shade + rng.normal(0, 6, (len(scan.vertices), 3))
    scan.visual.vertex_colors = np.hstack([np.clip(base, 0, 255), np.full((len(base), 1), 255)]).astype(np.uint8)
    scan_path = out / "scans" / DEMO_SCAN_ID / f"{DEMO_SCAN_ID}_vh_clean_2.ply"
    scan_path.parent.mkdir(parents=True, exist_ok=True)
    scan.export(scan_path, encoding="binary")

    # As in the real release, annotations live in a +Y-up world frame, not the scan frame.
    scan_to_world = Pose([0.3, -0.1, 0.2], matrix_to_quat(Z_UP_TO_Y_UP[:3, :3]), [1, 1, 1])
    W = scan_to_world.matrix()
    models_out = []
    for m, pose, center, half, kp_cad_scan, kp_scan in annotated:
        models_out.append(AnnotatedModel(
            catid=m.catid, id_cad=m.id_cad, sym=m.sym, pose_world=Pose.from_matrix(W @ pose.matrix()),
            center=center, bbox=half,
            keypoints_scan=transform_points(W, kp_scan), keypoints_cad=transform_points(W, kp_cad_scan)))
    scans = [ScanAnnotation(DEMO_SCAN_ID, scan_to_world, models_out,
                            id_alignment=hashlib.md5(b"demo-alignment").hexdigest()[:24])]
    write_annotations(out / "full_annotations.json", scans)
    write_appearances(out / "cad_appearances.json", derive_appearances(scans))
    return out
