"""The paper's losses: heatmap (weighted BCE on sigmoid(S) + NLL of softmax(S)), compatibility
BCE, scale MSE, weighted 1.0 / 0.1 / 0.2, heatmap and scale masked to positive samples.

The paper sums the heatmap terms over the 32^3 voxels; here both are averaged over the
voxels instead (the same ratio between them, a constant factor on the total) so the
heatmap term does not drown the compatibility and scale terms at their 0.1 and 0.2 weights.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from .metrics import TARGET_LEVEL

POSITIVE_WEIGHT = 64.0   # w(x) on target voxels above POSITIVE_LEVEL
NLL_WEIGHT = 64.0        # v
POSITIVE_LEVEL = 0.05    # target voxels counted as positive (within about 5 voxels of a keypoint)
# The Dice term scores sigmoid(DICE_SHARPNESS x S): with sigmoid(S) itself the many background
# voxels' small values outweigh the blob (on the third stage's heatmaps of 64 validation
# positives a soft F1 of 0.12 against the F1 of 0.34 at 0.5; 0.28 with the sharpness of 4).
DICE_SHARPNESS = 4.0
WEIGHTS = {"heatmap": 1.0, "compat": 0.1, "scale": 0.2}


@dataclass
class LossSwitches:
    """Ablations: train without a term (the paper's Table 1 variants)."""

    compat: bool = True
    scale: bool = True


def correspondence_loss(out: dict, heatmap: torch.Tensor, scale: torch.Tensor, label: torch.Tensor,
                        switches: LossSwitches = LossSwitches(),
                        positive_level: float = POSITIVE_LEVEL, dice: float = 0.0) -> dict[str, torch.Tensor]:
    """``positive_level``: the target value above which a voxel has the BCE weight w(x) = 64.
    ``dice``: the weight of a soft Dice term (one minus the soft F1 of the sigmoid sharpened by
    DICE_SHARPNESS against the target voxels the F1 counts, over all the batch's positives at
    once) added to the heatmap loss, and logged within it.

    Why a Dice term: the BCE drives each voxel's sigmoid to its expected target value, so where
    the network is unsure of the place by a voxel or two the blob's values fall under 0.5 and
    the F1, counted at 0.5, finds nothing (model/README.md, "Where the F1 is lost"); the soft
    Dice term is that F1 made differentiable."""
    positive = label > 0.5
    zero = out["compat_logit"].sum() * 0.0
    losses = {"heatmap": zero, "compat": zero, "scale": zero}
    if positive.any():
        # A network run with ``decode=positive`` returned the positives' heatmaps only.
        if "decoded" in out and not torch.equal(out["decoded"], positive):
            raise ValueError("the network decoded other samples than the positives")
        logits = out["heatmap_logits"] if "decoded" in out else out["heatmap_logits"][positive]
        logits = logits.flatten(1)
        target = heatmap[positive].flatten(1)
        weight = torch.where(target > positive_level, POSITIVE_WEIGHT, 1.0)
        bce = F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="none").mean(1)
        dist = target / target.sum(1, keepdim=True).clamp_min(1e-6)
        nll = -(dist * F.log_softmax(logits, dim=1)).sum(1) / logits.shape[1]
        losses["heatmap"] = (bce + NLL_WEIGHT * nll).mean()
        if dice:
            prob, hit = torch.sigmoid(DICE_SHARPNESS * logits), (target >= TARGET_LEVEL).float()
            soft_f1 = 2 * (prob * hit).sum() / (prob.sum() + hit.sum()).clamp_min(1e-6)
            losses["heatmap"] = losses["heatmap"] + dice * (1 - soft_f1)
        if switches.scale:
            losses["scale"] = F.mse_loss(out["scale"][positive], scale[positive])
    if switches.compat:
        losses["compat"] = F.binary_cross_entropy_with_logits(out["compat_logit"], label.float())
    losses["total"] = sum(WEIGHTS[k] * losses[k] for k in WEIGHTS)
    return losses
