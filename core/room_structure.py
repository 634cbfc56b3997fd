"""The room's own structure in a scan: its floor and its walls, :func:`structure_voxels`.

Pruning uses it to tell an object's surface from the room's. A thin CAD model (a monitor, a
panel, a cabinet seen from the front) fits a stretch of bare wall or floor about as well as
it fits the object it belongs to: its surface lies on the scan's surface there, and a box
around it holds nothing else. Over the benchmark, seed-19 and seed-7 rooms (docs/BENCHMARKS.md),
none of the 316 right placements had more than 70 % of its fitting surface on the floor or
wall voxels of the rule below (one had more than 50 %), and 3,426 of the 50,276 wrong
candidates did.

The rule needs a gravity-aligned scan (+Z up, as the whole pipeline assumes) and nothing
about the room's shape:
- the floor: the lowest level of surface voxels that holds a good part of the scan's
  horizontal surface (a chair's leg tips below a missing floor do not make one), and the
  two levels above it (a floor's surface band is two voxels thick);
- walls: columns of surface voxels that run, almost unbroken, from knee height to above
  the tallest furniture (a bookshelf or a wardrobe ends lower; a doorway or a window only
  breaks a wall for its width). A scan that never saw that high has no walls here, and then
  pruning ranks as it did without them.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .scan_sdf import ScanSDF

FLOOR_SEARCH = 1.0         # metres above the lowest surface voxel where the floor is looked for
FLOOR_SHARE = 0.3          # of the largest level in that range, for a level to be the floor
FLOOR_LEVELS = 3           # voxel levels from the floor's up that count as floor
WALL_BODY = (0.3, 2.1)     # metres above the floor a wall column must cover ...
WALL_BODY_COVER = 0.6      # ... at least this share of
WALL_TOP = (2.1, 2.4)      # and above the furniture, where a wall goes on and a bookshelf has ended
WALL_TOP_COVER = 0.5


def structure_voxels(scan: ScanSDF) -> np.ndarray:
    """A boolean grid over the scan: its observed surface voxels (|SDF| within a voxel) that are
    floor or wall, grown by one voxel (a surface point that fits lies within 1.5 voxels of the
    surface, so it may look up the voxel beside)."""
    surface = scan.surface_mask()
    structure = np.zeros_like(surface)
    per_level = np.bincount(np.nonzero(surface)[2], minlength=surface.shape[2])
    if not per_level.any():
        return structure
    lowest = int(np.argmax(per_level > 0))
    search = per_level[lowest:lowest + max(1, int(round(FLOOR_SEARCH / scan.voxel)))]
    floor = lowest + int(np.argmax(search >= FLOOR_SHARE * search.max()))
    structure[:, :, :floor + FLOOR_LEVELS] = surface[:, :, :floor + FLOOR_LEVELS]

    def level(metres: float) -> int:
        return floor + int(round(metres / scan.voxel))

    if level(WALL_TOP[1]) <= surface.shape[2]:
        body = surface[:, :, level(WALL_BODY[0]):level(WALL_BODY[1])].mean(axis=2) >= WALL_BODY_COVER
        top = surface[:, :, level(WALL_TOP[0]):level(WALL_TOP[1])].mean(axis=2) >= WALL_TOP_COVER
        structure |= surface & (body & top)[:, :, None]
    return ndimage.binary_dilation(structure)
