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


def _cmd_make_demo_data(args) -> int:
    from .synth.demo import make_demo_dataset

    out = make_demo_dataset(args.out, seed=args.seed)
    print(f"wrote the demo dataset to {out}")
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

    p = sub.add_parser("make-demo-data", help="regenerate the embedded demo dataset",
                       description="Write the small demo dataset (a furnished room scan, simple CAD models in ShapeNet "
                                   "layout, Scan2CAD annotations). The committed demo/ folder was made with "
                                   "'scan2cad make-demo-data --out demo --seed 0'.")
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.set_defaults(func=_cmd_make_demo_data)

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
