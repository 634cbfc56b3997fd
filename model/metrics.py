"""The figures of the paper's Table 1, accumulated over batches of predictions.

- Heatmap F1: voxel-wise, against the blurred target, both thresholded at 0.5 (the
  prediction is sigmoid(S)); a pair the compatibility head rejects (p < 0.5) predicts an
  empty heatmap, as the pipeline never decodes it. Counts are summed over all samples, so
  negatives (two thirds of them) can only add false positives. ``heatmap_f1_positives``: the
  same over every positive's heatmap, accepted or not, and no negative's: the heatmaps' own
  figure apart from the compatibility filter (the F1 a filter that accepted exactly the
  positives would give), so a run is judged by both. A network trained without the
  compatibility loss (the "-CP" ablation) has no score to reject with: every pair is decoded,
  and its compatibility figures are None (its scale error too, without the scale loss).
- Compatibility: precision-recall over the scores and average precision (the area under
  the stepwise PR curve).
- Scale: the mean of |s / s_gt - 1| over positives (percent).
"""
from __future__ import annotations

import numpy as np
import torch

TARGET_LEVEL = 0.5  # the blurred target's voxels the F1 counts as the correspondence (the Dice loss term too)


def _voxel_counts(pred: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    """(true positives, false positives, false negatives) of boolean voxel masks."""
    return np.array([int((pred & target).sum()), int((pred & ~target).sum()), int((~pred & target).sum())])


def _f1(tp: int, fp: int, fn: int) -> float:
    return 2 * tp / max(2 * tp + fp + fn, 1)


class CorrespondenceMetrics:
    def __init__(self, compatibility: bool = True, scale: bool = True):
        """``compatibility``, ``scale``: whether the network's heads were trained (the ablations
        train without them); an untrained compatibility head rejects nothing."""
        self.compatibility, self.scale = compatibility, scale
        self.counts = np.zeros(3, dtype=np.int64)  # tp, fp, fn of the pooled F1
        self.positives_counts = np.zeros(3, dtype=np.int64)  # the same over every positive's heatmap
        self.scores: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.scale_errors: list[np.ndarray] = []

    @torch.no_grad()
    def add(self, out: dict, heatmap: torch.Tensor, scale: torch.Tensor, label: torch.Tensor) -> None:
        prob = torch.sigmoid(out["compat_logit"])
        accepted = prob >= 0.5 if self.compatibility else torch.ones_like(prob, dtype=torch.bool)
        above = torch.sigmoid(out["heatmap_logits"]) >= 0.5
        pred = above & accepted[:, None, None, None]
        positive = label > 0.5
        target = (heatmap >= TARGET_LEVEL) & positive[:, None, None, None]
        self.counts += _voxel_counts(pred, target)
        self.positives_counts += _voxel_counts(above[positive], target[positive])
        self.scores.append(prob.cpu().numpy())
        self.labels.append(label.cpu().numpy())
        if positive.any():
            err = (out["scale"][positive] / scale[positive] - 1).abs().mean(1)
            self.scale_errors.append(100 * err.cpu().numpy())

    def add_rows(self, out: dict, heatmap: torch.Tensor, scale: torch.Tensor, label: torch.Tensor,
                 rows: torch.Tensor) -> None:
        """Adds the batch's ``rows`` alone (indices or a boolean mask): a group's figures."""
        self.add({k: v[rows] for k, v in out.items()}, heatmap[rows], scale[rows], label[rows])

    def precision_recall(self) -> tuple[np.ndarray, np.ndarray]:
        scores, labels = np.concatenate(self.scores), np.concatenate(self.labels) > 0.5
        order = np.argsort(-scores, kind="stable")
        hits = labels[order]
        tp = np.cumsum(hits)
        precision = tp / np.arange(1, len(hits) + 1)
        recall = tp / max(int(hits.sum()), 1)
        return precision, recall

    def summary(self) -> dict:
        precision, recall = self.precision_recall()
        labels = np.concatenate(self.labels) > 0.5
        # Without a positive there is nothing to rank (a class of CAD models no val scene holds).
        ranked = labels.any() and self.compatibility
        ap = float(np.sum(np.diff(np.concatenate([[0.0], recall])) * precision)) if ranked else None
        scores = np.concatenate(self.scores)
        tp, fp, fn = self.counts.tolist()
        return {"heatmap_f1": _f1(tp, fp, fn), "heatmap_precision": tp / max(tp + fp, 1),
                "heatmap_recall": tp / max(tp + fn, 1),
                "heatmap_f1_positives": _f1(*self.positives_counts.tolist()), "compat_ap": ap,
                "compat_accuracy": float(np.mean((scores >= 0.5) == labels)) if self.compatibility else None,
                "scale_error_percent": (float(np.mean(np.concatenate(self.scale_errors)))
                                        if self.scale_errors and self.scale else None),
                "n_samples": int(len(labels)), "n_positive": int(labels.sum()), "target_voxels": tp + fn}
