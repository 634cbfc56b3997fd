"""``scan2cad bench --methods scan2cad,fpfh``: several methods on the same scenes, side by side.

Each method runs as its own ``scan2cad bench`` child process into ``OUT/<method>/`` (so each
has its own peak memory, and one cannot warm the other's caches in memory), then:
- ``report.md`` / ``report.json``: the per-class accuracy table in the layout of the paper's
  Table 2, one row per method, and each method's time per scene and stage and peak memory;
- ``thresholds.png``: accuracy against each threshold, one curve per method;
- ``gallery.png``: for the first few scenes, the annotation and each method's placed models
  over the scan, rendered by Blender (skipped, and said so, without the bpy module).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from ..core.categories import CLASS_ORDER
from ..core.fileio import load_json, write_json
from ..core.plots import plot_threshold_sweeps

TABLE_NAMES = {"scan2cad": "Scan2CAD (ours)", "fpfh": "FPFH + RANSAC (baseline)"}


def run_comparison(methods: list[str], out: str | Path, bench_args: list[str], data: str | Path,
                   gallery_scenes: int = 3, command: str = "", scans: str | Path | None = None,
                   shapenet: str | Path | None = None) -> dict:
    """``bench_args``: the arguments every method's ``scan2cad bench`` shares (data, split, pool ...)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for method in methods:
        print(f"== {method} ==", flush=True)
        subprocess.run([sys.executable, "-m", "scan2cad", "bench", *bench_args, "--methods", method,
                        "--out", str(out / method)], check=True)
        reports[method] = load_json(out / method / "report.json")
    scenes = [[s["id_scan"] for s in r["scenes"]] for r in reports.values()]
    if any(s != scenes[0] for s in scenes):
        raise RuntimeError("the methods ran on different scenes; the comparison would not be fair")
    sweeps = {TABLE_NAMES.get(m, m): {k: (np.asarray(v[0]), np.asarray(v[1])) for k, v in r["threshold_sweep"].items()}
              for m, r in reports.items()}
    plot_threshold_sweeps(sweeps, out / "thresholds.png", title="Accuracy against each threshold, per method")
    gallery = render_gallery(data, out, methods, scenes[0][:gallery_scenes], scans, shapenet)
    report = {
        "methods": methods, "n_scenes": len(scenes[0]), "scenes": scenes[0], "command": command,
        "machine": next(iter(reports.values()))["machine"], "gallery": gallery,
        "per_method": {m: {k: r[k] for k in ("instance_average", "class_average", "per_class", "per_class_counts",
                                             "n_objects", "n_correct", "time_per_scene_s", "time_per_stage_s",
                                             "peak_memory_mb", "placed_per_scene", "command", "cad_set")}
                       for m, r in reports.items()},
    }
    write_json(out / "report.json", report, indent=1)
    (out / "report.md").write_text(comparison_markdown(report))
    return report


def comparison_markdown(report: dict) -> str:
    per = report["per_method"]
    present = {c for r in per.values() for c in r["per_class"]}
    classes = [c for c in CLASS_ORDER if c in present] + sorted(present - set(CLASS_ORDER))
    lines = [f"# Methods compared on {report['n_scenes']} scenes", "", f"Command: `{report['command']}`  ",
             f"Machine: {report['machine']}  ", f"CAD set: {next(iter(per.values()))['cad_set']}", "",
             "Alignment accuracy (%), the official benchmark's rules (the layout of the paper's Table 2):", "",
             "| method | " + " | ".join(classes) + " | class avg. | avg. |", "|---" * (len(classes) + 3) + "|"]
    for m, r in per.items():
        cells = [f"{100 * r['per_class'][c]:.2f}" if c in r["per_class"] else "-" for c in classes]
        lines.append(f"| {TABLE_NAMES.get(m, m)} | " + " | ".join(cells)
                     + f" | {100 * r['class_average']:.2f} | {100 * r['instance_average']:.2f} |")
    lines += ["", "Objects right, per method: " + "; ".join(f"{TABLE_NAMES.get(m, m)} {r['n_correct']}/{r['n_objects']}"
                                                          for m, r in per.items()), ""]
    lines += ["| method | time per scene, median (min to max) | peak memory | models placed per scene, median |",
              "|---|---|---|---|"]
    for m, r in per.items():
        t = r["time_per_scene_s"]
        lines.append(f"| {TABLE_NAMES.get(m, m)} | {t['median']:.1f} s ({t['min']:.1f} to {t['max']:.1f}) | "
                     f"{r['peak_memory_mb']:.0f} MB | {r['placed_per_scene']['median']:.0f} |")
    lines += ["", "Time per stage (median seconds per scene):", ""]
    for m, r in per.items():
        stages = ", ".join(f"{name} {v['median']:.2f}" for name, v in r["time_per_stage_s"].items())
        lines.append(f"- {TABLE_NAMES.get(m, m)}: {stages}")
    lines += ["", "![accuracy against each threshold](thresholds.png)", ""]
    if report["gallery"].get("path"):
        lines += ["Gallery (columns: the annotation, then each method; the scan in grey):", "",
                  "![gallery](gallery.png)", ""]
    else:
        lines += [f"No gallery: {report['gallery'].get('skipped')}", ""]
    return "\n".join(lines)


def render_gallery(data: str | Path, out: Path, methods: list[str], scan_ids: list[str],
                   scans: str | Path | None = None, shapenet: str | Path | None = None) -> dict:
    """One picture per scene and column (annotation, each method), rendered by Blender in a
    child process each (``scan2cad scene``), put together into ``gallery.png``."""
    try:
        import bpy  # noqa: F401  (only to know whether Blender can render here)
    except ImportError:
        return {"skipped": "the bpy module is not installed (pip install bpy==5.0.1)"}
    folder = out / "gallery"
    folder.mkdir(exist_ok=True)
    columns = ["annotation", *methods]
    cells = []
    for id_scan in scan_ids:
        row = []
        for column in columns:
            png = folder / f"{id_scan}_{column}.png"
            args = ["--data", str(data), "--scan", id_scan, "--png", str(png), "--size", "640x480"]
            args += ["--scans", str(scans)] if scans else []
            args += ["--shapenet", str(shapenet)] if shapenet else []
            if column != "annotation":
                args += ["--result", str(out / column / "results" / f"{id_scan}.json")]
            subprocess.run([sys.executable, "-m", "scan2cad", "scene", *args], check=True, capture_output=True)
            row.append(png)
        cells.append(row)
    _tile(cells, [TABLE_NAMES.get(c, c) for c in columns], scan_ids, out / "gallery.png")
    return {"path": str(out / "gallery.png"), "scenes": scan_ids, "columns": columns}


def _tile(cells: list[list[Path]], titles: list[str], row_names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = len(cells), len(titles)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False, constrained_layout=True)
    for r, row in enumerate(cells):
        for c, png in enumerate(row):
            ax = axes[r][c]
            ax.imshow(plt.imread(png))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c])
            if c == 0:
                ax.set_ylabel(row_names[r])
    fig.savefig(path, dpi=90)
    plt.close(fig)
