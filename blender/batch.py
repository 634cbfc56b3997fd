"""The headless batch jobs behind ``batch.py``:
- conversion: every scan of a folder aligned with a CAD set (``--scans DIR --cad-dir DIR
  --out DIR``), each scan ``X`` to ``OUT/X.glb``, ``OUT/X.png``, ``OUT/X.json`` and a line of
  ``OUT/summary.csv``; a scan that fails is reported and the others still done;
- a scene from a Scan2CAD annotation (or an alignment result JSON), written out as .glb, a
  preview .png and optionally a .blend (``--data DIR --scan ID``).

Runs inside Blender (``blender -b --python-exit-code 1 --python batch.py -- ARGS``) or with
the bpy module (``python batch.py ARGS``); timers do not fire in either, so everything is
called directly. Exits 0 on success, 2 with a one-line message on bad input.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def build_parser(prog: str = "batch.py") -> argparse.ArgumentParser:
    from ..core.meshes import CAD_UP_AXES, UNITS, UP_AXES

    p = argparse.ArgumentParser(
        prog=prog,
        description="Align the CAD models of --cad-dir to every scan of --scans and write each as .glb, .png and "
                    "result JSON with a summary.csv (conversion); or build the scene of one annotated scan (--data, "
                    "--scan), or of an alignment result JSON (--result), and export it.")
    p.add_argument("--scans", help="conversion: a folder of scan meshes (.ply/.obj/.glb, searched recursively); "
                                   "with --data: the ScanNet-layout scans folder (default DATA/scans)")
    p.add_argument("--cad-dir", help="conversion: the CAD models (ShapeNet layout, or files grouped by subfolder)")
    p.add_argument("--cad-up", default="y", choices=CAD_UP_AXES,
                   help="conversion: the axis that points up in the CAD files' numbers (default y, ShapeNet's)")
    p.add_argument("--out", help="conversion: output folder")
    p.add_argument("--weights", help="conversion: network weights (default: the shipped ones)")
    p.add_argument("--units", default="m", choices=list(UNITS),
                   help="conversion: what the scan meshes' numbers are in (default m)")
    p.add_argument("--up", choices=UP_AXES, help="conversion: the axis that points up in the scan meshes' numbers "
                                                 "(default: +Y for glTF, +Z for PLY and OBJ)")
    p.add_argument("--data", help="Scan2CAD dataset folder (full_annotations.json, scans/, shapenet/)")
    p.add_argument("--scan", help="scan id, e.g. scene0470_00")
    p.add_argument("--result", help="alignment result JSON to place instead of the annotation")
    p.add_argument("--shapenet", help="ShapeNet-layout CAD library (default DATA/shapenet)")
    p.add_argument("--glb", help="write the clean scene to this .glb")
    p.add_argument("--with-scan", action="store_true", help="include the scan mesh in the .glb")
    p.add_argument("--png", help="render a preview picture to this .png")
    p.add_argument("--blend", help="save the scene to this .blend")
    p.add_argument("--size", default="960x720", help="preview size WIDTHxHEIGHT (default 960x720)")
    return p


def _script_args(argv: list[str] | None) -> list[str]:
    if argv is not None:
        return argv
    # Inside Blender the script's own arguments follow "--".
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def run(args) -> dict:
    import bpy

    from ..core.datasets import Dataset
    from ..core.results import read_result_json
    from . import scene

    started = time.perf_counter()
    width, height = (int(v) for v in args.size.lower().split("x"))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if args.result:
        dataset = Dataset(args.data, scans=args.scans, shapenet=args.shapenet)
        result = read_result_json(args.result)
        with scene.scene_transaction():
            scene.import_scan(dataset.scan_mesh_path(args.scan), args.scan)
            placed = scene.place_alignments(result.alignments, dataset.library())
    else:
        created = scene.import_annotation(args.data, args.scan, with_scan=True, shapenet=args.shapenet, scans=args.scans)
        placed = [o for o in created if scene.PROP_KEY in o]
    outputs = {}
    if args.glb:
        outputs["glb"] = str(scene.export_glb(args.glb, with_scan=args.with_scan))
    if args.png:
        outputs["png"] = str(scene.render_preview(args.png, width, height))
    if args.blend:
        Path(args.blend).parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.blend).resolve()), check_existing=False)
        outputs["blend"] = args.blend
    return {"objects": len(placed), "outputs": outputs, "seconds": time.perf_counter() - started}


def write_result_scene(result, scan_mesh: str | Path | None, glb: str | Path | None = None,
                       png: str | Path | None = None, with_scan: bool = False, size: tuple[int, int] = (960, 720),
                       library=None, scan_units: str = "m", scan_up: str | None = None) -> dict:
    """A fresh scene of the scan and the result's placed models, written to .glb and/or .png
    (``scan_units`` and ``scan_up``: how the scan mesh's numbers are to be read, as the
    alignment read them)."""
    import bpy

    from . import scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    with scene.scene_transaction():
        if scan_mesh is not None and Path(scan_mesh).suffix.lower() in (".ply", ".obj", ".glb", ".gltf"):
            scene.import_scan(scan_mesh, result.id_scan or Path(scan_mesh).stem, scan_units, up=scan_up)
        scene.place_alignments(result.alignments, library)
    outputs = {}
    if glb and result.alignments:
        outputs["glb"] = str(scene.export_glb(glb, with_scan=with_scan))
    if png:
        outputs["png"] = str(scene.render_preview(png, *size))
    return outputs


SUMMARY_COLUMNS = ["scan", "objects", "seconds", "status", "warnings"]


def scan_files(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such scans folder")
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in (".ply", ".obj", ".glb", ".gltf"))


def convert_folder(args) -> int:
    """Every scan of ``args.scans`` to its files; 0 when all succeeded, 1 when any failed."""
    import csv

    from ..core.fileio import atomic_output
    from ..core.meshes import load_scan_mesh
    from ..core.results import write_result_json
    from ..model.inference import Predictor
    from .align import AlignInputs, AlignJob, cads_from_folder

    scans = scan_files(args.scans)
    if not scans:
        raise FileNotFoundError(f"{args.scans}: no scan meshes (.ply, .obj, .glb) in it")
    cads = cads_from_folder(args.cad_dir, args.cad_up)
    predictor = Predictor(weights=args.weights)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = (int(v) for v in args.size.lower().split("x"))
    rows, failed = [], 0
    for i, path in enumerate(scans, 1):
        name = path.stem.replace("_vh_clean_2", "")
        started = time.perf_counter()
        try:
            job = AlignJob(AlignInputs(name, load_scan_mesh(path, args.units, up=args.up), cads), predictor)
            result = job.run()
            write_result_json(out / f"{name}.json", result)
            write_result_scene(result, path, out / f"{name}.glb", out / f"{name}.png", args.with_scan, (width, height),
                               scan_units=args.units, scan_up=args.up)
            warnings = "" if result.alignments else "no model placed"
            rows.append([name, len(result.alignments), f"{time.perf_counter() - started:.1f}", "ok", warnings])
        except Exception as e:  # one bad scan must not stop the others; it is reported and counted
            failed += 1
            rows.append([name, 0, f"{time.perf_counter() - started:.1f}", "failed", f"{type(e).__name__}: {e}"])
        print(f"[{i}/{len(scans)}] {name}: {rows[-1][3]}, {rows[-1][1]} models, {rows[-1][2]} s"
              + (f" ({rows[-1][4]})" if rows[-1][4] else ""), flush=True)
    with atomic_output(out / "summary.csv") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(SUMMARY_COLUMNS)
        writer.writerows(rows)
    print(f"{len(scans) - failed} of {len(scans)} scans converted; summary: {out / 'summary.csv'}")
    return 1 if failed else 0


def main(argv: list[str] | None = None, prog: str = "batch.py") -> int:
    from ..core.errors import FormatError

    parser = build_parser(prog)
    args = parser.parse_args(_script_args(argv))
    conversion = args.data is None and (args.scans is not None or args.cad_dir is not None)
    if conversion and not (args.cad_dir and args.out):
        parser.error("converting a folder of scans needs --scans, --cad-dir and --out")
    if not conversion and not (args.data and args.scan):
        parser.error("give --scans, --cad-dir and --out (conversion), or --data and --scan (an annotated scene)")
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("error: batch.py needs Blender: run it with 'blender -b --python batch.py -- ARGS', "
              "or install the bpy module (pip install bpy==5.0.1)", file=sys.stderr)
        return 2
    try:
        if conversion:
            return convert_folder(args)
        summary = run(args)
    except (FormatError, FileNotFoundError, KeyError, ValueError) as e:
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {message}", file=sys.stderr)
        return 2
    print(f"{args.scan}: placed {summary['objects']} CAD models in {summary['seconds']:.1f} s")
    for kind, path in summary["outputs"].items():
        print(f"  wrote {kind}: {path}")
    return 0
