"""The ``scan2cad`` command line: one subcommand per job (``scan2cad --help``)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_evaluate(args) -> int:
    from .core.datasets import Dataset
    from .core.evaluate import compute_errors, evaluate, format_table, read_prediction_dir, threshold_sweep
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
                             max_objects=args.max_objects, write_vox=not args.no_vox)
    out = make_dataset(args.out, settings, workers=args.workers, overwrite=args.overwrite)
    print(f"wrote {args.scenes} scenes to {out} (realism report: {out / 'realism.md'})")
    return 0


def _cmd_extension(args) -> int:
    from .blender.extension import build_extension

    wheels = sorted(Path(args.wheels).glob("*.whl")) if args.wheels else []
    path = build_extension(Path(__file__).resolve().parent, Path(args.out), wheels)
    print(f"wrote {path}")
    return 0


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
    p.add_argument("--kinds", help="comma-separated room kinds (office, meeting, living, bedroom, dining, bathroom)")
    p.add_argument("--max-objects", type=int, default=30, help="most annotated objects per room (default 30)")
    p.add_argument("--no-vox", action="store_true", help="do not write the fused SDF volumes (.vox)")
    p.add_argument("--workers", type=int, help="parallel processes (default: all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace whatever is in --out")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("extension", help="build the installable Blender extension zip",
                       description="Write dist/scan2cad-<version>.zip, installable with Blender's "
                                   "'Install from Disk' or 'blender --command extension install-file'.")
    p.add_argument("--out", default="dist", help="output folder (default dist/)")
    p.add_argument("--wheels", help="folder of pure-Python wheels to bundle (Blender installs them offline)")
    p.set_defaults(func=_cmd_extension)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .core.errors import FormatError

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["scene"]:  # batch.py's own parser takes the rest, --help included
        from .blender.batch import main as batch_main

        return batch_main(argv[1:], prog="scan2cad scene")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FormatError, FileNotFoundError, KeyError, ValueError) as e:
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
