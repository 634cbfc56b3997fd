"""``scan2cad eval-correspondences``: the paper's Table 1 figures on validation samples.

Samples of a dataset's validation split (CAD models unseen in training when the dataset is
the training one or another; two thirds negatives by construction) are built once into a
cache folder beside the dataset, then every sample goes through the network.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..core.datasets import Dataset
from .metrics import CorrespondenceMetrics
from .samples import SampleSettings, iterate_samples, make_samples
from .train import stack_samples
from .weights import load_weights


def _add_batch(net, metrics: CorrespondenceMetrics, items) -> None:
    scan, cad, heatmap, scale, label = stack_samples(items)
    metrics.add(net(scan, cad), heatmap, scale, label)


def validation_samples(dataset: str | Path, split: str = "val", cache: str | Path | None = None) -> Path:
    data = Dataset(dataset)
    path = data.root / "splits" / f"{split}.txt"
    ids = path.read_text().split() if path.is_file() else list(data.annotations())
    folder = Path(cache) if cache else data.root / ".scan2cad" / f"{split}_samples"
    if not (folder / "report.json").is_file():
        make_samples(data.root, folder, ids, SampleSettings(seed=7), progress=False)
    return folder


@torch.no_grad()
def evaluate_correspondences(samples: str | Path, weights: str | Path | None = None, limit: int | None = None,
                             batch: int = 32) -> dict:
    net, info = load_weights(weights)
    metrics = CorrespondenceMetrics()
    items = []
    for i, s in enumerate(iterate_samples(samples, shuffle=False)):
        if limit is not None and i >= limit:
            break
        items.append((s["scan"], s["cad"], s["heatmap"], s["scale"], s["label"]))
        if len(items) == batch:
            _add_batch(net, metrics, items)
            items = []
    if items:
        _add_batch(net, metrics, items)
    summary = metrics.summary()
    precision, recall = metrics.precision_recall()
    idx = np.linspace(0, len(precision) - 1, min(50, len(precision))).astype(int)
    summary["pr_curve"] = {"precision": precision[idx].tolist(), "recall": recall[idx].tolist()}
    summary["weights_info"] = {k: v for k, v in info.items() if k != "settings"}
    return summary
