"""Procedural CAD models: parametric families for the benchmark classes and a few others.

Each family has structurally different styles and continuous parameters, so thousands
of distinct models can be drawn. Parts are built at real-world size in metres (+Y up,
front -Z), then the model is written in the ShapeNet v2 convention: bounding-box
diagonal 1, origin not at the box centre. The annotation scale that takes a model back
to the room is therefore about its real size divided by its normalised extent.

Symmetry tags are not declared by the families: :func:`symmetry_of` measures them on
the finished mesh (rotated copies about the vertical axis through the box centre must
lie on the mesh within 1 % of the diagonal).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..core.geometry import SYM_NONE, SYM_ROTATE_UP_2, SYM_ROTATE_UP_4, SYM_ROTATE_UP_INF
from .shapes import box, cylinder, ellipsoid, frustum, join, tube

U = np.random.Generator.uniform


@dataclass
class CadModel:
    catid: str
    family: str
    style: str
    id_cad: str
    mesh: trimesh.Trimesh          # ShapeNet frame: +Y up, front -Z, diagonal 1, not centred
    real_size: np.ndarray          # (3,) metres the model was designed at (x, y, z extents)
    sym: str = SYM_NONE
    params: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"

    @property
    def scale_to_real(self) -> np.ndarray:
        """Per-axis scale from the normalised mesh back to the designed real size."""
        return self.real_size / (self.mesh.bounds[1] - self.mesh.bounds[0])


# --------------------------------------------------------------------------- families
# Each family takes a random generator and returns (parts, style, params), in metres.

def _legs(rng, w, d, h, inset, thick, round_legs):
    parts = []
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = (sx * (w / 2 - inset), h / 2, sz * (d / 2 - inset))
            parts.append(cylinder(thick / 2, h, c, 12) if round_legs else box((thick, h, thick), c))
    return parts


def chair(rng):
    style = rng.choice(["four_legged", "slatted", "swivel", "armchair", "stool"], p=[0.3, 0.2, 0.2, 0.15, 0.15])
    w, d = U(rng, 0.40, 0.56), U(rng, 0.40, 0.55)
    seat_h, seat_t = U(rng, 0.40, 0.50), U(rng, 0.025, 0.07)
    back_h, leg = U(rng, 0.32, 0.55), U(rng, 0.025, 0.05)
    tilt = U(rng, 0.0, 0.22)
    parts = []
    if style == "stool":
        round_seat = rng.random() < 0.6
        n_legs = 4 if (not round_seat or rng.random() < 0.6) else 3
        r = U(rng, 0.16, 0.24)
        seat_h = U(rng, 0.45, 0.78)
        parts.append(cylinder(r, seat_t, (0, seat_h - seat_t / 2, 0), 32) if round_seat
                     else box((2 * r, seat_t, 2 * r), (0, seat_h - seat_t / 2, 0)))
        for k in range(n_legs):
            a = 2 * np.pi * k / n_legs + np.pi / 4
            parts.append(cylinder(leg / 2, seat_h - seat_t, (0.8 * r * np.cos(a), (seat_h - seat_t) / 2, 0.8 * r * np.sin(a)), 12))
        if rng.random() < 0.5:  # a foot ring
            parts.append(tube(0.65 * r, 0.65 * r + 0.015, 0.015, (0, 0.3 * seat_h, 0)))
        return parts, style, dict(radius=r, seat_h=seat_h, legs=n_legs)
    if style == "swivel":
        arm, base_r = U(rng, 0.25, 0.34), U(rng, 0.03, 0.05)
        for k in range(5):
            a = 2 * np.pi * k / 5
            parts.append(box((arm, 0.035, 0.05), (arm / 2 * np.cos(a), 0.06, -arm / 2 * np.sin(a)), yaw=a))
            parts.append(cylinder(0.025, 0.05, (arm * np.cos(a), 0.025, -arm * np.sin(a)), 10))
        parts.append(cylinder(base_r, seat_h - 0.08, (0, (seat_h + 0.08) / 2 - 0.04, 0), 16))
        parts.append(box((w, seat_t + 0.03, d), (0, seat_h, 0)))
        parts.append(box((0.05, back_h * 0.4, 0.03), (0, seat_h + back_h * 0.2, d / 2 + 0.02)))
        parts.append(box((w * 0.95, back_h * 0.7, 0.05), (0, seat_h + back_h * 0.6, d / 2 + 0.04), tilt_x=-tilt))
        if rng.random() < 0.5:
            for sx in (-1, 1):
                parts.append(box((0.05, 0.03, d * 0.6), (sx * (w / 2 + 0.03), seat_h + 0.22, 0)))
                parts.append(box((0.03, 0.22, 0.04), (sx * (w / 2 + 0.03), seat_h + 0.11, 0)))
        return parts, style, dict(w=w, d=d, seat_h=seat_h, back_h=back_h)
    if style == "armchair":
        w, d = U(rng, 0.62, 0.9), U(rng, 0.65, 0.85)
        seat_h, seat_t = U(rng, 0.38, 0.46), U(rng, 0.1, 0.2)
        arm_w, arm_h = U(rng, 0.08, 0.18), U(rng, 0.55, 0.68)
        leg_h = U(rng, 0.03, 0.15)
        parts.append(box((w - 2 * arm_w, seat_t, d - 0.12), (0, seat_h - seat_t / 2, -0.06)))
        parts.append(box((w, seat_h - seat_t - leg_h, d), (0, leg_h + (seat_h - seat_t - leg_h) / 2, 0)))
        top = U(rng, 0.75, 1.0)
        parts.append(box((w, top - leg_h, 0.14), (0, leg_h + (top - leg_h) / 2, d / 2 - 0.07)))
        for sx in (-1, 1):
            parts.append(box((arm_w, arm_h - leg_h, d), (sx * (w / 2 - arm_w / 2), leg_h + (arm_h - leg_h) / 2, 0)))
        parts += _legs(rng, w, d, leg_h, 0.05, 0.04, rng.random() < 0.5)
        return parts, style, dict(w=w, d=d, seat_h=seat_h)
    # four-legged, solid or slatted back
    round_legs = rng.random() < 0.4
    parts += _legs(rng, w, d, seat_h - seat_t, leg * 0.8, leg, round_legs)
    parts.append(box((w, seat_t, d), (0, seat_h - seat_t / 2, 0)))
    if rng.random() < 0.5:  # stretchers between the legs
        y = U(rng, 0.1, 0.2)
        for sx in (-1, 1):
            parts.append(box((leg * 0.6, leg * 0.6, d - 2 * leg), (sx * (w / 2 - leg * 0.8), y, 0)))
    post = leg * 0.9
    back_z = d / 2 - post / 2
    for sx in (-1, 1):
        parts.append(box((post, back_h, post), (sx * (w / 2 - post / 2), seat_h + back_h / 2, back_z), tilt_x=-tilt * 0.5))
    if style == "slatted":
        n = int(rng.integers(3, 7))
        for k in range(n):
            x = -w / 2 + post + (k + 0.5) * (w - 2 * post) / n
            parts.append(box(((w - 2 * post) / n * 0.5, back_h * 0.75, 0.02), (x, seat_h + back_h * 0.45, back_z),
                             tilt_x=-tilt * 0.5))
        parts.append(box((w, 0.06, 0.03), (0, seat_h + back_h - 0.03, back_z), tilt_x=-tilt * 0.5))
    else:
        parts.append(box((w - post, back_h * U(rng, 0.4, 0.85), 0.03), (0, seat_h + back_h * 0.6, back_z),
                         tilt_x=-tilt * 0.5))
    return parts, style, dict(w=w, d=d, seat_h=seat_h, back_h=back_h, round_legs=round_legs)


def table(rng):
    style = rng.choice(["rectangular", "square", "round", "pedestal", "coffee", "desk"], p=[0.3, 0.12, 0.15, 0.13, 0.15, 0.15])
    h, top_t = U(rng, 0.70, 0.78), U(rng, 0.02, 0.05)
    leg, round_legs = U(rng, 0.04, 0.08), rng.random() < 0.35
    parts = []
    if style in ("round", "pedestal"):
        r = U(rng, 0.35, 0.65) if style == "round" else U(rng, 0.4, 0.6)
        if style == "pedestal" and rng.random() < 0.5:  # an oval-free rectangular top on a trestle
            w, d = U(rng, 1.2, 2.0), U(rng, 0.7, 1.0)
            parts.append(box((w, top_t, d), (0, h - top_t / 2, 0)))
            for sx in (-1, 1):
                parts.append(box((0.06, h - top_t - 0.04, d * 0.5), (sx * w * 0.35, (h - top_t) / 2 + 0.02, 0)))
                parts.append(box((0.08, 0.04, d * 0.8), (sx * w * 0.35, 0.02, 0)))
            parts.append(box((w * 0.7, 0.05, 0.05), (0, 0.2, 0)))
            return parts, "trestle", dict(w=w, d=d, h=h)
        parts.append(cylinder(r, top_t, (0, h - top_t / 2, 0), 48))
        parts.append(cylinder(U(rng, 0.04, 0.08), h - top_t, (0, (h - top_t) / 2, 0), 24))
        if rng.random() < 0.5:
            parts.append(cylinder(r * U(rng, 0.45, 0.7), 0.03, (0, 0.015, 0), 48))
        else:
            foot = r * U(rng, 0.5, 0.8)
            for k in range(4):
                a = np.pi / 2 * k
                parts.append(box((foot, 0.04, 0.06), (foot / 2 * np.cos(a), 0.02, foot / 2 * np.sin(a)), yaw=-a))
        return parts, style, dict(r=r, h=h)
    if style == "square":
        w = d = U(rng, 0.7, 1.1)
    elif style == "coffee":
        w, d, h = U(rng, 0.8, 1.4), U(rng, 0.45, 0.8), U(rng, 0.35, 0.5)
    elif style == "desk":
        w, d = U(rng, 1.1, 1.8), U(rng, 0.6, 0.8)
    else:
        w, d = U(rng, 1.0, 2.2), U(rng, 0.65, 1.05)
    parts.append(box((w, top_t, d), (0, h - top_t / 2, 0)))
    if style == "desk":
        block_w = U(rng, 0.35, 0.5)
        side = rng.choice([-1, 1])
        bx = side * (w / 2 - block_w / 2 - 0.02)
        parts.append(box((block_w, h - top_t, d - 0.06), (bx, (h - top_t) / 2, 0.01)))
        n = int(rng.integers(2, 5))
        for k in range(n):
            y = (h - top_t) * (k + 0.5) / n
            parts.append(box((block_w - 0.04, (h - top_t) / n - 0.02, 0.02), (bx, y, -d / 2 + 0.02)))
            parts.append(box((0.1, 0.015, 0.02), (bx, y, -d / 2)))
        parts.append(box((0.04, h - top_t, d - 0.06), (-side * (w / 2 - 0.04), (h - top_t) / 2, 0.01)))
        parts.append(box((w - block_w - 0.1, (h - top_t) * 0.5, 0.02), (-side * block_w / 2, (h - top_t) * 0.7, d / 2 - 0.05)))
        return parts, style, dict(w=w, d=d, h=h, side=int(side))
    inset = U(rng, 0.03, 0.12)
    parts += _legs(rng, w, d, h - top_t, inset + leg / 2, leg, round_legs)
    if rng.random() < 0.6:  # an apron under the top
        ah = U(rng, 0.05, 0.12)
        for sz in (-1, 1):
            parts.append(box((w - 2 * inset, ah, 0.02), (0, h - top_t - ah / 2, sz * (d / 2 - inset))))
        for sx in (-1, 1):
            parts.append(box((0.02, ah, d - 2 * inset), (sx * (w / 2 - inset), h - top_t - ah / 2, 0)))
    if style == "coffee" and rng.random() < 0.5:
        parts.append(box((w - 2 * inset, 0.02, d - 2 * inset), (0, h * 0.3, 0)))
    return parts, style, dict(w=w, d=d, h=h)


def sofa(rng):
    style = rng.choice(["two_seat", "three_seat", "armless", "l_shaped"], p=[0.3, 0.3, 0.15, 0.25])
    seats = {"two_seat": 2, "three_seat": 3, "armless": int(rng.integers(2, 4)), "l_shaped": int(rng.integers(2, 4))}[style]
    seat_w = U(rng, 0.55, 0.72)
    arm_w = 0.0 if style == "armless" else U(rng, 0.1, 0.25)
    w = seats * seat_w + 2 * arm_w
    d, seat_h, back_h = U(rng, 0.8, 1.0), U(rng, 0.38, 0.46), U(rng, 0.7, 0.95)
    leg_h, cushion_t = U(rng, 0.03, 0.14), U(rng, 0.1, 0.18)
    back_t = U(rng, 0.15, 0.25)
    parts = [box((w, seat_h - cushion_t - leg_h, d), (0, leg_h + (seat_h - cushion_t - leg_h) / 2, 0)),
             box((w, back_h - leg_h, back_t), (0, leg_h + (back_h - leg_h) / 2, d / 2 - back_t / 2))]
    for k in range(seats):
        x = -w / 2 + arm_w + (k + 0.5) * seat_w
        parts.append(box((seat_w - 0.01, cushion_t, d - back_t), (x, seat_h - cushion_t / 2, -back_t / 2)))
    if arm_w:
        arm_h = U(rng, 0.55, 0.7)
        for sx in (-1, 1):
            parts.append(box((arm_w, arm_h - leg_h, d), (sx * (w / 2 - arm_w / 2), leg_h + (arm_h - leg_h) / 2, 0)))
    if style == "l_shaped":
        side = rng.choice([-1, 1])
        ext = U(rng, 0.6, 1.0)
        cw = seat_w + 0.1
        cx = side * (w / 2 - arm_w - cw / 2)
        parts.append(box((cw, seat_h - leg_h, ext), (cx, leg_h + (seat_h - leg_h) / 2, -d / 2 - ext / 2)))
        if arm_w:
            parts.append(box((arm_w, 0.6 - leg_h, ext), (side * (w / 2 - arm_w / 2), leg_h + (0.6 - leg_h) / 2, -d / 2 - ext / 2)))
    parts += _legs(rng, w, d, leg_h, 0.06, 0.05, rng.random() < 0.5)
    return parts, style, dict(w=w, d=d, seats=seats)


def cabinet(rng):
    style = rng.choice(["doors", "drawers", "mixed", "tall"], p=[0.3, 0.3, 0.2, 0.2])
    w, d = U(rng, 0.4, 1.2), U(rng, 0.35, 0.6)
    h = U(rng, 1.4, 2.1) if style == "tall" else U(rng, 0.5, 1.1)
    plinth = U(rng, 0.0, 0.1)
    parts = [box((w, h - plinth, d), (0, plinth + (h - plinth) / 2, 0))]
    if plinth > 0.02:
        parts.append(box((w - 0.04, plinth, d - 0.04), (0, plinth / 2, 0.01)))
    if rng.random() < 0.5:
        parts.append(box((w + 0.03, 0.03, d + 0.03), (0, h + 0.015, 0)))
    front = -d / 2 - 0.01
    body = (plinth, h)
    if style == "mixed":
        split = plinth + (h - plinth) * U(rng, 0.3, 0.5)
        parts += _drawers(rng, w, (split, h), front)
        parts += _doors(rng, w, (plinth, split), front)
    elif style == "drawers":
        parts += _drawers(rng, w, body, front)
    else:
        parts += _doors(rng, w, body, front)
    return parts, style, dict(w=w, h=h, d=d)


def _handle(rng, x, y, z, vertical):
    size = (0.015, 0.12, 0.025) if vertical else (0.12, 0.015, 0.025)
    return box(size, (x, y, z - 0.0125))


def _doors(rng, w, span, front):
    lo, hi = span
    n = 1 if w < 0.6 else 2
    parts = []
    for k in range(n):
        dw = w / n
        x = -w / 2 + (k + 0.5) * dw
        parts.append(box((dw - 0.01, hi - lo - 0.02, 0.02), (x, (lo + hi) / 2, front)))
        # One door: handle on its right edge; two doors: handles beside the middle gap.
        hx = x + dw / 2 - 0.06 if (n == 1 or k == 0) else x - dw / 2 + 0.06
        parts.append(_handle(rng, hx, (lo + hi) / 2, front - 0.01, True))
    return parts


def _drawers(rng, w, span, front):
    lo, hi = span
    n = max(1, int(round((hi - lo) / U(rng, 0.15, 0.3))))
    parts = []
    for k in range(n):
        dh = (hi - lo) / n
        y = lo + (k + 0.5) * dh
        parts.append(box((w - 0.02, dh - 0.015, 0.02), (0, y, front)))
        parts.append(_handle(rng, 0, y + dh * 0.2, front - 0.01, False))
    return parts


def bookshelf(rng):
    style = rng.choice(["open", "filled", "backed"], p=[0.3, 0.45, 0.25])
    w, h, d = U(rng, 0.6, 1.6), U(rng, 0.8, 2.2), U(rng, 0.25, 0.4)
    t = U(rng, 0.015, 0.03)
    n = max(2, int(round(h / U(rng, 0.3, 0.42))))
    parts = [box((t, h, d), (-w / 2 + t / 2, h / 2, 0)), box((t, h, d), (w / 2 - t / 2, h / 2, 0)),
             box((w, t, d), (0, h - t / 2, 0)), box((w, t, d), (0, t / 2 + 0.04, 0))]
    if style != "open" or rng.random() < 0.4:
        parts.append(box((w, h, 0.008), (0, h / 2, d / 2 - 0.004)))
    shelf_ys = [0.04 + (h - 0.04) * k / n for k in range(1, n)]
    for y in shelf_ys:
        parts.append(box((w - 2 * t, t, d - 0.01), (0, y, 0)))
    if style == "filled":  # books stand on some shelves; their sizes vary, so no symmetry
        for y0 in [0.04 + t] + [y + t / 2 for y in shelf_ys]:
            x = -w / 2 + t + U(rng, 0.0, 0.1)
            while x < w / 2 - t - 0.05 and rng.random() > 0.08:
                bw, bh = U(rng, 0.02, 0.05), U(rng, 0.15, 0.28)
                if x + bw > w / 2 - t:
                    break
                parts.append(box((bw, bh, d * U(rng, 0.6, 0.9)), (x + bw / 2, y0 + bh / 2, 0.02)))
                x += bw + (U(rng, 0.1, 0.3) if rng.random() < 0.1 else 0.002)
    return parts, style, dict(w=w, h=h, d=d, shelves=n)


def display(rng):
    style = rng.choice(["monitor", "tv_stand", "tv_feet", "flat"], p=[0.45, 0.2, 0.2, 0.15])
    aspect = rng.choice([16 / 9, 16 / 10, 4 / 3], p=[0.6, 0.3, 0.1])
    w = U(rng, 0.45, 0.75) if style in ("monitor", "flat") else U(rng, 0.9, 1.6)
    sh, depth = w / aspect, U(rng, 0.015, 0.05)
    lift = U(rng, 0.08, 0.2) if style == "monitor" else (U(rng, 0.05, 0.12) if style != "flat" else 0.0)
    parts = [box((w, sh, depth), (0, lift + sh / 2, 0))]
    if rng.random() < 0.6:
        parts.append(box((w * 0.6, sh * 0.6, depth * 1.5), (0, lift + sh / 2, depth * 1.2)))
    if style == "monitor":
        parts.append(box((0.05, lift + sh * 0.3, 0.03), (0, (lift + sh * 0.3) / 2, depth + 0.03)))
        parts.append(box((U(rng, 0.18, 0.28), 0.015, U(rng, 0.15, 0.22)), (0, 0.0075, depth + 0.02)))
    elif style == "tv_stand":
        parts.append(box((0.08, lift + 0.1, 0.04), (0, (lift + 0.1) / 2, depth + 0.02)))
        parts.append(box((w * 0.35, 0.02, 0.25), (0, 0.01, depth)))
    elif style == "tv_feet":
        for sx in (-1, 1):
            parts.append(box((0.04, lift + 0.05, 0.2), (sx * w * 0.38, (lift + 0.05) / 2, depth)))
    else:
        parts.append(box((w * 0.3, sh * 0.3, 0.04), (0, sh / 2, depth + 0.04)))  # a wall bracket
    return parts, style, dict(w=w, h=sh)


def bathtub(rng):
    style = rng.choice(["built_in", "freestanding", "clawfoot"], p=[0.5, 0.3, 0.2])
    l, wd, h = U(rng, 1.4, 1.85), U(rng, 0.68, 0.85), U(rng, 0.45, 0.62)
    t = U(rng, 0.05, 0.1)
    lift = U(rng, 0.1, 0.18) if style == "clawfoot" else 0.0
    parts = [box((l, t, wd), (0, lift + t / 2, 0)),
             box((t, h, wd), (-l / 2 + t / 2, lift + h / 2, 0)), box((t, h, wd), (l / 2 - t / 2, lift + h / 2, 0)),
             box((l, h, t), (0, lift + h / 2, -wd / 2 + t / 2)), box((l, h, t), (0, lift + h / 2, wd / 2 - t / 2))]
    if style == "built_in":
        parts.append(box((l + 0.04, 0.03, wd + 0.04), (0, h - 0.015, 0)))
        if rng.random() < 0.6:  # a tap at one end breaks the symmetry
            parts.append(cylinder(0.02, 0.15, (-l / 2 + 0.12, h + 0.075, wd / 2 - 0.1), 12))
    if style == "clawfoot":
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(cylinder(0.035, lift, (sx * (l / 2 - 0.15), lift / 2, sz * (wd / 2 - 0.12)), 12))
    return parts, style, dict(l=l, w=wd, h=h)


def trash_bin(rng):
    style = rng.choice(["round_open", "round_lid", "tapered", "square", "pedal"], p=[0.3, 0.2, 0.2, 0.15, 0.15])
    h, r = U(rng, 0.3, 0.75), U(rng, 0.12, 0.24)
    t = U(rng, 0.006, 0.015)
    if style == "square" or style == "pedal":
        w = 2 * r
        d = w if style == "square" else w * U(rng, 0.7, 0.9)
        parts = [box((w, 0.02, d), (0, 0.01, 0)), box((t, h, d), (-w / 2, h / 2, 0)), box((t, h, d), (w / 2, h / 2, 0)),
                 box((w, h, t), (0, h / 2, -d / 2)), box((w, h, t), (0, h / 2, d / 2))]
        if style == "pedal":
            parts.append(box((w + 0.01, 0.04, d + 0.01), (0, h + 0.02, 0)))
            parts.append(box((0.1, 0.02, 0.08), (0, 0.03, -d / 2 - 0.04)))
        return parts, style, dict(h=h, w=w, d=d)
    if style == "tapered":
        rb = r * U(rng, 0.65, 0.85)
        n = 48
        parts = [frustum(rb, r, 0.02, (0, 0.01, 0), n)]
        shell = frustum(rb, r, h, (0, h / 2, 0), n)
        inner = frustum(rb - t, r - t, h, (0, h / 2 + 0.02, 0), n)
        inner.invert()
        parts += [shell, inner]
        return parts, style, dict(h=h, r=r)
    parts = [tube(r - t, r, h, (0, h / 2, 0), 48), cylinder(r, 0.02, (0, 0.01, 0), 48)]
    if style == "round_lid":
        parts.append(cylinder(r + 0.01, 0.03, (0, h + 0.015, 0), 48))
        parts.append(ellipsoid((r * 0.9, r * 0.35, r * 0.9), (0, h + 0.03, 0), 3))
    return parts, style, dict(h=h, r=r)


def bed(rng):
    style = rng.choice(["single", "double"], p=[0.4, 0.6])
    w = U(rng, 0.9, 1.1) if style == "single" else U(rng, 1.4, 1.9)
    l, frame_h, matt_t = U(rng, 1.95, 2.15), U(rng, 0.2, 0.4), U(rng, 0.15, 0.28)
    head_h = U(rng, 0.8, 1.2)
    parts = [box((w, frame_h - 0.1, l), (0, 0.1 + (frame_h - 0.1) / 2, 0)),
             box((w - 0.04, matt_t, l - 0.06), (0, frame_h + matt_t / 2, -0.02)),
             box((w + 0.04, head_h, 0.06), (0, head_h / 2, l / 2 + 0.03))]
    parts += _legs(rng, w, l, 0.1, 0.05, 0.06, False)
    if rng.random() < 0.4:
        parts.append(box((w + 0.04, frame_h + 0.15, 0.05), (0, (frame_h + 0.15) / 2, -l / 2 - 0.025)))
    for k in range(1 if style == "single" else 2):
        x = 0 if style == "single" else (k - 0.5) * w / 2
        parts.append(ellipsoid((w / (2.6 if style == "single" else 5), 0.07, 0.17), (x, frame_h + matt_t + 0.05, l / 2 - 0.25)))
    return parts, style, dict(w=w, l=l)


def lamp(rng):
    style = rng.choice(["floor", "table", "desk_arm"], p=[0.45, 0.35, 0.2])
    if style == "desk_arm":
        base = U(rng, 0.07, 0.11)
        arm = U(rng, 0.3, 0.45)
        a = U(rng, 0.3, 0.7)
        parts = [cylinder(base, 0.03, (0, 0.015, 0), 32),
                 box((0.02, arm, 0.02), (0, 0.03 + arm / 2 * np.cos(a), arm / 2 * np.sin(a)), tilt_x=a),
                 box((0.02, arm * 0.8, 0.02), (0, 0.03 + arm * np.cos(a) + arm * 0.3, arm * np.sin(a) - arm * 0.25), tilt_x=-0.9),
                 frustum(0.03, 0.07, 0.1, (0, 0.03 + arm * np.cos(a) + arm * 0.55, arm * np.sin(a) - arm * 0.55), 24)]
        return parts, style, dict(arm=arm)
    h = U(rng, 1.4, 1.8) if style == "floor" else U(rng, 0.35, 0.6)
    base = U(rng, 0.12, 0.2) if style == "floor" else U(rng, 0.06, 0.1)
    shade_h, shade_r = h * U(rng, 0.18, 0.3), U(rng, 0.12, 0.25) if style == "floor" else U(rng, 0.1, 0.18)
    parts = [cylinder(base, 0.03, (0, 0.015, 0), 32), cylinder(0.012, h - shade_h, (0, (h - shade_h) / 2, 0), 12)]
    top_r = shade_r * U(rng, 0.55, 0.9)
    outer = frustum(shade_r, top_r, shade_h, (0, h - shade_h / 2, 0), 40)
    parts.append(outer)
    if style == "table" and rng.random() < 0.5:
        parts.append(ellipsoid((base * 1.2, h * 0.2, base * 1.2), (0, h * 0.25, 0), 3))
    return parts, style, dict(h=h, shade_r=shade_r)


def plant(rng):
    style = rng.choice(["potted_bush", "potted_tree"], p=[0.6, 0.4])
    pot_h, pot_r = U(rng, 0.2, 0.45), U(rng, 0.12, 0.25)
    parts = [frustum(pot_r * U(rng, 0.65, 0.85), pot_r, pot_h, (0, pot_h / 2, 0), 32)]
    if style == "potted_tree":
        trunk = U(rng, 0.5, 1.2)
        parts.append(cylinder(0.02, trunk, (0, pot_h + trunk / 2, 0), 10))
        crown_y = pot_h + trunk
    else:
        crown_y = pot_h + U(rng, 0.1, 0.3)
    for _ in range(int(rng.integers(4, 9))):
        rad = U(rng, 0.1, 0.25)
        off = rng.normal(0, 0.12, 3) * [1, 0.6, 1]
        parts.append(ellipsoid((rad, rad * U(rng, 0.7, 1.1), rad), (off[0], crown_y + abs(off[1]), off[2]), 2))
    return parts, style, dict(pot_h=pot_h, pot_r=pot_r)


def piano(rng):
    w, h, d = U(rng, 1.4, 1.6), U(rng, 1.05, 1.3), U(rng, 0.5, 0.65)
    key_h = U(rng, 0.7, 0.76)
    parts = [box((w, h - 0.05, d * 0.55), (0, 0.05 + (h - 0.05) / 2, d * 0.225)),
             box((w - 0.1, 0.08, d * 0.45), (0, key_h, -d * 0.225)),
             box((w - 0.12, 0.015, 0.15), (0, key_h + 0.045, -d * 0.3)),
             box((w - 0.1, 0.2, 0.03), (0, key_h + 0.25, -0.02))]
    for sx in (-1, 1):
        parts.append(box((0.06, key_h, 0.06), (sx * (w / 2 - 0.05), key_h / 2, -d * 0.4)))
        parts.append(box((0.05, key_h + 0.05, d * 0.45), (sx * (w / 2 - 0.025), (key_h + 0.05) / 2, -d * 0.225)))
    parts.append(box((0.3, 0.05, 0.08), (0.2, 0.03, -d * 0.35)))  # pedals, off-centre as on real pianos
    return parts, "upright", dict(w=w, h=h, d=d)


@dataclass(frozen=True)
class Family:
    name: str
    catid: str
    build: Callable


FAMILIES = [
    Family("bathtub", "02808440", bathtub), Family("bookshelf", "02871439", bookshelf),
    Family("cabinet", "02933112", cabinet), Family("chair", "03001627", chair),
    Family("display", "03211117", display), Family("sofa", "04256520", sofa),
    Family("table", "04379243", table), Family("trash bin", "02747177", trash_bin),
    Family("bed", "02818832", bed), Family("lamp", "03636649", lamp),
    Family("plant", "03991062", plant), Family("piano", "03928116", piano),
]
FAMILY_BY_NAME = {f.name: f for f in FAMILIES}


# --------------------------------------------------------------------------- normalising and symmetry
def normalise(mesh: trimesh.Trimesh, rng) -> trimesh.Trimesh:
    """ShapeNet v2 frame: diagonal 1, the origin where a modeller might have left it (off the
    box centre, mostly along the height), the model still inside the unit box [-0.5, 0.5]^3
    that the distance fields cover."""
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / np.linalg.norm(hi - lo))
    room = 0.5 - (mesh.bounds[1] - mesh.bounds[0]) / 2  # how far the box may move and stay inside
    mesh.apply_translation(room * rng.uniform([-0.3, -0.9, -0.3], [0.3, 0.9, 0.3]))
    return mesh


SYMMETRY_TOLERANCE = 0.01  # of the (unit) diagonal


class _RotationProbe:
    """Dense surface samples of a mesh, to measure how far rotated copies fall from it."""

    def __init__(self, mesh: trimesh.Trimesh, seed: int = 0):
        lo, hi = mesh.bounds
        self.axis_x, self.axis_z = (lo[0] + hi[0]) / 2, (lo[2] + hi[2]) / 2
        # Dense enough that a sampling gap wider than the tolerance is vanishingly rare.
        n_ref = int(np.clip(mesh.area * 5e4, 20_000, 200_000))
        self.tree = cKDTree(np.asarray(trimesh.sample.sample_surface(mesh, n_ref, seed=seed)[0]))
        self.query = np.asarray(trimesh.sample.sample_surface(mesh, 4000, seed=seed + 1)[0])

    def deviation(self, angle: float) -> float:
        """Largest distance from the copy rotated by ``angle`` about the vertical axis
        through the box centre to the model's surface (model units)."""
        c, s = np.cos(angle), np.sin(angle)
        x, z = self.query[:, 0] - self.axis_x, self.query[:, 2] - self.axis_z
        rotated = np.stack([c * x + s * z + self.axis_x, self.query[:, 1], -s * x + c * z + self.axis_z], 1)
        return float(self.tree.query(rotated, k=1)[0].max())


def rotation_deviation(mesh: trimesh.Trimesh, angle: float, seed: int = 0) -> float:
    return _RotationProbe(mesh, seed).deviation(angle)


def symmetry_of(mesh: trimesh.Trimesh, tolerance: float = SYMMETRY_TOLERANCE) -> str:
    """The rotational symmetry about the vertical (+Y) axis that the geometry has."""
    probe = _RotationProbe(mesh)

    def matches(deg):
        return probe.deviation(np.radians(deg)) <= tolerance

    if not matches(180):
        return SYM_NONE
    if not matches(90):
        return SYM_ROTATE_UP_2
    if all(matches(a) for a in (10, 45, 137)):
        return SYM_ROTATE_UP_INF
    return SYM_ROTATE_UP_4


# --------------------------------------------------------------------------- drawing models
def model_id(family: str, seed: int, index: int) -> str:
    """A ShapeNet-like 32-hex id, stable for (family, seed, index)."""
    return hashlib.md5(f"scan2cad-synth/{family}/{seed}/{index}".encode()).hexdigest()


def make_model(family: str, seed: int, index: int) -> CadModel:
    """Draw model ``index`` of a family; the same arguments always give the same mesh."""
    fam = FAMILY_BY_NAME[family]
    rng = np.random.default_rng([seed, index, int(fam.catid)])
    parts, style, params = fam.build(rng)
    mesh = join(parts)
    real_size = mesh.bounds[1] - mesh.bounds[0]
    mesh = normalise(mesh, rng)
    return CadModel(fam.catid, family, str(style), model_id(family, seed, index), mesh, real_size,
                    symmetry_of(mesh), {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()})
