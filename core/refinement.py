"""Refining candidate poses on the scan's geometry: :func:`refine_on_scan`.

The heatmap optimisation (:mod:`.alignment`) can only be as exact as the heatmaps, and on
CAD models the network never saw they are blurred and often a third of the object off.
The scan itself is exact where it was observed, so each candidate is then moved, turned
about the vertical and rescaled per axis to put its CAD surface on the observed scan
surface: Levenberg-Marquardt on

    E = mean over observed CAD surface points x of (d(T x) / truncation)^2
        + prior * ||log s - log s_0||^2

where d is the scan's truncated signed distance (trilinear), "observed" leaves out points
in unknown space (they cannot be checked, as in pruning) and s_0 is the candidate's scale
from the heatmaps, which keeps a partly seen object from shrinking onto its seen part.
On the tuning rooms (docs/BENCHMARKS.md) it raised the share of objects for which some
candidate is right from 48 to 56 of 90. With true correspondences, which fix the pose
already, it and the rank that goes with it cost a few objects (docs/BENCHMARKS.md).

Like the heatmap solver, all candidates are solved as one batch (in chunks that bound
memory) with per-candidate damping; it is deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from .geometry import Pose, affine_inverse, matrix_to_quat
from .scan_sdf import ScanSDF


@dataclass
class RefineSettings:
    iterations: int = 15        # 0 leaves the heatmap poses as they are
    max_candidates: int = 3000  # above it, each model keeps an equal share: its best by heatmap support
    points: int = 600           # CAD surface points per candidate (a fixed sample of its surface)
    scale_prior: float = 1.0    # weight of the pull towards the heatmap scale (0.1 and 10 did worse)
    chunk: int = 512            # candidates solved at once, which bounds the memory
    # Candidates of one model this close to a better one are dropped before refining (see
    # distinct); 0 metres keeps them all.
    copy_metres: float = 0.02
    copy_degrees: float = 2.0
    copy_scale: float = 0.02


class _ScanVolume:
    """The scan SDF, its observed mask and its differences between neighbouring voxels as
    (1, C, D, H, W) tensors for trilinear look-ups."""

    def __init__(self, scan: ScanSDF):
        observed = scan.known & (scan.sdf > -scan.truncation + 1e-4)
        sdf = np.where(scan.known, scan.sdf, -scan.truncation).astype(np.float32)
        self.sdf_observed = torch.from_numpy(np.stack([sdf, observed.astype(np.float32)]))[None]
        # The difference of two trilinear look-ups half a voxel either side of a point along an
        # axis is the trilinear look-up, at the point, of the differences between neighbouring
        # voxels, which lie half a voxel off the grid along that axis. So one look-up per axis
        # replaces two, the same value to rounding. Zeros padded on both sides keep the
        # look-ups' zero padding at the border.
        self.steps = [torch.from_numpy(np.diff(np.pad(sdf, [(1, 1) if a == axis else (0, 0) for a in range(3)]),
                                               axis=axis))[None, None] for axis in range(3)]
        inv = affine_inverse(scan.grid2world)
        self.world_to_grid = torch.from_numpy(inv[:3, :3].T.copy()).float(), torch.from_numpy(inv[:3, 3]).float()
        self.shape = torch.tensor(scan.shape, dtype=torch.float32)
        self.voxel, self.truncation = scan.voxel, scan.truncation

    def residuals(self, y: torch.Tensor):
        """At scan points y (N, K, 3): residuals d / truncation (0 where unobserved), their
        gradient in y (N, K, 3) (central differences over one voxel) and the observed mask (N, K)."""
        A, b = self.world_to_grid
        v = y @ A + b                                                             # (N, K, 3) voxel coordinates

        def look_up(volume, v, size):
            """(C, N, K) values at v. The volume is one, seen as a batch of N (no copy):
            grid_sample spreads a batch over the threads, and a batch of one would use one."""
            grid = (2 * v / (size - 1) - 1).flip(-1)[:, :, None, None]           # (x, y, z) = (k, j, i)
            return F.grid_sample(volume.expand(len(v), -1, -1, -1, -1), grid, mode="bilinear", padding_mode="zeros",
                                 align_corners=True)[:, :, :, 0, 0].transpose(0, 1)

        sdf, mask = look_up(self.sdf_observed, v, self.shape)
        half = torch.eye(3) * 0.5
        grad = torch.stack([look_up(self.steps[a], v + half[a], self.shape + 2 * half[a])[0] for a in range(3)], -1)
        # Fully inside observed space only: a look-up that mixes in unknown voxels is unreliable.
        seen = (mask > 0.99).float()
        r = seen * sdf / self.truncation
        grad = seen[..., None] * grad / (self.voxel * self.truncation)
        return r, grad, seen


def _solve(vol: _ScanVolume, X: torch.Tensor, R: torch.Tensor, t: torch.Tensor, logs: torch.Tensor,
           settings: RefineSettings):
    """LM over (yaw, t, log s) of N candidates with CAD points X (N, K, 3), each turned and
    scaled about the centre of its points' box, not the file's origin (see the heatmap
    solver's ``about_centres``): then the result does not depend on where the origin lies."""
    centre = (X.amin(1) + X.amax(1)) / 2                                          # (N, 3)
    X = X - centre[:, None]
    t = t + torch.einsum("nij,nj->ni", R, torch.exp(logs) * centre)
    logs0 = logs.clone()
    up = torch.tensor([0.0, 0.0, 1.0])

    def evaluate(R, t, logs):
        local = X * torch.exp(logs)[:, None]
        q = torch.einsum("nij,nkj->nki", R, local)                                 # y - t
        r, g, seen = vol.residuals(q + t[:, None])
        n = seen.sum(1).clamp_min(1)
        # y = exp(yaw [up]x) R (s * x) + t: dy/dyaw = up x q, dy/dt = I, dy/dlog s_j = R[:, j] s_j x_j.
        J = torch.cat([(g * torch.linalg.cross(up.expand_as(q), q)).sum(-1, keepdim=True), g,
                       torch.einsum("nki,nij,nkj->nkj", g, R, local)], -1)
        cost = (r ** 2).sum(1) / n + settings.scale_prior * ((logs - logs0) ** 2).sum(-1)
        return r, J, n, cost

    r, J, n, cost = evaluate(R, t, logs)
    mu = torch.full((len(R),), 1e-2)
    eye = torch.eye(3)
    for _ in range(settings.iterations):
        JtJ = torch.einsum("nki,nkj->nij", J, J) / n[:, None, None]
        Jtr = torch.einsum("nki,nk->ni", J, r) / n[:, None]
        JtJ[:, 4:, 4:] += settings.scale_prior * eye
        Jtr[:, 4:] += settings.scale_prior * (logs - logs0)
        damped = JtJ + torch.diag_embed(mu[:, None] * torch.diagonal(JtJ, dim1=-2, dim2=-1) + 1e-6)
        step = -torch.linalg.solve(damped.double(), Jtr.double()[..., None])[..., 0].float()
        c, s = torch.cos(step[:, 0]), torch.sin(step[:, 0])
        z, o = torch.zeros_like(c), torch.ones_like(c)
        turn = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
        R_new, t_new, logs_new = turn @ R, t + step[:, 1:4], logs + step[:, 4:]
        r_new, J_new, n_new, cost_new = evaluate(R_new, t_new, logs_new)
        better = cost_new < cost
        R = torch.where(better[:, None, None], R_new, R)
        t = torch.where(better[:, None], t_new, t)
        logs = torch.where(better[:, None], logs_new, logs)
        r = torch.where(better[:, None], r_new, r)
        J = torch.where(better[:, None, None], J_new, J)
        n = torch.where(better, n_new, n)
        cost = torch.where(better, cost_new, cost)
        mu = torch.where(better, mu / 3, mu * 4).clamp(1e-6, 1e6)
    return R, t - torch.einsum("nij,nj->ni", R, torch.exp(logs) * centre), logs


def distinct(models: list[int], poses: list[Pose], supports: list[int], energies: list[float],
             translation: float = 0.02, degrees: float = 2.0, scale: float = 0.02) -> list[int]:
    """Indices (in input order) of the candidates left when, of each group of near-copies (the
    same model within ``translation`` metres, ``degrees`` and a ``scale`` share on every axis),
    only the best is kept (most heatmap support, then lowest energy). Restarts often converge
    to one pose (on bench room scene0010_00, 193 of 607 candidates were such copies), and the
    refinement would move every copy to the same place at the same cost."""
    if translation <= 0:
        return list(range(len(models)))
    order = sorted(range(len(models)), key=lambda i: (-supports[i], energies[i]))
    t = np.array([p.t for p in poses]).reshape(-1, 3)
    q = np.array([p.q for p in poses]).reshape(-1, 4)
    logs = np.log(np.array([p.s for p in poses]).reshape(-1, 3))
    cos_half = np.cos(np.radians(degrees) / 2)
    kept: dict[int, list[int]] = {}
    for i in order:
        others = kept.setdefault(models[i], [])
        if others:
            near = ((np.linalg.norm(t[others] - t[i], axis=1) <= translation)
                    & (np.abs(q[others] @ q[i]) >= cos_half)
                    & (np.abs(logs[others] - logs[i]).max(1) <= np.log1p(scale)))
            if near.any():
                continue
        others.append(i)
    return sorted(i for group in kept.values() for i in group)


def shortlist(models: list[int], supports: list[int], energies: list[float], budget: int) -> list[int]:
    """Indices (in input order) of the candidates to refine: all of them when there are at most
    ``budget``; else each model's best ``budget / models`` (most heatmap support first, then
    lowest energy). With a pool of 100 models refining every restart would be most of a run's
    time, and the heatmap support is a weak guide: on the tuning rooms keeping 32 of each
    model's (at most 96) candidates placed 38 objects of 90 right against 39 with all, 16
    placed 28; on the 20 benchmark rooms 32 placed 41 of 156 against 45 with all (both with
    an earlier version of the rank)."""
    if len(models) <= budget:
        return list(range(len(models)))
    per_model = max(1, budget // len(set(models)))
    order = sorted(range(len(models)), key=lambda i: (-supports[i], energies[i]))
    taken: dict[int, int] = {}
    keep = []
    for i in order:
        if taken.get(models[i], 0) < per_model:
            taken[models[i]] = taken.get(models[i], 0) + 1
            keep.append(i)
    return sorted(keep)


def refine_on_scan(scan: ScanSDF, poses: list[Pose], models: list[int], surfaces: list[np.ndarray],
                   settings: RefineSettings = RefineSettings()) -> list[Pose]:
    """The poses (raw CAD frame -> scan) moved onto the scan's observed surface.

    Candidate i is ``poses[i]`` of model ``models[i]``, whose surface points (raw CAD frame)
    are ``surfaces[models[i]]``; a model without surface points keeps its poses. Rotation is
    about the scan's vertical only (gravity-aligned scans, as the heatmap solver assumes)."""
    if settings.iterations <= 0 or not poses:
        return list(poses)
    rng = np.random.default_rng(0)
    samples = [s[rng.choice(len(s), settings.points, replace=len(s) < settings.points)] if len(s) else None
               for s in surfaces]
    movable = [i for i, m in enumerate(models) if samples[m] is not None]
    out = list(poses)
    vol = _ScanVolume(scan)
    with torch.no_grad():
        for start in range(0, len(movable), settings.chunk):
            idx = movable[start:start + settings.chunk]
            X = torch.from_numpy(np.stack([samples[models[i]] for i in idx])).float()
            R = torch.from_numpy(np.stack([poses[i].R for i in idx])).float()
            t = torch.from_numpy(np.stack([poses[i].t for i in idx])).float()
            logs = torch.from_numpy(np.log(np.stack([poses[i].s for i in idx]))).float()
            R, t, logs = _solve(vol, X, R, t, logs, settings)
            quats, t, scales = matrix_to_quat(R.double().numpy()), t.double().numpy(), np.exp(logs.double().numpy())
            for j, i in enumerate(idx):
                out[i] = Pose(t[j], quats[j], scales[j])
    return out
