"""9-DoF poses from correspondence heatmaps (paper section 6, "Variational Optimization").

For one CAD model the network gives N (scan point p_j, heatmap H_j over the CAD's 32^3 grid)
pairs. A pose x_scan = t + R (s * x_cad) is good when each scan point, taken into the CAD
grid by its inverse, lands where its heatmap is high:

    E(R, t, s) = sum_j (1 - H_j(vox(s^-1 R^T (p_j - t))))^2 + lambda * |log s - log s0|^2

with trilinear heatmap look-ups. E is minimised by Levenberg-Marquardt over an incremental
9-vector (rotation in so(3) through the exponential map, translation, log scale) on a
3-level heatmap pyramid, coarse to fine (coarse levels have gradients far from the peaks).
The increments turn and scale the model about the centre of its box, so where the file
leaves its origin does not change the result.
Restarts begin at each kept scan point (the CAD origin placed so that p_j lands on its
heatmap's peak, or on each of its few highest peaks) at a few headings, and at the poses
that two correspondences fix together and most of the model's pairs agree with, all with
the predicted scale; every restart gives a candidate, so one model can be placed several
times in a room.

All restarts of all models are solved together as one batch (torch), not in a Python loop.
Heatmaps are normalised to a peak of 1 before solving, so every correspondence weighs the
same and the scale prior means the same for every model whatever the network's confidence.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from .cad_df import DF_DIM, DF_GRID2WORLD, DF_VOXEL, cad_to_df_grid
from .geometry import Z_UP_TO_Y_UP, Pose, matrix_to_quat

# CAD frame (+Y up) to scan frame (+Z up), the rotation of an upright object at heading 0.
UPRIGHT = Z_UP_TO_Y_UP[:3, :3].T.copy()


@dataclass
class AlignSettings:
    levels: int = 3                      # heatmap pyramid: 32^3, 16^3, 8^3
    iterations: int = 12                 # LM steps per pyramid level
    # Initial headings per restart (turns about the vertical). 8 and the 48 two-point starts
    # below placed 92 of the 172 objects of the 24 seed-7 tuning rooms against 87 with 4 and
    # 24, and 82 of 156 on the benchmark rooms against 80, at 4 to 6 s more a room (about
    # twice the alignment time, with a pool of 100 models too; docs/BENCHMARKS.md).
    headings: int = 8
    max_restarts: int = 24               # scan points used as restarts per model (best compatibility first)
    # Starts per scan point: its heatmap's highest local maxima. 3 gave 2 more right of 90 on
    # the tuning rooms but 5 fewer of 156 on the 20 benchmark rooms, at 2 to 3 times the
    # alignment and refinement time (docs/BENCHMARKS.md): the default stays at the highest.
    peaks: int = 1
    # lambda, on log scale relative to the predicted scale. At 30 a 20 % change of one axis
    # costs about one wholly missed correspondence; at 1 noisy heatmaps inflated the scale
    # (the scan points then fall on the heatmaps' central mass): 69 % of the placed models
    # were over 50 % off in some axis (docs/BENCHMARKS.md).
    scale_prior: float = 30.0
    # Starts from two correspondences that agree on a pose (see two_point_starts): at most this
    # many a model, beside the single-point starts. With true correspondences 24 of them placed
    # 159 of the 187 benchmark objects against 151 without (docs/BENCHMARKS.md). 0: none.
    two_point_starts: int = 48
    two_point_pairs: int = 96            # best pairs (by compatibility) those hypotheses are built from
    two_point_peaks: int = 3             # highest local maxima of each heatmap they may use
    two_point_tolerance: float = 0.08    # metres two correspondences may disagree by
    upright: bool = True                 # rotate about the scan's vertical only (gravity-aligned scans)
    damping: float = 1e-2                # initial LM damping (relative to the diagonal)


@dataclass
class ModelCorrespondences:
    """The kept pairs of one CAD model."""

    points: np.ndarray          # (N, 3) scan points
    heatmaps: np.ndarray        # (N, 32, 32, 32) over the CAD grid
    scales: np.ndarray          # (N, 3) predicted per-axis scale
    compatibility: np.ndarray   # (N,) compatibility of each pair
    centre: np.ndarray | None = None  # (3,) CAD box centre, which the solver turns and scales the model about


@dataclass
class Candidate:
    model: int                  # index of the model in the list given to :func:`align_models`
    pose: Pose                  # raw CAD frame -> scan
    energy: float               # final E (heatmap part) over the model's pairs
    support: int                # pairs whose point lands where its heatmap is at least 0.5
    compatibility: float        # mean compatibility of the supporting pairs


# --------------------------------------------------------------------------- heatmaps
def heatmap_pyramid(heatmaps: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """[(P, 1, G, G, G) for G = 32, 16, 8 ...], each heatmap normalised to a peak of 1."""
    out, h = [], heatmaps[:, None].float()
    for level in range(levels):
        if level:
            h = F.avg_pool3d(h, 2)
        out.append(h / h.flatten(1).amax(1).clamp_min(1e-12)[:, None, None, None, None])
    return out


# The look-up points for a value and its central differences: v, v -+ half a voxel on each axis
# (the refinement on the scan samples its SDF the same way).
CENTRAL_DIFFERENCES = torch.tensor([[0, 0, 0], [-.5, 0, 0], [.5, 0, 0], [0, -.5, 0], [0, .5, 0], [0, 0, -.5], [0, 0, .5]])


def _sample(volumes: torch.Tensor, v: torch.Tensor, with_gradient: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Trilinear look-ups of ``volumes`` (P, 1, G, G, G) at voxel coordinates ``v`` (P, K, 3)
    (voxel centres at integers, axes in array order), zero outside the grid: values (P, K) and,
    if asked, gradients (P, K, 3) by central differences over one voxel."""
    to_unit = 2 / (volumes.shape[-1] - 1)
    # grid_sample wants (x, y, z) = (last, middle, first) axis, in [-1, 1]; the offsets are
    # added after the scaling and the flip, which are done on the (P, K, 3) points only.
    grid = (v.flip(-1) * to_unit - 1)[:, :, None]
    if with_gradient:
        grid = grid + CENTRAL_DIFFERENCES.flip(-1) * to_unit                   # (P, K, 7, 3)
    looked = F.grid_sample(volumes, grid[:, :, :, None, :], mode="bilinear", padding_mode="zeros",
                           align_corners=True)[:, 0, :, :, 0]                   # (P, K, O)
    if not with_gradient:
        return looked[..., 0], None
    return looked[..., 0], looked[..., 2::2] - looked[..., 1::2]


# --------------------------------------------------------------------------- rotations
def _hat(w: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1), torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp_so3(w: torch.Tensor) -> torch.Tensor:
    return torch.linalg.matrix_exp(_hat(w))


def _yaw(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    R = np.zeros((len(angles), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    return R


# --------------------------------------------------------------------------- the solver
class _Problem:
    """All restarts of all models: restart k of model m has pose (R, t, log s)[m, k], with t
    where the model's box centre lands (:meth:`about_centres` converts), and each
    pair p of model m contributes one residual to every restart of m. Arrays are laid out
    pair-major, (P, K, ...), so each heatmap is sampled at the K points of its model's restarts
    in one grid_sample call; the 9x9 normal equations of all restarts come from one batched
    product per model."""

    def __init__(self, models: list[ModelCorrespondences], settings: AlignSettings):
        self.settings = settings
        self.n_models = len(models)
        counts = [len(m.points) for m in models]
        self.pair_model = torch.from_numpy(np.concatenate([np.full(n, i) for i, n in enumerate(counts)]))
        ends = np.cumsum(counts)
        self.spans = list(zip((ends - counts).tolist(), ends.tolist()))  # each model's rows, in order
        self.points = torch.from_numpy(np.concatenate([m.points for m in models]).astype(np.float32))
        heat = torch.from_numpy(np.concatenate([m.heatmaps for m in models]).astype(np.float32, copy=False))
        self.pyramid = heatmap_pyramid(heat, settings.levels)
        self.centres = torch.from_numpy(np.stack([np.zeros(3) if m.centre is None else np.asarray(m.centre, float)
                                                  for m in models]).astype(np.float32))   # (M, 3)

    def about_centres(self, R, t, logs, sign: float):
        """Translations of the poses taken to (sign +1) or from (-1) the solver's parameters.

        The solver's pose maps the CAD model's box centre c to t' = t + R (s * c), so its
        increments turn and scale the model about its own middle. About the file's origin
        (which may lie at the model's foot, or far away) a small turn swings the whole model
        through the heatmaps, and the solution would depend on where the modeller left the
        origin."""
        return t + sign * torch.einsum("mkij,mkj->mki", R, torch.exp(logs) * self.centres[:, None])

    def per_restart(self, values: torch.Tensor) -> torch.Tensor:
        """Sum (P, K, ...) over the pairs of each model: (M, K, ...)."""
        out = torch.zeros((self.n_models, *values.shape[1:]), dtype=values.dtype)
        return out.index_add_(0, self.pair_model, values)

    def residuals(self, R, t, logs, level: int, with_jacobian: bool):
        """Residuals (P, K) = 1 - H_p(pose_k(p)), and their Jacobian (P, K, 9) in (rotation,
        translation, log scale) increments."""
        pm = self.pair_model
        Rp, inv_s = R[pm], torch.exp(-logs)[pm]
        q = self.points[:, None] - t[pm]                                     # (P, K, 3)
        local = torch.einsum("pkji,pkj->pki", Rp, q) * inv_s                 # s^-1 R^T (p - t'), about the centre
        x = local + self.centres[pm][:, None]                                # CAD frame
        to_grid = 1.0 / (DF_VOXEL * 2 ** level)
        origin = torch.from_numpy(DF_GRID2WORLD[:3, 3]).float()
        shift = (2 ** level - 1) / 2 / 2 ** level                          # centre of a pooled voxel
        value, grad = _sample(self.pyramid[level], (x - origin) * to_grid - shift, with_jacobian)
        r = 1 - value
        if not with_jacobian:
            return r, None
        dv = -grad * to_grid                                                 # d r / d x, (P, K, 3)
        u = torch.einsum("pkji,pki->pkj", Rp, dv * inv_s)                  # d r / d q = dv s^-1 R^T
        # x = s^-1 R^T (q - w x q) + c after a turn w about the centre: d r / d w = u [q]x = u x q.
        J = torch.cat([torch.linalg.cross(u, q), -u, -dv * local], dim=-1)
        if self.settings.upright:
            J[..., 0:2] = 0                                                  # no tilt: yaw about scan +Z only
        return r, J

    def normal_equations(self, J, r):
        """J^T J (M, K, 9, 9) and J^T r (M, K, 9) of each restart, over its model's pairs: one
        batched product per model over its own rows (padding every model to the most pairs
        was four times the real pairs with a pool of 100 models, and ten times slower)."""
        return (torch.stack([torch.einsum("nki,nkj->kij", J[a:b], J[a:b]) for a, b in self.spans]),
                torch.stack([torch.einsum("nki,nk->ki", J[a:b], r[a:b]) for a, b in self.spans]))

    def cost(self, r, logs, logs0):
        return self.per_restart(r ** 2) + self.settings.scale_prior * ((logs - logs0) ** 2).sum(-1)

    def solve(self, R, t, logs):
        """LM from the starts (M, K, ...), coarse to fine; returns the final poses and residuals."""
        s = self.settings
        logs0 = logs.clone()
        eye = torch.eye(3)
        for level in reversed(range(s.levels)):
            mu = torch.full(t.shape[:2], s.damping)
            r, J = self.residuals(R, t, logs, level, True)
            cost = self.cost(r, logs, logs0)
            for _ in range(s.iterations):
                JtJ, Jtr = self.normal_equations(J, r)
                JtJ[..., 6:, 6:] += s.scale_prior * eye
                Jtr[..., 6:] += s.scale_prior * (logs - logs0)
                diag = torch.diagonal(JtJ, dim1=-2, dim2=-1)
                damped = (JtJ + torch.diag_embed(mu[..., None] * diag + 1e-6)).double()
                step = -torch.linalg.solve(damped, Jtr.double()[..., None])[..., 0].float()
                R_new = _exp_so3(step[..., :3]) @ R
                t_new, logs_new = t + step[..., 3:6], logs + step[..., 6:]
                r_new, J_new = self.residuals(R_new, t_new, logs_new, level, True)
                cost_new = self.cost(r_new, logs_new, logs0)
                better = cost_new < cost
                R = torch.where(better[..., None, None], R_new, R)
                t = torch.where(better[..., None], t_new, t)
                logs = torch.where(better[..., None], logs_new, logs)
                pb = better[self.pair_model]
                r = torch.where(pb, r_new, r)
                J = torch.where(pb[..., None], J_new, J)
                cost = torch.where(better, cost_new, cost)
                mu = torch.where(better, mu / 3, mu * 4).clamp(1e-6, 1e6)
        r, _ = self.residuals(R, t, logs, 0, False)
        return R, t, logs, r


def _box_max(volumes: torch.Tensor, radius: int) -> torch.Tensor:
    """The maximum over each voxel's (2 radius + 1)^3 box of (N, G, G, G) volumes: one axis at
    a time over shifted views (the same values as a 3D max pooling, seven times faster on a
    CPU, where that pooling was half the alignment's time with a pool of 100 models)."""
    for axis in (1, 2, 3):
        size = volumes.shape[axis]
        pad = [0] * 6
        pad[2 * (3 - axis)] = pad[2 * (3 - axis) + 1] = radius   # F.pad lists the last axis first
        padded = F.pad(volumes, pad, value=float("-inf"))
        out = padded.narrow(axis, 0, size)
        for shift in range(1, 2 * radius + 1):
            out = torch.maximum(out, padded.narrow(axis, shift, size))
        volumes = out
    return volumes


def heatmap_peaks(heatmaps: np.ndarray, count: int, radius: int = 2, floor: float = 0.1) -> list[np.ndarray]:
    """Per heatmap, the CAD-frame points of its ``count`` highest local maxima (over a
    (2 radius + 1)^3 neighbourhood), best first, those under ``floor`` of the peak left out."""
    h = torch.from_numpy(np.asarray(heatmaps, dtype=np.float32))
    top = _box_max(h, radius)
    peak = h.flatten(1).amax(1)[:, None, None, None]
    is_max = ((h == top) & (h >= floor * peak)).flatten(1)
    value = torch.where(is_max, h.flatten(1), torch.full_like(h.flatten(1), -1.0))
    best = torch.topk(value, min(count, value.shape[1]), dim=1)
    out = []
    for v, i in zip(best.values.numpy(), best.indices.numpy()):
        i = i[v >= 0]  # never empty: the highest voxel is a local maximum
        out.append(np.stack(np.unravel_index(i, (DF_DIM,) * 3), 1) * DF_VOXEL + DF_GRID2WORLD[:3, 3])
    return out


def _heat_at(heatmaps: np.ndarray, peaks: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Heatmap values (relative to each peak) at CAD points x (H, N, 3) of the N heatmaps, nearest voxel."""
    ijk = np.rint(cad_to_df_grid(x)).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < DF_DIM), axis=-1)
    ijk = np.where(inside[..., None], ijk, 0)
    n = np.broadcast_to(np.arange(heatmaps.shape[0]), inside.shape)
    return np.where(inside, heatmaps[n, ijk[..., 0], ijk[..., 1], ijk[..., 2]] / peaks[n], 0.0)


def two_point_starts(m: ModelCorrespondences, scale: np.ndarray, settings: AlignSettings,
                     peaks: list[np.ndarray] | None = None) -> list[tuple]:
    """Upright poses from two correspondences at once: scan points p_j, p_k and CAD points c_a,
    c_b (peaks of their heatmaps) fix the heading and the translation when the two differences
    agree in height and horizontal length (within the tolerance) and the points lie at least
    twice the tolerance apart horizontally (closer, the heading is noise). Each such pose is
    scored by how many of the model's pairs then land on their heatmaps (at least half their
    peak); the best-scored, distinct by 15 cm or 20 degrees, are returned as (R, t) starts.

    Why: the single-point starts try four fixed headings and one peak per heatmap; on unseen
    models the true point is often a lower peak, and a heading between the four must be found
    by the LM on blurred heatmaps.

    ``peaks``: each pair's heatmap peaks, pairs by compatibility (best first), when the caller
    has them already (:func:`_starts` finds them once for both kinds of start)."""
    order = np.argsort(-m.compatibility, kind="stable")[:settings.two_point_pairs]
    if len(order) < 2:
        return []
    heat = np.asarray(m.heatmaps[order], dtype=np.float32)
    tops = heat.reshape(len(order), -1).max(1).clip(1e-12)
    if peaks is None:
        peaks = heatmap_peaks(heat, settings.two_point_peaks)
    peaks = [p[:settings.two_point_peaks] for p in peaks[:len(order)]]
    # One row per (pair, peak): its scan point and its CAD point turned upright at heading 0.
    point = np.concatenate([np.repeat(m.points[j][None], len(ps), 0) for j, ps in zip(order, peaks)])
    cad = np.concatenate([(scale * ps) @ UPRIGHT.T for ps in peaks])
    owner = np.concatenate([np.full(len(ps), j) for j, ps in enumerate(peaks)])
    a, b = np.triu_indices(len(point), 1)
    a, b = a[owner[a] != owner[b]], b[owner[a] != owner[b]]
    d_scan, d_cad = point[b] - point[a], cad[b] - cad[a]
    h_scan, h_cad = np.linalg.norm(d_scan[:, :2], axis=1), np.linalg.norm(d_cad[:, :2], axis=1)
    tol = settings.two_point_tolerance
    ok = (np.abs(d_scan[:, 2] - d_cad[:, 2]) < tol) & (np.abs(h_scan - h_cad) < tol) & (h_scan > 2 * tol)
    a, b, d_scan, d_cad = a[ok], b[ok], d_scan[ok], d_cad[ok]
    if not len(a):
        return []
    yaw = np.arctan2(d_scan[:, 1], d_scan[:, 0]) - np.arctan2(d_cad[:, 1], d_cad[:, 0])
    Rz = _yaw(yaw)
    t = ((point[a] + point[b]) - np.einsum("hij,hj->hi", Rz, cad[a] + cad[b])) / 2
    # Consensus: every pair of the model taken into the CAD frame by each hypothesis.
    R = Rz @ UPRIGHT
    x = np.einsum("hji,hnj->hni", R, m.points[order][None] - t[:, None]) / scale
    support = (_heat_at(heat, tops, x) >= 0.5).sum(1)
    chosen: list[int] = []
    for h in np.argsort(-support, kind="stable"):
        if len(chosen) == settings.two_point_starts:
            break
        if not chosen or np.all((np.linalg.norm(t[chosen] - t[h], axis=1) > 0.15)
                                | (np.abs(np.angle(np.exp(1j * (yaw[chosen] - yaw[h])))) > np.radians(20))):
            chosen.append(int(h))
    return [(R[h], t[h]) for h in chosen]


def _starts(models: list[ModelCorrespondences], settings: AlignSettings):
    """Initial poses (M, K, ...): per model, its best scan points (by compatibility), each at its
    heatmap's few highest peaks and a few headings, the CAD origin placed so that the point
    lands on the peak, and then its two-point starts (:func:`two_point_starts`); models with
    fewer starts repeat their last (``valid`` marks the real ones).

    More than one peak (``settings.peaks``) because on CAD models the network never saw the
    heatmaps are multimodal: on the tuning rooms the true point was the highest peak for 24 %
    of the pairs on their object and among the three highest for 58 % (docs/BENCHMARKS.md)."""
    headings = 2 * np.pi * np.arange(settings.headings) / settings.headings
    rotations = _yaw(headings) @ UPRIGHT
    per_model = []
    for m in models:
        ranked = np.argsort(-m.compatibility, kind="stable")
        scale = np.median(m.scales, axis=0)
        scale = np.where(scale > 0.05, scale, 1.0)    # the network does not force positive scales
        # The peaks of both kinds of start at once: the best pairs' heatmaps, as many peaks as
        # either kind uses (each list is best first, so fewer are its head).
        two_point = settings.two_point_starts > 0
        wanted = max(settings.max_restarts, settings.two_point_pairs if two_point else 0)
        peaks = heatmap_peaks(m.heatmaps[ranked[:wanted]],
                              max(settings.peaks, settings.two_point_peaks if two_point else 0))
        starts = [(Rh, m.points[j] - Rh @ (scale * peak)) for j, points in zip(ranked[:settings.max_restarts], peaks)
                  for peak in points[:settings.peaks] for Rh in rotations]
        if two_point:
            starts += two_point_starts(m, scale, settings, peaks)
        per_model.append((scale, starts))
    k = max(len(starts) for _, starts in per_model)
    R = np.zeros((len(models), k, 3, 3))
    t = np.zeros((len(models), k, 3))
    logs = np.zeros((len(models), k, 3))
    valid = np.zeros((len(models), k), dtype=bool)
    for i, (scale, starts) in enumerate(per_model):
        for slot in range(k):
            Rh, th = starts[min(slot, len(starts) - 1)]
            R[i, slot], t[i, slot], logs[i, slot] = Rh, th, np.log(scale)
        valid[i, :len(starts)] = True
    return (torch.from_numpy(R).float(), torch.from_numpy(t).float(), torch.from_numpy(logs).float(), valid)


def align_models(models: list[ModelCorrespondences], settings: AlignSettings = AlignSettings()) -> list[Candidate]:
    """Candidate poses for every model with at least one pair, all restarts solved as one batch.

    Deterministic: the restarts are fixed by the inputs (no random sampling)."""
    used = [i for i, m in enumerate(models) if len(m.points)]
    if not used:
        return []
    subset = [models[i] for i in used]
    with torch.no_grad():
        problem = _Problem(subset, settings)
        R, t, logs, valid = _starts(subset, settings)
        R, t, logs, r = problem.solve(R, problem.about_centres(R, t, logs, 1.0), logs)
        t = problem.about_centres(R, t, logs, -1.0)
    energy = problem.per_restart(r ** 2).numpy()
    quats = matrix_to_quat(R.double().numpy())                               # (M, K, 4), all at once
    translations, scales = t.double().numpy(), np.exp(logs.double().numpy())
    hit = (1 - r.numpy()) >= 0.5                                             # (P, K)
    out = []
    for i, (m, (a, b)) in enumerate(zip(subset, problem.spans)):
        hits = hit[a:b]                                                      # (N_m, K): model i's pairs
        support = hits.sum(0)
        compatibility = (np.asarray(m.compatibility, dtype=np.float64)[:, None] * hits).sum(0) / np.maximum(support, 1)
        for k in np.flatnonzero(valid[i]):
            out.append(Candidate(used[i], Pose(translations[i, k], quats[i, k], scales[i, k]), float(energy[i, k]),
                                 int(support[k]), float(compatibility[k])))
    return out
