"""Furnished rooms: the room's shell and a plausible layout of CAD models.

Scan coordinates: metres, +Z up, the floor at z = 0. A CAD model (ShapeNet frame: +Y up,
front -Z) stands upright when its +Y maps to +Z; at yaw 0 its front faces +Y. Layouts
follow simple rules of real rooms: storage and sofas against walls, chairs around and
facing tables, displays and lamps on tables and cabinets, bins and plants near walls and
in corners, identical chairs in rows; objects rest on their support and their footprints
never overlap. Unannotated clutter (boxes, books, a rug) is added to make the scan harder.
One more kind, "single", is not in the default mix: one model set alone on a bare floor (no
walls), as a user scans a single piece of furniture.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from ..core.geometry import Pose, axis_angle_to_quat, quat_multiply
from .cad_library import CadModel
from .shapes import box

_UPRIGHT = axis_angle_to_quat(np.array([1.0, 0, 0]), np.pi / 2)  # CAD +Y -> scan +Z, CAD -Z (front) -> scan +Y


@dataclass
class Placement:
    model: CadModel
    pose: Pose                 # raw CAD frame -> scan
    footprint: np.ndarray      # (4, 2) corners on the floor plane
    top: float                 # height of the object's top (m)
    role: str = ""


@dataclass
class Room:
    cells: list[tuple[float, float, float, float]]  # axis-aligned rectangles (x0, y0, x1, y1) whose union is the floor
    height: float
    ceiling: bool
    placements: list[Placement] = field(default_factory=list)
    clutter: list[trimesh.Trimesh] = field(default_factory=list)
    kind: str = ""
    walled: bool = True  # False: a bare floor; walls() still outlines it for the camera's path

    @property
    def bounds(self) -> np.ndarray:
        c = np.asarray(self.cells)
        return np.array([[c[:, 0].min(), c[:, 1].min()], [c[:, 2].max(), c[:, 3].max()]])

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        points = np.atleast_2d(points)
        inside = np.zeros(len(points), dtype=bool)
        for x0, y0, x1, y1 in self.cells:
            inside |= ((points[:, 0] >= x0 + margin) & (points[:, 0] <= x1 - margin)
                       & (points[:, 1] >= y0 + margin) & (points[:, 1] <= y1 - margin))
        return inside

    def boundary(self) -> np.ndarray:
        """The floor outline as a counter-clockwise polygon (rectangle or L)."""
        if len(self.cells) == 1:
            x0, y0, x1, y1 = self.cells[0]
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        # An L: the big rectangle minus its top-right corner (see make_shell).
        (x0, y0, x1, ya), (_, _, xb, y1) = self.cells
        return np.array([[x0, y0], [x1, y0], [x1, ya], [xb, ya], [xb, y1], [x0, y1]])

    def walls(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(start, end, inward normal) of each wall segment."""
        poly = self.boundary()
        out = []
        for i in range(len(poly)):
            a, b = poly[i], poly[(i + 1) % len(poly)]
            d = (b - a) / np.linalg.norm(b - a)
            out.append((a, b, np.array([-d[1], d[0]])))  # left of a CCW edge is inside
        return out


# --------------------------------------------------------------------------- geometry helpers
def _front(yaw: float) -> np.ndarray:
    return np.array([-np.sin(yaw), np.cos(yaw)])


def make_pose(model: CadModel, scale: np.ndarray, yaw: float, center_xy, base_z: float) -> Pose:
    """The pose that stands ``model`` upright, turned by ``yaw``, its box centred over ``center_xy``
    with its lowest point at ``base_z``."""
    q = quat_multiply(axis_angle_to_quat(np.array([0, 0, 1.0]), yaw), _UPRIGHT)
    lo, hi = model.mesh.bounds
    center_cad = (lo + hi) / 2
    half_height = scale[1] * (hi[1] - lo[1]) / 2
    centre = np.array([center_xy[0], center_xy[1], base_z + half_height])
    R = Pose([0, 0, 0], q, [1, 1, 1]).R
    return Pose(centre - R @ (scale * center_cad), q, scale)


def footprint(model: CadModel, scale: np.ndarray, yaw: float, center_xy) -> np.ndarray:
    lo, hi = model.mesh.bounds
    hw, hd = scale[0] * (hi[0] - lo[0]) / 2, scale[2] * (hi[2] - lo[2]) / 2
    ex, ey = np.array([np.cos(yaw), np.sin(yaw)]), _front(yaw)
    c = np.asarray(center_xy, dtype=np.float64)
    return np.array([c - hw * ex - hd * ey, c + hw * ex - hd * ey, c + hw * ex + hd * ey, c - hw * ex + hd * ey])


def overlaps(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test of two convex quads on the floor, with a clearance ``gap``."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / (np.linalg.norm(edge) + 1e-12)
            pa, pb = a @ axis, b @ axis
            if pa.max() + gap <= pb.min() or pb.max() + gap <= pa.min():
                return False
    return True


# --------------------------------------------------------------------------- the room
def make_shell(rng, kind: str) -> Room:
    if kind == "single":
        side = rng.uniform(3.0, 5.0)
        return Room([(0.0, 0.0, side, side)], rng.uniform(2.4, 3.2), ceiling=False, kind=kind, walled=False)
    small = kind == "bathroom"
    w = rng.uniform(2.6, 4.0) if small else rng.uniform(3.5, 9.0)
    d = rng.uniform(2.4, 3.5) if small else rng.uniform(3.0, min(8.0, w + 2))
    h = rng.uniform(2.4, 3.2)
    cells = [(0.0, 0.0, w, d)]
    if not small and w > 5 and rng.random() < 0.3:  # an L: cut away the top-right corner
        cx, cy = rng.uniform(0.35, 0.6) * w, rng.uniform(0.45, 0.7) * d
        cells = [(0.0, 0.0, w, cy), (0.0, cy, cx, d)]
    return Room(cells, h, ceiling=rng.random() < 0.3, kind=kind)


def shell_mesh(room: Room) -> trimesh.Trimesh:
    """Floor, walls and optional ceiling, single-sided, facing into the room (as a scan sees them)."""
    parts = []
    for x0, y0, x1, y1 in room.cells:
        v = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
        parts.append(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False))
        if room.ceiling:
            parts.append(trimesh.Trimesh(v + [0, 0, room.height], [[0, 2, 1], [0, 3, 2]], process=False))
    for a, b, _ in room.walls() if room.walled else []:
        v = np.array([[a[0], a[1], 0], [b[0], b[1], 0], [b[0], b[1], room.height], [a[0], a[1], room.height]])
        parts.append(trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False))  # (top - a) x (b - a) points inwards
    return trimesh.util.concatenate(parts)


# --------------------------------------------------------------------------- layout
class Layout:
    """Places models one by one, keeping them inside the room and apart from each other."""

    def __init__(self, room: Room, rng, scale_jitter: float = 0.08):
        self.room, self.rng, self.jitter = room, rng, scale_jitter
        self.floor: list[np.ndarray] = []  # footprints on the floor
        self.tops: list[tuple[Placement, list[np.ndarray]]] = []  # supports and what stands on them

    def scale_for(self, model: CadModel) -> np.ndarray:
        """Real size with an anisotropic per-instance variation, as real objects differ from their CAD."""
        return model.scale_to_real * self.rng.uniform(1 - self.jitter, 1 + self.jitter, 3)

    def try_floor(self, model: CadModel, yaw: float, xy, scale=None, role: str = "", gap: float = 0.05) -> Placement | None:
        scale = self.scale_for(model) if scale is None else scale
        fp = footprint(model, scale, yaw, xy)
        if not self.room.contains(fp, margin=0.01).all() or not self.room.contains(np.mean(fp, 0, keepdims=True)).all():
            return None
        if any(overlaps(fp, other, gap) for other in self.floor):
            return None
        return self._commit(model, scale, yaw, xy, 0.0, fp, role)

    def _commit(self, model, scale, yaw, xy, base_z, fp, role, on_floor=True) -> Placement:
        pose = make_pose(model, scale, yaw, xy, base_z)
        lo, hi = model.mesh.bounds
        p = Placement(model, pose, fp, base_z + scale[1] * (hi[1] - lo[1]), role)
        if on_floor:
            self.floor.append(fp)
        self.room.placements.append(p)
        return p

    def against_wall(self, model: CadModel, role: str = "", attempts: int = 30, gap: float = 0.02,
                     scale=None) -> Placement | None:
        walls = self.room.walls()
        lengths = np.array([np.linalg.norm(b - a) for a, b, _ in walls])
        for _ in range(attempts):
            a, b, n = walls[self.rng.choice(len(walls), p=lengths / lengths.sum())]
            s = self.scale_for(model) if scale is None else scale
            lo, hi = model.mesh.bounds
            half_w, half_d = s[0] * (hi[0] - lo[0]) / 2, s[2] * (hi[2] - lo[2]) / 2
            length = np.linalg.norm(b - a)
            if length < 2 * half_w + 0.1:
                continue
            u = (b - a) / length
            along = self.rng.uniform(half_w + 0.02, length - half_w - 0.02)
            xy = a + u * along + n * (half_d + gap)
            yaw = np.arctan2(-n[0], n[1]) + self.rng.normal(0, 0.02)  # the front faces into the room
            placed = self.try_floor(model, yaw, xy, s, role)
            if placed:
                return placed
        return None

    def in_open(self, model: CadModel, role: str = "", attempts: int = 40, margin: float = 0.6,
                yaw: float | None = None) -> Placement | None:
        (x0, y0), (x1, y1) = self.room.bounds
        for _ in range(attempts):
            xy = self.rng.uniform([x0 + margin, y0 + margin], [x1 - margin, y1 - margin])
            y = self.rng.choice([0, np.pi / 2, np.pi, -np.pi / 2]) + self.rng.normal(0, 0.05) if yaw is None else yaw
            placed = self.try_floor(model, y, xy, role=role, gap=0.6)
            if placed:
                return placed
        return None

    def on_top(self, support: Placement, model: CadModel, role: str = "", attempts: int = 15,
               facing: float | None = None) -> Placement | None:
        """Stand a model on a support's top (a table or cabinet), inside its footprint."""
        fp = support.footprint
        centre, ex, ey = fp.mean(0), (fp[1] - fp[0]) / 2, (fp[3] - fp[0]) / 2
        standing = next((items for s, items in self.tops if s is support), None)
        if standing is None:
            standing = []
            self.tops.append((support, standing))
        for _ in range(attempts):
            s = self.scale_for(model)
            yaw = (np.arctan2(ey[1], ey[0]) - np.pi / 2 if facing is None else facing) + self.rng.normal(0, 0.15)
            xy = centre + ex * self.rng.uniform(-0.6, 0.6) + ey * self.rng.uniform(-0.5, 0.5)
            own = footprint(model, s, yaw, xy)
            if not all(in_quad(p, fp, 0.02) for p in own):
                continue
            if any(overlaps(own, other, 0.02) for other in standing):
                continue
            standing.append(own)
            return self._commit(model, s, yaw, xy, support.top, own, role, on_floor=False)
        return None

    def chairs_around(self, table: Placement, chair: CadModel, count: int, row_scale=None,
                      front_only: bool = False) -> list[Placement]:
        """Chairs at the table's sides (only its front for a desk), facing it, with one shared scale."""
        fp = table.footprint
        centre = fp.mean(0)
        ex, ey = (fp[1] - fp[0]) / 2, (fp[3] - fp[0]) / 2
        scale = self.scale_for(chair) if row_scale is None else row_scale
        lo, hi = chair.mesh.bounds
        chair_w, chair_d = scale[0] * (hi[0] - lo[0]), scale[2] * (hi[2] - lo[2])
        sides = [(ey, ex)] if front_only else [(ey, ex), (-ey, ex), (ex, ey), (-ex, ey)]
        spots = []
        for normal, along in sides:
            length = 2 * np.linalg.norm(along)
            n_fit = max(int(length // (chair_w + 0.12)), 0)
            if n_fit == 0:
                continue
            u = along / np.linalg.norm(along)
            nu = normal / np.linalg.norm(normal)
            for k in range(n_fit):
                offset = (k + 0.5) * length / n_fit - length / 2
                pull = self.rng.uniform(0.05, 0.25)
                xy = centre + normal + nu * (chair_d / 2 + pull) + u * offset
                yaw = np.arctan2(nu[0], -nu[1]) + self.rng.normal(0, 0.12)  # front faces the table (-nu)
                spots.append((xy, yaw))
        placed = []
        for idx in self.rng.permutation(len(spots))[:count]:
            xy, yaw = spots[idx]
            p = self.try_floor(chair, yaw, xy, scale, role="chair", gap=0.03)
            if p:
                placed.append(p)
        return placed

    def corner(self, model: CadModel, role: str = "") -> Placement | None:
        poly = self.room.boundary()
        for i in self.rng.permutation(len(poly)):
            c = poly[i]
            inward = self.room.contains(c + np.array([[0.3, 0.3], [-0.3, 0.3], [0.3, -0.3], [-0.3, -0.3]]))
            if not inward.any():
                continue
            d = np.array([[0.3, 0.3], [-0.3, 0.3], [0.3, -0.3], [-0.3, -0.3]])[np.argmax(inward)]
            s = self.scale_for(model)
            lo, hi = model.mesh.bounds
            r = max(s[0] * (hi[0] - lo[0]), s[2] * (hi[2] - lo[2])) / 2
            xy = c + d / 0.3 * (r + 0.05)
            p = self.try_floor(model, self.rng.uniform(0, 2 * np.pi), xy, s, role)
            if p:
                return p
        return None


def in_quad(p, quad, margin: float = 0.0) -> bool:
    """Whether floor point p lies in a footprint quad at least ``margin`` inside its edges
    (a negative margin lets it lie that far outside)."""
    o, ex, ey = quad[0], quad[1] - quad[0], quad[3] - quad[0]
    u = np.dot(p - o, ex) / np.dot(ex, ex)
    v = np.dot(p - o, ey) / np.dot(ey, ey)
    mu, mv = margin / np.linalg.norm(ex), margin / np.linalg.norm(ey)
    return mu <= u <= 1 - mu and mv <= v <= 1 - mv


# --------------------------------------------------------------------------- room kinds
ROOM_KINDS = {"office": 0.25, "meeting": 0.15, "living": 0.2, "bedroom": 0.15, "dining": 0.15, "bathroom": 0.1}
OTHER_KINDS = {"single": 0.15}  # chosen only by name (--kinds), never in the default mix
ALL_KINDS = {**ROOM_KINDS, **OTHER_KINDS}  # every kind --kinds accepts, with its weight in a mix


class ModelPool:
    """The split's CAD models by family; a scene reuses one model for a row of chairs."""

    def __init__(self, models: list[CadModel], rng):
        self.rng = rng
        self.by_family: dict[str, list[CadModel]] = {}
        for m in models:
            self.by_family.setdefault(m.family, []).append(m)

    def pick(self, family: str, style: str | None = None) -> CadModel | None:
        options = self.by_family.get(family, [])
        if style:
            options = [m for m in options if m.style == style] or options
        return options[self.rng.integers(len(options))] if options else None


def furnish(room: Room, pool: ModelPool, rng, max_objects: int = 30) -> Room:
    lay = Layout(room, rng)
    kind = room.kind

    def wall(family, n=1, style=None, same=False):
        model = pool.pick(family, style)
        for _ in range(n):
            if model is None or len(room.placements) >= max_objects:
                return
            lay.against_wall(model, family)
            if not same:
                model = pool.pick(family, style)

    def desk_setup(table_style="desk"):
        t_model = pool.pick("table", table_style)
        desk = lay.against_wall(t_model, "table") if t_model else None
        if desk:
            chair_model = pool.pick("chair", rng.choice(["swivel", "four_legged"]))
            if chair_model:
                lay.chairs_around(desk, chair_model, 1, front_only=True)
            for _ in range(int(rng.integers(0, 3))):
                d = pool.pick("display", "monitor")
                if d:
                    lay.on_top(desk, d, "display")
            if rng.random() < 0.4 and pool.pick("lamp", "desk_arm"):
                lay.on_top(desk, pool.pick("lamp", "desk_arm"), "lamp")
        return desk

    if kind == "office":
        for _ in range(int(rng.integers(1, 5))):
            desk_setup()
        wall("cabinet", int(rng.integers(1, 4)), same=rng.random() < 0.5)
        wall("bookshelf", int(rng.integers(0, 3)), same=True)
        wall("trash bin", int(rng.integers(1, 3)))
        if rng.random() < 0.5:
            lay.corner(pool.pick("plant"), "plant")
    elif kind == "meeting":
        t = lay.in_open(pool.pick("table", rng.choice(["rectangular", "pedestal"])), "table", margin=1.2)
        if t:
            lay.chairs_around(t, pool.pick("chair", rng.choice(["four_legged", "swivel", "slatted"])), int(rng.integers(4, 13)))
        else:  # rows of identical tables and chairs, as in a classroom
            chair_model, table_model = pool.pick("chair"), pool.pick("table", "rectangular")
            scale = lay.scale_for(chair_model)
            for _ in range(int(rng.integers(2, 5))):
                row = lay.in_open(table_model, "table", margin=0.9, yaw=0.0)
                if row:
                    lay.chairs_around(row, chair_model, int(rng.integers(2, 5)), row_scale=scale)
        wall("display", 1, style="flat")
        wall("cabinet", int(rng.integers(0, 3)))
        wall("trash bin", 1)
    elif kind == "living":
        sofa = lay.against_wall(pool.pick("sofa"), "sofa")
        if sofa:
            fp = sofa.footprint
            facing = (fp[3] - fp[0]) / np.linalg.norm(fp[3] - fp[0])  # the sofa's front, into the room
            c = fp.mean(0) + facing * rng.uniform(0.9, 1.3)
            coffee = pool.pick("table", "coffee")
            yaw = np.arctan2(fp[1][1] - fp[0][1], fp[1][0] - fp[0][0])
            if coffee:
                rug_under(room, lay, c, yaw, rng)
                lay.try_floor(coffee, yaw, c, role="table")
        for _ in range(int(rng.integers(0, 3))):
            lay.in_open(pool.pick("chair", "armchair"), "chair", margin=0.8)
        tv_stand = lay.against_wall(pool.pick("cabinet"), "cabinet")
        if tv_stand and rng.random() < 0.8:
            lay.on_top(tv_stand, pool.pick("display", rng.choice(["tv_stand", "tv_feet"])), "display")
        wall("bookshelf", int(rng.integers(0, 3)))
        if rng.random() < 0.7:
            lay.corner(pool.pick("lamp", "floor"), "lamp")
        if rng.random() < 0.6:
            lay.corner(pool.pick("plant"), "plant")
        if rng.random() < 0.3:
            wall("piano", 1)
        wall("trash bin", int(rng.integers(0, 2)))
    elif kind == "bedroom":
        bed = lay.against_wall(pool.pick("bed"), "bed")
        if bed:
            for side in (-1, 1):
                if rng.random() < 0.7:
                    stand = pool.pick("cabinet", "drawers")
                    fp = bed.footprint
                    ex = (fp[1] - fp[0]) / np.linalg.norm(fp[1] - fp[0])
                    back = (fp[0] + fp[1]) / 2  # the headboard's edge, against the wall
                    inward = (fp[3] - fp[0]) / np.linalg.norm(fp[3] - fp[0])
                    half_bed = np.linalg.norm(fp[1] - fp[0]) / 2
                    xy = back + side * ex * (half_bed + 0.35) + inward * 0.3
                    yaw = np.arctan2(ex[1], ex[0])
                    p = lay.try_floor(stand, yaw, xy, role="cabinet") if stand else None
                    if p and rng.random() < 0.6:
                        lay.on_top(p, pool.pick("lamp", "table"), "lamp")
        wall("cabinet", int(rng.integers(1, 3)), style="tall")
        if rng.random() < 0.6:
            desk_setup()
        wall("bookshelf", int(rng.integers(0, 2)))
        wall("trash bin", int(rng.integers(0, 2)))
    elif kind == "dining":
        t = lay.in_open(pool.pick("table", rng.choice(["rectangular", "round", "square"])), "table", margin=1.0)
        if t:
            lay.chairs_around(t, pool.pick("chair", rng.choice(["four_legged", "slatted"])), int(rng.integers(2, 9)))
        wall("cabinet", int(rng.integers(2, 6)), same=True)  # a kitchen run of identical cabinets
        wall("trash bin", int(rng.integers(1, 3)))
        if rng.random() < 0.4:
            lay.corner(pool.pick("plant"), "plant")
    elif kind == "single":  # any family, turned freely, near the middle of the floor; nothing else
        family = str(rng.choice(sorted(pool.by_family)))
        (x0, y0), (x1, y1) = room.bounds
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        for _ in range(10):
            if lay.try_floor(pool.pick(family), rng.uniform(0, 2 * np.pi), centre + rng.uniform(-0.3, 0.3, 2), role=family):
                break
        return room
    elif kind == "bathroom":
        wall("bathtub", 1)
        wall("cabinet", int(rng.integers(1, 3)))
        wall("trash bin", 1)
        if rng.random() < 0.3:
            lay.corner(pool.pick("plant"), "plant")
    add_clutter(room, lay, rng)
    return room


def rug_under(room: Room, lay: Layout, centre, yaw, rng):
    """A flat rug on the floor: unannotated, and allowed under furniture."""
    w, d = rng.uniform(1.2, 2.4), rng.uniform(0.9, 1.8)
    rug = box((w, 0.012, d), (0, 0.006, 0))
    rug.apply_transform(Pose([0, 0, 0], quat_multiply(axis_angle_to_quat(np.array([0, 0, 1.0]), yaw), _UPRIGHT), [1, 1, 1]).matrix())
    rug.apply_translation([centre[0], centre[1], 0])
    if room.contains(rug.vertices[:, :2], 0.05).all():
        room.clutter.append(rug)


def add_clutter(room: Room, lay: Layout, rng):
    """Unannotated small things: boxes on the floor, books and boxes on tables and cabinets."""
    (x0, y0), (x1, y1) = room.bounds
    for _ in range(int(rng.integers(0, 5))):
        size = rng.uniform([0.2, 0.2, 0.15], [0.6, 0.5, 0.5])
        xy = rng.uniform([x0 + 0.3, y0 + 0.3], [x1 - 0.3, y1 - 0.3])
        yaw = rng.uniform(0, np.pi)
        ex, ey = np.array([np.cos(yaw), np.sin(yaw)]) * size[0] / 2, np.array([-np.sin(yaw), np.cos(yaw)]) * size[1] / 2
        fp = np.array([xy - ex - ey, xy + ex - ey, xy + ex + ey, xy - ex + ey])
        if room.contains(fp, 0.02).all() and not any(overlaps(fp, other, 0.05) for other in lay.floor):
            lay.floor.append(fp)
            m = box((size[0], size[1], size[2]), (0, 0, size[2] / 2))
            m.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
            m.apply_translation([xy[0], xy[1], 0])
            room.clutter.append(m)
    for p in list(room.placements):
        if p.role not in ("table", "cabinet") or rng.random() < 0.5:
            continue
        fp = p.footprint
        for _ in range(int(rng.integers(1, 4))):
            size = rng.uniform([0.12, 0.08, 0.02], [0.35, 0.25, 0.12])
            c = fp.mean(0) + (fp[1] - fp[0]) * rng.uniform(-0.35, 0.35) + (fp[3] - fp[0]) * rng.uniform(-0.3, 0.3)
            m = box(size, (0, 0, size[2] / 2))
            m.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), [0, 0, 1]))
            m.apply_translation([c[0], c[1], p.top])
            room.clutter.append(m)


def make_room(models: list[CadModel], rng, kind: str | None = None, max_objects: int = 30) -> Room:
    """A furnished room drawn from the given CAD models; at least 4 objects when the models allow
    (one for a single-model floor)."""
    for _ in range(20):
        k = kind or rng.choice(list(ROOM_KINDS), p=list(ROOM_KINDS.values()))
        room = furnish(make_shell(rng, k), ModelPool(models, rng), rng, max_objects)
        if len(room.placements) >= (1 if k == "single" else 4):
            return room
    return room
