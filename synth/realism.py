"""How real the synthetic scans look: completeness and accuracy, by class and for the set.

- completeness of an object: the share of its true surface within 3 cm of the scan
  (real ScanNet objects are partial: chair legs, undersides and backs go missing);
- accuracy of a scan: distances from its vertices to the true surfaces;
- unknown share: the voxels never observed (about a fifth in real scans).
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from ..core.categories import CLASS_ORDER
from ..core.fileio import atomic_output, write_json


def summarise(records: list[dict]) -> dict:
    by_class: dict[str, list[float]] = defaultdict(list)
    annotated: dict[str, list[bool]] = defaultdict(list)
    for r in records:
        for o in r["objects"]:
            by_class[o["class"]].append(o["completeness"])
            annotated[o["class"]].append(o["annotated"])
    classes = [c for c in CLASS_ORDER if c in by_class]
    per_class = {c: {"objects": len(by_class[c]), "annotated": int(sum(annotated[c])),
                     "completeness_mean": float(np.mean(by_class[c])),
                     "completeness_median": float(np.median(by_class[c])),
                     "complete_over_80": float(np.mean(np.asarray(by_class[c]) > 0.8))} for c in classes}
    everything = [v for c in classes for v in by_class[c]]
    return {
        "scenes": len(records),
        "objects": len(everything),
        "annotated": int(sum(sum(v) for v in annotated.values())),
        "completeness_mean": float(np.mean(everything)) if everything else 0.0,
        "accuracy_median_cm": float(np.median([r["accuracy"]["median_cm"] for r in records])),
        "accuracy_p90_cm": float(np.median([r["accuracy"]["p90_cm"] for r in records])),
        "unknown_share": float(np.mean([r["unknown_share"] for r in records])),
        "per_class": per_class,
    }


def markdown(summary: dict, records: list[dict]) -> str:
    lines = ["# Realism of the synthetic scans", "",
             f"{summary['scenes']} scenes, {summary['objects']} objects ({summary['annotated']} annotated: the others "
             "are too little seen to annotate). Completeness is the share of an object's true surface within 3 cm "
             "of the scan; accuracy the distance from scan vertices to the true surfaces.", "",
             f"- mean completeness: {100 * summary['completeness_mean']:.1f} %",
             f"- scan accuracy: median {summary['accuracy_median_cm']:.2f} cm, 90th percentile "
             f"{summary['accuracy_p90_cm']:.2f} cm (medians over scenes)",
             f"- never observed voxels: {100 * summary['unknown_share']:.1f} % (real ScanNet scans: about 20 %)", "",
             "| class | objects | annotated | mean completeness | median completeness | over 80 % complete |",
             "|---|---|---|---|---|---|"]
    for c, v in summary["per_class"].items():
        lines.append(f"| {c} | {v['objects']} | {v['annotated']} | {100 * v['completeness_mean']:.1f} % | "
                     f"{100 * v['completeness_median']:.1f} % | {100 * v['complete_over_80']:.0f} % |")
    lines += ["", "| scene | kind | split | room (m) | objects | mean completeness | accuracy median (cm) | unknown |",
              "|---|---|---|---|---|---|---|---|"]
    for r in records:
        comp = np.mean([o["completeness"] for o in r["objects"]]) if r["objects"] else 0.0
        size = " x ".join(f"{v:.1f}" for v in r["room_m"])
        lines.append(f"| {r['id_scan']} | {r['kind']} | {r['split']} | {size} | {len(r['objects'])} | "
                     f"{100 * comp:.1f} % | {r['accuracy']['median_cm']:.2f} | {100 * r['unknown_share']:.1f} % |")
    return "\n".join(lines) + "\n"


def write_realism_report(out: Path, records: list[dict]) -> dict:
    summary = summarise(records)
    write_json(Path(out) / "realism.json", {"summary": summary, "scenes": records}, indent=1)
    with atomic_output(Path(out) / "realism.md") as f:
        f.write(markdown(summary, records))
    return summary
