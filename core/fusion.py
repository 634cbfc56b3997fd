"""Volumetric fusion of depth images (Curless and Levoy 1996) and ray-cast depth rendering.

Shared by the scan simulator (synthetic data) and the scan voxeliser (real meshes seen
from virtual viewpoints): projective truncated signed distances averaged in voxels,
voxels never observed kept apart as unknown, and the zero level set as a mesh.
Coordinates: metres; camera frames x right, y down, z forward; +Z up in the world.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

VOXEL = 0.03        # metres, as the Scan2CAD release
TRUNCATION = 0.15   # metres
_SLAB = 16          # x-slices of a frame's voxel block fused at once


@dataclass
class Camera:
    width: int = 160
    height: int = 120
    fov_x_deg: float = 58.0
    min_range: float = 0.35
    max_range: float = 4.0

    @property
    def focal(self) -> float:
        return self.width / 2 / np.tan(np.radians(self.fov_x_deg) / 2)

    def ray_directions(self) -> np.ndarray:
        """(H*W, 3) unit rays in the camera frame (x right, y down, z forward)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(u - self.width / 2) / self.focal, (v - self.height / 2) / self.focal, np.ones_like(u)], -1)
        return (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation (columns: right, down, forward) looking from eye at target, +Z up."""
    f = target - eye
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0, 0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0, 0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return np.stack([right, down, f], axis=1)


class DepthRenderer:
    """Noise-free depth by ray casting a mesh with Embree (through trimesh)."""

    def __init__(self, mesh: trimesh.Trimesh, camera: Camera):
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.mesh, self.camera = mesh, camera
        self.intersector = RayMeshIntersector(mesh)
        self.rays = camera.ray_directions()

    def cast(self, R: np.ndarray, eye: np.ndarray):
        """Rays of a view: (world directions (N, 3), hit points, indices of the rays hit, triangles hit)."""
        dirs = self.rays @ R.T
        loc, ray_idx, tri = self.intersector.intersects_location(np.broadcast_to(eye, dirs.shape), dirs,
                                                                 multiple_hits=False)
        return dirs, loc, ray_idx, tri

    def depth_and_normals(self, R: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) depth along the optical axis (0 where nothing is hit or out of range) and
        (H, W, 3) surface normals in the camera frame, turned towards the camera (so a
        mesh's own normal orientation, often flipped in real scans, does not matter)."""
        dirs, loc, ray_idx, tri = self.cast(R, eye)
        cam = self.camera
        depth = np.zeros(cam.width * cam.height)
        normals = np.zeros((cam.width * cam.height, 3))
        z = (loc - eye) @ R[:, 2]
        ok = (z > cam.min_range) & (z < cam.max_range)
        n = np.asarray(self.mesh.face_normals)[tri[ok]]
        n = np.where((np.sum(n * dirs[ray_idx[ok]], axis=1) > 0)[:, None], -n, n)
        depth[ray_idx[ok]] = z[ok]
        normals[ray_idx[ok]] = n @ R  # world to camera frame
        return depth.reshape(cam.height, cam.width), normals.reshape(cam.height, cam.width, 3)


@dataclass
class FusedVolume:
    tsdf: np.ndarray             # (X, Y, Z) metres, truncated to [-TRUNCATION, TRUNCATION]
    weight: np.ndarray           # (X, Y, Z) number of observations; 0 = unknown
    colour: np.ndarray | None    # (X, Y, Z, 3) 0..1, or None when fused without colour
    origin: np.ndarray           # world position of voxel (0, 0, 0)'s centre
    voxel: float = VOXEL

    def grid2world(self) -> np.ndarray:
        M = np.eye(4) * self.voxel
        M[3, 3] = 1.0
        M[:3, 3] = self.origin
        return M

    def release_sdf(self) -> np.ndarray:
        """The SDF as the release stores it: unknown space at -truncation."""
        return np.where(self.weight > 0, self.tsdf, -TRUNCATION).astype(np.float32)


def fuse(frames, camera: Camera, bounds_min: np.ndarray, bounds_max: np.ndarray,
         voxel: float = VOXEL, truncation: float = TRUNCATION, with_colour: bool = True) -> FusedVolume:
    """Projective TSDF fusion of (depth, colour or None, R, eye) frames over a box of the scene.

    Each frame touches only the block of voxels around its view frustum (about a tenth of
    a room), which is what makes fusion cheap enough to run per scene on a laptop CPU.
    """
    origin = np.asarray(bounds_min, dtype=np.float64) + voxel / 2
    dims = np.ceil((np.asarray(bounds_max) - bounds_min) / voxel).astype(int)
    tsdf = np.zeros(dims, dtype=np.float32)
    weight = np.zeros(dims, dtype=np.float32)
    colour = np.zeros((*dims, 3), dtype=np.float32) if with_colour else None
    colour_weight = np.zeros(dims, dtype=np.float32) if with_colour else None
    f, cx, cy = camera.focal, camera.width / 2, camera.height / 2
    far = camera.max_range + truncation
    corners_cam = np.array([[sx * cx / f * z, sy * cy / f * z, z] for z in (camera.min_range, far)
                            for sx in (-1, 1) for sy in (-1, 1)])
    axes = [np.arange(n, dtype=np.float32) * voxel + o for n, o in zip(dims, origin.astype(np.float32))]
    # Flat views: one index per voxel gathers and scatters faster than three.
    flat_tsdf, flat_weight = tsdf.reshape(-1), weight.reshape(-1)
    flat_colour = colour.reshape(-1, 3) if with_colour else None
    flat_colour_weight = colour_weight.reshape(-1) if with_colour else None
    for depth, rgb, R, eye in frames:
        corners = corners_cam @ R.T + eye
        lo = np.clip(np.floor((corners.min(0) - origin) / voxel).astype(int), 0, dims)
        hi = np.clip(np.ceil((corners.max(0) - origin) / voxel).astype(int) + 1, 0, dims)
        if np.any(hi <= lo):
            continue
        Rf = R.astype(np.float32)
        # The block's voxel centres relative to the eye, as three broadcast axes: each camera
        # coordinate below then takes one full-size operation instead of five (and no meshgrid).
        gy = (axes[1][lo[1]:hi[1]] - np.float32(eye[1]))[None, :, None]
        gz = (axes[2][lo[2]:hi[2]] - np.float32(eye[2]))[None, None, :]
        rows, cols = hi[1] - lo[1], hi[2] - lo[2]
        # A few x-slices of the block at a time, so the temporaries stay in the CPU's cache.
        for start in range(lo[0], hi[0], _SLAB):
            gx = (axes[0][start:min(start + _SLAB, hi[0])] - np.float32(eye[0]))[:, None, None]
            x = gx * Rf[0, 0] + gy * Rf[1, 0] + gz * Rf[2, 0]
            y = gx * Rf[0, 1] + gy * Rf[1, 1] + gz * Rf[2, 1]
            z = gx * Rf[0, 2] + gy * Rf[1, 2] + gz * Rf[2, 2]
            front = z > camera.min_range
            zs = np.where(front, z, np.float32(1))
            u = np.floor(x / zs * f + cx).astype(np.int32)
            v = np.floor(y / zs * f + cy).astype(np.int32)
            inside = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            sel = np.flatnonzero(inside)
            uu, vv, zz = u.reshape(-1)[sel], v.reshape(-1)[sel], z.reshape(-1)[sel]
            d = depth[vv, uu]
            sdf = d - zz
            ok = (d > 0) & (sdf > -truncation)
            i, rest = np.divmod(sel[ok], rows * cols)
            j, k = np.divmod(rest, cols)
            cells = ((i + start) * dims[1] + (j + lo[1])) * dims[2] + (k + lo[2])
            sdf, uu, vv = np.minimum(sdf[ok], truncation), uu[ok], vv[ok]
            w = flat_weight[cells]
            flat_tsdf[cells] = (flat_tsdf[cells] * w + sdf) / (w + 1)
            flat_weight[cells] = w + 1
            if colour is None:
                continue
            near = np.abs(sdf) < 2 * voxel
            cc = cells[near]
            cw = flat_colour_weight[cc][:, None]
            flat_colour[cc] = (flat_colour[cc] * cw + rgb[vv[near], uu[near]]) / (cw + 1)
            flat_colour_weight[cc] += 1
    return FusedVolume(tsdf, weight, colour, origin, voxel)


def extract_mesh(volume: FusedVolume) -> trimesh.Trimesh:
    """The zero level set of the observed part of the volume, normals towards the sensor, coloured."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(volume.tsdf, level=0.0, spacing=(volume.voxel,) * 3, allow_degenerate=False)
    # Unknown voxels hold no distance: a vertex on an edge that touches one is no surface
    # (it is where observed space meets unknown space), so its faces go.
    known = volume.weight > 0
    grid = verts / volume.voxel
    top = np.array(known.shape) - 1
    lo = np.clip(np.floor(grid + 1e-6).astype(int), 0, top)
    hi = np.clip(np.ceil(grid - 1e-6).astype(int), 0, top)
    real = known[lo[:, 0], lo[:, 1], lo[:, 2]] & known[hi[:, 0], hi[:, 1], hi[:, 2]]
    faces = faces[real[faces].all(axis=1)]
    used = np.unique(faces)
    remap = np.full(len(verts), -1)
    remap[used] = np.arange(len(used))
    verts, faces = verts[used], remap[faces]
    # skimage's winding already faces the increasing (free, positive) side: towards the sensor.
    colours = None
    if volume.colour is not None:
        ijk = np.clip(np.round(verts / volume.voxel).astype(int), 0, np.array(volume.tsdf.shape) - 1)
        rgb = volume.colour[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        colours = np.hstack([np.clip(rgb * 255, 0, 255), np.full((len(rgb), 1), 255)]).astype(np.uint8)
    return trimesh.Trimesh(verts + volume.origin, faces, vertex_colors=colours, process=False)


def crop_to_observed(volume: FusedVolume, margin: int = 2) -> FusedVolume:
    """The box of observed voxels (plus a margin), as the release's grids span the scan only."""
    known = np.argwhere(volume.weight > 0)
    if len(known) == 0:
        return volume
    lo = np.maximum(known.min(0) - margin, 0)
    hi = np.minimum(known.max(0) + margin + 1, volume.weight.shape)
    block = tuple(slice(a, b) for a, b in zip(lo, hi))
    colour = None if volume.colour is None else volume.colour[block].copy()
    return FusedVolume(volume.tsdf[block].copy(), volume.weight[block].copy(), colour,
                       volume.origin + lo * volume.voxel, volume.voxel)
