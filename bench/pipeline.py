"""``scan2cad bench``: the whole pipeline on every scene of a dataset, scored by the official rules.

Per scene: the CAD set (the scene's own models from cad_appearances, each allowed as many
placements as it appears; or a pool of N models: the scene's own and seeded random others
from the dataset's library),
the pipeline, the official CSV under ``OUT/predictions/`` and the result JSON under
``OUT/results/``. Then ``scan2cad evaluate``'s scoring over all scenes, and a report:
``report.json`` (the figures, per-stage times, peak memory, the command and the machine),
``report.md`` (the same as tables), ``thresholds.png`` (accuracy against each threshold) and
``stages.png`` (time per stage). Without a predictor, ground-truth correspondences stand in
for the network (:mod:`.oracle`), which measures alignment and pruning alone.
"""
from __future__ import annotations

import resource
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from ..core.cad_sets import library_symmetries
from ..core.datasets import Dataset
from ..core.evaluate import ScanErrors, compute_errors, evaluate, format_table, match_scan, threshold_sweep
from ..core.fileio import write_json
from ..core.pipeline import (
    CadModel,
    PipelineSettings,
    align_scene,
    load_cad_model,
)
from ..core.plots import plot_threshold_sweeps
from ..core.progress import Progress
from ..core.results import (
    read_predictions_csv,
    write_predictions_csv,
    write_result_json,
)
from ..core.scan_sdf import scan_vox_path
from .host import machine


def _peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def scene_cads(data: Dataset, id_scan: str, pool: int | None, seed: int, index: int) -> list[CadModel]:
    """The scene's own CAD set, each model capped at its appearances; or, with ``pool``, a pool
    of that many models: the scene's own (uncapped) and random others from the library.

    The benchmark skips rows of models that are not in the scan's appearances, so a pool
    without the scene's models could score nothing: the pool measures how well the right
    models are found among distractors (the paper's unconstrained setting)."""
    counts = data.appearances().get(id_scan, {})
    syms = {m.key: m.sym for m in data.annotation(id_scan).models}
    library = data.library()
    own = [load_cad_model(library.get(*key.split("_", 1)).path, *key.split("_", 1), syms.get(key, "__SYM_NONE"),
                          None if pool is not None else count) for key, count in counts.items()]
    if pool is None:
        return own
    if pool < len(own):
        raise ValueError(f"{id_scan} has {len(own)} models of its own, more than a pool of {pool}")
    others = [e for e in library.entries() if e.key not in counts]
    if pool - len(own) > len(others):
        raise ValueError(f"a pool of {pool} models was asked for, but the library {library.root} holds only "
                         f"{len(others) + len(own)}")
    rng = np.random.default_rng([seed, index])
    pick = sorted(rng.choice(len(others), size=pool - len(own), replace=False))
    all_syms = _annotated_symmetries(data)
    return own + [load_cad_model(others[i].path, others[i].catid, others[i].id_cad,
                                 all_syms.get(others[i].key, "__SYM_NONE")) for i in pick]


def default_fpfh_settings(data: Dataset):
    """The baseline's settings with the fixed scales of this dataset's training scans (the
    paper's choice), or the shipped table when the dataset has no training split."""
    from ..core.fpfh_baseline import FpfhSettings, class_average_scales

    path = data.root / "splits" / "train.txt"
    annotations = data.annotations()
    train = [annotations[i] for i in path.read_text().split() if i in annotations] if path.is_file() else []
    return FpfhSettings(class_scales=class_average_scales(train)) if train else FpfhSettings()


def _annotated_symmetries(data: Dataset) -> dict[str, str]:
    syms = library_symmetries(data.shapenet_root)
    for scan in data.annotations().values():
        syms.update({m.key: m.sym for m in scan.models})
    return syms


def _scan_input(data: Dataset, id_scan: str) -> Path:
    vox = scan_vox_path(data.scans_root, id_scan)
    return vox if vox.is_file() else data.scan_mesh_path(id_scan)


def _spread(values: list[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if not len(v):
        return {"median": None, "min": None, "max": None}
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "p90": float(np.percentile(v, 90))}


def run_bench(data_dir: str | Path, out: str | Path, predictor=None, split: str | None = None, scenes: int | None = None,
              pool: int | None = None, seed: int = 0, settings: PipelineSettings | None = None,
              command: str = "", label: str = "scan2cad", progress: bool = True, method: str = "scan2cad",
              fpfh_settings=None, scans: str | Path | None = None, shapenet: str | Path | None = None,
              candidates: str | Path | None = None) -> dict:
    """``method``: ``scan2cad`` (the pipeline with ``predictor``, or true correspondences
    without one) or ``fpfh`` (the paper's FPFH + RANSAC baseline, :mod:`core.fpfh_baseline`).
    ``candidates``: a folder for every candidate pruning ranked, per scene ``ID.csv`` (the
    benchmark's rows) and ``ID.npy`` (their ranker features, :mod:`core.candidate_ranker`)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    data = Dataset(data_dir, scans=scans, shapenet=shapenet)
    out = Path(out)
    settings = settings or PipelineSettings()
    if split:
        # A split's name (DATA/splits/NAME.txt) or a list file of its own (ScanNet's scannetv2_val.txt).
        path = Path(split) if Path(split).suffix == ".txt" else data.root / "splits" / f"{split}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no split list")
        annotated = data.annotations()
        ids = [i for i in path.read_text().split() if i in annotated]
    else:
        ids = list(data.annotations())
    ids = ids[:scenes] if scenes else ids
    if not ids:
        raise ValueError(f"{data.root}: no scenes to run")
    if method == "fpfh" and fpfh_settings is None:
        fpfh_settings = default_fpfh_settings(data)
    (out / "predictions").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(parents=True, exist_ok=True)
    bar = Progress(len(ids), "bench") if progress else None
    per_scene = []
    scores: dict[str, list[dict]] = {}  # each placed model's figures, in CSV row order
    for index, id_scan in enumerate(ids):
        started = time.perf_counter()
        cads = scene_cads(data, id_scan, pool, seed, index)
        cad_seconds = time.perf_counter() - started
        if method == "fpfh":
            from ..core.fpfh_baseline import align_scene_fpfh

            result = align_scene_fpfh(_scan_input(data, id_scan), cads, fpfh_settings, id_scan=id_scan)
        else:
            scene_predictor = predictor
            if scene_predictor is None:  # ground-truth correspondences (bench --oracle)
                from .oracle import OraclePredictor

                scene_predictor = OraclePredictor(data.annotation(id_scan), cads)
            result = align_scene(_scan_input(data, id_scan), cads, scene_predictor, settings, id_scan=id_scan,
                                 keep_candidates=candidates is not None)
            if candidates is not None:
                Path(candidates).mkdir(parents=True, exist_ok=True)
                write_predictions_csv(Path(candidates) / f"{id_scan}.csv", result.candidates)
                np.save(Path(candidates) / f"{id_scan}.npy", result.candidate_features)
        write_predictions_csv(out / "predictions" / f"{id_scan}.csv", result.alignments)
        write_result_json(out / "results" / f"{id_scan}.json", result)
        scores[id_scan] = [a.scores for a in result.alignments]
        stages = {"cad_models": cad_seconds, **result.info["seconds"]}
        per_scene.append({"id_scan": id_scan, "seconds": sum(stages.values()), "stages": stages,
                          "placed": len(result.alignments), "cad_models": len(cads),
                          "keypoints": result.info["keypoints"], "pairs_kept": result.info["pairs_kept"]})
        if bar:
            bar.update(note=f"{id_scan}: {len(result.alignments)} placed, {per_scene[-1]['seconds']:.1f} s")

    annotations = {i: data.annotation(i) for i in ids}
    predictions = {i: read_predictions_csv(out / "predictions" / f"{i}.csv") for i in ids}
    appearances = data.appearances()
    evaluation = evaluate(annotations, predictions, appearances)
    all_errors = compute_errors(annotations, predictions, appearances)
    sweep = threshold_sweep(all_errors)
    acceptance = {name: acceptance_sweep(all_errors, scores, name) for name in ACCEPTANCE_SCORES}
    plot_threshold_sweeps({label: sweep}, out / "thresholds.png")
    _plot_stages(per_scene, out / "stages.png")
    report = {
        "instance_average": evaluation.instance_average, "class_average": evaluation.class_average,
        "per_class": evaluation.per_class, "per_class_counts": evaluation.per_class_counts,
        "n_scenes": len(ids), "n_objects": evaluation.n_objects, "n_correct": evaluation.n_correct,
        "cad_set": (f"a pool of {pool}: the scene's own models and random others" if pool is not None
                    else "the scene's own (cad_appearances)"),
        "time_per_scene_s": _spread([s["seconds"] for s in per_scene]),
        "time_per_stage_s": {st: _spread([s["stages"][st] for s in per_scene]) for st in per_scene[0]["stages"]},
        "peak_memory_mb": _peak_memory_mb(), "placed_per_scene": _spread([s["placed"] for s in per_scene]),
        "method": method, "label": label, "scenes": per_scene, "data": str(data.root), "split": split, "command": command or " ".join(sys.argv),
        "machine": machine(), "threshold_sweep": {k: [v[0].tolist(), v[1].tolist()] for k, v in sweep.items()},
        "acceptance_sweep": acceptance,
        "acceptance": {"min_surface_fit": settings.prune.min_surface_fit,
                       "min_confidence": settings.prune.min_confidence, "min_support": settings.prune.min_support,
                       "max_objects": settings.prune.max_objects},
    }
    write_json(out / "report.json", report, indent=1)
    (out / "report.md").write_text(_markdown(report, evaluation))
    return report


METHODS = ("scan2cad", "fpfh")
ACCEPTANCE_SCORES = ("surface_fit", "support", "confidence")


def acceptance_sweep(all_errors: list[ScanErrors], scores: dict[str, list[dict]], name: str,
                     quantiles: int = 21) -> list[dict]:
    """What a stricter acceptance threshold on one score of the placed models would give:
    for thresholds at quantiles of that score, the models still placed, how many of them
    match an annotated object (benchmark rules) and the precision and recall that makes."""
    values = np.concatenate([[s.get(name, 0.0) for s in scores[e.id_scan]] for e in all_errors] or [[]])
    n_gt = sum(len(e.gt_catids) for e in all_errors)
    out = []
    # Quantiles taken among the observed values, so each threshold is a score a model really has.
    levels = np.unique(np.quantile(values, np.linspace(0, 1, quantiles), method="lower")) if len(values) else []
    for threshold in levels:
        placed = correct = 0
        for errors in all_errors:
            keep = np.array([s.get(name, 0.0) >= threshold for s in scores[errors.id_scan]], dtype=bool)
            placed += int(keep.sum())
            correct += int((match_scan(_subset(errors, keep)) >= 0).sum())
        out.append({"threshold": float(threshold), "placed": placed, "correct": correct,
                    "precision": correct / max(placed, 1), "recall": correct / max(n_gt, 1)})
    return out


def _subset(errors: ScanErrors, keep: np.ndarray) -> ScanErrors:
    """The scan's errors with only the kept rows, the appearance cap counted again over them."""
    rows = [r for r, k in zip(errors.rows, keep) if k]
    caps = Counter(r.key for r, a in zip(errors.rows, errors.allowed) if a)  # appearances, as the cap let them in
    uses: Counter[str] = Counter()
    allowed = np.zeros(len(rows), dtype=bool)
    for i, row in enumerate(rows):
        allowed[i] = uses[row.key] < caps[row.key]
        uses[row.key] += 1
    return ScanErrors(errors.id_scan, errors.gt_catids, rows, allowed, errors.same_category[keep],
                      errors.translation[keep], errors.rotation[keep], errors.scale[keep])


def _markdown(report: dict, evaluation) -> str:
    t, stages = report["time_per_scene_s"], report["time_per_stage_s"]
    lines = [f"# scan2cad bench: {report['n_scenes']} scenes of {report['data']}"
             + (f" (split {report['split']})" if report["split"] else ""), "",
             f"Command: `{report['command']}`  ", f"Machine: {report['machine']}  ",
             f"CAD set: {report['cad_set']}", "", format_table(evaluation), "",
             "| time per scene (s) | median | min | max |", "|---|---|---|---|",
             f"| whole pipeline | {t['median']:.1f} | {t['min']:.1f} | {t['max']:.1f} |"]
    lines += [f"| {name} | {v['median']:.2f} | {v['min']:.2f} | {v['max']:.2f} |" for name, v in stages.items()]
    lines += ["", f"Peak memory: {report['peak_memory_mb']:.0f} MB (the whole benchmark process).", ""]
    lines += ["Placed models against a stricter acceptance threshold on their surface fit (the shares of "
              "CAD and scan surface that lie on each other, multiplied); precision counts every placed model, "
              "recall every annotated object:", "",
              "| min surface fit | placed | correct | precision | recall |", "|---|---|---|---|---|"]
    lines += [f"| {r['threshold']:.3g} | {r['placed']} | {r['correct']} | {100 * r['precision']:.1f} % | "
              f"{100 * r['recall']:.1f} % |" for r in report["acceptance_sweep"]["surface_fit"]]
    lines.append("")
    return "\n".join(lines)


def _plot_stages(per_scene: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per_scene[0]["stages"])
    values = [[s["stages"][n] for s in per_scene] for n in names]
    fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    ax.boxplot(values, vert=False)
    ax.set_yticks(range(1, len(names) + 1), names)
    ax.set_xlabel("seconds per scene")
    ax.set_title(f"Time per stage over {len(per_scene)} scenes")
    ax.grid(alpha=0.3, axis="x")
    fig.savefig(path, dpi=110)
    plt.close(fig)
