"""``scan2cad eval-correspondences``: the paper's Table 1 figures on validation samples.

Samples of a dataset's validation split (CAD models unseen in training when the dataset is
the training one or another; two thirds negatives by construction) are built once into a
cache folder beside the dataset, then every sample goes through the network.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..core.categories import benchmark_class
from ..core.datasets import Dataset
from .metrics import CorrespondenceMetrics
from .network import inference_copy
from .samples import SampleSettings, iterate_samples, make_samples
from .train import stack_samples
from .weights import load_weights


def _add_batch(net, metrics: CorrespondenceMetrics, groups: dict[str, dict[str, CorrespondenceMetrics]], items,
               names: dict[str, list[str]]) -> None:
    """Scores a batch overall and in each grouping: ``names[grouping]`` names each sample's group."""
    scan, cad, heatmap, scale, label = stack_samples(items)
    out = net(scan, cad)
    metrics.add(out, heatmap, scale, label)
    for grouping, of_sample in names.items():
        for name in sorted(set(of_sample)):
            rows = torch.tensor([i for i, n in enumerate(of_sample) if n == name])
            groups[grouping].setdefault(name, CorrespondenceMetrics(metrics.compatibility, metrics.scale)).add_rows(
                out, heatmap, scale, label, rows)


def validation_samples(dataset: str | Path, split: str = "val", cache: str | Path | None = None) -> Path:
    data = Dataset(dataset)
    path = data.root / "splits" / f"{split}.txt"
    ids = path.read_text().split() if path.is_file() else list(data.annotations())
    folder = Path(cache) if cache else data.root / ".scan2cad" / f"{split}_samples"
    if not (folder / "report.json").is_file() or not _has_centred_fields(folder):
        make_samples(data.root, folder, ids, SampleSettings(seed=7), progress=False)
    return folder


def _has_centred_fields(folder: Path) -> bool:
    """False for a samples folder cached before samples held the pipeline's centred CAD fields."""
    with np.load(folder / "cads.npz") as cads:
        return "centred_dfs" in cads.files


@torch.no_grad()
def evaluate_correspondences(samples: str | Path, weights: str | Path | None = None, limit: int | None = None,
                             batch: int = 32, cad_frame: str = "centred") -> dict:
    """The figures over all samples; ``per_class``: the same figures over the samples of each
    benchmark class's CAD models (its positives against the negatives that pair a scan point
    with one of its models), which shows the classes the network does not carry to unseen models;
    ``per_symmetry``: the same over the samples of each symmetry tag's models. The F1 pools voxels,
    and a rotation-symmetric model's target is a ring of copies, so each group's ``target_voxels``
    says how much of the pooled F1 it carries."""
    net, info = load_weights(weights)
    net = inference_copy(net)
    trained = info.get("settings", {})
    metrics = CorrespondenceMetrics(trained.get("compat", True), trained.get("scale", True))
    groups: dict[str, dict[str, CorrespondenceMetrics]] = {"per_class": {}, "per_symmetry": {}}
    items, names = [], {grouping: [] for grouping in groups}
    for i, s in enumerate(iterate_samples(samples, shuffle=False, cad_frame=cad_frame)):
        if limit is not None and i >= limit:
            break
        items.append((s["scan"], s["cad"], s["heatmap"], s["scale"], s["label"]))
        names["per_class"].append(benchmark_class(s["cad_key"].split("_")[0]))
        names["per_symmetry"].append(s["sym"])
        if len(items) == batch:
            _add_batch(net, metrics, groups, items, names)
            items, names = [], {grouping: [] for grouping in groups}
    if items:
        _add_batch(net, metrics, groups, items, names)
    summary = metrics.summary()
    for grouping, by_name in groups.items():
        summary[grouping] = {name: m.summary() for name, m in sorted(by_name.items())}
    if metrics.compatibility:
        precision, recall = metrics.precision_recall()
        idx = np.linspace(0, len(precision) - 1, min(50, len(precision))).astype(int)
        summary["pr_curve"] = {"precision": precision[idx].tolist(), "recall": recall[idx].tolist()}
    summary["weights_info"] = {k: v for k, v in info.items() if k != "settings"}
    return summary
