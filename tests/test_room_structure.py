"""The room's floor and walls in a scan, and pruning's rank against fits that they give."""
import numpy as np
from scipy import ndimage

from scan2cad.core.alignment import UPRIGHT, _yaw
from scan2cad.core.geometry import Pose, matrix_to_quat
from scan2cad.core.pruning import PruneSettings, cad_surface_points, fits_in_scan, prune
from scan2cad.core.room_structure import structure_voxels
from scan2cad.core.scan_sdf import ScanSDF

VOXEL = 0.05


def _room_scan(objects):
    """The SDF of a 4 m x 4 m room, 3 m high, seen from inside: floor at z = 0, walls at x and y
    = 0 and 4, and ``objects``, boxes ((x0, y0, z0), (x1, y1, z1)) of solid. Solid deeper than
    the truncation is unknown, as behind a scanned surface."""
    lo = np.array([-0.3, -0.3, -0.3])
    shape = (98, 98, 67)
    centres = lo + VOXEL * np.indices(shape).transpose(1, 2, 3, 0)
    x, y, z = centres[..., 0], centres[..., 1], centres[..., 2]
    solid = (z < -1e-3) | (x < -1e-3) | (x > 4 + 1e-3) | (y < -1e-3) | (y > 4 + 1e-3)
    for a, b in objects:
        solid |= np.all((centres >= np.array(a) - 1e-3) & (centres <= np.array(b) + 1e-3), axis=-1)
    sdf = (ndimage.distance_transform_edt(~solid) - ndimage.distance_transform_edt(solid)) * VOXEL
    known = sdf > -0.15 + 1e-6
    g2w = np.eye(4)
    g2w[:3, :3] *= VOXEL
    g2w[:3, 3] = lo
    return ScanSDF(np.where(known, np.clip(sdf, -0.15, 0.15), -0.15).astype(np.float32), known, g2w, voxel=VOXEL)


BOOKSHELF = ((0.5, 0.5, 0.0), (1.0, 1.5, 2.0))   # 2 m tall, standing free
BOARD = ((1.5, 1.95, 0.7), (2.5, 2.05, 1.7))     # a thin upright board, 1 m square, in the room


def test_structure_is_the_floor_and_the_walls_not_the_furniture():
    scan = _room_scan([BOOKSHELF, BOARD])
    structure = structure_voxels(scan)

    def at(point):
        return bool(scan.sample_mask(structure, scan.nearest_voxels(np.array([point])))[0])

    assert at([2.0, 3.0, 0.0]) and at([3.0, 0.5, -0.05])          # the floor's band
    assert at([0.0, 2.0, 1.2]) and at([2.0, 4.0, 2.5])            # walls, low and high
    assert not at([1.0, 1.0, 1.2]) and not at([0.75, 1.5, 1.9])   # the bookshelf's side and front
    assert not at([2.0, 1.95, 1.2])                               # the board
    surface = scan.known & (np.abs(scan.sdf) <= scan.voxel)
    assert structure[surface].mean() > 0.7                        # most of a room's surface is its shell
    # A scan that never saw above the furniture has no walls, only its floor.
    low = ScanSDF(scan.sdf[:, :, :40], scan.known[:, :, :40], scan.grid2world, voxel=VOXEL)
    low_structure = structure_voxels(low)
    assert low_structure[:, :, :9].any() and not low_structure[:, :, 12:].any()


def panel_on_board_and_on_wall():
    """A thin upright panel (CAD z = 1/60, the middle of its box), 1 m square, which fits the
    board's front face and a bare patch of wall equally well: its DF, surface points, box and
    the two poses (on the board, on the wall), front (CAD -Z) towards -y, the room."""
    df = np.broadcast_to(np.abs(np.arange(32) - 16.0)[None, None, :], (32, 32, 32)).astype(np.float32)
    box = (np.array([0.0, 0.0, 1 / 60]), np.array([0.5, 0.5, 0.05]))
    R = _yaw(np.array([0.0]))[0] @ UPRIGHT
    poses = [Pose(np.array([x, y, 1.2]) - R @ box[0], matrix_to_quat(R), np.ones(3)).matrix()
             for x, y in ((2.0, 1.95), (2.0, 4.0))]
    return df, cad_surface_points(df), box, poses


def test_a_thin_model_on_a_bare_wall_ranks_below_the_same_model_on_an_object():
    scan = _room_scan([BOARD])
    df, surface, box, poses = panel_on_board_and_on_wall()
    fits = fits_in_scan(scan, [surface], poses, [0, 0], structure=structure_voxels(scan))
    assert all(f.inlier_share > 0.9 for f in fits)
    assert fits[0].structure_share < 0.05 and fits[1].structure_share > 0.95

    # One placement of the model allowed, and the wall patch with a little more heatmap support:
    # without the structure it wins, with it the board does.
    kept, _ = prune(scan, poses, [0, 0], [surface], [box], [df], PruneSettings(structure_weight=0.0),
                    caps=[1], supports=[4, 6])
    assert kept == [1]
    kept, fits = prune(scan, poses, [0, 0], [surface], [box], [df], caps=[1], supports=[4, 6])
    assert kept == [0] and fits[1].structure_share > 0.95
