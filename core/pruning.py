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
``suppression_radius`` (0.3 m) of a higher-ranked one is dropped. The paper ranks by
confidence alone; here the rank is confidence times the candidate's support (how many of
its model's correspondences it explains), which ranks right more often when several
candidates fit the scan's geometry equally well (docs/BENCHMARKS.md has the comparison).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cad_df import df_centres
from .geometry import transform_points
from .scan_sdf import ScanSDF


@dataclass
class PruneSettings:
    min_observed: float = 0.3          # share of the CAD surface that must land in seen space
    suppression_radius: float = 0.3    # metres between box centres of kept alignments
    surface_level: float = 1.0         # CAD DF voxels (voxel units) counted as its surface
    min_confidence: float = 0.0        # candidates below it are dropped
    min_support: int = 0               # candidates explaining fewer correspondences are dropped
    max_objects: int | None = None     # keep at most this many (best first)


@dataclass
class Fit:
    observed_share: float
    misfit: float          # m^2
    confidence: float      # 1 - sqrt(misfit) / truncation


def cad_surface_points(df: np.ndarray, level: float = 1.0) -> np.ndarray:
    """(K, 3) raw-CAD-frame centres of the voxels of a 32^3 DF closer than ``level`` to the surface."""
    return df_centres()[np.asarray(df).reshape(-1) < level]


def fit_in_scan(scan: ScanSDF, surface_cad: np.ndarray, pose_matrix: np.ndarray) -> Fit:
    """How the CAD surface points, posed by ``pose_matrix`` (CAD -> scan), agree with the scan."""
    if len(surface_cad) == 0:
        return Fit(0.0, float(scan.truncation ** 2), 0.0)
    values, known = scan.sample(transform_points(pose_matrix, surface_cad))
    seen = known & (values > -scan.truncation)
    misfit = float(np.mean(np.where(seen, values, 0.0) ** 2))
    return Fit(float(seen.mean()), misfit, float(1 - np.sqrt(misfit) / scan.truncation))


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
          box_centres: list[np.ndarray], settings: PruneSettings = PruneSettings(),
          caps: list[int | None] | None = None, supports: list[int] | None = None) -> tuple[list[int], list[Fit]]:
    """Which candidates survive, best first, and every candidate's :class:`Fit`.

    Candidate i is the 4x4 CAD -> scan matrix ``poses[i]`` of model ``models[i]``; per model m,
    ``surfaces[m]`` are its surface points and ``box_centres[m]`` its box centre (raw CAD
    frame), and ``caps[m]`` how many of its candidates may be kept at most (None: no limit).
    ``supports[i]``: how many correspondences candidate i explains (None: rank by confidence
    alone, as the paper does)."""
    fits = [fit_in_scan(scan, surfaces[m], M) for M, m in zip(poses, models)]
    support = np.ones(len(poses)) if supports is None else np.asarray(supports, dtype=np.float64)
    rank = np.array([f.confidence for f in fits]) * support
    ok = [i for i, f in enumerate(fits) if f.observed_share >= settings.min_observed
          and f.confidence >= settings.min_confidence and support[i] >= settings.min_support]
    order = np.array(sorted(ok, key=lambda i: -rank[i]), dtype=int)
    centres = np.array([transform_points(M, np.asarray(box_centres[m], dtype=np.float64)[None])[0]
                        for M, m in zip(poses, models)]).reshape(-1, 3)
    kept = suppress(centres, order, settings.suppression_radius, list(models),
                    [caps[m] for m in models] if caps is not None else None)
    if settings.max_objects is not None:
        kept = kept[:settings.max_objects]
    return kept, fits
