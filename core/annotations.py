"""Scan2CAD annotation files: ``full_annotations.json`` and ``cad_appearances.json``.

Schema of ``full_annotations.json`` (a list, one entry per scan)::

    {"id_scan": str, "id_alignment": str (optional), "n_aligned_models": int (optional),
     "trs": TRS,                                  # scan frame -> annotation world frame
     "aligned_models": [
        {"catid_cad": str (8 digits), "id_cad": str, "sym": "__SYM_*",
         "trs": TRS,                              # raw CAD frame -> world frame
         "center": [3], "bbox": [3],              # AABB centre / half extents, CAD units
         "keypoints_scan": {"n_keypoints": N, "position": [3N]},   # world frame
         "keypoints_cad":  {"n_keypoints": N, "position": [3N]}}]} # world frame

    TRS = {"translation": [3], "rotation": [qw, qx, qy, qz] (unit), "scale": [3] (> 0)}

``cad_appearances.json`` is ``{id_scan: {"<catid>_<id_cad>": count}}``; it is derived
from the annotations when a dataset lacks it.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .fileio import load_json, write_json
from .errors import FormatError, float_vector, positive_vector, require, unit_quaternion
from .geometry import SYMMETRY_ORDERS, Pose, translation_matrix


@dataclass
class AnnotatedModel:
    """One annotated CAD model of a scan; ``pose_world`` maps raw CAD to the world frame."""

    catid: str
    id_cad: str
    sym: str
    pose_world: Pose
    center: np.ndarray
    bbox: np.ndarray
    keypoints_scan: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    keypoints_cad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"


@dataclass
class ScanAnnotation:
    """All annotated models of one scan; ``pose_world`` maps the scan to the world frame."""

    id_scan: str
    pose_world: Pose
    models: list[AnnotatedModel]
    id_alignment: str = ""

    def cad_to_scan(self, model: AnnotatedModel) -> np.ndarray:
        """4x4 pose of a model's raw CAD frame in scan coordinates, ``inv(M_scan) @ M_cad``."""
        return np.linalg.inv(self.pose_world.matrix()) @ model.pose_world.matrix()

    def benchmark_pose(self, model: AnnotatedModel) -> Pose:
        """The ground-truth pose as the official script builds it: the CAD box centre
        moved to the origin first, ``inv(M_scan) @ M_cad @ T(-center)``."""
        return Pose.from_matrix(self.cad_to_scan(model) @ translation_matrix(-model.center))

    def keypoints_in_scan(self, model: AnnotatedModel) -> tuple[np.ndarray, np.ndarray]:
        """(scan keypoints, CAD keypoints) of a model, both in scan coordinates."""
        to_scan = np.linalg.inv(self.pose_world.matrix())
        pts = [k @ to_scan[:3, :3].T + to_scan[:3, 3] for k in (model.keypoints_scan, model.keypoints_cad)]
        return pts[0], pts[1]

    def appearances(self) -> dict[str, int]:
        return dict(Counter(m.key for m in self.models))


# --------------------------------------------------------------------------- parsing
def parse_trs(value, path, field_name: str) -> Pose:
    t = float_vector(require(value, "translation", path, field_name), 3, path, f"{field_name}.translation")
    q = unit_quaternion(require(value, "rotation", path, field_name), path, f"{field_name}.rotation")
    s = positive_vector(require(value, "scale", path, field_name), 3, path, f"{field_name}.scale")
    return Pose(t, q, s)


def _keypoints(value, path, field_name: str) -> np.ndarray:
    n = require(value, "n_keypoints", path, field_name)
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise FormatError(path, f"{field_name}.n_keypoints", f"expected a non-negative integer, got {n!r}")
    pos = float_vector(require(value, "position", path, field_name), 3 * n, path, f"{field_name}.position")
    return np.asarray(pos, dtype=np.float64).reshape(n, 3)


def _catid(value, path, field_name: str) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        value = f"{value:08d}"  # a synset read as a number lost its leading zero
    if not isinstance(value, str) or not value:
        raise FormatError(path, field_name, f"expected a synset string, got {value!r}")
    return value


def _parse_model(entry, path, field_name: str) -> AnnotatedModel:
    catid = _catid(require(entry, "catid_cad", path, field_name), path, f"{field_name}.catid_cad")
    id_cad = require(entry, "id_cad", path, field_name)
    if not isinstance(id_cad, str) or not id_cad:
        raise FormatError(path, f"{field_name}.id_cad", f"expected a model id string, got {id_cad!r}")
    sym = entry.get("sym", "__SYM_NONE")
    if sym not in SYMMETRY_ORDERS:
        raise FormatError(path, f"{field_name}.sym", f"unknown symmetry {sym!r}")
    model = AnnotatedModel(
        catid=catid, id_cad=id_cad, sym=sym,
        pose_world=parse_trs(require(entry, "trs", path, field_name), path, f"{field_name}.trs"),
        center=np.asarray(float_vector(require(entry, "center", path, field_name), 3, path, f"{field_name}.center")),
        bbox=np.asarray(float_vector(require(entry, "bbox", path, field_name), 3, path, f"{field_name}.bbox")),
    )
    if "keypoints_scan" in entry or "keypoints_cad" in entry:
        model.keypoints_scan = _keypoints(require(entry, "keypoints_scan", path, field_name), path, f"{field_name}.keypoints_scan")
        model.keypoints_cad = _keypoints(require(entry, "keypoints_cad", path, field_name), path, f"{field_name}.keypoints_cad")
        if len(model.keypoints_scan) != len(model.keypoints_cad):
            raise FormatError(path, f"{field_name}.keypoints_cad",
                              f"{len(model.keypoints_cad)} keypoints, but keypoints_scan has {len(model.keypoints_scan)}")
    return model


def parse_annotations(data, path=None) -> list[ScanAnnotation]:
    if not isinstance(data, list):
        raise FormatError(path, "", f"expected a list of scans, got {type(data).__name__}")
    scans, seen = [], set()
    for i, entry in enumerate(data):
        where = f"[{i}]"
        id_scan = require(entry, "id_scan", path, where)
        if not isinstance(id_scan, str) or not id_scan:
            raise FormatError(path, f"{where}.id_scan", f"expected a scan id string, got {id_scan!r}")
        if id_scan in seen:
            raise FormatError(path, f"{where}.id_scan", f"scan {id_scan!r} appears twice")
        seen.add(id_scan)
        where = f"[{i}] ({id_scan})"
        models_raw = require(entry, "aligned_models", path, where)
        if not isinstance(models_raw, list):
            raise FormatError(path, f"{where}.aligned_models", "expected a list")
        scans.append(ScanAnnotation(
            id_scan=id_scan,
            id_alignment=str(entry.get("id_alignment", "")),
            pose_world=parse_trs(require(entry, "trs", path, where), path, f"{where}.trs"),
            models=[_parse_model(m, path, f"{where}.aligned_models[{j}]") for j, m in enumerate(models_raw)],
        ))
    return scans


def read_annotations(path: str | Path) -> list[ScanAnnotation]:
    """Read ``full_annotations.json``; raises FormatError naming the file and field."""
    path = Path(path)
    return parse_annotations(load_json(path), path)


def annotations_to_json(scans: list[ScanAnnotation]) -> list[dict]:
    out = []
    for scan in scans:
        models = []
        for m in scan.models:
            models.append({
                "catid_cad": m.catid, "id_cad": m.id_cad, "sym": m.sym,
                "trs": m.pose_world.as_dict(),
                "center": np.asarray(m.center).tolist(), "bbox": np.asarray(m.bbox).tolist(),
                "keypoints_scan": {"n_keypoints": len(m.keypoints_scan), "position": m.keypoints_scan.reshape(-1).tolist()},
                "keypoints_cad": {"n_keypoints": len(m.keypoints_cad), "position": m.keypoints_cad.reshape(-1).tolist()},
            })
        out.append({"id_scan": scan.id_scan, "id_alignment": scan.id_alignment,
                    "n_aligned_models": len(models), "trs": scan.pose_world.as_dict(), "aligned_models": models})
    return out


def write_annotations(path: str | Path, scans: list[ScanAnnotation]) -> None:
    write_json(path, annotations_to_json(scans))


def merge_into_annotations(path: str | Path, scan: ScanAnnotation) -> int:
    """Add one scan's annotation to ``full_annotations.json`` (created if missing), replacing
    an earlier entry of the same scan and keeping the others, so a dataset can be annotated
    scan by scan. Returns how many scans the file then holds; a corrupt file is not overwritten."""
    path = Path(path)
    scans = [s for s in read_annotations(path) if s.id_scan != scan.id_scan] if path.is_file() else []
    write_annotations(path, scans + [scan])
    return len(scans) + 1


# --------------------------------------------------------------------------- appearances
def derive_appearances(scans: list[ScanAnnotation]) -> dict[str, dict[str, int]]:
    return {scan.id_scan: scan.appearances() for scan in scans}


def read_appearances(path: str | Path) -> dict[str, dict[str, int]]:
    """Read ``cad_appearances.json``: ``{id_scan: {"<catid>_<id_cad>": count}}``."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict):
        raise FormatError(path, "", f"expected an object of scans, got {type(data).__name__}")
    out: dict[str, dict[str, int]] = {}
    for id_scan, counts in data.items():
        if not isinstance(counts, dict):
            raise FormatError(path, id_scan, "expected an object of model counts")
        for key, n in counts.items():
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise FormatError(path, f"{id_scan}.{key}", f"expected a non-negative integer count, got {n!r}")
        out[id_scan] = dict(counts)
    return out


def write_appearances(path: str | Path, appearances: dict[str, dict[str, int]]) -> None:
    write_json(path, appearances)

