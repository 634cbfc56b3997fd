"""Mesh files in, plain arrays out, with clear errors for what users actually bring.

Scans (.ply / .obj / .glb / .gltf) are returned in scan coordinates, metres, +Z up:
PLY and OBJ numbers are taken as they are (ScanNet's ``_vh_clean_2.ply`` is already
in that frame) unless the caller says the file is +Y up; glTF files are +Y up by
definition. A +Y-up scan is turned to +Z up the way Blender's importers turn one. CAD
models are returned in their raw frame, as stored.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError
from .geometry import Z_UP_TO_Y_UP

SCAN_SUFFIXES = (".ply", ".obj", ".glb", ".gltf")
CAD_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")
# A room-scale scan wider than this is in the wrong unit (cm or mm), not a big room.
MAX_SCAN_EXTENT_M = 200.0


@dataclass
class MeshData:
    vertices: np.ndarray            # (N, 3) float64
    faces: np.ndarray               # (M, 3) int64
    colors: np.ndarray | None = None  # (N, 4) uint8 RGBA per vertex, or None

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(0), self.vertices.max(0)])


def load_mesh(path: str | Path) -> MeshData:
    """Read a triangle mesh; raises FileNotFoundError or FormatError naming the file."""
    import trimesh  # imported here: registering the add-on must not need it

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    suffix = path.suffix.lower()
    if suffix not in CAD_SUFFIXES:
        raise FormatError(path, "", f"unsupported mesh type {suffix!r} (use one of {', '.join(CAD_SUFFIXES)})")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    except Exception as e:  # trimesh raises many kinds for corrupt files
        raise FormatError(path, "", f"cannot read mesh: {type(e).__name__}: {e}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0 or len(loaded.faces) == 0:
        raise FormatError(path, "", "the file holds no triangles")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if not np.all(np.isfinite(vertices)):
        raise FormatError(path, "vertices", "contain NaN or infinite coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise FormatError(path, "faces", "reference vertices that do not exist")
    colors = None
    if loaded.visual is not None and loaded.visual.kind == "vertex":
        vc = np.asarray(loaded.visual.vertex_colors)
        if vc.shape == (len(vertices), 4):
            colors = vc.astype(np.uint8)
    return MeshData(vertices, faces, colors)


UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES = ("z", "y")
GLTF_SUFFIXES = (".glb", ".gltf")
MIN_SCAN_EXTENT_M = 0.1


def scan_size_problem(vertices: np.ndarray) -> tuple[str, str | None] | None:
    """What is wrong with the size of a scan in metres, and the unit ("cm" or "mm") that
    would make it room-sized; None for a plausible room."""
    extent = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    if extent > MAX_SCAN_EXTENT_M:
        # The unit that makes it room-sized (a diagonal of a metre or more) is the likely one.
        unit = "mm" if extent * UNITS["mm"] >= 1.0 else "cm"
        name = {"mm": "millimetres", "cm": "centimetres"}[unit]
        return f"the scan spans {extent:.0f} m, too big for a room: it looks like {name}", unit
    if extent < MIN_SCAN_EXTENT_M:
        return f"the scan spans only {extent:.3f} m: a degenerate scan, or not in metres", None
    return None


def load_scan_mesh(path: str | Path, units: str = "m", unit_hint: str = "--units {unit}",
                   up: str | None = None) -> MeshData:
    """A scan mesh in scan coordinates (metres, +Z up), checked for a plausible unit.

    ``units``: what the file's numbers are in ("m", "cm" or "mm"); they are converted to metres.
    ``unit_hint``: how the caller's user gives the unit, named in the error for a scan that
    looks like centimetres or millimetres. ``up``: the axis that points up in the file's
    numbers, "z" or "y" (OBJ files often are +Y up: Blender's OBJ writer by default); None:
    +Y for glTF, as its specification says, +Z for PLY and OBJ."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise FormatError(path, "", f"unsupported scan type {path.suffix!r} (use one of {', '.join(SCAN_SUFFIXES)})")
    if units not in UNITS:
        raise ValueError(f"unknown unit {units!r}: use one of {', '.join(UNITS)}")
    if up is not None and up not in UP_AXES:
        raise ValueError(f"unknown up axis {up!r}: use one of {', '.join(UP_AXES)}")
    mesh = load_mesh(path)
    if _scan_file_up(suffix, up) == "y":
        mesh.vertices = mesh.vertices @ Z_UP_TO_Y_UP[:3, :3]  # inverse of the +Z-up to +Y-up rotation
    mesh.vertices *= UNITS[units]
    problem = scan_size_problem(mesh.vertices)
    if problem is not None:
        message, unit = problem
        if unit:
            message += f" (convert it, or give its unit: {unit_hint.format(unit=unit)})"
        raise FormatError(path, "vertices", message)
    return mesh


def _scan_file_up(suffix: str, up: str | None) -> str:
    return up or ("y" if suffix in GLTF_SUFFIXES else "z")


def scan_file_to_scan(path: str | Path, units: str = "m", up: str | None = None) -> np.ndarray:
    """4x4 from a scan mesh file's numbers to the scan coordinates :func:`load_scan_mesh` gives
    (metres, +Z up). Results are in those; the inverse takes them back to the file's frame."""
    M = np.eye(4)
    if _scan_file_up(Path(path).suffix.lower(), up) == "y":
        M[:3, :3] = Z_UP_TO_Y_UP[:3, :3].T
    M[:3, :3] *= UNITS[units]
    return M


def load_cad_mesh(path: str | Path) -> MeshData:
    """A CAD model in its raw frame (ShapeNet convention: +Y up, front -Z)."""
    return load_mesh(path)


CAD_UP_AXES = ("y", "z")
# ShapeNet's model_normalized boxes have a diagonal of 1 to rounding; a model within 2 % of it
# keeps its size.
_UNIT_DIAGONAL_TOLERANCE = 0.02


def cad_normaliser(vertices: np.ndarray, up: str = "y") -> np.ndarray:
    """4x4 from a CAD file's frame to the frame the network and the distance field see:
    ShapeNet's model_normalized orientation and size (+Y up, box diagonal 1), centred on the
    model's box.

    A +Z-up file (``up="z"``: PLY and STL from CAD tools, ModelNet) is turned to +Y up. A
    model of another size (metres, millimetres) is scaled to a unit diagonal. Every model,
    ShapeNet's own too, is moved so that its box centre is the origin: ShapeNet leaves the
    origin where the modeller put it, often near the bottom of the box, and the network finds
    correspondences better for a model in the middle of its field than for one near the
    field's edge (docs/BENCHMARKS.md, "CAD models centred in their fields"). The front stays
    where it is: the alignment searches the heading."""
    if up not in CAD_UP_AXES:
        raise ValueError(f"unknown up axis {up!r} for CAD models: use one of {', '.join(CAD_UP_AXES)}")
    turn = Z_UP_TO_Y_UP if up == "z" else np.eye(4)
    turned = np.asarray(vertices, dtype=np.float64) @ turn[:3, :3].T
    lo, hi = turned.min(0), turned.max(0)
    diagonal = float(np.linalg.norm(hi - lo))
    if not diagonal > 0:
        raise ValueError("the model is a single point")
    size = 1.0 if abs(diagonal - 1.0) <= _UNIT_DIAGONAL_TOLERANCE else 1.0 / diagonal
    normaliser = np.diag([size] * 3 + [1.0])
    normaliser[:3, 3] = -size * (lo + hi) / 2
    return normaliser @ turn


def cad_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(center, half extents) of the axis-aligned box of raw CAD vertices, as the annotations store them."""
    lo, hi = vertices.min(0), vertices.max(0)
    return (lo + hi) / 2.0, (hi - lo) / 2.0
