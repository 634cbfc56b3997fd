"""Pictures of results (matplotlib, headless)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

_LABELS = {"translation": ("translation threshold (m)", 0.20), "rotation": ("rotation threshold (deg)", 20.0),
           "scale": ("scale threshold (%)", 20.0)}


def plot_threshold_sweeps(sweeps: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]], path: str | Path,
                          title: str = "Alignment accuracy against each threshold") -> Path:
    """One panel per threshold, one curve per method; ``sweeps[method][threshold] = (values, accuracy)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    for ax, (name, (label, default)) in zip(axes, _LABELS.items()):
        for method, sweep in sweeps.items():
            values, acc = sweep[name]
            ax.plot(values, 100 * np.asarray(acc), label=method, linewidth=2)
        ax.axvline(default, color="0.6", linestyle="--", linewidth=1)
        ax.set_xlabel(label)
        ax.set_ylabel("instance accuracy (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right")
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
