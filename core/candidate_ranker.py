"""A learned weight on pruning's rank: how likely a refined candidate is a right placement.

Pruning's rank (:mod:`.pruning`) multiplies figures whose exponents were chosen by hand. How
they interact is not a product: a display whose fit is high but whose front is closed, a
cabinet whose fit is middling but whose support is strong. A small gradient-boosted tree
ensemble learns that from candidates of rooms it did not see in the benchmark, labelled by the
official thresholds (right: within 0.2 m, 20 degrees and 20 % of an object of its class), and
pruning ranks by the geometric mean of its probability and the hand-made rank.

The ensemble reads only figures that any scan gives (no class, no room size): the surface fit
and its two shares, the observed share, the confidence, the heatmap support, compatibility and
energy, the open share in front and the share on the room's floor and walls. It is stored as
JSON (trees of thresholds and leaf values) and evaluated with numpy; scikit-learn is needed
only to train one (``scan2cad train-ranker``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FEATURES = ("log_surface_fit", "inlier_share", "explained_share", "observed_share", "confidence",
            "log_support", "front_openness", "structure_share", "compatibility", "energy")
FORMAT = "scan2cad-candidate-ranker-1"
DEFAULT_RANKER = Path(__file__).with_name("candidate_ranker.json")


def candidate_features(fits: list, supports, compatibilities, energies, facing) -> np.ndarray:
    """(N, len(FEATURES)) per candidate: its :class:`.pruning.Fit`, heatmap support,
    compatibility, energy and whether its front counts (``facing``, 0 or 1)."""
    return np.array([[np.log(max(f.surface_fit, 1e-3)), f.inlier_share, f.explained_share, f.observed_share,
                      f.confidence, np.log(max(float(s), 1.0)), float(a) * f.front_openness, f.structure_share,
                      float(c), float(e)]
                     for f, s, c, e, a in zip(fits, supports, compatibilities, energies, facing)],
                    dtype=np.float64).reshape(-1, len(FEATURES))


class CandidateRanker:
    """Trees read from :func:`load_ranker`'s JSON; :meth:`probability` of a right placement."""

    def __init__(self, spec: dict):
        if spec.get("format") != FORMAT:
            raise ValueError(f"not a candidate ranker (format {spec.get('format')!r}, expected {FORMAT!r})")
        if tuple(spec.get("features", ())) != FEATURES:
            raise ValueError(f"the ranker reads features {spec.get('features')}, this version computes {list(FEATURES)}")
        self.spec = spec
        self.baseline = float(spec["baseline"])
        self.trees = []
        for tree in spec["trees"]:
            arrays = {k: np.asarray(v) for k, v in tree.items()}
            for k in ("feature", "left", "right", "leaf", "missing_left", "threshold", "value"):
                if k not in arrays or len(arrays[k]) != len(arrays["value"]):
                    raise ValueError(f"a ranker tree lacks a full {k!r} array")
            self.trees.append(arrays)

    def probability(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64).reshape(-1, len(FEATURES))
        raw = np.full(len(X), self.baseline)
        rows = np.arange(len(X))
        for t in self.trees:
            node = np.zeros(len(X), dtype=np.int64)
            for _ in range(len(t["value"])):       # at most as many steps as nodes
                inner = ~t["leaf"][node].astype(bool)
                if not inner.any():
                    break
                x = X[rows[inner], t["feature"][node[inner]]]
                go_left = np.where(np.isnan(x), t["missing_left"][node[inner]].astype(bool),
                                   x <= t["threshold"][node[inner]])
                node[inner] = np.where(go_left, t["left"][node[inner]], t["right"][node[inner]])
            raw += t["value"][node]
        return 1.0 / (1.0 + np.exp(-raw))


def load_ranker(path: str | Path = DEFAULT_RANKER) -> CandidateRanker:
    path = Path(path)
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no candidate ranker there (pruning's --prune ranker= turns it off)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    return CandidateRanker(spec)


def fit_ranker(X: np.ndarray, y: np.ndarray, max_depth: int = 3, iterations: int = 200,
               learning_rate: float = 0.05, seed: int = 0) -> dict:
    """The JSON spec of a gradient-boosted ensemble fitted to features X (N, F) and labels y
    (right placement or not); scikit-learn's histogram gradient boosting does the fit."""
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        raise ImportError("training a candidate ranker needs scikit-learn: pip install 'scikit-learn<1.7'") from None
    X = np.asarray(X, dtype=np.float64).reshape(-1, len(FEATURES))
    y = np.asarray(y, dtype=bool)
    if not y.any() or y.all():
        raise ValueError(f"the candidates need both right and wrong ones ({int(y.sum())} right of {len(y)})")
    model = HistGradientBoostingClassifier(max_depth=max_depth, max_iter=iterations, learning_rate=learning_rate,
                                           l2_regularization=1.0, random_state=seed).fit(X, y)
    # The fitted trees are private attributes of scikit-learn's model: the check below refuses
    # an export that does not give its probabilities.
    trees = []
    for (predictor,) in model._predictors:
        nodes = predictor.nodes
        trees.append({"feature": nodes["feature_idx"].tolist(), "threshold": nodes["num_threshold"].tolist(),
                      "left": nodes["left"].tolist(), "right": nodes["right"].tolist(),
                      "leaf": nodes["is_leaf"].astype(int).tolist(),
                      "missing_left": nodes["missing_go_to_left"].astype(int).tolist(),
                      "value": nodes["value"].tolist()})
    spec = {"format": FORMAT, "features": list(FEATURES), "baseline": float(np.ravel(model._baseline_prediction)[0]),
            "trees": trees, "max_depth": max_depth, "iterations": iterations, "learning_rate": learning_rate,
            "seed": seed, "candidates": int(len(y)), "right": int(y.sum())}
    check = CandidateRanker(spec).probability(X[:1000])
    if not np.allclose(check, model.predict_proba(X[:1000])[:, 1], atol=1e-6):
        raise RuntimeError("the exported trees do not reproduce scikit-learn's probabilities")
    return spec


def training_set(data_dir: str | Path, candidates_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Features and labels of the candidates ``scan2cad bench --candidates`` wrote for a
    dataset: a candidate is right when it passes the benchmark's thresholds for some annotated
    object of its class (appearance caps and matching aside: each candidate on its own)."""
    from .datasets import Dataset
    from .evaluate import Thresholds, compute_errors
    from .results import read_predictions_csv

    data, folder = Dataset(data_dir), Path(candidates_dir)
    ids = sorted(p.stem for p in folder.glob("*.npy"))
    if not ids:
        raise FileNotFoundError(f"{folder}: no candidates (ID.npy and ID.csv, from scan2cad bench --candidates)")
    annotations = data.annotations()
    missing = [i for i in ids if i not in annotations]
    if missing:
        raise ValueError(f"{folder}: scenes {', '.join(missing[:3])} are not annotated in {data.root}")
    features = {i: np.load(folder / f"{i}.npy") for i in ids}
    rows = {i: read_predictions_csv(folder / f"{i}.csv") for i in ids}
    for i in ids:
        if len(rows[i]) != len(features[i]):
            raise ValueError(f"{folder}/{i}: {len(rows[i])} rows but {len(features[i])} feature rows")
    th = Thresholds()
    labels = {}
    for e in compute_errors({i: annotations[i] for i in ids}, rows, {}):
        right = e.same_category & (e.translation <= th.translation) & (e.rotation <= th.rotation) & (e.scale <= th.scale)
        labels[e.id_scan] = right.any(axis=1) if right.size else np.zeros(len(rows[e.id_scan]), dtype=bool)
    return (np.concatenate([features[i] for i in ids]).reshape(-1, len(FEATURES)),
            np.concatenate([labels[i] for i in ids]).astype(bool))
