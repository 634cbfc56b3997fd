"""CAD distance fields in the Scan2CAD release's convention, cached on disk by content.

A 32^3 grid over the raw CAD frame's box [-0.5, 0.5]^3 plus one voxel of padding on each
side (voxel size 1/30), holding the unsigned distance to the model's surface in voxel
units. ShapeNet meshes are rarely watertight, so no inside/outside is assumed: the
distance is to the nearest surface point, through dense surface samples (1/100 apart, so
within about 0.15 voxel of the exact distance). Parts of a model outside the box are simply not in the field.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from .geometry import transform_points
from .meshes import MeshData, load_cad_mesh
from .voxels import VoxelGrid, read_voxel_grid, write_voxel_grid

DF_DIM = 32
DF_VOXEL = 1.0 / 30.0
# index i -> voxel centre: the first and last voxels are the padding around [-0.5, 0.5].
DF_GRID2WORLD = np.array([[DF_VOXEL, 0, 0, -0.5 - DF_VOXEL / 2], [0, DF_VOXEL, 0, -0.5 - DF_VOXEL / 2],
                          [0, 0, DF_VOXEL, -0.5 - DF_VOXEL / 2], [0, 0, 0, 1.0]])
_CACHE_VERSION = "df32-v1"


def df_centres() -> np.ndarray:
    """(32^3, 3) voxel centres in the raw CAD frame, i fastest last (C order of [i, j, k])."""
    ijk = np.indices((DF_DIM,) * 3).reshape(3, -1).T
    return ijk * DF_VOXEL + DF_GRID2WORLD[:3, 3]


def cad_to_df_grid(points: np.ndarray) -> np.ndarray:
    """Continuous DF voxel coordinates of raw-CAD-frame points."""
    return (np.asarray(points, dtype=np.float64) - DF_GRID2WORLD[:3, 3]) / DF_VOXEL


def distance_field(mesh: MeshData, spacing: float = 1.0 / 100) -> np.ndarray:
    """(32, 32, 32) float32 unsigned distance (voxel units) from each voxel centre to the surface."""
    import trimesh
    from scipy.spatial import cKDTree

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    count = int(np.clip(tm.area / spacing ** 2, 10_000, 100_000))
    samples = np.vstack([mesh.vertices, trimesh.sample.sample_surface(tm, count, seed=0)[0]])
    # Non-compact, unbalanced nodes build and query faster on a model's surface samples, the
    # distances the same exact ones (the DFs of 200 procedural models bit for bit).
    tree = cKDTree(samples, balanced_tree=False, compact_nodes=False)
    dist, _ = tree.query(df_centres(), k=1, workers=-1)
    return (dist / DF_VOXEL).astype(np.float32).reshape((DF_DIM,) * 3)


def default_cache_dir() -> Path:
    return Path(os.environ.get("SCAN2CAD_CACHE", Path.home() / ".cache" / "scan2cad")) / "cad_df"


def cached_distance_field(path: str | Path, cache_dir: str | Path | None = None,
                          to_cad: np.ndarray | None = None, cad_mesh: MeshData | None = None) -> np.ndarray:
    """The DF of a CAD mesh file, computed once per file content and kept as a release ``.df``.

    ``to_cad``: the 4x4 that takes the file's frame to the CAD frame (``meshes.cad_normaliser``),
    applied first; None for a file in that frame already. It is part of the cache key.
    ``cad_mesh``: the file's mesh already read and in the CAD frame, so a miss does not read it again."""
    path = Path(path)
    key = _CACHE_VERSION.encode() + path.read_bytes()
    if to_cad is not None:
        key += np.asarray(to_cad, dtype=np.float64).tobytes()
    digest = hashlib.sha256(key).hexdigest()
    cached = Path(cache_dir or default_cache_dir()) / digest[:2] / f"{digest}.df"
    if cached.is_file():
        return read_voxel_grid(cached).data
    if cad_mesh is None:
        cad_mesh = load_cad_mesh(path)
        if to_cad is not None:
            cad_mesh = MeshData(transform_points(to_cad, cad_mesh.vertices), cad_mesh.faces)
    df = distance_field(cad_mesh)
    write_voxel_grid(cached, VoxelGrid(df, DF_VOXEL, DF_GRID2WORLD))
    return df
