"""Harris 3D keypoints on a scan SDF: where the surface bends in every direction (corners,
tips, the ends of legs), the points the network is asked about.

1. Gradients of the (slightly smoothed) SDF, zeroed where the neighbourhood is not
   fully observed, so the edge of unknown space is no corner.
2. The structure tensor M: outer products of the gradients, Gaussian-weighted over a
   window of ``sigma`` voxels.
3. The response R = det(M) - k trace(M)^3, large only where gradients point three ways.
4. Non-maximum suppression over a (2 r + 1)^3 window, on observed surface voxels only
   (|sdf| within one voxel).
5. A minimum spacing between keypoints (strongest first), and a cap on their number.
Parameters (``HarrisSettings``) were tuned on the synthetic validation scenes; see
docs/BENCHMARKS.md for the figures and the command.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scan_sdf import ScanSDF
from .threads import map_in_threads


@dataclass(frozen=True)
class HarrisSettings:
    smoothing: float = 0.7        # voxels: Gaussian blur of the SDF before differentiating
    sigma: float = 1.5            # voxels: integration window of the structure tensor
    k: float = 0.001              # weight of the trace term (det / trace^3 is at most 1/27)
    relative_threshold: float = 0.001  # response floor, as a share of the scan's strongest response
    nms_radius: int = 2           # voxels
    min_spacing: float = 0.08     # metres between keypoints
    max_keypoints: int = 400


@dataclass
class Keypoints:
    positions: np.ndarray   # (N, 3) scan coordinates, metres
    ijk: np.ndarray         # (N, 3) voxel indices
    response: np.ndarray    # (N,) strongest first


def harris_response(scan: ScanSDF, settings: HarrisSettings = HarrisSettings()) -> np.ndarray:
    from scipy.ndimage import binary_erosion, gaussian_filter

    sdf = gaussian_filter(scan.sdf.astype(np.float32), settings.smoothing) / scan.truncation
    gx, gy, gz = np.gradient(sdf)
    reliable = binary_erosion(scan.known, iterations=2)
    for g in (gx, gy, gz):
        g[~reliable] = 0.0
    # The six filters in threads: scipy's filters run outside the GIL.
    xx, yy, zz, xy, xz, yz = map_in_threads(lambda ab: gaussian_filter(ab[0] * ab[1], settings.sigma),
                                            [(gx, gx), (gy, gy), (gz, gz), (gx, gy), (gx, gz), (gy, gz)])
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    trace = xx + yy + zz
    return det - settings.k * trace ** 3


def harris_keypoints(scan: ScanSDF, settings: HarrisSettings = HarrisSettings()) -> Keypoints:
    from scipy.ndimage import maximum_filter

    response = harris_response(scan, settings)
    surface = scan.surface_mask()
    # Peaks among surface voxels only: the response's own maximum often lies just off the surface.
    response = np.where(surface, response, -np.inf).astype(np.float32)
    peak = response == maximum_filter(response, size=2 * settings.nms_radius + 1)
    floor = settings.relative_threshold * max(float(response[surface].max(initial=0.0)), 1e-12)
    candidates = np.argwhere(surface & peak & (response > floor))
    strength = response[tuple(candidates.T)]
    order = np.argsort(-strength, kind="stable")
    candidates, strength = candidates[order], strength[order]
    positions = scan.grid_to_world(candidates)
    keep = _spaced(positions, settings.min_spacing, settings.max_keypoints)
    return Keypoints(positions[keep], candidates[keep], strength[keep])


_NEIGHBOUR_CELLS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]


def _spaced(points: np.ndarray, spacing: float, limit: int) -> np.ndarray:
    """Indices of points (strongest first) no two closer than ``spacing``: a greedy pass over a
    hash grid of cell size ``spacing``."""
    grid: dict[tuple, list[int]] = {}
    keep: list[int] = []
    cells = np.floor(points / spacing).astype(np.int64)
    for i, (cx, cy, cz) in enumerate(cells.tolist()):
        near = any(np.sum((points[j] - points[i]) ** 2) < spacing * spacing
                   for dx, dy, dz in _NEIGHBOUR_CELLS for j in grid.get((cx + dx, cy + dy, cz + dz), ()))
        if near:
            continue
        grid.setdefault((cx, cy, cz), []).append(i)
        keep.append(i)
        if len(keep) >= limit:
            break
    return np.asarray(keep, dtype=np.int64)


def keypoints_on_objects(keypoints: np.ndarray, object_surfaces: list[np.ndarray], radius: float = 0.05) -> np.ndarray:
    """How many keypoints lie within ``radius`` of each object's surface (points sampled on it)."""
    from scipy.spatial import cKDTree

    if len(keypoints) == 0:
        return np.zeros(len(object_surfaces), dtype=np.int64)
    counts = []
    for surface in object_surfaces:
        dist, _ = cKDTree(surface).query(keypoints, k=1, distance_upper_bound=radius)
        counts.append(int(np.sum(np.isfinite(dist))))
    return np.asarray(counts, dtype=np.int64)
