"""Mesh primitives for the procedural CAD models, in a metre-scale frame that is +Y up
with the front facing -Z (the ShapeNet orientation).

Models are part soups, as ShapeNet models are: parts overlap and are not merged, and
nothing is watertight as a whole.
"""
from __future__ import annotations

import numpy as np
import trimesh

_Y_FROM_Z = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])  # +Z axis -> +Y axis


def _placed(mesh: trimesh.Trimesh, center, yaw: float = 0.0, tilt_x: float = 0.0) -> trimesh.Trimesh:
    if tilt_x:
        mesh.apply_transform(trimesh.transformations.rotation_matrix(tilt_x, [1, 0, 0]))
    if yaw:
        mesh.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 1, 0]))
    mesh.apply_translation(center)
    return mesh


def box(size, center, yaw: float = 0.0, tilt_x: float = 0.0) -> trimesh.Trimesh:
    """An axis-aligned box of ``size`` (x, y, z) centred at ``center``, optionally turned about Y / tilted about X."""
    return _placed(trimesh.creation.box(extents=np.asarray(size, dtype=np.float64)), center, yaw, tilt_x)


def cylinder(radius: float, height: float, center, sections: int = 24, tilt_x: float = 0.0) -> trimesh.Trimesh:
    """A closed cylinder standing on +Y."""
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(_Y_FROM_Z)
    return _placed(m, center, 0.0, tilt_x)


def tube(r_inner: float, r_outer: float, height: float, center, sections: int = 32) -> trimesh.Trimesh:
    """An open-ended thick-walled tube standing on +Y (bins, pots, shades)."""
    m = trimesh.creation.annulus(r_min=r_inner, r_max=r_outer, height=height, sections=sections)
    m.apply_transform(_Y_FROM_Z)
    return _placed(m, center)


def frustum(r_bottom: float, r_top: float, height: float, center, sections: int = 32) -> trimesh.Trimesh:
    """A closed truncated cone standing on +Y, centred at ``center``."""
    angles = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], 1)
    bottom = ring * [r_bottom, 0, r_bottom] + [0, -height / 2, 0]
    top = ring * [r_top, 0, r_top] + [0, height / 2, 0]
    vertices = np.vstack([bottom, top, [[0, -height / 2, 0], [0, height / 2, 0]]])
    i = np.arange(sections)
    j = (i + 1) % sections
    faces = np.vstack([
        np.stack([i, sections + j, j], 1), np.stack([i, sections + i, sections + j], 1),   # side
        np.stack([np.full(sections, 2 * sections), i, j], 1),                              # bottom cap
        np.stack([np.full(sections, 2 * sections + 1), sections + j, sections + i], 1),    # top cap
    ])
    m = trimesh.Trimesh(vertices, faces, process=False)
    m.fix_normals()
    return _placed(m, center)


def ellipsoid(radii, center, subdivisions: int = 2) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    m.apply_scale(np.asarray(radii, dtype=np.float64))
    return _placed(m, center)


def join(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One mesh of all parts (a soup: overlaps kept, vertices not merged)."""
    return trimesh.util.concatenate(parts)
