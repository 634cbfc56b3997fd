"""A 9-DoF pose from hand-marked keypoint pairs, as the Scan2CAD annotators' tool found it.

Given N >= 6 pairs (a point on the CAD model, the same point on the scan), the pose
x_scan = t + R (s * x_cad) minimising the mean squared distance between posed CAD points
and scan points is searched with CMA-ES (the ``cma`` package) over a rotation vector, the
translation and the log of the per-axis scale. It starts from the closed-form similarity
fit (Umeyama 1991, one scale for all axes), so CMA-ES only has to refine it and free the
per-axis scale; that start also makes the result independent of a poor initial guess.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .geometry import Pose, matrix_to_quat, so3_exp

MIN_PAIRS = 6


@dataclass
class PairFit:
    pose: Pose
    rms: float          # metres, over the pairs
    evaluations: int


def similarity_fit(cad: np.ndarray, scan: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) of the least-squares similarity scan = t + s R cad (Umeyama)."""
    mc, ms = cad.mean(0), scan.mean(0)
    a, b = cad - mc, scan - ms
    U, S, Vt = np.linalg.svd(b.T @ a / len(cad))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(cad)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return R, ms - s * R @ mc, s


def align_from_pairs(cad_points: np.ndarray, scan_points: np.ndarray, seed: int = 0,
                     max_evaluations: int = 6000) -> PairFit:
    """The pose mapping ``cad_points`` (N, 3, raw CAD frame) onto ``scan_points`` (N, 3)."""
    with warnings.catch_warnings():  # cma warns at import when matplotlib (its plots) is absent, as in Blender
        warnings.simplefilter("ignore", UserWarning)
        import cma

    cad = np.asarray(cad_points, dtype=np.float64).reshape(-1, 3)
    scan = np.asarray(scan_points, dtype=np.float64).reshape(-1, 3)
    if len(cad) != len(scan):
        raise ValueError(f"{len(cad)} CAD points but {len(scan)} scan points: mark them in pairs")
    if len(cad) < MIN_PAIRS:
        raise ValueError(f"{len(cad)} keypoint pairs: at least {MIN_PAIRS} are needed for a 9-DoF pose")
    if np.linalg.matrix_rank(cad - cad.mean(0), tol=1e-6) < 3:
        raise ValueError("the CAD points lie on a line or a plane: mark points that span the model in 3D")
    R0, t0, s0 = similarity_fit(cad, scan)
    extent = float(np.linalg.norm(scan.max(0) - scan.min(0))) or 1.0

    def unpack(x):
        return so3_exp(x[:3]) @ R0, t0 + extent * x[3:6], s0 * np.exp(x[6:])

    def cost(x):
        R, t, s = unpack(x)
        return float(np.mean(np.sum((t + (R @ (cad * s).T).T - scan) ** 2, axis=1)))

    es = cma.CMAEvolutionStrategy(np.zeros(9), 0.05, {"seed": seed + 1, "verbose": -9, "maxfevals": max_evaluations,
                                                      "tolfun": 1e-14, "tolx": 1e-10})
    es.optimize(cost)
    best = es.result.xbest if es.result.fbest is not None and es.result.fbest < cost(np.zeros(9)) else np.zeros(9)
    R, t, s = unpack(best)
    return PairFit(Pose(t, matrix_to_quat(R), s), float(np.sqrt(cost(best))), int(es.result.evaluations))
