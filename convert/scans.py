"""The work of a batch: which scans, where their outputs go, which are already done.

A scan ``NAME`` (its file name less ``_vh_clean_2`` and the suffix) becomes ``OUT/NAME.json``
(the result), ``OUT/NAME.csv`` (the official benchmark CSV) and ``OUT/NAME.glb``. Each is
written to a temporary file and renamed, and the JSON last: a scan whose JSON exists was
finished, whatever happened to the run, and a rerun skips it.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from ..core.fileio import atomic_output

SCAN_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".vox")
SUMMARY_COLUMNS = ["scan", "objects", "seconds", "status", "error"]


@dataclass(frozen=True)
class ScanTask:
    name: str
    path: str


def scan_name(path: str | Path) -> str:
    return Path(path).stem.replace("_vh_clean_2", "")


def list_scans(source: str | Path) -> list[ScanTask]:
    """The scans of a folder (searched recursively) or of a list file (one path a line, relative
    paths from the list's folder, ``#`` comments), in a stable order."""
    source = Path(source)
    if source.is_dir():
        paths = sorted(p for p in source.rglob("*") if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
        if not paths:
            raise FileNotFoundError(f"{source}: no scans ({', '.join(SCAN_SUFFIXES)}) in it")
    elif source.is_file():
        lines = [line.split("#", 1)[0].strip() for line in source.read_text().splitlines()]
        paths = [p if p.is_absolute() else source.parent / p for p in map(Path, filter(None, lines))]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{source} lists scans that do not exist: {', '.join(missing[:5])}")
        if not paths:
            raise ValueError(f"{source}: the list names no scans")
    else:
        raise FileNotFoundError(f"{source}: no such scans folder or list file")
    tasks = [ScanTask(scan_name(p), str(p.resolve())) for p in paths]
    seen: dict[str, str] = {}
    for t in tasks:
        if t.name in seen:
            raise ValueError(f"two scans would write the same outputs {t.name}.*: {seen[t.name]} and {t.path}")
        seen[t.name] = t.path
    return tasks


def output_paths(out: str | Path, name: str) -> dict[str, Path]:
    out = Path(out)
    return {"csv": out / f"{name}.csv", "glb": out / f"{name}.glb", "json": out / f"{name}.json"}


def is_complete(out: str | Path, name: str) -> bool:
    """The result JSON is written last, so its presence means every output of the scan is there
    (a scan where nothing was placed has no .glb)."""
    return output_paths(out, name)["json"].is_file()


def write_summary(path: str | Path, rows: list[dict]) -> None:
    with atomic_output(path) as f:
        writer = csv.DictWriter(f, SUMMARY_COLUMNS, lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
