"""Alignment results: the benchmark CSV and the project's own result JSON.

Benchmark CSV (one file per scan, ``<id_scan>.csv``, best alignment first, no header)::

    catid_cad,id_cad,tx,ty,tz,qw,qx,qy,qz,sx,sy,sz

in scan coordinates, with the translation in the official convention: the official
script poses each ground truth as ``M_cad @ T(-center)``, so a raw-frame pose
(t, R, s) is written as ``t - R @ (s * center)``; R and s are unchanged.

Result JSON (``scan2cad.alignments``, version 1) keeps raw-frame poses and everything a
later step needs::

    {"format": "scan2cad.alignments", "version": 1, "id_scan": str, "scan_path": str,
     "info": {...free-form: settings, timings...},
     "alignments": [{"catid_cad": str, "id_cad": str, "category": str, "sym": "__SYM_*",
                     "pose": {"translation": [3], "rotation": [wxyz], "scale": [3]},   # CAD file as stored -> scan
                     "matrix": [[4x4]],           # the same pose, for convenience
                     "center": [3], "bbox": [3],  # AABB centre / half extents of the raw CAD
                     "cad_path": str, "scores": {"confidence": f, "compatibility": f,
                                                 "observed_share": f, "energy": f, ...}}]}
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .annotations import parse_trs
from .categories import category_name
from .errors import FormatError, float_vector, positive_vector, require, unit_quaternion
from .fileio import atomic_output, load_json, write_json
from .geometry import SYM_NONE, SYMMETRY_ORDERS, Pose

RESULT_FORMAT = "scan2cad.alignments"
RESULT_VERSION = 1
CSV_COLUMNS = ["catid_cad", "id_cad", "tx", "ty", "tz", "qw", "qx", "qy", "qz", "sx", "sy", "sz"]


@dataclass
class Alignment:
    """One placed CAD model: ``pose`` maps its raw CAD frame into scan coordinates."""

    catid: str
    id_cad: str
    pose: Pose
    center: np.ndarray
    bbox: np.ndarray
    sym: str = SYM_NONE
    scores: dict[str, float] = field(default_factory=dict)
    cad_path: str = ""

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"

    def benchmark_pose(self) -> Pose:
        """The pose as the benchmark CSV must hold it (box centre at the origin)."""
        p = self.pose
        return Pose(p.t - p.R @ (p.s * np.asarray(self.center, dtype=np.float64)), p.q, p.s)


@dataclass
class PredictionRow:
    """One row of a benchmark CSV; ``pose`` is in the benchmark's centre convention."""

    catid: str
    id_cad: str
    pose: Pose

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"


@dataclass
class AlignmentResult:
    """Alignments in scan coordinates: metres, +Z up. ``file_to_scan`` maps the scan file's own
    numbers (a mesh in centimetres, or +Y up) into them, so its inverse takes a pose back; the
    identity for a scan given as a grid or a ``.vox``, and for a Blender scene's export."""

    id_scan: str
    alignments: list[Alignment]
    scan_path: str = ""
    info: dict = field(default_factory=dict)
    file_to_scan: np.ndarray = field(default_factory=lambda: np.eye(4))
    # Every candidate pruning ranked and its ranker features (only when asked: align_scene's keep_candidates).
    candidates: list[Alignment] = field(default_factory=list)
    candidate_features: np.ndarray | None = None


# --------------------------------------------------------------------------- CSV
def write_predictions_csv(path: str | Path, alignments: list[Alignment]) -> None:
    """Write alignments, in the given (best-first) order, as a benchmark CSV."""
    with atomic_output(path) as f:
        writer = csv.writer(f, lineterminator="\n")
        for a in alignments:
            p = a.benchmark_pose()
            writer.writerow([a.catid, a.id_cad, *map(repr, p.t.tolist()), *map(repr, p.q.tolist()), *map(repr, p.s.tolist())])


def read_predictions_csv(path: str | Path) -> list[PredictionRow]:
    """Read a benchmark CSV (a header row is skipped). Raises FormatError naming row and column."""
    path = Path(path)
    rows: list[PredictionRow] = []
    with open(path, newline="", encoding="utf-8") as f:
        for lineno, raw in enumerate(csv.reader(f), start=1):
            if not raw or all(not c.strip() for c in raw):
                continue
            if lineno == 1 and raw[0].strip() == "catid_cad":
                continue
            if len(raw) != 12:
                raise FormatError(path, f"row {lineno}", f"expected 12 columns ({','.join(CSV_COLUMNS)}), got {len(raw)}")
            try:
                values = [float(c) for c in raw[2:]]
            except ValueError:
                bad = next(i for i, c in enumerate(raw[2:]) if not _is_float(c))
                raise FormatError(path, f"row {lineno} {CSV_COLUMNS[2 + bad]}", f"not a number: {raw[2 + bad]!r}") from None
            field_name = f"row {lineno}"
            t = float_vector(values[0:3], 3, path, f"{field_name} t")
            q = unit_quaternion(values[3:7], path, f"{field_name} q")
            s = positive_vector(values[7:10], 3, path, f"{field_name} s")
            rows.append(PredictionRow(raw[0].strip(), raw[1].strip(), Pose(t, q, s)))
    return rows


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


# --------------------------------------------------------------------------- JSON
def alignment_to_json(a: Alignment) -> dict:
    return {
        "catid_cad": a.catid, "id_cad": a.id_cad, "category": category_name(a.catid), "sym": a.sym,
        "pose": a.pose.as_dict(), "matrix": a.pose.matrix().tolist(),
        "center": np.asarray(a.center, dtype=float).tolist(), "bbox": np.asarray(a.bbox, dtype=float).tolist(),
        "cad_path": a.cad_path, "scores": {k: float(v) for k, v in a.scores.items()},
    }


def write_result_json(path: str | Path, result: AlignmentResult) -> None:
    write_json(path, {
        "format": RESULT_FORMAT, "version": RESULT_VERSION, "id_scan": result.id_scan,
        "scan_path": result.scan_path, "info": result.info,
        "scan_frame": {"units": "m", "up": "+z",
                       "file_to_scan": np.asarray(result.file_to_scan, dtype=float).tolist()},
        "alignments": [alignment_to_json(a) for a in result.alignments],
    }, indent=1)


def read_result_json(path: str | Path) -> AlignmentResult:
    path = Path(path)
    data = load_json(path)
    if require(data, "format", path, "") != RESULT_FORMAT:
        raise FormatError(path, "format", f"expected {RESULT_FORMAT!r}, got {data['format']!r}")
    if require(data, "version", path, "") != RESULT_VERSION:
        raise FormatError(path, "version", f"unsupported version {data['version']!r} (this reader knows {RESULT_VERSION})")
    items = require(data, "alignments", path, "")
    if not isinstance(items, list):
        raise FormatError(path, "alignments", "expected a list")
    alignments = []
    for i, item in enumerate(items):
        where = f"alignments[{i}]"
        sym = item.get("sym", SYM_NONE) if isinstance(item, dict) else SYM_NONE
        if sym not in SYMMETRY_ORDERS:
            raise FormatError(path, f"{where}.sym", f"unknown symmetry {sym!r}")
        scores = item.get("scores", {})
        if not isinstance(scores, dict):
            raise FormatError(path, f"{where}.scores", "expected an object")
        alignments.append(Alignment(
            catid=str(require(item, "catid_cad", path, where)), id_cad=str(require(item, "id_cad", path, where)),
            pose=parse_trs(require(item, "pose", path, where), path, f"{where}.pose"),
            center=np.asarray(float_vector(require(item, "center", path, where), 3, path, f"{where}.center")),
            bbox=np.asarray(float_vector(require(item, "bbox", path, where), 3, path, f"{where}.bbox")),
            sym=sym, scores={k: float(v) for k, v in scores.items()}, cad_path=str(item.get("cad_path", "")),
        ))
    frame = data.get("scan_frame", {})       # results written before it was recorded: the file's own frame
    if not isinstance(frame, dict):
        raise FormatError(path, "scan_frame", "expected an object")
    try:
        file_to_scan = np.asarray(frame.get("file_to_scan", np.eye(4).tolist()), dtype=float)
    except (TypeError, ValueError):
        file_to_scan = None
    if file_to_scan is None or file_to_scan.shape != (4, 4) or not np.all(np.isfinite(file_to_scan)):
        raise FormatError(path, "scan_frame.file_to_scan", "expected a 4x4 matrix of numbers")
    return AlignmentResult(id_scan=str(require(data, "id_scan", path, "")), alignments=alignments,
                           scan_path=str(data.get("scan_path", "")), info=data.get("info", {}), file_to_scan=file_to_scan)
