"""One worker of a batch: the network loaded once, the CAD set given once, then scan after scan.

The same class runs in this process, in a local worker process, and as a Ray actor, so the
three paths give the same results.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from ..core.fileio import atomic_output
from ..core.pipeline import CadModel, PipelineSettings, align_scene
from ..core.results import write_predictions_csv, write_result_json
from .scans import ScanTask, output_paths

# A test-only switch: "NAME:MARKER" makes the worker converting scan NAME die abruptly in the
# middle of it (after its CSV, before its result JSON), once: the marker file records that it
# happened. The tests use it to show a killed worker loses nothing.
FAULT_ENV = "SCAN2CAD_TEST_KILL_WORKER"


class Converter:
    def __init__(self, cads: list[CadModel], weights: str | None = None, settings: PipelineSettings | None = None,
                 threads: int | None = None, glb: str = "auto"):
        import torch

        from ..model.inference import Predictor

        if threads:
            torch.set_num_threads(threads)
        self.cads = cads
        self.settings = settings or PipelineSettings()
        self.predictor = Predictor(weights=weights)
        self.glb = glb_writer(glb)

    def convert(self, task: ScanTask, out: str) -> dict:
        """Align one scan and write its outputs; a scan that cannot be converted (a corrupt
        file, a scan with nothing in it) is reported in the row, not raised."""
        started = time.perf_counter()
        paths = output_paths(out, task.name)
        try:
            result = align_scene(task.path, self.cads, self.predictor, self.settings, id_scan=task.name)
            write_predictions_csv(paths["csv"], result.alignments)
            _maybe_die(task.name)
            if result.alignments:
                self.glb(result, task.path, paths["glb"])
            result.info["batch_seconds"] = time.perf_counter() - started
            write_result_json(paths["json"], result)  # last: its presence marks the scan done
        except Exception as e:  # one bad scan must not stop the batch
            return {"scan": task.name, "objects": 0, "seconds": round(time.perf_counter() - started, 1),
                    "status": "failed", "error": f"{type(e).__name__}: {e}", "pid": os.getpid()}
        return {"scan": task.name, "objects": len(result.alignments), "seconds": round(time.perf_counter() - started, 1),
                "status": "ok", "error": "", "pid": os.getpid()}


def glb_writer(kind: str = "auto"):
    """``blender`` (the bpy module: Blender's own glTF exporter), ``trimesh`` (no Blender), or
    ``auto``: Blender where the bpy module is installed."""
    if kind == "auto":
        try:
            import bpy  # noqa: F401
            kind = "blender"
        except ImportError:
            kind = "trimesh"
    if kind == "blender":
        return _blender_glb
    if kind == "trimesh":
        return _trimesh_glb
    raise ValueError(f"unknown glb writer {kind!r} (auto, blender or trimesh)")


def _trimesh_glb(result, scan_path: str, path: Path) -> None:
    from ..core.scene_glb import write_alignments_glb

    write_alignments_glb(path, result.alignments)


def _blender_glb(result, scan_path: str, path: Path) -> None:
    from ..blender.batch import write_result_scene

    # Blender writes the file itself: into a temporary name beside it, renamed when complete.
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.glb")
    try:
        write_result_scene(result, None, tmp)
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _maybe_die(name: str) -> None:
    switch = os.environ.get(FAULT_ENV, "")
    target, _, marker = switch.partition(":")
    if target == name and marker and not Path(marker).exists():
        with atomic_output(marker) as f:
            f.write(f"killed pid {os.getpid()} converting {name}\n")
        os._exit(70)
