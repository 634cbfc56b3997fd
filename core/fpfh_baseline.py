"""The paper's hand-crafted baseline (its appendix, "Baseline Method Details"): FPFH
descriptors matched between scan and CAD keypoints, and RANSAC over up-right poses.

1. Scan: the observed surface voxels of the scan SDF (3 cm), moved onto the surface along
   the SDF gradient, which also gives their normals (pointing into free space). Keypoints:
   the same Harris 3D keypoints the network is asked about.
2. Each CAD model at a fixed scale, its class's average scale over a training set (the
   paper's choice: the baseline cannot estimate scale), stood up (+Y up to +Z up): its
   surface sampled and thinned to the scan's 3 cm, normals pointed away from its box centre;
   keypoints: Harris 3D on its distance field at 3 cm, the same detector as the scan's.
3. FPFH descriptors (Open3D's implementation) over each thinned cloud; a keypoint takes the
   descriptor of its nearest point.
4. Correspondences: a scan keypoint and a CAD keypoint whose heights (above the scan's floor,
   above the model's bottom) differ by less than 0.8 m and whose descriptors are closer
   than ``max_descriptor_distance``; at most the 8 closest per scan keypoint.
5. RANSAC per model: 3 random correspondences give the rotation about +Z and the translation
   (a closed form); inliers lie within 0.20 m. Greedy over all models: the model with the
   most inlier scan keypoints is placed (pose refitted on its inliers), its inliers and the
   scan keypoints inside its box are marked off, and the others are matched again, until no
   model reaches ``min_inliers``. (The paper takes the models one after another; taking the
   best-supported first does not depend on the order the CAD set happens to list them in.)

Open3D is optional (``pip install 'scan2cad[baselines]'``; its Linux wheel needs the
system's libusb-1.0); nothing else in the project needs it.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .categories import benchmark_class
from .geometry import Pose, matrix_to_quat
from .keypoints import HarrisSettings, harris_keypoints
from .meshes import MeshData
from .pipeline import CadModel, StageClock, prepare_scan
from .results import AlignmentResult
from .scan_sdf import ScanSDF

STAGES = ("voxelize", "keypoints", "descriptors", "registration")
# CAD frame (+Y up) to scan frame (+Z up): a quarter turn about +X.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class FpfhSettings:
    """The paper's fixed figures (0.8 m, top 8, 0.20 m) and ours, tuned on validation scenes
    (docs/BENCHMARKS.md)."""

    voxel: float = 0.03                 # m: the point spacing of both clouds (the scan SDF's voxel)
    normal_radius: float = 0.08         # m: neighbourhood of the CAD normals
    feature_radius: float = 0.25        # m: FPFH support radius
    max_height_difference: float = 0.8  # m (paper)
    top_k: int = 8                      # correspondences per scan keypoint (paper)
    max_descriptor_distance: float = float("inf")  # L2 between FPFH histograms (each sums to 300)
    inlier_distance: float = 0.20       # m (paper)
    iterations: int = 2000              # RANSAC hypotheses per model and round
    min_inliers: int = 4                # scan keypoints a placed model must explain
    max_objects: int = 40
    # benchmark class -> (3,) fixed scale; the shipped table is the synthetic training set's
    class_scales: dict[str, list[float]] = field(default_factory=lambda: default_class_scales())
    keypoints: HarrisSettings = field(default_factory=HarrisSettings)
    seed: int = 0


def _require_open3d():
    try:
        import open3d
    except ImportError as e:  # missing, or its shared libraries (libusb-1.0 on Linux) are
        raise RuntimeError("the FPFH baseline needs Open3D: pip install 'scan2cad[baselines]' (on Linux also the "
                           f"system's libusb-1.0, e.g. apt-get install libusb-1.0-0); import failed: {e}") from None
    return open3d


def class_average_scales(annotations) -> dict[str, list[float]]:
    """Benchmark class -> mean per-axis scale of its annotated models (the paper's fixed scale
    for the baselines, taken from the training scans); ``"*"`` holds the mean over all."""
    by_class: dict[str, list[np.ndarray]] = {}
    for scan in annotations:
        for m in scan.models:
            scale = np.linalg.norm(scan.cad_to_scan(m)[:3, :3], axis=0)
            by_class.setdefault(benchmark_class(m.catid), []).append(scale)
            by_class.setdefault("*", []).append(scale)
    return {k: np.mean(v, axis=0).round(4).tolist() for k, v in sorted(by_class.items())}


CLASS_SCALES_FILE = Path(__file__).with_name("class_scales.json")


def default_class_scales() -> dict[str, list[float]]:
    """The shipped table (``core/class_scales.json``; its ``command`` says how it was made)."""
    from .fileio import load_json

    return load_json(CLASS_SCALES_FILE)["scales"]


def _scale_of(catid: str, table: dict[str, list[float]]) -> np.ndarray:
    scale = table.get(benchmark_class(catid), table.get("*"))
    if scale is None:
        raise ValueError(f"no fixed scale for class {benchmark_class(catid)!r} (the FPFH baseline needs a table of "
                         "class average scales; make one with 'scan2cad class-scales')")
    return np.asarray(scale, dtype=np.float64)


# --------------------------------------------------------------------------- point clouds
def scan_points(scan: ScanSDF) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points on the observed surface and their (N, 3) unit normals, from the SDF."""
    ijk = scan.surface_voxels()
    shape = np.array(scan.shape)
    grad = np.zeros((len(ijk), 3))
    for a in range(3):
        hi, lo = ijk.copy(), ijk.copy()
        hi[:, a] = np.minimum(hi[:, a] + 1, shape[a] - 1)
        lo[:, a] = np.maximum(lo[:, a] - 1, 0)
        grad[:, a] = (scan.sdf[tuple(hi.T)] - scan.sdf[tuple(lo.T)]) / 2
    grad = grad @ scan.grid2world[:3, :3].T / scan.voxel ** 2  # index steps to metres (an isotropic grid)
    length = np.linalg.norm(grad, axis=1)
    ok = length > 1e-6
    normals = grad[ok] / length[ok, None]
    values = scan.sdf[tuple(ijk[ok].T)].astype(np.float64)
    return scan.grid_to_world(ijk[ok]) - values[:, None] * normals, normals


def _thin(points: np.ndarray, normals: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per ``spacing`` cell (the first), so both clouds have the scan's density. The
    cells start at the cloud's lowest corner, so that a model's cloud does not depend on where
    its file leaves the origin."""
    cells = np.floor((points - points.min(0)) / spacing).astype(np.int64) if len(points) else np.zeros((0, 3), np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    first.sort()
    return points[first], normals[first]


@dataclass
class CadCloud:
    points: np.ndarray      # (N, 3) stood up and scaled, metres
    normals: np.ndarray     # (N, 3)
    keypoints: np.ndarray   # (K, 3)
    scale: np.ndarray       # (3,) the fixed scale, CAD axes
    bottom: float           # lowest z of the stood-up model


def cad_cloud(mesh: MeshData, center: np.ndarray, scale: np.ndarray, settings: FpfhSettings) -> CadCloud:
    import trimesh
    from scipy.spatial import cKDTree

    local = (mesh.vertices * scale) @ Y_UP_TO_Z_UP.T
    tm = trimesh.Trimesh(local, mesh.faces, process=False)
    count = int(np.clip(tm.area / (settings.voxel / 3) ** 2, 5_000, 60_000))
    samples, faces = trimesh.sample.sample_surface(tm, count, seed=settings.seed)
    normals = tm.face_normals[faces]
    # Mesh windings are not to be trusted (ShapeNet's are not): point normals away from the centre.
    centre = (center * scale) @ Y_UP_TO_Z_UP.T
    normals = np.where(np.sum(normals * (samples - centre), axis=1, keepdims=True) < 0, -normals, normals)
    points, normals = _thin(samples, normals, settings.voxel)
    # Harris on the model's distance field, on the scan's grid spacing.
    lo = samples.min(0) - 4 * settings.voxel
    dims = np.ceil((samples.max(0) + 4 * settings.voxel - lo) / settings.voxel).astype(int) + 1
    grid2world = np.eye(4)
    grid2world[:3, :3] *= settings.voxel
    grid2world[:3, 3] = lo
    centres = np.indices(dims).reshape(3, -1).T * settings.voxel + lo
    dist, _ = cKDTree(samples).query(centres, k=1, workers=-1)
    truncation = 5 * settings.voxel
    field = ScanSDF(np.minimum(dist, truncation).astype(np.float32).reshape(dims), np.ones(dims, dtype=bool),
                    grid2world, settings.voxel, truncation)
    keypoints = harris_keypoints(field, settings.keypoints).positions
    return CadCloud(points, normals, keypoints, scale, float(local[:, 2].min()))


def fpfh_at(points: np.ndarray, normals: np.ndarray, queries: np.ndarray, radius: float) -> np.ndarray:
    """(Q, 33) FPFH descriptors of the cloud's points nearest to ``queries``."""
    from scipy.spatial import cKDTree

    o3d = _require_open3d()
    # Open3D's descriptors of a CAD cloud change with the last bits of its coordinates: the
    # same cloud from a file with another origin (points 2e-16 m apart once both are taken
    # from their lowest corner) had histogram bins up to 2 apart, of a feature's 100. Taken
    # from the lowest corner and rounded to a nanometre, the numbers, and so the
    # descriptors, are the same wherever the model's file leaves its origin.
    corner = points.min(0) if len(points) else np.zeros(3)
    points = np.round(points - corner, 9)
    normals = np.round(normals, 9)
    queries = np.asarray(queries, dtype=np.float64).reshape(-1, 3) - corner
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    features = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100))
    descriptors = np.asarray(features.data).T
    if len(queries) == 0:
        return np.zeros((0, descriptors.shape[1]))
    _, nearest = cKDTree(points).query(queries, k=1)
    return descriptors[nearest]


# --------------------------------------------------------------------------- matching and RANSAC
def correspondences(scan_desc: np.ndarray, scan_heights: np.ndarray, cad_desc: np.ndarray, cad_heights: np.ndarray,
                    settings: FpfhSettings) -> np.ndarray:
    """(C, 2) (scan keypoint, CAD keypoint) pairs: close heights and descriptors, the top k per scan keypoint."""
    if not len(scan_desc) or not len(cad_desc):
        return np.zeros((0, 2), dtype=np.int64)
    d2 = (np.sum(scan_desc ** 2, 1)[:, None] + np.sum(cad_desc ** 2, 1)[None] - 2 * scan_desc @ cad_desc.T)
    dist = np.sqrt(np.maximum(d2, 0))
    dist[np.abs(scan_heights[:, None] - cad_heights[None]) >= settings.max_height_difference] = np.inf
    dist[dist >= settings.max_descriptor_distance] = np.inf
    k = min(settings.top_k, dist.shape[1])
    best = np.argsort(dist, axis=1, kind="stable")[:, :k]
    rows = np.repeat(np.arange(len(dist)), k)
    cols = best.ravel()
    ok = np.isfinite(dist[rows, cols])
    return np.stack([rows[ok], cols[ok]], 1)


def _yaw_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation about +Z and translation with b = Rz a + t, batched: a, b (H, n, 3)
    -> angles (H,), translations (H, 3)."""
    ca, cb = a.mean(1), b.mean(1)
    pa, pb = a - ca[:, None], b - cb[:, None]
    cross = np.sum(pa[..., 0] * pb[..., 1] - pa[..., 1] * pb[..., 0], axis=1)
    dot = np.sum(pa[..., 0] * pb[..., 0] + pa[..., 1] * pb[..., 1], axis=1)
    angle = np.arctan2(cross, dot)
    c, s = np.cos(angle), np.sin(angle)
    rotated = np.stack([c * ca[:, 0] - s * ca[:, 1], s * ca[:, 0] + c * ca[:, 1], ca[:, 2]], 1)
    return angle, cb - rotated


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Registration:
    inliers: np.ndarray   # scan keypoint indices explained by the pose
    angle: float
    translation: np.ndarray


def ransac(scan_kp: np.ndarray, cad_kp: np.ndarray, pairs: np.ndarray, settings: FpfhSettings,
           rng: np.random.Generator) -> Registration | None:
    """The best up-right pose for one model's correspondences (None without 3 usable ones)."""
    if len(np.unique(pairs[:, 0])) < 3:
        return None
    # Correspondences grouped by scan keypoint, so inliers count scan keypoints, not pairs.
    pairs = pairs[np.argsort(pairs[:, 0], kind="stable")]
    a, b = cad_kp[pairs[:, 1]], scan_kp[pairs[:, 0]]
    starts = np.flatnonzero(np.r_[True, pairs[1:, 0] != pairs[:-1, 0]])
    pick = rng.integers(len(pairs), size=(settings.iterations, 3))
    sa, sb = a[pick], b[pick]
    # Cheap rejections: three distinct, spread scan points whose distances the CAD points repeat.
    edges = [(0, 1), (1, 2), (0, 2)]
    db = np.stack([np.linalg.norm(sb[:, i] - sb[:, j], axis=1) for i, j in edges], 1)
    da = np.stack([np.linalg.norm(sa[:, i] - sa[:, j], axis=1) for i, j in edges], 1)
    ok = np.all(db > 2 * settings.voxel, axis=1) & np.all(np.abs(db - da) < settings.inlier_distance, axis=1)
    if not ok.any():
        return None
    angle, t = _yaw_fit(sa[ok], sb[ok])
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    moved = np.stack([c * a[None, :, 0] - s * a[None, :, 1], s * a[None, :, 0] + c * a[None, :, 1],
                      np.broadcast_to(a[None, :, 2], (len(angle), len(a)))], 2) + t[:, None]
    hit = np.linalg.norm(moved - b[None], axis=2) < settings.inlier_distance
    per_keypoint = np.logical_or.reduceat(hit, starts, axis=1)
    best = int(np.argmax(per_keypoint.sum(1)))
    # Refit on the inliers: for each inlier scan keypoint, its closest CAD keypoint under the pose.
    residual = np.linalg.norm(moved[best] - b, axis=1)
    chosen = []
    for lo, hi in zip(starts, np.r_[starts[1:], len(pairs)]):
        j = lo + int(np.argmin(residual[lo:hi]))
        if residual[j] < settings.inlier_distance:
            chosen.append(j)
    chosen = np.asarray(chosen, dtype=np.int64)
    if len(chosen) < 3:
        return None
    angle_fit, t_fit = _yaw_fit(a[chosen][None], b[chosen][None])
    R = _rz(float(angle_fit[0]))
    final = np.linalg.norm(a[chosen] @ R.T + t_fit[0] - b[chosen], axis=1) < settings.inlier_distance
    if final.sum() < per_keypoint[best].sum():  # the refit lost inliers: keep the sampled pose
        return Registration(pairs[chosen, 0], float(angle[best]), t[best])
    return Registration(pairs[chosen[final], 0], float(angle_fit[0]), t_fit[0])


# --------------------------------------------------------------------------- the scene
def align_scene_fpfh(scan: ScanSDF | str | Path, cads: list[CadModel], settings: FpfhSettings | None = None,
                     id_scan: str = "", units: str = "m", progress: Callable[[str, float], None] | None = None,
                     cancel: Callable[[], bool] | None = None, up: str | None = None) -> AlignmentResult:
    """Posed CAD models for a scan (an SDF, a ``.vox`` or a mesh file), best supported first;
    ``progress`` and ``cancel`` as for :func:`core.pipeline.align_scene`."""
    _require_open3d()
    settings = settings or FpfhSettings()
    if not cads:
        raise ValueError("no CAD models to align: give at least one")
    done = StageClock(STAGES, progress, cancel)
    seconds = done.seconds

    scan, scan_path, file_to_scan = prepare_scan(scan, units, up)
    done("voxelize")

    scan_kp = harris_keypoints(scan, settings.keypoints).positions
    done("keypoints")

    points, normals = _thin(*scan_points(scan), settings.voxel)
    floor = float(np.percentile(points[:, 2], 1)) if len(points) else 0.0
    scan_desc = fpfh_at(points, normals, scan_kp, settings.feature_radius)
    clouds, model_pairs = [], []
    for cad in cads:
        cloud = cad_cloud(cad.mesh(), cad.center, _scale_of(cad.catid, settings.class_scales), settings)
        desc = fpfh_at(cloud.points, cloud.normals, cloud.keypoints, settings.feature_radius)
        clouds.append(cloud)
        model_pairs.append(correspondences(scan_desc, scan_kp[:, 2] - floor, desc, cloud.keypoints[:, 2] - cloud.bottom,
                                           settings))
    done("descriptors")

    available = np.ones(len(scan_kp), dtype=bool)
    placed_count = np.zeros(len(cads), dtype=int)
    cache: dict[int, Registration | None] = {}
    alignments = []
    for round_ in range(settings.max_objects):
        for m, cad in enumerate(cads):
            if m in cache or (cad.max_count is not None and placed_count[m] >= cad.max_count):
                continue
            pairs = model_pairs[m][available[model_pairs[m][:, 0]]]
            cache[m] = ransac(scan_kp, clouds[m].keypoints, pairs, settings,
                              np.random.default_rng([settings.seed, m, round_]))
        scored = [(len(r.inliers), -m) for m, r in cache.items() if r is not None
                  and (cads[m].max_count is None or placed_count[m] < cads[m].max_count)]
        if not scored or max(scored)[0] < settings.min_inliers:
            break
        m = -max(scored)[1]
        reg, cad, cloud = cache[m], cads[m], clouds[m]
        R = _rz(reg.angle) @ Y_UP_TO_Z_UP
        pose = Pose(reg.translation, matrix_to_quat(R), cloud.scale)
        # Scan keypoints used up: the inliers and every one inside the placed model's box.
        raw = ((scan_kp - reg.translation) @ R) / cloud.scale
        inside = np.all(np.abs(raw - cad.center) <= cad.bbox, axis=1)
        used = inside.copy()
        used[reg.inliers] = True
        newly = used & available
        available &= ~used
        placed_count[m] += 1
        scores = {"support": float(len(reg.inliers)), "confidence": len(reg.inliers) / max(len(cloud.keypoints), 1),
                  "correspondences": float(len(model_pairs[m]))}
        alignments.append(cad.alignment(pose, scores))
        # Only models whose pairs touched the keypoints just marked off must be matched again.
        for k in list(cache):
            if k == m or (len(model_pairs[k]) and newly[model_pairs[k][:, 0]].any()):
                del cache[k]
    done("registration")

    info = {"method": "fpfh", "seconds": seconds, "keypoints": int(len(scan_kp)), "cad_models": len(cads),
            "pairs_kept": int(sum(len(p) for p in model_pairs)), "pairs_tested": int(len(scan_kp) * len(cads)),
            "scan_voxels": list(scan.shape)}
    return AlignmentResult(id_scan, alignments, scan_path, info, file_to_scan)
