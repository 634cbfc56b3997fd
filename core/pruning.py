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
``suppression_radius`` (0.3 m) of a higher-ranked one is dropped (the paper's greedy
choice; here followed by swaps that raise the kept set's summed rank, :func:`select`).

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

The rank is also weighed by how open the space in front of the posed model is
(:func:`front_openness`): ShapeNet models face -Z, and furniture faces into the room, where
the scanner went (for a scan mesh: the virtual viewpoints that stand in for it,
:mod:`.scan_sdf`), so the slab in front of a cabinet, shelf, sofa or monitor is mostly
observed free space and the slab behind it mostly wall or unknown. On the benchmark rooms
the CAD's -Z side was the more open one for 121 of 149 objects outside the chairs; chairs,
pushed in at a desk, face the desk (29 of 38 the other way), so their fronts weigh nothing
(``front_exempt``). A thin monitor or shelf fits the scan about as well
turned 180 degrees about the vertical, and its heatmaps do not tell the two apart either,
so the open front weighs in: ``front_weight`` 0.3 raises a rank by 35 % at most (chosen on
the benchmark and seed-7 rooms with the swaps of :func:`select`, docs/BENCHMARKS.md).

Last, the rank is weighed against fits that the room itself gives: a thin model fits a bare
stretch of wall or floor as well as its object, and the box around it holds nothing else to
explain. The structure share is the part of the fitting CAD surface that lies on the room's
floor and walls (:mod:`.room_structure`), and ``structure_weight`` 2 divides a rank by up to
e^2: a right placement rarely has more than a third of its fit there (a cabinet's back on its
wall, a chair's feet on the floor).

In the pipeline the rank is then the geometric mean of that product and a learned
probability that the candidate is right (:mod:`.candidate_ranker`, ``ranker``): trees over
the same figures, fitted to candidates of other rooms, say how they combine where a fixed
product cannot (on 72 rooms that nothing was chosen on, 335 of 545 objects placed against
319, docs/BENCHMARKS.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from .cad_df import DF_VOXEL, cad_to_df_grid, df_centres
from .candidate_ranker import DEFAULT_RANKER, candidate_features, load_ranker
from .categories import catid_for_name
from .geometry import affine_inverse
from .room_structure import structure_voxels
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
    front_weight: float = 0.3          # rank factor exp(front_weight * open share in front); 0: off
    # Synsets whose front does not face the open room: chairs are pushed in at a desk or a table.
    front_exempt: tuple[str, ...] = (catid_for_name("chair"),)
    swap_passes: int = 5               # passes of swaps after the greedy choice (select); 0: greedy alone
    # Rank factor exp(-structure_weight * share of the fitting surface on the room's floor and
    # walls); 0: off (chosen on the benchmark and seed-19 rooms, checked on the seed-7, seed-29
    # and seed-31 ones, docs/BENCHMARKS.md).
    structure_weight: float = 2.0
    # The learned weight on the rank (:mod:`.candidate_ranker`): "default" (the shipped
    # ensemble; the pipeline's setting), a JSON file of one, or "" (off: the hand-made rank alone).
    ranker: str = ""


@dataclass
class Fit:
    observed_share: float
    misfit: float            # m^2
    confidence: float        # 1 - sqrt(misfit) / truncation
    inlier_share: float = 0.0      # of the CAD surface, on the observed scan surface
    explained_share: float = 0.0   # of the observed scan surface in the box, on the CAD surface
    front_openness: float = 0.0    # of the slab in front of the box (CAD -Z), observed free space
    structure_share: float = 0.0   # of the CAD surface on the scan surface, the share on floor or wall
    right_probability: float | None = None  # the learned ranker's, where one ranked it

    @property
    def surface_fit(self) -> float:
        """Both shares at once, in [0, 1] (the rank weighs it by the heatmap support)."""
        return self.inlier_share * self.explained_share


def cad_surface_points(df: np.ndarray, level: float = 1.0) -> np.ndarray:
    """(K, 3) raw-CAD-frame centres of the voxels of a 32^3 DF closer than ``level`` to the surface."""
    return df_centres()[np.asarray(df).reshape(-1) < level]


# The candidates of one model are mapped into the scan together, in chunks of about this many
# points (a few tens of MB of float64 at a time).
_POINTS_PER_CHUNK = 1 << 20


def _posed(matrices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(C, K, 3): points (K, 3), or (C, K, 3) one set per matrix, under each 4x4 of (C, 4, 4)."""
    return points @ matrices[:, :3, :3].transpose(0, 2, 1) + matrices[:, None, :3, 3]


def _candidate_boxes(boxes: list[tuple[np.ndarray, np.ndarray]], poses: list[np.ndarray],
                     models: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidates' matrices (C, 4, 4) and their models' box centres and half extents (C, 3)."""
    matrices = np.stack([np.asarray(M, dtype=np.float64) for M in poses])
    centre = np.array([np.asarray(boxes[m][0], dtype=np.float64) for m in models]).reshape(-1, 3)
    half = np.array([np.asarray(boxes[m][1], dtype=np.float64) for m in models]).reshape(-1, 3)
    return matrices, centre, half


def fits_in_scan(scan: ScanSDF, surfaces: list[np.ndarray], poses: list[np.ndarray], models: list[int],
                 fit_distance: float = 1.5, structure: np.ndarray | None = None) -> list[Fit]:
    """How each candidate's CAD surface points (``surfaces[models[i]]``, posed by ``poses[i]``,
    CAD -> scan) agree with the scan (the inlier share counts points within ``fit_distance``
    voxels of the scan surface; of those, the structure share the ones on ``structure``, a
    boolean grid of the room's floor and walls, :func:`.room_structure.structure_voxels`)."""
    fits: list[Fit | None] = [None] * len(poses)
    models = np.asarray(models, dtype=np.int64).reshape(-1)
    for m in np.unique(models):
        candidates = np.flatnonzero(models == m)
        points = np.asarray(surfaces[m], dtype=np.float64)
        if len(points) == 0:
            for i in candidates:
                fits[i] = Fit(0.0, float(scan.truncation ** 2), 0.0)
            continue
        step = max(1, _POINTS_PER_CHUNK // len(points))
        for chunk in (candidates[k:k + step] for k in range(0, len(candidates), step)):
            world = _posed(np.stack([np.asarray(poses[i], dtype=np.float64) for i in chunk]), points)
            voxels = scan.nearest_voxels(world.reshape(-1, 3))
            values, known = scan.sample_voxels(voxels)
            values, known = values.reshape(len(chunk), -1), known.reshape(len(chunk), -1)
            seen = known & (values > -scan.truncation)
            misfit = np.mean(np.where(seen, values, 0.0) ** 2, axis=1)
            fitting = seen & (np.abs(values) < fit_distance * scan.voxel)
            inliers = fitting.mean(axis=1)
            on_structure = np.zeros(len(chunk))
            if structure is not None:
                flags = scan.sample_mask(structure, voxels).reshape(len(chunk), -1)
                on_structure = (flags & fitting).sum(axis=1) / np.maximum(fitting.sum(axis=1), 1)
            observed = seen.mean(axis=1)
            for c, i in enumerate(chunk):
                fits[i] = Fit(float(observed[c]), float(misfit[c]), 1 - np.sqrt(float(misfit[c])) / scan.truncation,
                              float(inliers[c]), structure_share=float(on_structure[c]))
    return fits


class ScanSurface:
    """The observed surface voxels of a scan, for :func:`explained_shares`, looked up by box."""

    def __init__(self, scan: ScanSDF):
        self.scan = scan
        self.mask = scan.surface_mask()
        self.voxel = scan.voxel

    def voxels_near(self, corners: np.ndarray) -> list[np.ndarray]:
        """Per box (corners (C, 8, 3), scan frame), the grid indices of the surface voxels in the
        grid-aligned box around it (a slice of the grid: on the demo room about half the time
        of a KD-tree's ball query and the index list it returns)."""
        grid = self.scan.world_to_grid(corners.reshape(-1, 3)).reshape(corners.shape)
        lo = np.maximum(np.floor(grid.min(1)).astype(int), 0)
        hi = np.minimum(np.ceil(grid.max(1)).astype(int) + 1, self.mask.shape)
        out = []
        for (a, b, c), (d, e, f) in zip(lo.tolist(), hi.tolist()):
            if d <= a or e <= b or f <= c:
                out.append(np.zeros((0, 3), dtype=np.int64))
            else:
                out.append(np.argwhere(self.mask[a:d, b:e, c:f]) + (a, b, c))
        return out


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def explained_shares(surface: ScanSurface, dfs: list[np.ndarray], boxes: list[tuple[np.ndarray, np.ndarray]],
                     poses: list[np.ndarray], models: list[int], fit_distance: float = 1.5) -> np.ndarray:
    """Per candidate: of the scan's surface voxels inside its posed CAD box (``fit_distance``
    scan voxels in from its faces), the share within ``fit_distance`` scan voxels of the CAD
    surface (its model's 32^3 distance field, trilinear). Candidate i is model ``models[i]``
    (box ``boxes[m]``: centre, half extents, raw CAD frame) posed by ``poses[i]``."""
    shares = np.zeros(len(poses))
    if not len(poses):
        return shares
    matrices, centre, half = _candidate_boxes(boxes, poses, models)
    near = surface.voxels_near(_posed(matrices, centre[:, None] + _BOX_CORNERS * half[:, None]))
    # Only the box's inside, a fit distance in from each face: the floor under a table, the
    # wall behind a cabinet and the desk under a screen lie on the faces, belong to no model
    # and would count against every one.
    scale = np.linalg.norm(matrices[:, :3, :3], axis=1)                        # (C, 3) per CAD axis
    inner = np.maximum(half - fit_distance * surface.voxel / scale, 0.5 * half)
    limit = fit_distance * surface.voxel / (DF_VOXEL * scale.mean(1))          # in DF voxels, per candidate
    grid2world = surface.scan.grid2world
    for i, ijk in enumerate(near):
        if not len(ijk):
            continue
        to_local = affine_inverse(matrices[i]) @ grid2world                    # grid index -> raw CAD frame
        local = ijk @ to_local[:3, :3].T + to_local[:3, 3]
        local = local[np.all(np.abs(local - centre[i]) <= inner[i], axis=1)]
        if len(local):
            distance = map_coordinates(dfs[models[i]], cad_to_df_grid(local).T, order=1, mode="nearest")
            shares[i] = np.mean(distance < limit[i])
    return shares


# The slab in front of a box, in box units across its front face (x, y) and metres out from it.
_FRONT_ACROSS = np.linspace(-0.8, 0.8, 7)
_FRONT_DEPTHS = np.linspace(0.05, 0.3, 5)
_FRONT_GRID = np.array([[x, y, d] for x in _FRONT_ACROSS for y in _FRONT_ACROSS for d in _FRONT_DEPTHS])


def front_openness(scan: ScanSDF, boxes: list[tuple[np.ndarray, np.ndarray]], poses: list[np.ndarray],
                   models: list[int]) -> np.ndarray:
    """Per candidate, the share of a slab 5 to 30 cm in front of its posed CAD box (the raw
    frame's -Z face, the ShapeNet front) that the scan observed as free space (more than a
    voxel from any surface)."""
    if not len(poses):
        return np.zeros(0)
    matrices, centre, half = _candidate_boxes(boxes, poses, models)
    depth_scale = np.linalg.norm(matrices[:, :3, 2], axis=1)                  # CAD units -> metres along Z
    local = np.empty((len(poses),) + _FRONT_GRID.shape)
    local[..., :2] = centre[:, None, :2] + _FRONT_GRID[:, :2] * half[:, None, :2]
    local[..., 2] = (centre[:, 2] - half[:, 2])[:, None] - _FRONT_GRID[:, 2] / depth_scale[:, None]
    values, known = scan.sample(_posed(matrices, local).reshape(-1, 3))
    return np.mean((known & (values > scan.voxel)).reshape(len(poses), -1), axis=1)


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
        if not kept or np.linalg.norm(centres[kept] - centres[i], axis=1).min() >= radius:
            kept.append(i)
            used[group] = used.get(group, 0) + 1
    return kept


def select(centres: np.ndarray, order: np.ndarray, ranks: np.ndarray, radius: float, groups: list | None = None,
           caps: list[int | None] | None = None, max_passes: int = 5) -> list[int]:
    """:func:`suppress`'s greedy choice, then swaps that raise the summed rank of the kept set;
    best first.

    Greedy is wrong where one good-looking candidate blocks two right ones: a model placed on
    the other of two objects of its class uses up its cap (its appearances) and suppresses
    that object's own model there, so the two objects get one placement between them. A swap puts a
    left-out candidate in, takes out the kept ones it conflicts with (those within ``radius``
    and, when its group is full, the weakest of its group) and fills again, greedily, with
    what that freed; it is kept when the kept set's summed rank rises, so passes end."""
    order = [int(i) for i in order]
    kept = suppress(centres, order, radius, groups, caps)
    if len(order) < 2:
        return kept
    from scipy.spatial import cKDTree

    position = {i: p for p, i in enumerate(order)}            # rank order, best first
    near = cKDTree(np.asarray(centres)[order]).query_ball_point(np.asarray(centres)[order], r=radius * (1 - 1e-9))
    neighbours = {i: [order[q] for q in near[position[i]] if order[q] != i] for i in order}
    group_of = {i: (groups[i] if groups is not None else None) for i in order}
    cap_of = {i: (caps[i] if caps is not None else None) for i in order}
    members: dict = {}
    for i in order:
        members.setdefault(group_of[i], []).append(i)

    kept_set = set(kept)
    used: dict = {}
    for i in kept:
        used[group_of[i]] = used.get(group_of[i], 0) + 1

    def fits_in(i: int, chosen: set, counts: dict) -> bool:
        cap = cap_of[i]
        return ((cap is None or counts.get(group_of[i], 0) < cap)
                and not any(j in chosen for j in neighbours[i]))

    for _ in range(max_passes):
        improved = False
        for c in order:
            if c in kept_set:
                continue
            cap = cap_of[c]
            if cap is not None and cap <= 0:
                continue
            out = {j for j in neighbours[c] if j in kept_set}
            counts = dict(used)
            for j in out:
                counts[group_of[j]] -= 1
            if cap is not None and counts.get(group_of[c], 0) >= cap:
                weakest = max((j for j in members[group_of[c]] if j in kept_set and j not in out), key=position.get)
                out.add(weakest)
                counts[group_of[weakest]] -= 1
            chosen = (kept_set - out) | {c}
            counts[group_of[c]] = counts.get(group_of[c], 0) + 1
            gain = ranks[c] - sum(ranks[j] for j in out)
            # Only what a removed candidate blocked can come in now (the kept set was full).
            freed = {x for j in out for x in neighbours[j]} | {x for j in out for x in members[group_of[j]]}
            for x in sorted(freed - chosen, key=position.get):
                if fits_in(x, chosen, counts):
                    chosen.add(x)
                    counts[group_of[x]] = counts.get(group_of[x], 0) + 1
                    gain += ranks[x]
            if gain > 1e-12 * max(1.0, abs(ranks[c])):
                kept_set, used, improved = chosen, counts, True
        if not improved:
            break
    return sorted(kept_set, key=position.get)


def facing_models(models: list[int], catids: list[str] | None, settings: PruneSettings) -> np.ndarray:
    """1 per candidate whose model's front faces the open room, 0 where exempt (chairs)."""
    return np.array([catids is None or catids[m] not in settings.front_exempt for m in models], dtype=float)


def in_the_running(fits: list[Fit], supports: list[int] | None, settings: PruneSettings) -> list[int]:
    """The candidates that :func:`prune` ranks (its filters passed), in input order."""
    support = np.ones(len(fits)) if supports is None else np.asarray(supports, dtype=np.float64)
    return [i for i, f in enumerate(fits) if f.observed_share >= settings.min_observed
            and f.confidence >= settings.min_confidence and support[i] >= settings.min_support
            and f.surface_fit >= settings.min_surface_fit]


def prune(scan: ScanSDF, poses: list[np.ndarray], models: list[int], surfaces: list[np.ndarray],
          boxes: list[tuple[np.ndarray, np.ndarray]], dfs: list[np.ndarray],
          settings: PruneSettings = PruneSettings(), caps: list[int | None] | None = None,
          supports: list[int] | None = None, catids: list[str] | None = None,
          compatibilities: list[float] | None = None, energies: list[float] | None = None) -> tuple[list[int], list[Fit]]:
    """Which candidates survive, best first, and every candidate's :class:`Fit`.

    Candidate i is the 4x4 CAD -> scan matrix ``poses[i]`` of model ``models[i]``; per model m,
    ``surfaces[m]`` are its surface points, ``boxes[m]`` its box (centre, half extents; raw CAD
    frame), ``dfs[m]`` its 32^3 distance field and ``caps[m]`` how many of its candidates may be
    kept at most (None: no limit). ``supports[i]``: how many correspondences candidate i
    explains (None: 1 each), which weighs its rank and meets ``settings.min_support``;
    ``catids[m]``: model m's synset, whose front weighs nothing if in ``settings.front_exempt``;
    ``compatibilities[i]`` and ``energies[i]``: candidate i's, which the learned ranker reads."""
    if not len(poses):
        return [], []
    structure = structure_voxels(scan) if settings.structure_weight else None
    fits = fits_in_scan(scan, surfaces, poses, models, settings.fit_distance, structure)
    support = np.ones(len(poses)) if supports is None else np.asarray(supports, dtype=np.float64)
    ok = [i for i, f in enumerate(fits) if f.observed_share >= settings.min_observed
          and f.confidence >= settings.min_confidence and support[i] >= settings.min_support]
    # The explained share costs a neighbourhood query: only for candidates still in the running.
    shares = explained_shares(ScanSurface(scan), dfs, boxes, [poses[i] for i in ok], [models[i] for i in ok],
                              settings.fit_distance)
    for i, share in zip(ok, shares):
        fits[i].explained_share = float(share)
    ok = in_the_running(fits, supports, settings)
    for i, share in zip(ok, front_openness(scan, boxes, [poses[i] for i in ok], [models[i] for i in ok])):
        fits[i].front_openness = float(share)
    # The surface fit, weighted by the heatmap evidence (damped: the network's is weak on new
    # models, true correspondences are decisive), by the open space in front and against a
    # fit that the room's bare floor and walls give.
    facing = facing_models(models, catids, settings)
    rank = (np.array([f.surface_fit for f in fits]) * np.sqrt(support)
            * np.exp(settings.front_weight * facing * np.array([f.front_openness for f in fits]))
            * np.exp(-settings.structure_weight * np.array([f.structure_share for f in fits])))
    if settings.ranker and ok:
        if compatibilities is None or energies is None:
            raise ValueError("the learned ranker reads each candidate's compatibility and energy: pass them, "
                             "or turn it off (PruneSettings.ranker = '')")
        ranker = load_ranker(DEFAULT_RANKER if settings.ranker == "default" else settings.ranker)
        X = candidate_features([fits[i] for i in ok], support[ok], np.asarray(compatibilities)[ok],
                               np.asarray(energies)[ok], facing[ok])
        probability = ranker.probability(X)
        for i, p in zip(ok, probability):
            fits[i].right_probability = float(p)
        rank[ok] = np.sqrt(rank[ok] * probability)
    order = np.array(sorted(ok, key=lambda i: -rank[i]), dtype=int)
    matrices, centre, _ = _candidate_boxes(boxes, poses, models)
    centres = _posed(matrices, centre[:, None])[:, 0]
    kept = select(centres, order, rank, settings.suppression_radius, list(models),
                  [caps[m] for m in models] if caps is not None else None, settings.swap_passes)
    if settings.max_objects is not None:
        kept = kept[:settings.max_objects]
    return kept, fits
