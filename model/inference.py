"""Correspondence prediction for a whole scene, without running the whole network per pair.

A scene tests every keypoint against every CAD model. So each scan crop is encoded once,
each CAD model once; the compatibility of all pairs comes from the bottleneck (cheap: a
1x1x1 convolution and a residual block at 4^3); pairs are kept by an Otsu threshold on
compatibility (the paper's filter); and only the kept pairs go through the decoder, in
batches. This is the predictor that ``core``'s pipeline takes as an argument.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..core.scan_sdf import ScanSDF
from .network import CorrespondenceNet, heatmap_from_logits, inference_copy
from .samples import scan_crop
from .weights import checked_device, load_weights


@dataclass
class PairPredictions:
    compatibility: np.ndarray   # (K, M) probability of each keypoint x CAD pair
    threshold: float            # the Otsu threshold used
    pairs: np.ndarray           # (P, 2) kept (keypoint index, CAD index)
    heatmaps: np.ndarray        # (P, 32, 32, 32) H = sigmoid(S) * softmax(S) over the CAD grid
    scales: np.ndarray          # (P, 3) predicted per-axis scale


def otsu_threshold(values: np.ndarray, bins: int = 64) -> float:
    """The threshold that best separates ``values`` into two classes (Otsu 1979)."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if len(values) == 0 or values.max() - values.min() < 1e-9:
        return float(values.min()) if len(values) else 0.5
    hist, edges = np.histogram(values, bins=bins)
    p = hist / hist.sum()
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(p)
    mu = np.cumsum(p * centres)
    w1 = 1 - w0
    between = np.where((w0 > 0) & (w1 > 0), (mu[-1] * w0 - mu) ** 2 / np.maximum(w0 * w1, 1e-12), 0)
    # Between two separated groups every cut in the gap is best: take the middle of the gap.
    best = np.flatnonzero(between >= between.max() * (1 - 1e-9))
    return float((edges[1:][best[0]] + edges[1:][best[-1]]) / 2)


class Predictor:
    def __init__(self, net: CorrespondenceNet | None = None, weights: str | None = None,
                 device: str | torch.device = "cpu", batch: int = 16):
        self.device, self.batch = checked_device(device), batch
        # A copy: the caller's network (a training run's, say) is left as it was.
        self.net = inference_copy(net if net is not None else load_weights(weights, self.device)[0]).to(self.device)

    @torch.no_grad()
    def encode_scan(self, scan: ScanSDF, keypoints: np.ndarray) -> torch.Tensor:
        feats = []
        for i in range(0, len(keypoints), self.batch):
            crops = np.stack([scan_crop(scan, p) for p in keypoints[i:i + self.batch]])
            feats.append(self.net.encode_scan(torch.from_numpy(crops).to(self.device)))
        return torch.cat(feats) if feats else torch.zeros(0)

    @torch.no_grad()
    def encode_cads(self, dfs: np.ndarray) -> list[torch.Tensor]:
        """Each CAD's encoder levels (32^3 field, 16^3, 8^3, 4^3), batched over the models."""
        chunks = [self.net.encode_cad_levels(torch.from_numpy(np.asarray(dfs[i:i + self.batch], dtype=np.float32))
                                             .to(self.device)) for i in range(0, len(dfs), self.batch)]
        return [torch.cat(level) for level in zip(*chunks)]

    @torch.no_grad()
    def predict(self, scan: ScanSDF, keypoints: np.ndarray, cad_dfs: np.ndarray, min_compatibility: float = 0.5,
                max_pairs: int | None = None) -> PairPredictions:
        """Compatibility of every keypoint with every CAD; heatmaps and scales of the kept pairs.

        A pair is kept when its compatibility passes both the Otsu threshold of the scene's
        scores and ``min_compatibility``; ``max_pairs`` keeps at most that many, best first."""
        keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
        k, m = len(keypoints), len(cad_dfs)
        if k == 0 or m == 0:
            return PairPredictions(np.zeros((k, m)), 0.5, np.zeros((0, 2), int), np.zeros((0, 32, 32, 32), np.float32),
                                   np.zeros((0, 3), np.float32))
        scan_feat, cad_levels = self.encode_scan(scan, keypoints), self.encode_cads(cad_dfs)
        cad_feat = cad_levels[-1]
        compat = np.zeros((k, m), dtype=np.float32)
        for i in range(0, k, self.batch):
            s = scan_feat[i:i + self.batch]
            pairs_s = s.repeat_interleave(m, 0)
            pairs_c = cad_feat.repeat(len(s), 1, 1, 1, 1)
            logits, _ = self.net.heads(self.net.join(pairs_s, pairs_c))
            compat[i:i + len(s)] = torch.sigmoid(logits).view(len(s), m).cpu().numpy()
        threshold = otsu_threshold(compat)
        kept = np.argwhere(compat >= max(threshold, min_compatibility))
        kept = kept[np.argsort(-compat[kept[:, 0], kept[:, 1]], kind="stable")]
        if max_pairs is not None:
            kept = kept[:max_pairs]
        heatmaps, scales = [], []
        for i in range(0, len(kept), self.batch):
            chunk = kept[i:i + self.batch]
            z = self.net.join(scan_feat[chunk[:, 0]], cad_feat[chunk[:, 1]])
            _, scale = self.net.heads(z)
            levels = [level[chunk[:, 1]] for level in cad_levels]
            heatmaps.append(heatmap_from_logits(self.net.decode(z, levels)).cpu().numpy())
            scales.append(scale.cpu().numpy())
        return PairPredictions(compat, threshold, kept,
                               np.concatenate(heatmaps) if heatmaps else np.zeros((0, 32, 32, 32), np.float32),
                               np.concatenate(scales) if scales else np.zeros((0, 3), np.float32))
