"""The Scan2CAD release's voxel grids: scan ``.vox`` / ``.vox2`` and CAD ``.df`` / ``.sdf``.

Binary layout, little-endian::

    uint32 dimx, dimy, dimz; float32 res; float32 grid2world[16];
    float32 data[dimx * dimy * dimz]          # x fastest
    float32 data2[dimx * dimy * dimz]         # optional second channel (a heatmap)

``grid2world`` is row-major in ``.df`` / ``.sdf`` files and column-major in ``.vox`` /
``.vox2`` files; ``world = grid2world @ (i, j, k, 1)``. In memory the grids are indexed
``[i, j, k]`` (x, y, z), matching that formula.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError
from .fileio import atomic_output

_HEADER = np.dtype([("dims", "<u4", 3), ("res", "<f4"), ("grid2world", "<f4", 16)])
# Grids beyond this many voxels are certainly a corrupt header (a 30 m cube at 1 cm).
_MAX_VOXELS = 3_000_000_000
# Unknown (never observed) space in a scan .vox: the negative truncation distance.
UNKNOWN_SDF = -0.15


@dataclass
class VoxelGrid:
    """A dense grid: ``data[i, j, k]``, voxel size ``res``, ``grid2world`` 4x4 (float64)."""

    data: np.ndarray
    res: float
    grid2world: np.ndarray
    data2: np.ndarray | None = None

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(d) for d in self.data.shape)


def _row_major_for(path: Path, row_major: bool | None) -> bool:
    if row_major is not None:
        return row_major
    suffix = path.suffix.lower()
    if suffix in (".df", ".sdf"):
        return True
    if suffix in (".vox", ".vox2"):
        return False
    raise FormatError(path, "", f"unknown voxel file type {suffix!r}: pass row_major explicitly")


def read_voxel_grid(path: str | Path, row_major: bool | None = None) -> VoxelGrid:
    """Read a release voxel file. The matrix order follows the suffix unless ``row_major`` is given."""
    path = Path(path)
    row_major = _row_major_for(path, row_major)
    raw = path.read_bytes()
    if len(raw) < _HEADER.itemsize:
        raise FormatError(path, "header", f"file has {len(raw)} bytes, a header needs {_HEADER.itemsize}")
    header = np.frombuffer(raw, dtype=_HEADER, count=1)[0]
    dimx, dimy, dimz = (int(d) for d in header["dims"])
    n = dimx * dimy * dimz
    if n == 0 or n > _MAX_VOXELS:
        raise FormatError(path, "dims", f"implausible grid size {dimx} x {dimy} x {dimz}")
    body = len(raw) - _HEADER.itemsize
    if body not in (4 * n, 8 * n):
        raise FormatError(path, "data", f"{body} bytes of data for a {dimx} x {dimy} x {dimz} grid "
                                        f"(expected {4 * n}, or {8 * n} with a second channel)")
    res = float(header["res"])
    if not np.isfinite(res) or res <= 0:
        raise FormatError(path, "res", f"voxel size must be positive, got {res}")
    m = header["grid2world"].astype(np.float64).reshape(4, 4)
    grid2world = m if row_major else m.T
    if not np.all(np.isfinite(grid2world)) or abs(np.linalg.det(grid2world)) < 1e-15:
        raise FormatError(path, "grid2world", "not a finite invertible matrix")
    values = np.frombuffer(raw, dtype="<f4", offset=_HEADER.itemsize)
    # x fastest on disk is C order (z, y, x); transpose to index [x, y, z].
    channels = [values[c * n:(c + 1) * n].reshape(dimz, dimy, dimx).transpose(2, 1, 0) for c in range(body // (4 * n))]
    return VoxelGrid(channels[0].astype(np.float32), res, grid2world,
                     channels[1].astype(np.float32) if len(channels) > 1 else None)


def write_voxel_grid(path: str | Path, grid: VoxelGrid, row_major: bool | None = None) -> None:
    path = Path(path)
    row_major = _row_major_for(path, row_major)
    dims = np.asarray(grid.data.shape, dtype="<u4")
    header = np.zeros(1, dtype=_HEADER)
    header["dims"] = dims
    header["res"] = grid.res
    m = np.asarray(grid.grid2world, dtype=np.float64)
    header["grid2world"] = (m if row_major else m.T).reshape(16)
    with atomic_output(path, "wb") as f:
        f.write(header.tobytes())
        for channel in (grid.data, grid.data2):
            if channel is None:
                continue
            if channel.shape != grid.data.shape:
                raise ValueError(f"second channel shape {channel.shape} differs from {grid.data.shape}")
            f.write(np.ascontiguousarray(np.asarray(channel, dtype="<f4").transpose(2, 1, 0)).tobytes())
