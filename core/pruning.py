"""Pruning candidate poses with the scan's observed space (paper appendix, "Alignment
Algorithm Details").

For a candidate, the CAD's surface voxels (distance field below one voxel) are mapped into
the scan's SDF grid:
- observed share: the fraction of them that lands in seen space (SDF above -truncation);
  below ``min_observed`` (30 %) the candidate is rejected: too little of it can be checked;
- misfit: the mean over them of the squared scan SDF, unseen space counting as 0 (the
  paper's c, in m^2). A CAD surface that lies on the observed scan surface scores 0; one
  floating in observed free space scores up to the truncation squared. The confidence is
  1 - sqrt(misfit) / truncation, in [0, 1].
Candidates of all models are then ranked, and a candidate whose box centre is within
``suppression_radius`` (0.3 m) of a higher-ranked one is dropped.

The paper ranks by confidence alone. Here the rank is a two-sided surface fit, as a
registration's fitness is: the share of the CAD surface that lies on the observed scan
surface (within 1.5 voxels), times the share of the observed scan surface inside the
candidate's box (1.5 voxels in from its faces, where floors, walls and supporting tops
lie) that the CAD surface explains (within 1.5 voxels of it). The first alone prefers a
small model tucked into a big object's surface, the second alone a big model swallowing
its neighbours. The fit is weighted by the square root of the candidate's heatmap support:
true correspondences are decisive, the network's weak on new models. On the tuning rooms
(docs/BENCHMARKS.md) this placed 41 of 90 objects right with the network where
confidence times support placed 24 (67 and 70 with true correspondences). Candidates
whose surface fit is below ``min_surface_fit`` (0.1) are not placed, against the clutter
of an unconstrained CAD set.

The rank is also weighed, lightly, by how open the space in front of the posed model is
(:func:`front_openness`): ShapeNet models face -Z, and furniture faces into the room, where
the scanner went (for a scan mesh: the virtual viewpoints that stand in for it,
:mod:`.scan_sdf`), so the slab in front of a cabinet, shelf, sofa or monitor is mostly
observed free space and the slab behind it mostly wall or unknown. On the benchmark rooms
the CAD's -Z side was the more open one for 121 of 149 objects outside the chairs (chairs
pushed in at a desk face the desk). The weight is small (``front_weight``, 5 % at most) because
it is a tie-break: a thin monitor or shelf fits the scan about as well turned 180 degrees
about the vertical, and its heatmaps do not tell the two apart either (docs/BENCHMARKS.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from .cad_df import DF_VOXEL, cad_to_df_grid, df_centres
from .geometry import affine_inverse, transform_points
from .scan_sdf import ScanSDF


@dataclass
class PruneSettings:
    min_observed: float = 0.3          # share of the CAD surface that must land in seen space
    suppression_radius: float = 0.3    # metres between box centres of kept alignments
    surface_level: float = 1.0         # CAD DF voxels (voxel units) counted as its surface
    fit_distance: float = 1.5          # scan voxels: a surface point this close to the other surface fits
    min_confidence: float = 0.0        # candidates below it are dropped
    min_support: int = 0               # candidates explaining fewer correspondences are dropped
    min_surface_fit: float = 0.1       # candidates whose surface fit is below it are dropped
    max_objects: int | None = None     # keep at most this many (best first)
    front_weight: float = 0.05         # rank factor exp(front_weight * open share in front); 0: off


@dataclass
class Fit:
    observed_share: float
    misfit: float            # m^2
    confidence: float        # 1 - sqrt(misfit) / truncation
    inlier_share: float = 0.0      # of the CAD surface, on the observed scan surface
    explained_share: float = 0.0   # of the observed scan surface in the box, on the CAD surface
    front_openness: float = 0.0    # of the slab in front of the box (CAD -Z), observed free space

    @property
    def surface_fit(self) -> float:
        """Both shares at once, in [0, 1] (the rank weighs it by the heatmap support)."""
        return self.inlier_share * self.explained_share


def cad_surface_points(df: np.ndarray, level: float = 1.0) -> np.ndarray:
    """(K, 3) raw-CAD-frame centres of the voxels of a 32^3 DF closer than ``level`` to the surface."""
    return df_centres()[np.asarray(df).reshape(-1) < level]


def fit_in_scan(scan: ScanSDF, surface_cad: np.ndarray, pose_matrix: np.ndarray,
                fit_distance: float = 1.5) -> Fit:
    """How the CAD surface points, posed by ``pose_matrix`` (CAD -> scan), agree with the scan
    (the inlier share counts points within ``fit_distance`` voxels of the scan surface)."""
    if len(surface_cad) == 0:
        return Fit(0.0, float(scan.truncation ** 2), 0.0)
    values, known = scan.sample(transform_points(pose_matrix, surface_cad))
    seen = known & (values > -scan.truncation)
    misfit = float(np.mean(np.where(seen, values, 0.0) ** 2))
    inliers = seen & (np.abs(values) < fit_distance * scan.voxel)
    return Fit(float(seen.mean()), misfit, float(1 - np.sqrt(misfit) / scan.truncation), float(inliers.mean()))


class ScanSurface:
    """The observed surface voxels of a scan, for :func:`explained_share`, looked up by box."""

    def __init__(self, scan: ScanSDF):
        self.scan = scan
        self.mask = scan.known & (np.abs(scan.sdf) <= scan.voxel)   # scan.surface_voxels(), as a grid
        self.voxel = scan.voxel

    def points_near(self, corners: np.ndarray) -> np.ndarray:
        """Centres (scan frame) of the surface voxels in the grid-aligned box around ``corners``
        (a slice of the grid: on the demo room about half the time of a KD-tree's ball query
        and the index list it returns)."""
        grid = self.scan.world_to_grid(corners)
        lo = np.maximum(np.floor(grid.min(0)).astype(int), 0)
        hi = np.minimum(np.ceil(grid.max(0)).astype(int) + 1, self.mask.shape)
        if np.any(hi <= lo):
            return np.zeros((0, 3))
        ijk = np.argwhere(self.mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]) + lo
        return self.scan.grid_to_world(ijk)


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def explained_share(surface: ScanSurface, df: np.ndarray, center: np.ndarray, half_extents: np.ndarray,
                    pose_matrix: np.ndarray, fit_distance: float = 1.5) -> float:
    """Of the scan's surface voxels inside the posed CAD box (``fit_distance`` scan voxels in
    from its faces), the share within ``fit_distance`` scan voxels of the CAD surface (its
    32^3 distance field, trilinear)."""
    center = np.asarray(center, dtype=np.float64)
    half = np.asarray(half_extents, dtype=np.float64)
    near = surface.points_near(transform_points(pose_matrix, center + _BOX_CORNERS * half))
    if not len(near):
        return 0.0
    local = transform_points(affine_inverse(pose_matrix), near)
    # Only the box's inside, a fit distance in from each face: the floor under a table, the
    # wall behind a cabinet and the desk under a screen lie on the faces, belong to no model
    # and would count against every one.
    scale = np.linalg.norm(pose_matrix[:3, :3], axis=0)
    inner = np.maximum(half - fit_distance * surface.voxel / scale, 0.5 * half)
    local = local[np.all(np.abs(local - center) <= inner, axis=1)]
    if not len(local):
        return 0.0
    distance = map_coordinates(df, cad_to_df_grid(local).T, order=1, mode="nearest")
    # DF voxels to metres: the model's mean scale times the DF voxel (the scale is near uniform).
    metres = distance * DF_VOXEL * float(np.mean(scale))
    return float(np.mean(metres < fit_distance * surface.voxel))


# The slab in front of a box, in box units across its front face (x, y) and metres out from it.
_FRONT_ACROSS = np.linspace(-0.8, 0.8, 7)
_FRONT_DEPTHS = np.linspace(0.05, 0.3, 5)
_FRONT_GRID = np.array([[x, y, d] for x in _FRONT_ACROSS for y in _FRONT_ACROSS for d in _FRONT_DEPTHS])


def front_openness(scan: ScanSDF, center: np.ndarray, half_extents: np.ndarray, pose_matrix: np.ndarray) -> float:
    """Share of a slab 5 to 30 cm in front of the posed CAD box (its raw frame's -Z face, the
    ShapeNet front) that the scan observed as free space (more than a voxel from any surface)."""
    center = np.asarray(center, dtype=np.float64)
    half = np.asarray(half_extents, dtype=np.float64)
    depth_scale = float(np.linalg.norm(pose_matrix[:3, 2]))   # CAD units -> metres along Z
    local = np.empty_like(_FRONT_GRID)
    local[:, :2] = center[:2] + _FRONT_GRID[:, :2] * half[:2]
    local[:, 2] = center[2] - half[2] - _FRONT_GRID[:, 2] / depth_scale
    values, known = scan.sample(transform_points(pose_matrix, local))
    return float(np.mean(known & (values > scan.voxel)))


def suppress(centres: np.ndarray, order: np.ndarray, radius: float, groups: list | None = None,
             caps: list[int | None] | None = None) -> list[int]:
    """Indices (in ``order``, best first) kept after dropping those within ``radius`` of a kept
    one. With ``groups`` and ``caps``, candidate i is also dropped once ``caps[i]`` candidates of
    its group are kept (a dropped candidate suppresses nothing)."""
    kept: list[int] = []
    used: dict = {}
    for i in order:
        i = int(i)
        group = groups[i] if groups is not None else None
        if caps is not None and caps[i] is not None and used.get(group, 0) >= caps[i]:
            continue
        if all(np.linalg.norm(centres[i] - centres[k]) >= radius for k in kept):
            kept.append(i)
            used[group] = used.get(group, 0) + 1
    return kept


def prune(scan: ScanSDF, poses: list[np.ndarray], models: list[int], surfaces: list[np.ndarray],
          boxes: list[tuple[np.ndarray, np.ndarray]], dfs: list[np.ndarray],
          settings: PruneSettings = PruneSettings(), caps: list[int | None] | None = None,
          supports: list[int] | None = None) -> tuple[list[int], list[Fit]]:
    """Which candidates survive, best first, and every candidate's :class:`Fit`.

    Candidate i is the 4x4 CAD -> scan matrix ``poses[i]`` of model ``models[i]``; per model m,
    ``surfaces[m]`` are its surface points, ``boxes[m]`` its box (centre, half extents; raw CAD
    frame), ``dfs[m]`` its 32^3 distance field and ``caps[m]`` how many of its candidates may be
    kept at most (None: no limit). ``supports[i]``: how many correspondences candidate i
    explains (None: 1 each), which weighs its rank and meets ``settings.min_support``."""
    fits = [fit_in_scan(scan, surfaces[m], M, settings.fit_distance) for M, m in zip(poses, models)]
    support = np.ones(len(poses)) if supports is None else np.asarray(supports, dtype=np.float64)
    ok = [i for i, f in enumerate(fits) if f.observed_share >= settings.min_observed
          and f.confidence >= settings.min_confidence and support[i] >= settings.min_support]
    # The explained share costs a neighbourhood query: only for candidates still in the running.
    scan_surface = ScanSurface(scan)
    for i in ok:
        fits[i].explained_share = explained_share(scan_surface, dfs[models[i]], *boxes[models[i]], poses[i],
                                                  settings.fit_distance)
    ok = [i for i in ok if fits[i].surface_fit >= settings.min_surface_fit]
    for i in ok:
        fits[i].front_openness = front_openness(scan, *boxes[models[i]], poses[i])
    # The surface fit, weighted by the heatmap evidence (damped: the network's is weak on new
    # models, true correspondences are decisive) and, as a tie-break, by the open space in front.
    rank = (np.array([f.surface_fit for f in fits]) * np.sqrt(support)
            * np.exp(settings.front_weight * np.array([f.front_openness for f in fits])))
    order = np.array(sorted(ok, key=lambda i: -rank[i]), dtype=int)
    centres = np.array([transform_points(M, np.asarray(boxes[m][0], dtype=np.float64)[None])[0]
                        for M, m in zip(poses, models)]).reshape(-1, 3)
    kept = suppress(centres, order, settings.suppression_radius, list(models),
                    [caps[m] for m in models] if caps is not None else None)
    if settings.max_objects is not None:
        kept = kept[:settings.max_objects]
    return kept, fits
