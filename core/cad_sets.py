"""The CAD set a scan is aligned with: a ShapeNet-layout folder, files chosen by hand, or a
random pool from a library (the paper's unconstrained setting).

A model is named the ShapeNet way, by synset id and model id: from the folder layout
``<catid>/<id_cad>/models/model_normalized.obj`` where a file sits in one, else the file's
folder name is the category and its stem the id. Symmetry tags come from a
``library.json`` next to (or one level above) the library when there is one (synthetic
datasets write it), else from ``symmetries`` given by the caller, else none.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .datasets import SHAPENET_MESH, ShapeNetLibrary
from .geometry import SYM_NONE
from .meshes import CAD_SUFFIXES
from .pipeline import CadModel, load_cad_model


def library_symmetries(root: str | Path) -> dict[str, str]:
    """Model key -> symmetry tag from a synthetic library's ``library.json``, if one is found."""
    root = Path(root)
    for path in (root / "library.json", root.parent / "library.json"):
        if path.is_file():
            return {f"{r['catid_cad']}_{r['id_cad']}": r["sym"] for r in json.loads(path.read_text())}
    return {}


def name_of(path: str | Path) -> tuple[str, str]:
    """(catid, id_cad) of a CAD file: from the ShapeNet layout when the file sits in one."""
    path = Path(path).resolve()
    if path.parts[-len(SHAPENET_MESH.parts):] == SHAPENET_MESH.parts and len(path.parts) > 4:
        return path.parts[-4], path.parts[-3]
    return path.parent.name, path.stem


def _load(items: list[tuple[Path, str, str]], symmetries: dict[str, str], counts: dict[str, int] | None,
          cache_dir, up: str) -> list[CadModel]:
    models = []
    for path, catid, id_cad in items:
        key = f"{catid}_{id_cad}"
        models.append(load_cad_model(path, catid, id_cad, symmetries.get(key, SYM_NONE),
                                     counts.get(key) if counts else None, cache_dir, up))
    return models


def cads_from_library(root: str | Path, keys: list[str] | None = None, counts: dict[str, int] | None = None,
                      symmetries: dict[str, str] | None = None, cache_dir=None, up: str = "y") -> list[CadModel]:
    """Every model of a ShapeNet-layout folder, or those of ``keys`` (``<catid>_<id_cad>``).
    ``up``: the axis up in the model files (see :func:`pipeline.load_cad_model`)."""
    library = ShapeNetLibrary(root)
    syms = {**library_symmetries(root), **(symmetries or {})}
    if keys is None:
        entries = library.entries()
        if not entries:
            raise FileNotFoundError(f"{root}: no CAD models in ShapeNet layout (<catid>/<id>/{SHAPENET_MESH.as_posix()})")
    else:
        entries = [library.get(*key.split("_", 1)) for key in keys]
    return _load([(e.path, e.catid, e.id_cad) for e in entries], syms, counts, cache_dir, up)


def cads_from_files(paths: list[str | Path], symmetries: dict[str, str] | None = None, cache_dir=None,
                    up: str = "y") -> list[CadModel]:
    """Models chosen by hand, each named by :func:`name_of`."""
    items = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such CAD model file")
        if p.suffix.lower() not in CAD_SUFFIXES:
            raise ValueError(f"{p}: not a CAD mesh (use one of {', '.join(CAD_SUFFIXES)})")
        items.append((p, *name_of(p)))
    return _load(items, symmetries or {}, None, cache_dir, up)


def random_pool(root: str | Path, n: int, seed: int = 0, symmetries: dict[str, str] | None = None,
                cache_dir=None, up: str = "y") -> list[CadModel]:
    """``n`` models drawn without replacement from a ShapeNet-layout library, seeded."""
    library = ShapeNetLibrary(root)
    entries = library.entries()
    if n < 1:
        raise ValueError(f"a pool needs at least one model, not {n}")
    if n > len(entries):
        raise ValueError(f"a pool of {n} models was asked for, but the library {root} holds only {len(entries)}")
    pick = np.random.default_rng(seed).choice(len(entries), size=n, replace=False)
    syms = {**library_symmetries(root), **(symmetries or {})}
    picked = [(entries[i].path, entries[i].catid, entries[i].id_cad) for i in sorted(pick)]
    return _load(picked, syms, None, cache_dir, up)
