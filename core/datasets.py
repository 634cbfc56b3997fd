"""Where things lie in the datasets' own layouts, found without loading any mesh.

- A ShapeNet-layout library: ``<root>/<catid>/<id_cad>/models/model_normalized.obj``.
- A ScanNet-layout scan folder: ``<root>/<id_scan>/<id_scan>_vh_clean_2.ply``.
- A Scan2CAD dataset folder (the project's own data, or the real release with links to
  ScanNet and ShapeNet)::

      <dataset>/full_annotations.json
      <dataset>/cad_appearances.json      (optional: derived when absent)
      <dataset>/scans/                    (ScanNet layout)
      <dataset>/shapenet/                 (ShapeNet layout)
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .annotations import ScanAnnotation, derive_appearances, read_annotations, read_appearances

SHAPENET_MESH = Path("models") / "model_normalized.obj"


@dataclass(frozen=True)
class CadEntry:
    catid: str
    id_cad: str
    path: Path

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"


class ShapeNetLibrary:
    """An index of a ShapeNet-layout folder: one directory listing per synset, no mesh reads."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: CAD library folder does not exist")
        self._entries: dict[str, CadEntry] | None = None

    def _index(self) -> dict[str, CadEntry]:
        if self._entries is None:
            entries = {}
            for cat in sorted(os.scandir(self.root), key=lambda e: e.name):
                if not cat.is_dir():
                    continue
                for model in sorted(os.scandir(cat.path), key=lambda e: e.name):
                    mesh = Path(model.path) / SHAPENET_MESH
                    if model.is_dir() and mesh.is_file():
                        entry = CadEntry(cat.name, model.name, mesh)
                        entries[entry.key] = entry
            self._entries = entries
        return self._entries

    def entries(self, catids: set[str] | None = None) -> list[CadEntry]:
        return [e for e in self._index().values() if catids is None or e.catid in catids]

    def __len__(self) -> int:
        return len(self._index())

    def __contains__(self, key: str) -> bool:
        return key in self._index()

    def get(self, catid: str, id_cad: str) -> CadEntry:
        """The entry of one model; the path is checked on disk, not only in the index."""
        path = self.root / catid / id_cad / SHAPENET_MESH
        if not path.is_file():
            raise FileNotFoundError(f"{path}: CAD model {catid}/{id_cad} is not in the library {self.root}")
        return CadEntry(catid, id_cad, path)


def scannet_mesh_path(scans_root: str | Path, id_scan: str) -> Path:
    return Path(scans_root) / id_scan / f"{id_scan}_vh_clean_2.ply"


class Dataset:
    """A Scan2CAD dataset folder; ``scans`` and ``shapenet`` may point elsewhere (the real data)."""

    def __init__(self, root: str | Path, scans: str | Path | None = None, shapenet: str | Path | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset folder does not exist")
        self.scans_root = Path(scans) if scans else self.root / "scans"
        self.shapenet_root = Path(shapenet) if shapenet else self.root / "shapenet"
        self._annotations: dict[str, ScanAnnotation] | None = None
        self._appearances: dict[str, dict[str, int]] | None = None

    @property
    def annotations_path(self) -> Path:
        return self.root / "full_annotations.json"

    def annotations(self) -> dict[str, ScanAnnotation]:
        """Scan annotations by scan id, in file order."""
        if self._annotations is None:
            self._annotations = {s.id_scan: s for s in read_annotations(self.annotations_path)}
        return self._annotations

    def annotation(self, id_scan: str) -> ScanAnnotation:
        scans = self.annotations()
        if id_scan not in scans:
            known = ", ".join(list(scans)[:5])
            raise KeyError(f"scan {id_scan!r} is not annotated in {self.annotations_path} (it has {len(scans)}: {known}...)")
        return scans[id_scan]

    def appearances(self) -> dict[str, dict[str, int]]:
        if self._appearances is None:
            path = self.root / "cad_appearances.json"
            self._appearances = read_appearances(path) if path.is_file() else derive_appearances(list(self.annotations().values()))
        return self._appearances

    def scan_mesh_path(self, id_scan: str) -> Path:
        path = scannet_mesh_path(self.scans_root, id_scan)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: scan mesh of {id_scan} not found (ScanNet layout <scans>/<id>/<id>_vh_clean_2.ply)")
        return path

    def library(self) -> ShapeNetLibrary:
        return ShapeNetLibrary(self.shapenet_root)
