"""The scan as a truncated signed distance field: 3 cm voxels, 15 cm truncation, with the
voxels never observed kept apart (the pruning stage needs free and unknown space apart).

Two sources:
- a fused volume of the dataset (``.vox``, the release's format): used as it is;
- any scan mesh (ScanNet, phone scanners, photogrammetry; holes, flipped normals and
  all): looked at from virtual viewpoints inside the room, as a scanner would have, and
  fused. Space between a viewpoint and the first surface it sees is observed free space;
  a band behind each seen surface is observed inside; everything else is unknown. The
  sign therefore comes from the side the surface was seen from, whatever way the mesh's
  normals point. Distances near a surface are taken to its tangent plane.

Cost of the mesh path: V viewpoints (at most 16, about one per 2.5 m^2 of floor), each
rendered as a 6-face cube map of 192 x 192 pixels (Embree ray casting, V x 221k rays),
and fused into the voxels each face's frustum reaches (about V x 3 x the grid size in
voxel updates). It is linear in the grid size and in V.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fusion import TRUNCATION, VOXEL, Camera, DepthRenderer
from .geometry import affine_inverse
from .meshes import SCAN_SUFFIXES, MeshData, load_scan_mesh
from .threads import map_in_threads, thread_count
from .voxels import VoxelGrid, read_voxel_grid


@dataclass
class ScanSDF:
    """``sdf[i, j, k]`` in metres, in [-truncation, truncation]; unknown voxels hold -truncation
    (the release's convention) and are False in ``known``. ``grid2world`` maps an index to its
    voxel centre in scan coordinates."""

    sdf: np.ndarray
    known: np.ndarray
    grid2world: np.ndarray
    voxel: float = VOXEL
    truncation: float = TRUNCATION

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(d) for d in self.sdf.shape)

    def world_to_grid(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel coordinates of scan-frame points (N, 3)."""
        inv = affine_inverse(self.grid2world)
        return np.asarray(points, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]

    def grid_to_world(self, ijk: np.ndarray) -> np.ndarray:
        return np.asarray(ijk, dtype=np.float64) @ self.grid2world[:3, :3].T + self.grid2world[:3, 3]

    def nearest_voxels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The indices (N, 3) of the voxels nearest to the points and which of them lie in the
        grid: one mapping for several look-ups (:meth:`sample_voxels`, :meth:`sample_mask`)."""
        ijk = np.round(self.world_to_grid(points)).astype(np.int64)
        return ijk, np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=1)

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sdf, known) at the voxels nearest to the points; outside the grid: (-truncation, False)."""
        return self.sample_voxels(self.nearest_voxels(points))

    def sample_voxels(self, voxels: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample` at the voxels :meth:`nearest_voxels` gave."""
        ijk, inside = voxels
        values = np.full(len(ijk), -self.truncation, dtype=np.float32)
        known = np.zeros(len(ijk), dtype=bool)
        i, j, k = ijk[inside].T
        values[inside] = self.sdf[i, j, k]
        known[inside] = self.known[i, j, k]
        return values, known

    def sample_mask(self, mask: np.ndarray, voxels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """``mask`` (a boolean grid of the scan's shape) at the voxels :meth:`nearest_voxels`
        gave; False outside the grid."""
        ijk, inside = voxels
        out = np.zeros(len(ijk), dtype=bool)
        out[inside] = mask[tuple(ijk[inside].T)]
        return out

    def surface_mask(self, band: float | None = None) -> np.ndarray:
        """The grid's observed voxels within ``band`` (default: one voxel) of the surface."""
        return self.known & (np.abs(self.sdf) <= (self.voxel if band is None else band))

    def surface_voxels(self, band: float | None = None) -> np.ndarray:
        """(N, 3) indices of :meth:`surface_mask`'s voxels."""
        return np.argwhere(self.surface_mask(band))

    def to_voxel_grid(self) -> VoxelGrid:
        return VoxelGrid(np.where(self.known, self.sdf, -self.truncation).astype(np.float32), self.voxel, self.grid2world)


def scan_sdf_from_grid(grid: VoxelGrid, truncation: float = TRUNCATION) -> ScanSDF:
    """A release ``.vox`` grid: values at (or below) -truncation mark unknown space."""
    data = np.asarray(grid.data, dtype=np.float32)
    known = data > -truncation + 1e-5
    return ScanSDF(np.clip(data, -truncation, truncation), known, np.asarray(grid.grid2world, dtype=np.float64),
                   float(grid.res), truncation)


# --------------------------------------------------------------------------- from a mesh
def _sphere_directions(n: int) -> np.ndarray:
    """Roughly even unit directions (a Fibonacci sphere)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def virtual_viewpoints(mesh, max_views: int = 16, spacing: float = 1.6, clearance: float = 0.35,
                       intersector=None) -> np.ndarray:
    """Where a scanner could have stood: points at eye height with room around them that are
    enclosed by the scan (most directions hit a surface). Falls back to a ring around the mesh
    for scans that enclose nothing (a single object, an open scene). ``intersector``: the
    mesh's Embree ray intersector, when the caller has one already (building one costs about
    half a second for a room)."""
    from scipy.spatial import cKDTree
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    v = np.asarray(mesh.vertices)
    floor, top = np.percentile(v[:, 2], 2), np.percentile(v[:, 2], 98)
    lo, hi = v.min(0), v.max(0)
    height = float(np.clip(floor + 1.4, floor + 0.3, max(top - 0.2, floor + 0.3)))
    xs = np.arange(lo[0] + spacing / 2, hi[0], spacing)
    ys = np.arange(lo[1] + spacing / 2, hi[1], spacing)
    candidates = np.array([[x, y, height] for x in xs for y in ys]) if len(xs) and len(ys) else np.zeros((0, 3))
    picked = np.zeros((0, 3))
    if len(candidates):
        step = max(1, len(v) // 200_000)
        far_enough = cKDTree(v[::step]).query(candidates, k=1)[0] > clearance
        candidates = candidates[far_enough]
    if len(candidates):
        dirs = _sphere_directions(32)
        origins = np.repeat(candidates, len(dirs), axis=0)
        rays = np.tile(dirs, (len(candidates), 1))
        hit = (intersector or RayMeshIntersector(mesh)).intersects_any(origins, rays).reshape(len(candidates), len(dirs))
        enclosed = hit.mean(1) >= 0.6
        picked = candidates[enclosed]
    if len(picked) > max_views:  # spread them out: farthest-point sampling
        chosen = [0]
        dist = np.linalg.norm(picked - picked[0], axis=1)
        while len(chosen) < max_views:
            chosen.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(picked - picked[chosen[-1]], axis=1))
        picked = picked[chosen]
    if len(picked) < 2:
        centre = (lo + hi) / 2
        radius = 0.6 * np.linalg.norm(hi - lo) + 0.5
        a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        picked = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a),
                           np.full_like(a, centre[2] + 0.3 * (hi[2] - lo[2]))], 1)
    return picked


# Camera-to-world rotations (columns: right, down, forward) of a cube map's faces, in the
# order +X, -X, +Y, -Y, +Z, -Z of the forward axis (face index = 2 * axis + negative).
_CUBE_FACES = [
    np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64),
    np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], dtype=np.float64),
    np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64),
    np.array([[-1, 0, 0], [0, 0, -1], [0, -1, 0]], dtype=np.float64),
    np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64),
    np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64),
]


# The same faces as (world axis, sign) of each camera axis: camera = world[:, axes] * signs.
_CUBE_AXES = np.stack([np.abs(R).argmax(0) for R in _CUBE_FACES])
_CUBE_SIGNS = np.stack([R[np.abs(R).argmax(0), range(3)] for R in _CUBE_FACES]).astype(np.float32)


def scan_sdf_from_mesh(mesh: MeshData, voxel: float = VOXEL, truncation: float = TRUNCATION,
                       viewpoints: np.ndarray | None = None, resolution: int = 192,
                       coarse_factor: int = 4) -> ScanSDF:
    """Voxelise a scan mesh (scan coordinates, metres) as seen from virtual viewpoints.

    Voxels within the truncation band of the surface are observed one by one; the rest of
    space, which is either free or unknown as a whole, is observed on a grid ``coarse_factor``
    times coarser and inherited, which keeps the cost near that of the band alone.
    """
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    # A slightly wider than 90 degree cube map leaves no seams between its faces.
    camera = Camera(width=resolution, height=resolution, fov_x_deg=92.0, min_range=0.05,
                    max_range=float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))) + 1.0)
    renderer = DepthRenderer(tm, camera)
    views = (virtual_viewpoints(tm, intersector=renderer.intersector) if viewpoints is None
             else np.asarray(viewpoints, dtype=np.float64))
    # The Embree scene and the face normals are built on first use: once, here, not by
    # every render thread at the same time.
    renderer.intersector.intersects_any(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    _ = tm.face_normals
    cube_maps = map_in_threads(lambda eye: _cube_map(renderer, eye), views)

    margin = truncation + 2 * voxel
    lo = np.asarray(mesh.vertices).min(0) - margin
    shape = tuple(np.ceil((np.asarray(mesh.vertices).max(0) + margin - lo) / voxel).astype(int))
    grid2world = np.diag([voxel, voxel, voxel, 1.0])
    grid2world[:3, 3] = lo + voxel / 2

    samples = _surface_samples(tm)
    band = _near_surface(samples, grid2world, shape, truncation / voxel + 1.5)
    band_ijk = np.argwhere(band)
    band_known, band_free = _observe(band_ijk @ grid2world[:3, :3].T + grid2world[:3, 3], views, cube_maps,
                                     camera, truncation)
    # Far from every surface a voxel is free or unknown like its whole neighbourhood.
    coarse_shape = tuple(-(-n // coarse_factor) for n in shape)
    coarse_ijk = np.indices(coarse_shape).reshape(3, -1).T
    centres = (coarse_ijk * coarse_factor + (coarse_factor - 1) / 2) * voxel + grid2world[:3, 3]
    coarse_known, coarse_free = _observe(centres, views, cube_maps, camera, truncation)
    fine = (coarse_known & coarse_free).reshape(coarse_shape)
    for axis in range(3):
        fine = fine.repeat(coarse_factor, axis)
    known = fine[tuple(slice(0, n) for n in shape)]
    sdf = np.where(known, truncation, -truncation).astype(np.float32)
    known[band] = band_known
    # The sign: a voxel some view saw in front of a surface is free space (a ray went through
    # it); one only ever seen behind a surface is inside. The magnitude is the Euclidean
    # distance to the mesh, not a view-dependent projective one.
    distance = _distance_to_surface(samples, grid2world, band_ijk, truncation)
    # A known voxel stays above -truncation, which the release's files reserve for unknown space.
    sdf[band] = np.where(band_free, distance, np.maximum(-distance, -truncation + 1e-4))
    sdf[~known] = -truncation
    return ScanSDF(sdf, known, grid2world, voxel, truncation)


def _cube_map(renderer: DepthRenderer, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The six faces seen from ``eye``: depth (6, H, W) and camera-frame normals (6, H, W, 3),
    float32, faces in the order of ``_CUBE_FACES``."""
    faces = [renderer.depth_and_normals(R, eye) for R in _CUBE_FACES]
    return (np.stack([d for d, _ in faces]).astype(np.float32),
            np.stack([n for _, n in faces]).astype(np.float32))


def _observe(points: np.ndarray, views: np.ndarray, cube_maps, camera: Camera, truncation: float):
    """(observed, seen free) for each point, from every viewpoint's cube map (the points split
    between the threads: numpy's work on large arrays runs outside the GIL)."""
    parts = map_in_threads(lambda chunk: _observe_points(chunk, views, cube_maps, camera, truncation),
                           np.array_split(np.asarray(points, dtype=np.float32), thread_count()))
    return np.concatenate([o for o, _ in parts]), np.concatenate([f for _, f in parts])


def _observe_points(points: np.ndarray, views: np.ndarray, cube_maps, camera: Camera, truncation: float):
    """:func:`_observe` for one chunk of points.

    A point is seen free when it lies in front of the surface its pixel sees, and observed
    when it also may lie up to the truncation behind it. Where the ray and the seen
    surface's tangent plane disagree about the side, the point is beside a silhouette and
    nothing is concluded from that view."""
    points = np.asarray(points, dtype=np.float32)
    observed = np.zeros(len(points), dtype=bool)
    free = np.zeros(len(points), dtype=bool)
    f, c = np.float32(camera.focal), np.float32(camera.width / 2)
    rows = np.arange(len(points))
    for eye, (depth, normals) in zip(views, cube_maps):
        rel = points - eye.astype(np.float32)
        axis = np.argmax(np.abs(rel), axis=1)
        face = 2 * axis + (rel[rows, axis] < 0)
        # Each face's camera frame is a signed permutation of the world's axes.
        cam = np.take_along_axis(rel, _CUBE_AXES[face], 1) * _CUBE_SIGNS[face]
        z = cam[:, 2]
        u = np.clip((cam[:, 0] / z * f + c).astype(np.int32), 0, camera.width - 1)
        v = np.clip((cam[:, 1] / z * f + c).astype(np.int32), 0, camera.height - 1)
        d = depth[face, v, u]
        n = normals[face, v, u]
        projective = d - z
        hx, hy = (u + 0.5 - c) / f * d, (v + 0.5 - c) / f * d
        plane = (cam[:, 0] - hx) * n[:, 0] + (cam[:, 1] - hy) * n[:, 1] + (z - d) * n[:, 2]
        agree = (np.sign(plane) == np.sign(projective)) | (np.abs(projective) > truncation)
        seen = (d > 0) & (projective > -truncation) & agree
        # A ray that hit nothing within range saw free space all along it.
        nothing = (d == 0) & (z < camera.max_range)
        observed |= seen | nothing
        free |= (seen & (projective > 0)) | nothing
    return observed, free


def _surface_samples(mesh, spacing: float = 0.01) -> np.ndarray:
    """Dense points on the mesh, about ``spacing`` apart (distances through them err by about spacing / 2)."""
    import trimesh

    count = int(np.clip(mesh.area / spacing ** 2, 10_000, 6_000_000))
    return np.vstack([np.asarray(mesh.vertices), trimesh.sample.sample_surface(mesh, count, seed=0)[0]])


def _near_surface(samples: np.ndarray, grid2world: np.ndarray, shape, radius_voxels: float) -> np.ndarray:
    """Voxels within ``radius_voxels`` (centre to centre) of a voxel holding surface."""
    ijk = np.round((samples - grid2world[:3, 3]) / np.diag(grid2world)[:3]).astype(np.int64)
    ijk = ijk[np.all((ijk >= 0) & (ijk < np.array(shape)), axis=1)]
    surface = np.zeros(shape, dtype=bool)
    surface[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return ball_dilation(surface, radius_voxels)


def ball_dilation(mask: np.ndarray, radius: float) -> np.ndarray:
    """The voxels within ``radius`` (Euclidean, centre to centre) of a True voxel of a 3D mask:
    the same set as a Euclidean distance transform thresholded at ``radius``, in about an
    eighth of its time on a room's grid (0.2 s against 1.4 to 2.2 s). The ball is built from
    runs along the last axis (prefix sums), then discs from shifted runs, then the ball from
    shifted discs."""
    if radius < 0:
        return np.zeros(mask.shape, dtype=bool)
    r2, reach = radius * radius, int(np.floor(radius))
    # counts[..., reach + j] = number of True voxels before index j along the last axis, for j
    # from -reach (none) to n + reach (all), so that every run is a difference of two slices.
    n = mask.shape[2]
    counts = np.zeros(mask.shape[:2] + (n + 1 + 2 * reach,), dtype=np.int32)
    np.cumsum(mask, axis=2, out=counts[:, :, reach + 1:reach + 1 + n])
    counts[:, :, reach + 1 + n:] = counts[:, :, reach + n:reach + 1 + n]
    runs = [counts[:, :, reach + e + 1:reach + e + 1 + n] > counts[:, :, reach - e:reach - e + n]
            for e in range(reach + 1)]                                       # runs[e]: within e along the last axis

    def or_shifted(out: np.ndarray, source: np.ndarray, shift: int, axis: int) -> None:
        size = out.shape[axis]
        if abs(shift) >= size:
            return
        to = [slice(None)] * 3
        frm = [slice(None)] * 3
        to[axis], frm[axis] = slice(max(shift, 0), size + min(shift, 0)), slice(max(-shift, 0), size - max(shift, 0))
        out[tuple(to)] |= source[tuple(frm)]

    discs = []                                                               # discs[|dx|]: over the last two axes
    for dx in range(reach + 1):
        disc = np.zeros_like(runs[0])
        for dy in range(-reach, reach + 1):
            left = r2 - dx * dx - dy * dy
            if left >= 0:  # the run reaches the largest e with e^2 <= left (e^2 is an integer)
                or_shifted(disc, runs[math.isqrt(int(left))], dy, 1)
        discs.append(disc)
    ball = discs[0].copy()
    for dx in range(1, reach + 1):
        or_shifted(ball, discs[dx], dx, 0)
        or_shifted(ball, discs[dx], -dx, 0)
    return ball


def _distance_to_surface(samples: np.ndarray, grid2world: np.ndarray, ijk: np.ndarray,
                         truncation: float) -> np.ndarray:
    """Distances (m, capped at the truncation) from voxel centres to the nearest surface sample."""
    from scipy.spatial import cKDTree

    if len(ijk) == 0:
        return np.zeros(0, dtype=np.float32)
    centres = ijk @ grid2world[:3, :3].T + grid2world[:3, 3]
    # Non-compact nodes (leaves bounded by their split planes, not shrunk to their points)
    # halve the queries' time on a scan's surface samples; the answer is the same exact one.
    tree = cKDTree(samples, balanced_tree=False, compact_nodes=False)
    dist, _ = tree.query(centres, k=1, distance_upper_bound=truncation, workers=thread_count())
    return np.minimum(dist, truncation).astype(np.float32)


def scan_vox_path(scans_root: str | Path, id_scan: str) -> Path:
    """Where a dataset keeps a scan's fused volume: ``<scans>/<id>/<id>.vox``."""
    return Path(scans_root) / id_scan / f"{id_scan}.vox"


def load_dataset_scan_sdf(dataset, id_scan: str) -> ScanSDF:
    """A dataset scan's SDF: its fused volume when the dataset has one, else from its mesh."""
    vox = scan_vox_path(dataset.scans_root, id_scan)
    return scan_sdf_from_grid(read_voxel_grid(vox)) if vox.is_file() else load_scan_sdf(dataset.scan_mesh_path(id_scan))


def load_scan_sdf(path: str | Path, voxel: float = VOXEL, units: str = "m", up: str | None = None) -> ScanSDF:
    """A scan SDF from a release voxel file (.vox, metres) or from a scan mesh (.ply/.obj/.glb,
    in ``units``, ``up`` as for :func:`load_scan_mesh`)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".vox", ".vox2", ".sdf"):
        return scan_sdf_from_grid(read_voxel_grid(path))
    if suffix in SCAN_SUFFIXES:
        return scan_sdf_from_mesh(load_scan_mesh(path, units, up=up), voxel)
    raise ValueError(f"{path}: not a scan SDF or mesh (use .vox, .ply, .obj or .glb)")
