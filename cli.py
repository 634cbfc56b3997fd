"""The ``scan2cad`` command line: one subcommand per job (``scan2cad --help``)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_evaluate(args) -> int:
    from .core.datasets import Dataset
    from .core.evaluate import (
        compute_errors,
        evaluate,
        format_table,
        read_prediction_dir,
        threshold_sweep,
    )
    from .core.fileio import write_json
    from .core.plots import plot_threshold_sweeps

    data = Dataset(args.data)
    annotations = data.annotations()
    predictions = read_prediction_dir(args.predictions, set(annotations))
    if not predictions:
        print(f"error: no <id_scan>.csv in {args.predictions} matches a scan of {data.annotations_path}", file=sys.stderr)
        return 2
    result = evaluate(annotations, predictions, data.appearances())
    print(format_table(result))
    if args.json:
        write_json(args.json, result.as_dict(), indent=1)
        print(f"wrote {args.json}")
    plot = args.plot or (Path(args.json).with_suffix(".png") if args.json else None)
    if plot:
        sweep = threshold_sweep(compute_errors(annotations, predictions, data.appearances()))
        plot_threshold_sweeps({args.label: sweep}, plot)
        print(f"wrote {plot}")
    return 0


def _cmd_synth(args) -> int:
    from .synth.dataset import SynthSettings, make_dataset

    settings = SynthSettings(scenes=args.scenes, seed=args.seed, models_per_family=args.models_per_family,
                             frames=args.frames, kinds=args.kinds.split(",") if args.kinds else SynthSettings().kinds,
                             max_objects=args.max_objects, write_vox=not args.no_vox, scan_style=args.scan_style)
    out = make_dataset(args.out, settings, workers=args.workers, overwrite=args.overwrite)
    print(f"wrote {args.scenes} scenes to {out} (realism report: {out / 'realism.md'})")
    return 0


def _cmd_keypoints(args) -> int:
    from .core.datasets import Dataset
    from .core.fileio import write_json
    from .core.keypoint_report import keypoint_report, tuning_grid
    from .core.keypoints import HarrisSettings

    data = Dataset(args.data)
    ids = _split_ids(data, args.split)
    ids = ids[: args.scenes] if args.scenes else ids
    rows = keypoint_report(data, ids, tuning_grid() if args.tune else [HarrisSettings()])
    rows.sort(key=lambda r: -r["objects_with_4_or_more"])
    for r in rows:
        st = r["settings"]
        print(f"sigma {st['sigma']:.1f} k {st['k']:.3f} threshold {st['relative_threshold']:.3f} "
              f"spacing {st['min_spacing']:.2f}: "
              f"{r['keypoints_per_scene_median']:.0f} keypoints per scene, {100 * r['objects_with_4_or_more']:.1f} % "
              f"of {r['objects']} objects with >= 4, {100 * r['keypoints_on_objects_share']:.0f} % on objects, "
              f"{r['seconds_per_scene_median']:.2f} s per scene")
    if args.out:
        write_json(args.out, {"data": str(args.data), "split": args.split, "scans": ids, "results": rows}, indent=1)
        print(f"wrote {args.out}")
    return 0


def _cmd_samples(args) -> int:
    from .core.datasets import Dataset
    from .model.samples import SampleSettings, make_samples

    data = Dataset(args.data)
    ids = _split_ids(data, args.split)
    ids = ids[: args.scenes] if args.scenes else ids
    report = make_samples(args.data, args.out, ids, SampleSettings(augment=args.augment, seed=args.seed),
                          workers=args.workers)
    kinds = ", ".join(f"{v} {k}" for k, v in report["by_kind"].items())
    print(f"wrote {report['samples']} samples of {report['scans']} scans to {args.out} ({kinds}); "
          f"{report['bytes_per_sample'] / 1024:.1f} KiB per sample, {report['samples_per_second']:.1f} samples/s")
    return 0


def _cmd_bench_stages(args) -> int:
    from .bench.stages import run

    report = run(Path(args.out), repeats=args.repeats, cad_models=args.cad_models)
    print((Path(args.out) / "stages.md").read_text())
    print(f"machine: {report['machine']}; report: {Path(args.out) / 'stages.json'}")
    return 0


def _cad_frame_argument(p) -> None:
    p.add_argument("--cad-frame", default="centred", choices=["centred", "file"],
                   help="CAD fields centred on each model's box, as the pipeline feeds them (default), or where the "
                        "files leave the models (as the shipped weights' first two training stages were trained)")


def _cmd_train(args) -> int:
    import torch

    from .model.train import TrainSettings, train

    if args.threads:
        torch.set_num_threads(args.threads)
    settings = TrainSettings(config=args.config, steps=args.steps, batch=args.batch, lr=args.lr, optimizer=args.optimizer,
                             positives=args.positives, stretch=args.stretch, seed=args.seed, pretrain_steps=args.pretrain_steps,
                             freeze_pretrained=args.freeze_pretrained,
                             symmetry=not args.no_symmetry, compat=not args.no_compat, scale=not args.no_scale,
                             validate_every=args.validate_every, max_minutes=args.max_minutes,
                             positive_level=args.positive_level, dice=args.dice, decoder_only=args.decoder_only,
                             init=args.init,
                             cad_frame=args.cad_frame, compile=args.compile)
    info = train(args.data, args.out, settings, val_samples=args.val, device=args.device)
    print(f"trained {info['steps']} steps in {info['train_seconds'] / 60:.1f} min; weights: {Path(args.out) / 'weights.pt'}, "
          f"curves: {Path(args.out) / 'curves.png'}")
    return 0


def _cmd_eval_correspondences(args) -> int:
    from .core.fileio import write_json
    from .model.evaluate import evaluate_correspondences, validation_samples

    if not args.samples and not args.data:
        raise ValueError("give --data DATASET (validation samples are built from it) or --samples FOLDER")
    folder = args.samples or validation_samples(args.data, args.split)
    figures = evaluate_correspondences(folder, args.weights, limit=args.limit, cad_frame=args.cad_frame)
    compat = ("compatibility not trained" if figures["compat_accuracy"] is None else
              f"compatibility AP {figures['compat_ap']:.3f} (accuracy {100 * figures['compat_accuracy']:.1f} %)")
    scale = "-" if figures["scale_error_percent"] is None else f"{figures['scale_error_percent']:.1f} %"
    print(f"{figures['n_samples']} samples ({figures['n_positive']} positive): heatmap F1 {100 * figures['heatmap_f1']:.1f} % "
          f"({100 * figures['heatmap_f1_positives']:.1f} % over the positives' heatmaps alone), {compat}, scale error {scale}")
    for name, f in figures["per_class"].items():
        ap = "-" if f["compat_ap"] is None else f"{f['compat_ap']:.3f}"
        print(f"  {name:10s} {f['n_samples']:6d} samples ({f['n_positive']:5d} positive): heatmap F1 "
              f"{100 * f['heatmap_f1']:5.1f} %, compatibility AP {ap}")
    # The F1 pools voxels: a rotation-symmetric model's ring of targets weighs many times a point's.
    pooled = max(figures["target_voxels"], 1)
    print("by symmetry (share of the target voxels the F1 pools):")
    for name, f in figures["per_symmetry"].items():
        print(f"  {name:20s} {f['n_positive']:5d} positive, {100 * f['target_voxels'] / pooled:5.1f} % of target voxels: "
              f"heatmap F1 {100 * f['heatmap_f1']:5.1f} % ({100 * f['heatmap_f1_positives']:5.1f} % over the positives alone)")
    if args.json:
        write_json(args.json, figures, indent=1)
        print(f"wrote {args.json}")
    return 0


def _cad_set(args):
    """The CAD models of --cad-dir, --cads or --pool/--library."""
    from .core.cad_sets import cads_from_files, cads_from_library, random_pool

    chosen = [bool(args.cad_dir), bool(args.cads), args.pool is not None]
    if sum(chosen) != 1:
        raise ValueError("give exactly one CAD source: --cad-dir DIR, --cads FILE... or --pool N --library DIR")
    if args.cad_dir:
        return cads_from_library(args.cad_dir, up=args.cad_up)
    if args.cads:
        return cads_from_files(args.cads, up=args.cad_up)
    if not args.library:
        raise ValueError("--pool N needs --library DIR (a ShapeNet-layout folder to draw the models from)")
    return random_pool(args.library, args.pool, seed=args.seed, up=args.cad_up)


def _stage_printer(label: str):
    def report(stage: str, fraction: float) -> None:
        print(f"{label}: {stage} done ({100 * fraction:.0f} %)", file=sys.stderr, flush=True)
    return report


def _cmd_align(args) -> int:
    from .core.pipeline import PipelineSettings, align_scene
    from .core.results import write_predictions_csv, write_result_json
    from .model.inference import Predictor

    cads = _cad_set(args)
    id_scan = args.id or Path(args.scan).stem.replace("_vh_clean_2", "")
    if args.method == "fpfh":
        from .core.fpfh_baseline import align_scene_fpfh

        result = align_scene_fpfh(args.scan, cads, _fpfh_settings(args), id_scan=id_scan, units=args.units,
                                  progress=_stage_printer(id_scan), up=args.up)
    else:
        settings = _with_acceptance(PipelineSettings(scan_units=args.units, scan_up=args.up), args)
        predictor = Predictor(weights=args.weights, device=args.device)
        result = align_scene(args.scan, cads, predictor, settings, id_scan=id_scan, progress=_stage_printer(id_scan))
    write_result_json(args.out, result)
    print(f"{id_scan}: {len(result.alignments)} CAD models placed ({len(cads)} tested, {result.info['keypoints']} "
          f"keypoints, {result.info['pairs_kept']} pairs kept) in {sum(result.info['seconds'].values()):.1f} s; "
          f"wrote {args.out}")
    if args.csv:
        write_predictions_csv(args.csv, result.alignments)
        print(f"wrote {args.csv}")
    if args.glb or args.png:
        try:
            from .blender.batch import write_result_scene
        except ImportError:
            raise ValueError("--glb and --png need the bpy module (pip install bpy==5.0.1) or Blender") from None
        outputs = write_result_scene(result, args.scan, args.glb, args.png, with_scan=args.with_scan,
                                     scan_units=args.units, scan_up=args.up)
        for path in outputs.values():
            print(f"wrote {path}")
    return 0


def _cmd_batch(args) -> int:
    from .convert.run import run_batch
    from .convert.scans import list_scans
    from .core.pipeline import PipelineSettings

    tasks = list_scans(args.scans)
    cads = _cad_set(args)
    settings = _with_acceptance(PipelineSettings(scan_units=args.units, scan_up=args.up), args)
    summary = run_batch(tasks, cads, args.out, weights=args.weights, settings=settings,
                        workers=args.workers, ray_address=args.ray, glb=args.glb, worker_memory_gb=args.worker_memory_gb,
                        retries=args.retries)
    for row in summary["rows"]:
        if row["status"] == "failed":
            print(f"{row['scan']}: failed: {row['error']}", file=sys.stderr)
    rate = f", {summary['scans_per_hour']:.0f} scans/h" if summary["scans_per_hour"] else ""
    print(f"{summary['converted']} converted, {summary['skipped']} done before, {summary['failed']} failed, of "
          f"{len(tasks)} scans in {summary['seconds']:.0f} s{rate}; summary: {Path(args.out) / 'summary.csv'}")
    return 1 if summary["failed"] else 0


def _fpfh_settings(args):
    from .core.fpfh_baseline import FpfhSettings
    from .core.fileio import load_json

    settings = FpfhSettings(class_scales=load_json(args.class_scales)["scales"]) if args.class_scales else FpfhSettings()
    return _with_options(settings, args.fpfh, "--fpfh")


def _with_options(settings, options: list[str] | None, flag: str):
    """``FLAG NAME=VALUE`` overrides of a settings object's numbers (``--fpfh``, ``--align``, ``--refine``,
    ``--prune``), for tuning."""
    from dataclasses import fields

    numeric = {f.name: f.type for f in fields(settings) if f.type in ("int", "float", int, float)}
    lists = {f.name for f in fields(settings) if f.type in ("tuple[str, ...]", tuple[str, ...])}  # a,b; empty: none
    strings = {f.name for f in fields(settings) if f.type in ("str", str)}  # empty: off
    for option in options or []:
        name, _, value = option.partition("=")
        if name in strings:
            setattr(settings, name, value.strip())
            continue
        if name in lists:
            setattr(settings, name, tuple(v.strip() for v in value.split(",") if v.strip()))
            continue
        if name not in numeric or not value:
            raise ValueError(f"{flag} {option!r}: give NAME=VALUE with NAME one of "
                             f"{', '.join(sorted(set(numeric) | lists | strings))}")
        setattr(settings, name, (int if numeric[name] in ("int", int) else float)(value))
    return settings


def _cmd_train_ranker(args) -> int:
    import time

    import numpy as np

    from .core.candidate_ranker import fit_ranker, training_set
    from .core.fileio import write_json

    parts = [training_set(data, candidates) for data, candidates in args.set]
    X = np.concatenate([x for x, _ in parts])
    y = np.concatenate([t for _, t in parts])
    started = time.perf_counter()
    spec = fit_ranker(X, y, max_depth=args.max_depth, iterations=args.iterations, seed=args.seed)
    spec["command"] = "scan2cad " + " ".join(args.argv)
    spec["sets"] = [{"data": d, "candidates": c, "candidates_n": int(len(t)), "right": int(t.sum())}
                    for (d, c), (_, t) in zip(args.set, parts)]
    write_json(args.out, spec)
    print(f"{len(y)} candidates, {int(y.sum())} right; {len(spec['trees'])} trees fitted in "
          f"{time.perf_counter() - started:.1f} s; wrote {args.out}")
    return 0


def _cmd_class_scales(args) -> int:
    from .core.datasets import Dataset
    from .core.fileio import write_json
    from .core.fpfh_baseline import class_average_scales

    data = Dataset(args.data)
    annotations = data.annotations()
    scales = class_average_scales(annotations[i] for i in _split_ids(data, args.split) if i in annotations)
    if not scales:
        raise ValueError(f"{data.annotations_path}: no annotated scan of split {args.split!r}, so no scales to average")
    write_json(args.out, {"command": "scan2cad " + " ".join(args.argv), "data": str(data.root), "split": args.split,
                          "scales": scales}, indent=1)
    for name, scale in scales.items():
        print(f"{name}: {scale}")
    print(f"wrote {args.out}")
    return 0


def _cmd_bench(args) -> int:
    from .bench.pipeline import METHODS, run_bench

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"unknown method {', '.join(unknown) or '(none)'}; --methods takes a comma-separated list "
                         f"of {', '.join(METHODS)}")
    if len(methods) > 1:
        from .bench.compare import run_comparison

        shared = _without_options(args.argv[1:], {"--methods": 1, "--out": 1, "--gallery": 1})
        run_comparison(methods, args.out, shared, args.data, gallery_scenes=args.gallery,
                       command="scan2cad " + " ".join(args.argv), scans=args.scans, shapenet=args.shapenet)
        print((Path(args.out) / "report.md").read_text())
        return 0
    common = dict(split=args.split, scenes=args.scenes, pool=args.pool, seed=args.seed, scans=args.scans,
                  shapenet=args.shapenet, command="scan2cad " + " ".join(args.argv))
    if methods[0] == "fpfh":
        from .bench.pipeline import default_fpfh_settings
        from .core.datasets import Dataset

        fpfh = (_fpfh_settings(args) if args.class_scales else
                _with_options(default_fpfh_settings(Dataset(args.data, scans=args.scans, shapenet=args.shapenet)),
                              args.fpfh, "--fpfh"))
        run_bench(args.data, args.out, method="fpfh", label="FPFH + RANSAC", fpfh_settings=fpfh, **common)
    else:
        from .core.pipeline import PipelineSettings

        predictor = None
        if not args.oracle:
            from .model.inference import Predictor

            predictor = Predictor(weights=args.weights, device=args.device)
        run_bench(args.data, args.out, predictor, settings=_with_acceptance(PipelineSettings(), args),
                  label="oracle correspondences" if args.oracle else "scan2cad", candidates=args.candidates, **common)
    print((Path(args.out) / "report.md").read_text())
    print(f"report: {Path(args.out) / 'report.json'}")
    return 0


def _without_options(argv: list[str], options: dict[str, int]) -> list[str]:
    """``argv`` less the given options (each with its number of values, also as ``--opt=value``)."""
    out, skip = [], 0
    for arg in argv:
        if skip:
            skip -= 1
        elif arg in options:
            skip = options[arg]
        elif not any(arg.startswith(o + "=") for o in options):
            out.append(arg)
    return out


def _acceptance_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--min-support", type=int, help="place only models that explain at least this many keypoint "
                                                   "correspondences (default: the pipeline's)")
    p.add_argument("--min-confidence", type=float, help="place only models of at least this confidence, 0..1 "
                                                        "(default: the pipeline's)")
    p.add_argument("--min-surface-fit", type=float, help="place only models whose surface fit (the shares of "
                                                         "CAD and scan surface on each other, multiplied) is at "
                                                         "least this, 0..1 (default: the pipeline's)")
    p.add_argument("--max-objects", type=int, help="place at most this many models, the best first")
    p.add_argument("--min-compatibility", type=float,
                   help="decode a (keypoint, model) pair only when the network's compatibility is at least this, "
                        "0..1, besides passing the scene's Otsu threshold (default: the pipeline's)")
    p.add_argument("--align", action="append", metavar="NAME=VALUE",
                   help="override one of the pose optimisation's settings, e.g. scale_prior=10 (repeatable)")
    p.add_argument("--refine", action="append", metavar="NAME=VALUE",
                   help="override one of the refinement's settings on the scan, e.g. iterations=0 to leave "
                        "the heatmap poses as they are (repeatable)")
    p.add_argument("--prune", action="append", metavar="NAME=VALUE",
                   help="override one of pruning's settings, e.g. front_weight=0 to rank without the open "
                        "space in front of each model, front_exempt= to weigh it for chairs too (a comma-separated "
                        "list of synsets), swap_passes=0 for the greedy choice alone, or suppression_radius=0.2 "
                        "(repeatable)")


def _with_acceptance(settings, args):
    """The acceptance options and ``--align``, ``--refine`` and ``--prune NAME=VALUE`` applied to pipeline settings."""
    for name in ("min_support", "min_confidence", "min_surface_fit", "max_objects"):
        if getattr(args, name) is not None:
            setattr(settings.prune, name, getattr(args, name))
    if args.min_compatibility is not None:
        if not 0 <= args.min_compatibility <= 1:
            raise ValueError(f"--min-compatibility {args.min_compatibility}: give a compatibility between 0 and 1")
        settings.min_compatibility = args.min_compatibility
    _with_options(settings.align, args.align, "--align")
    _with_options(settings.refine, args.refine, "--refine")
    _with_options(settings.prune, args.prune, "--prune")
    return settings


def _split_ids(data, split: str | None) -> list[str]:
    if not split:
        return list(data.annotations())
    # A split's name (DATA/splits/NAME.txt) or a list file of scan ids (ScanNet's scannetv2_train.txt).
    path = Path(split) if split.endswith(".txt") else data.root / "splits" / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no split list (the dataset has splits/train.txt, val.txt, test.txt?)")
    return path.read_text().split()


def _cmd_extension(args) -> int:
    from .blender.extension import build_extension, pinned_requirements

    root = Path(__file__).resolve().parent
    if not args.platform:
        wheels = sorted(Path(args.wheels).glob("*.whl")) if args.wheels else []
        print(f"wrote {build_extension(root, Path(args.out), wheels)}")
        return 0
    try:
        requirements = pinned_requirements()
        for platform in args.platform:
            _build_platform_extension(args, root, platform, requirements)
    except RuntimeError as e:  # pip could not fetch a wheel, or a dependency is missing here
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _build_platform_extension(args, root: Path, platform: str, requirements: list[str]) -> None:
    from .blender.extension import build_extension, download_wheels

    if args.wheels:
        wheels = sorted(Path(args.wheels, platform).glob("*.whl"))
        if not wheels:
            raise FileNotFoundError(f"{Path(args.wheels, platform)}: no wheels for {platform}")
    else:
        print(f"{platform}: fetching the wheels of {' '.join(requirements)} ...", flush=True)
        wheels = download_wheels(platform, Path(args.wheel_cache, platform), requirements)
    path = build_extension(root, Path(args.out), wheels, platform)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.0f} MB, {len(wheels)} wheels)")


def _scan_reading_arguments(p: argparse.ArgumentParser, whose: str) -> None:
    """How scan meshes' numbers are read (``--units``, ``--up``), as ``core.meshes.load_scan_mesh`` takes them
    (its UNITS and UP_AXES, spelled out: parsing the command line must not wait for numpy)."""
    p.add_argument("--units", default="m", choices=["m", "cm", "mm"], help=f"unit of {whose} numbers (default m)")
    p.add_argument("--up", choices=["z", "y"],
                   help=f"the axis that points up in {whose} numbers: y for a +Y-up file (OBJ files often are: "
                        "Blender's OBJ writer by default); default: +Y for glTF, +Z for PLY and OBJ (ScanNet's); "
                        "results are +Z up")


def _cad_set_arguments(p: argparse.ArgumentParser) -> None:
    """The CAD set's three sources, as :func:`_cad_set` reads them."""
    p.add_argument("--cad-dir", help="ShapeNet-layout folder (<catid>/<id>/models/model_normalized.obj): all its models")
    p.add_argument("--cads", nargs="+", help="CAD files chosen by hand (category = folder name unless ShapeNet layout)")
    p.add_argument("--pool", type=int, help="a random pool of N models from --library (the unconstrained setting)")
    p.add_argument("--library", help="ShapeNet-layout library for --pool")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pool (default 0)")
    p.add_argument("--cad-up", default="y", choices=["y", "z"],
                   help="the axis that points up in the CAD files' numbers: y (ShapeNet's, the default) or z (PLY and "
                        "STL from CAD tools often are); models of any size are normalised as ShapeNet's are, and "
                        "their poses are written for the files as they are")


def _method_arguments(p: argparse.ArgumentParser, name: str) -> None:
    if name == "--method":
        p.add_argument("--method", default="scan2cad", choices=["scan2cad", "fpfh"],
                       help="scan2cad (the network, default) or fpfh (the paper's FPFH + RANSAC baseline; needs Open3D)")
    else:
        p.add_argument("--methods", default="scan2cad",
                       help="comma-separated methods run on the same scenes: scan2cad (default), fpfh (the FPFH + "
                            "RANSAC baseline; needs Open3D); several give a side-by-side report")
    p.add_argument("--class-scales", help="fpfh: table of fixed class scales (scan2cad class-scales; default: the "
                                          "dataset's training split in bench, the shipped table in align)")
    p.add_argument("--fpfh", action="append", metavar="NAME=VALUE",
                   help="fpfh: override one of the baseline's settings, e.g. feature_radius=0.3 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scan2cad", description="Align CAD models to RGB-D scans of rooms (Scan2CAD). One subcommand per job; "
                                     "'scan2cad COMMAND --help' explains each.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("evaluate", help="score prediction CSVs with the official Scan2CAD benchmark rules",
                       description="Score <id_scan>.csv prediction files exactly as the official Scan2CAD script does "
                                   "(0.20 m / 20 deg / 20 %%, symmetry of the predicted model, greedy matching in file "
                                   "order, appearance caps). Prints the per-class table, class and instance averages.")
    p.add_argument("--data", required=True, help="dataset folder with full_annotations.json (and cad_appearances.json)")
    p.add_argument("--predictions", required=True, help="folder of <id_scan>.csv files (scans without one are left out)")
    p.add_argument("--json", help="write the scores and per-object errors to this JSON file")
    p.add_argument("--plot", help="write accuracy against each threshold as a PNG (default: beside --json)")
    p.add_argument("--label", default="predictions", help="name of the curve in the plot")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("scene", help="build a Blender scene from a Scan2CAD annotation or result and export it (.glb/.blend/.png)",
                       description="Run the headless batch job of batch.py (needs the bpy module); "
                                   "arguments after 'scene' are those of batch.py, see 'scan2cad scene --help'.",
                       add_help=False)

    p = sub.add_parser("synth", help="generate a synthetic Scan2CAD dataset (CAD library, rooms, simulated scans)",
                       description="Procedural CAD models in ShapeNet layout, furnished rooms, a simulated hand-held "
                                   "RGB-D scan of each fused into an SDF (.vox) and a mesh (_vh_clean_2.ply), Scan2CAD "
                                   "annotations with keypoint pairs, train/val/test splits with disjoint models, and a "
                                   "realism report. The same arguments give the same bytes; rerunning an interrupted "
                                   "run resumes it.")
    p.add_argument("--out", required=True, help="output dataset folder (new, or one this command made)")
    p.add_argument("--scenes", type=int, default=20, help="number of scenes (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--models-per-family", type=int, default=24,
                   help="CAD models drawn per family, split 70/15/15 into train/val/test (default 24)")
    p.add_argument("--frames", type=int, default=200, help="depth frames per scan (default 200)")
    p.add_argument("--kinds", help="comma-separated room kinds (office, meeting, living, bedroom, dining, bathroom; default all "
                        "six), or single: one model alone on a bare floor")
    p.add_argument("--max-objects", type=int, default=30, help="most annotated objects per room (default 30)")
    p.add_argument("--no-vox", action="store_true", help="do not write the fused SDF volumes (.vox)")
    p.add_argument("--scan-style", choices=["sensor", "clean"], default="sensor",
                   help="sensor: a simulated hand-held RGB-D scan fused into an SDF, noisy and with holes, as "
                        "ScanNet's are (default); clean: the scene's own surfaces, as a finished reconstruction "
                        "or a model set on a floor by hand")
    p.add_argument("--workers", type=int, help="parallel processes (default: all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace whatever is in --out")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("keypoints", help="Harris 3D keypoints of a dataset's scans: counts and object coverage",
                       description="Detect Harris 3D keypoints on each scan SDF (the dataset's .vox, or voxelised from "
                                   "its mesh) and report keypoints per scene and the share of annotated objects with at "
                                   "least 4 keypoints on them; --tune tries a grid of detector settings.")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", help="train, val or test (default: every annotated scan)")
    p.add_argument("--scenes", type=int, help="use only the first N scans")
    p.add_argument("--tune", action="store_true", help="try a grid of settings and rank them")
    p.add_argument("--out", help="write the figures to this JSON file")
    p.set_defaults(func=_cmd_keypoints)

    p = sub.add_parser("samples", help="training samples for the correspondence network, in shards",
                       description="Positive (annotated and augmented keypoint pairs) and negative (random scan points, "
                                   "other-class models) samples, 1:2, each a 63^3 scan SDF crop padded to 64^3, a CAD "
                                   "distance field, a heatmap target and a scale; one compressed shard per scan.")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output folder for the shards")
    p.add_argument("--split", default="train", help="train, val or test (default train)")
    p.add_argument("--scenes", type=int, help="use only the first N scans of the split")
    p.add_argument("--augment", type=int, default=4, help="augmented positives per annotated keypoint (default 4)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=int, help="parallel processes (default: all cores)")
    p.set_defaults(func=_cmd_samples)

    p = sub.add_parser("train", help="train the correspondence network on sample shards",
                       description="Train the 3D CNN (heatmap, compatibility, scale) on shards of 'scan2cad samples'. "
                                   "Shows progress, checkpoints, resumes when rerun with the same --out, logs losses and "
                                   "validation figures as CSV and plots them (curves.png).")
    p.add_argument("--data", required=True, nargs="+",
                   help="training samples folder, or several (say, one per CAD library) drawn from together")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, weights.pt)")
    p.add_argument("--val", help="validation samples folder (figures every --validate-every steps)")
    p.add_argument("--config", default="small", choices=["small", "paper"], help="network size (default small)")
    p.add_argument("--steps", type=int, default=3000, help="training steps (default 3000)")
    p.add_argument("--batch", type=int, default=16, help="batch size (default 16)")
    p.add_argument("--positives", type=int,
                   help="positive samples in each batch (default: batches drawn uniformly, about a third positive)")
    p.add_argument("--stretch", type=float, default=0.0,
                   help="augmentation: stretch half the samples' CAD models per axis by up to 1 + STRETCH "
                        "(e.g. 0.25; default 0, none)")
    p.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (default 1e-3)")
    p.add_argument("--optimizer", default="adamw", choices=["adamw", "sgd"],
                   help="adamw (default) or sgd (the paper's, momentum 0.9)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--pretrain-steps", type=int, default=300, help="CAD auto-encoder pre-training steps (0: none)")
    p.add_argument("--freeze-pretrained", type=int, default=0, metavar="N",
                   help="keep the first N of the CAD encoder's 3 blocks as pre-training left them (the paper's "
                        "PT variants: 1 or 3; default 0)")
    p.add_argument("--no-symmetry", action="store_true", help="ablation: targets without symmetric copies")
    p.add_argument("--no-compat", action="store_true",
                   help="ablation: no compatibility loss (eval-correspondences then scores every pair)")
    p.add_argument("--no-scale", action="store_true", help="ablation: no scale loss")
    p.add_argument("--positive-level", type=float, default=0.05,
                   help="heatmap target value above which the BCE weighs a voxel 64 times (default 0.05)")
    p.add_argument("--dice", type=float, default=0.0,
                   help="weight of a soft Dice term (the heatmap's soft F1 at 0.5) added to the heatmap loss "
                        "(default 0: the paper's BCE and NLL alone)")
    p.add_argument("--decoder-only", action="store_true",
                   help="train only the heatmap decoder of the --init weights; the encoders and the compatibility "
                        "and scale heads stay as they are")
    p.add_argument("--compile", action="store_true",
                   help="train through torch.compile: steps about a fifth faster on a CPU after some seconds "
                        "of compiling (needs a C++ compiler; the rounding differs, so the weights do too)")
    p.add_argument("--validate-every", type=int, default=500, help="steps between validations (default 500)")
    p.add_argument("--max-minutes", type=float,
                   help="stop (and save) when this much training time is spent in all; rerun with a larger "
                        "budget to go on")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="torch device to train on (default cpu; cuda for a GPU)")
    p.add_argument("--init", help="start from these trained weights (a second stage: no pre-training, its own "
                                  "learning-rate schedule)")
    _cad_frame_argument(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval-correspondences", help="heatmap F1, compatibility AP and scale error (paper Table 1)",
                       description="Evaluate network weights (default: the shipped ones) on validation samples built "
                                   "from a dataset's split (cached beside it) or given as a samples folder.")
    p.add_argument("--data", help="dataset folder (its validation samples are built once and cached)")
    p.add_argument("--samples", help="a samples folder instead of --data")
    p.add_argument("--split", default="val", help="split of --data to evaluate on (default val)")
    p.add_argument("--weights", help="weights file (default: model/weights/ shipped ones)")
    p.add_argument("--limit", type=int, help="evaluate only the first N samples")
    p.add_argument("--json", help="write the figures (and the PR curve) to this JSON file")
    _cad_frame_argument(p)
    p.set_defaults(func=_cmd_eval_correspondences)

    p = sub.add_parser("align", help="align CAD models to a scan: posed models as JSON, CSV, .glb and a picture",
                       description="Voxelise the scan, detect Harris keypoints, predict correspondences with the network, "
                                   "solve 9-DoF poses and prune them against the scan's observed space. The CAD set is a "
                                   "ShapeNet-layout folder, files chosen by hand, or a random pool from a library.")
    p.add_argument("--scan", required=True, help="scan mesh (.ply/.obj/.glb; metres and +Z up unless --units and --up "
                                                 "say otherwise) or release volume (.vox)")
    _cad_set_arguments(p)
    p.add_argument("--out", required=True, help="result JSON (poses, scores, timings)")
    p.add_argument("--csv", help="also write the alignments as a Scan2CAD benchmark CSV")
    p.add_argument("--glb", help="also write the clean scene as .glb (needs the bpy module)")
    p.add_argument("--with-scan", action="store_true", help="include the scan mesh in the .glb")
    p.add_argument("--png", help="also render a preview picture (needs the bpy module)")
    _scan_reading_arguments(p, "the scan mesh's")
    p.add_argument("--id", help="scan id written in the result (default: from the file name)")
    _acceptance_arguments(p)
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu; cuda where torch sees a GPU)")
    _method_arguments(p, "--method")
    p.set_defaults(func=_cmd_align)

    p = sub.add_parser("bench", help="run the pipeline on a dataset's scenes and score it with the official rules",
                       description="Align every scene (of --split) with its own CAD set (cad_appearances) or a random "
                                   "pool, write official CSVs to OUT/predictions/, score them, and write a report: "
                                   "per-class table, class and instance averages, time per scene and stage, peak memory, "
                                   "plots (report.json, report.md, thresholds.png, stages.png).")
    p.add_argument("--data", required=True, help="dataset folder (full_annotations.json, scans/, shapenet/)")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--split", help="train, val or test (DATA/splits/NAME.txt), or a list file of scan ids such as "
                                   "ScanNet's scannetv2_val.txt (default: every annotated scene)")
    p.add_argument("--scans", help="ScanNet-layout scans folder (default DATA/scans)")
    p.add_argument("--shapenet", help="ShapeNet-layout CAD library (default DATA/shapenet)")
    p.add_argument("--scenes", type=int, help="only the first K scenes")
    p.add_argument("--pool", type=int,
                   help="a pool of N models per scene: its own models and random others from the library")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pools (default 0)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--oracle", action="store_true",
                   help="use ground-truth correspondences instead of the network (measures alignment and pruning alone)")
    p.add_argument("--candidates", metavar="DIR",
                   help="also write every candidate pruning ranked, per scene DIR/ID.csv and its ranker features "
                        "DIR/ID.npy (what scan2cad train-ranker learns from)")
    _acceptance_arguments(p)
    _method_arguments(p, "--methods")
    p.add_argument("--gallery", type=int, default=3, help="with several methods: scenes in the gallery (default 3)")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("batch", help="convert many scans: each to its result JSON, benchmark CSV and .glb (here or on Ray)",
                       description="Every scan of --scans (a folder, searched recursively, or a list file) aligned with "
                                   "the CAD set, each to OUT/NAME.json, OUT/NAME.csv and OUT/NAME.glb, with OUT/summary.csv. "
                                   "Outputs are written atomically; a rerun skips finished scans; a failed scan is "
                                   "recorded and the rest go on. With --ray the scans run as Ray actors (the network "
                                   "loaded once per worker, the CAD distance fields shared through the object store).")
    p.add_argument("--scans", required=True, help="folder of scans (.ply/.obj/.glb/.vox) or a file listing them")
    _cad_set_arguments(p)
    p.add_argument("--out", required=True, help="output folder")
    _scan_reading_arguments(p, "all the scan meshes'")
    p.add_argument("--ray", metavar="local|auto|ADDRESS",
                   help="run on Ray: local (a Ray instance on this machine), auto (this machine's cluster), or a "
                        "cluster address (HOST:6379, ray://HOST:10001); default: without Ray, on this machine")
    p.add_argument("--workers", type=int, help="workers (default: 1 here; with --ray one per CPU of the cluster, "
                                               "each worker's CPUs = cluster CPUs / workers)")
    p.add_argument("--worker-memory-gb", type=float, default=3.0,
                   help="memory each Ray worker declares (default 3; docs/BENCHMARKS.md has what a scan needs)")
    p.add_argument("--retries", type=int, default=2, help="Ray: restarts of a lost worker and retries of its scan")
    p.add_argument("--glb", default="auto", choices=["auto", "blender", "trimesh"],
                   help="the .glb writer: Blender's exporter (the bpy module), trimesh's, or auto (Blender if present)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    _acceptance_arguments(p)
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("train-ranker", help="fit pruning's learned candidate ranker to candidates of benchmark runs",
                       description="Gradient-boosted trees (scikit-learn) on the candidates that scan2cad bench "
                                   "--candidates wrote, labelled right or wrong by the benchmark's thresholds against "
                                   "their dataset's annotations; written as JSON for --prune ranker=FILE "
                                   "(core/candidate_ranker.json is the shipped one).")
    p.add_argument("--set", nargs=2, action="append", required=True, metavar=("DATA", "CANDIDATES"),
                   help="a dataset folder and the candidates folder of a bench run on it (repeatable)")
    p.add_argument("--out", required=True, help="the ranker (JSON)")
    p.add_argument("--max-depth", type=int, default=3, help="depth of each tree (default 3)")
    p.add_argument("--iterations", type=int, default=200, help="trees (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.set_defaults(func=_cmd_train_ranker)

    p = sub.add_parser("class-scales", help="class average scales of a dataset's scans (the FPFH baseline's fixed scales)",
                       description="The mean per-axis scale of the annotated models of each benchmark class over a "
                                   "split, as the JSON table --class-scales takes.")
    p.add_argument("--data", required=True, help="dataset folder (full_annotations.json)")
    p.add_argument("--split", default="train", help="split to average over (default train)")
    p.add_argument("--out", required=True, help="the table (JSON)")
    p.set_defaults(func=_cmd_class_scales)

    p = sub.add_parser("bench-stages", help="benchmark voxelisation, CAD distance fields and keypoints",
                       description="Time and peak memory of voxelising a simulated 10 m x 10 m x 3 m scan mesh, of "
                                   "32^3 CAD distance fields, and of Harris keypoints; writes stages.json and stages.md.")
    p.add_argument("--out", required=True, help="report folder (the generated scan is kept there and reused)")
    p.add_argument("--repeats", type=int, default=3, help="voxelisation runs (default 3)")
    p.add_argument("--cad-models", type=int, default=100, help="CAD models to voxelise (default 100)")
    p.set_defaults(func=_cmd_bench_stages)

    p = sub.add_parser("extension", help="build the installable Blender extension zip",
                       description="Write dist/scan2cad-<version>.zip, installable with Blender's "
                                   "'Install from Disk' or 'blender --command extension install-file'.")
    p.add_argument("--out", default="dist", help="output folder (default dist/)")
    p.add_argument("--platform", action="append", choices=("linux-x64", "windows-x64", "macos-arm64"),
                   help="build a zip for this platform with the wheels of every dependency Blender lacks "
                        "(torch, scipy, trimesh, embreex, cma, at the versions installed here); repeatable. "
                        "Without it: the add-on alone, for a Blender whose Python has them already")
    p.add_argument("--wheels", help="take the wheels from this folder (one subfolder per platform with --platform) "
                                    "instead of fetching them with pip")
    p.add_argument("--wheel-cache", default="build/wheels", help="where fetched wheels go (default build/wheels)")
    p.set_defaults(func=_cmd_extension)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .core.errors import FormatError

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["scene"]:  # batch.py's own parser takes the rest, --help included
        from .blender.batch import main as batch_main

        return batch_main(argv[1:], prog="scan2cad scene")
    args = build_parser().parse_args(argv)
    args.argv = list(argv)  # as given, for commands that pass their arguments on
    try:
        return int(args.func(args) or 0)
    except (FormatError, FileNotFoundError, KeyError, ValueError) as e:
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
