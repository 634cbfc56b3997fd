"""The official Scan2CAD alignment accuracy, rule for rule (see reference/benchmark.md).

For each scan that has a prediction CSV:
1. rows are read in file order; a row whose ``catid_id`` key is not among the scan's
   appearances gets no uses; each key is used at most ``count`` times, the counter
   bumped before matching whether or not the row then matches;
2. the row is compared, in annotation order, with the still-unmatched ground truths
   of the same synset (the CAD id may differ);
3. errors: translation (m), rotation ``2 acos |<q, q_gt Ry(2 pi i / m)>|`` minimised over
   the PREDICTED model's symmetry, scale ``100 |mean(s / s_gt) - 1|`` (%);
4. the first ground truth within all three thresholds (inclusive) is matched and removed.
Per class accuracy = matched / ground truths; class average over classes with ground
truth ("other" included); instance average = all matched / all ground truths.

The error matrices of a scan do not depend on the thresholds, so they are computed once
(:func:`scan_errors`) and the greedy matching (:func:`match_scan`) is rerun cheaply for
threshold sweeps.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .annotations import ScanAnnotation
from .categories import CLASS_ORDER, benchmark_class
from .geometry import SYM_NONE, quat_angle_deg, quat_multiply, symmetry_quats
from .results import PredictionRow, read_predictions_csv


@dataclass(frozen=True)
class Thresholds:
    translation: float = 0.20  # metres
    rotation: float = 20.0     # degrees
    scale: float = 20.0        # percent


@dataclass
class ScanErrors:
    """Everything the matching of one scan needs; matrices are (rows, ground truths)."""

    id_scan: str
    gt_catids: list[str]
    rows: list[PredictionRow]
    allowed: np.ndarray        # (R,) bool: the row survives the appearance cap
    same_category: np.ndarray  # (R, G) bool
    translation: np.ndarray    # (R, G) metres
    rotation: np.ndarray       # (R, G) degrees, symmetry-aware
    scale: np.ndarray          # (R, G) percent


def _sym_lookup(annotations: dict[str, ScanAnnotation]) -> dict[str, str]:
    """Symmetry tag of every annotated model key (the first annotation of it wins)."""
    table: dict[str, str] = {}
    for scan in annotations.values():
        for m in scan.models:
            table.setdefault(m.key, m.sym)
    return table


def scan_errors(scan: ScanAnnotation, rows: list[PredictionRow], appearances: dict[str, int],
                sym_of: dict[str, str]) -> ScanErrors:
    gt = [scan.benchmark_pose(m) for m in scan.models]
    own_sym = {m.key: m.sym for m in scan.models}
    n_rows, n_gt = len(rows), len(gt)

    uses: Counter[str] = Counter()
    allowed = np.zeros(n_rows, dtype=bool)
    for i, row in enumerate(rows):
        if uses[row.key] < appearances.get(row.key, 0):
            allowed[i] = True
        uses[row.key] += 1

    same = np.zeros((n_rows, n_gt), dtype=bool)
    err_t = np.full((n_rows, n_gt), np.inf)
    err_r = np.full((n_rows, n_gt), np.inf)
    err_s = np.full((n_rows, n_gt), np.inf)
    if n_gt:
        gt_t = np.stack([p.t for p in gt])
        gt_q = np.stack([p.q for p in gt])
        gt_s = np.stack([p.s for p in gt])
        gt_cat = np.array([m.catid for m in scan.models])
        for i, row in enumerate(rows):
            same[i] = gt_cat == row.catid
            sym = own_sym.get(row.key) or sym_of.get(row.key, SYM_NONE)
            gt_q_sym = quat_multiply(gt_q[:, None, :], symmetry_quats(sym)[None, :, :])  # (G, m, 4)
            err_t[i] = np.linalg.norm(gt_t - row.pose.t, axis=1)
            err_r[i] = quat_angle_deg(row.pose.q[None, None, :], gt_q_sym).min(axis=1)
            err_s[i] = 100.0 * np.abs(np.mean(row.pose.s / gt_s, axis=1) - 1.0)
    return ScanErrors(scan.id_scan, [m.catid for m in scan.models], rows, allowed, same, err_t, err_r, err_s)


def match_scan(errors: ScanErrors, thresholds: Thresholds = Thresholds()) -> np.ndarray:
    """(R,) index of the ground truth each row matched, -1 for none (greedy, file order)."""
    passes = (errors.same_category & (errors.translation <= thresholds.translation)
              & (errors.rotation <= thresholds.rotation) & (errors.scale <= thresholds.scale))
    free = np.ones(len(errors.gt_catids), dtype=bool)
    matched = np.full(len(errors.rows), -1, dtype=np.int64)
    for i in np.flatnonzero(errors.allowed):
        candidates = np.flatnonzero(passes[i] & free)
        if len(candidates):
            matched[i] = candidates[0]
            free[candidates[0]] = False
    return matched


@dataclass
class Evaluation:
    per_class: dict[str, float]
    per_class_counts: dict[str, dict[str, int]]
    class_average: float
    instance_average: float
    n_objects: int
    n_correct: int
    n_scans: int
    thresholds: Thresholds
    objects: list[dict] = field(default_factory=list)       # per prediction row
    ground_truth: list[dict] = field(default_factory=list)  # per annotated object

    def as_dict(self) -> dict:
        return {
            "instance_average": self.instance_average, "class_average": self.class_average,
            "per_class": self.per_class, "per_class_counts": self.per_class_counts,
            "n_objects": self.n_objects, "n_correct": self.n_correct, "n_scans": self.n_scans,
            "thresholds": {"translation_m": self.thresholds.translation, "rotation_deg": self.thresholds.rotation,
                           "scale_percent": self.thresholds.scale},
            "predictions": self.objects, "ground_truth": self.ground_truth,
        }


def _summarise(all_errors: list[ScanErrors], matches: list[np.ndarray], thresholds: Thresholds,
               details: bool) -> Evaluation:
    correct: Counter[str] = Counter()
    total: Counter[str] = Counter()
    objects, ground_truth = [], []
    for errors, matched in zip(all_errors, matches):
        classes = [benchmark_class(c) for c in errors.gt_catids]
        total.update(classes)
        hit = set(int(g) for g in matched if g >= 0)
        correct.update(classes[g] for g in hit)
        if not details:
            continue
        by_gt = {int(g): i for i, g in enumerate(matched) if g >= 0}
        for g, catid in enumerate(errors.gt_catids):
            ground_truth.append({"id_scan": errors.id_scan, "index": g, "catid_cad": catid, "class": classes[g],
                                 "matched": g in by_gt, "matched_row": by_gt.get(g, -1)})
        for i, row in enumerate(errors.rows):
            cand = np.flatnonzero(errors.same_category[i])
            entry = {"id_scan": errors.id_scan, "row": i, "catid_cad": row.catid, "id_cad": row.id_cad,
                     "class": benchmark_class(row.catid), "allowed": bool(errors.allowed[i]),
                     "matched_gt": int(matched[i]), "nearest_gt": -1,
                     "translation_error_m": None, "rotation_error_deg": None, "scale_error_percent": None}
            if len(cand):
                g = int(cand[np.argmin(errors.translation[i, cand])])
                entry.update(nearest_gt=g, translation_error_m=float(errors.translation[i, g]),
                             rotation_error_deg=float(errors.rotation[i, g]),
                             scale_error_percent=float(errors.scale[i, g]))
            objects.append(entry)
    names = [c for c in CLASS_ORDER if total[c] > 0] + sorted(c for c in total if c not in CLASS_ORDER and total[c] > 0)
    per_class = {c: correct[c] / total[c] for c in names}
    n_objects, n_correct = sum(total.values()), sum(correct.values())
    return Evaluation(
        per_class=per_class,
        per_class_counts={c: {"correct": correct[c], "total": total[c]} for c in names},
        class_average=float(np.mean(list(per_class.values()))) if per_class else 0.0,
        instance_average=n_correct / n_objects if n_objects else 0.0,
        n_objects=n_objects, n_correct=n_correct, n_scans=len(all_errors), thresholds=thresholds,
        objects=objects, ground_truth=ground_truth)


def compute_errors(annotations: dict[str, ScanAnnotation], predictions: dict[str, list[PredictionRow]],
                   appearances: dict[str, dict[str, int]]) -> list[ScanErrors]:
    """Error matrices of every scan that has predictions, in annotation order."""
    sym_of = _sym_lookup(annotations)
    return [scan_errors(scan, predictions[id_scan], appearances.get(id_scan, {}), sym_of)
            for id_scan, scan in annotations.items() if id_scan in predictions]


def evaluate(annotations: dict[str, ScanAnnotation], predictions: dict[str, list[PredictionRow]],
             appearances: dict[str, dict[str, int]], thresholds: Thresholds = Thresholds(),
             details: bool = True) -> Evaluation:
    """Score predictions (scan id -> rows, best first) against annotations (scan id -> annotation)."""
    all_errors = compute_errors(annotations, predictions, appearances)
    return _summarise(all_errors, [match_scan(e, thresholds) for e in all_errors], thresholds, details)


def threshold_sweep(all_errors: list[ScanErrors], steps: int = 41,
                    base: Thresholds = Thresholds()) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Instance accuracy as each threshold varies from 0 to twice its default, the others fixed."""
    out = {}
    for name in ("translation", "rotation", "scale"):
        values = np.linspace(0.0, 2.0 * getattr(base, name), steps)
        acc = []
        for v in values:
            th = Thresholds(**{**base.__dict__, name: float(v)})
            acc.append(_summarise(all_errors, [match_scan(e, th) for e in all_errors], th, False).instance_average)
        out[name] = (values, np.asarray(acc))
    return out


def read_prediction_dir(directory: str | Path, known_scans: set[str] | None = None) -> dict[str, list[PredictionRow]]:
    """``<id_scan>.csv`` files of a folder; files of scans not in ``known_scans`` are ignored."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: predictions folder does not exist")
    out = {}
    for path in sorted(directory.glob("*.csv")):
        if known_scans is None or path.stem in known_scans:
            out[path.stem] = read_predictions_csv(path)
    return out


def format_table(ev: Evaluation) -> str:
    """The per-class table in the layout of the paper's Table 2 (percent), as Markdown."""
    classes = [c for c in CLASS_ORDER if c in ev.per_class] + [c for c in ev.per_class if c not in CLASS_ORDER]
    header = "| " + " | ".join(classes + ["class avg", "instance avg"]) + " |"
    rule = "|" + "---|" * (len(classes) + 2)
    values = [f"{100 * ev.per_class[c]:.2f}" for c in classes]
    row = "| " + " | ".join(values + [f"{100 * ev.class_average:.2f}", f"{100 * ev.instance_average:.2f}"]) + " |"
    counts = ", ".join(f"{c} {ev.per_class_counts[c]['correct']}/{ev.per_class_counts[c]['total']}" for c in classes)
    return f"{header}\n{rule}\n{row}\n\n{ev.n_correct}/{ev.n_objects} objects in {ev.n_scans} scans ({counts})"
