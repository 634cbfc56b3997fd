"""A .glb of posed CAD models without Blender (trimesh's glTF writer), laid out as Blender's
exporter lays out the scenes of ``blender/scene.py``, so either file serves the same reader:

- one node per alignment, named ``<category>.<index:03d>`` (index = position in the result),
  meshes named ``<category>.<id_cad[:8]>`` and shared between instances of a model;
- glTF is +Y up: a node's matrix is ``C M C^-1`` for the pose M and the mesh holds ``C v``
  for the raw CAD vertices v (C: (x, y, z) -> (x, z, -y)), as Blender's exporter writes them;
- node extras carry the same ``scan2cad_*`` properties (model, symmetry, scores).
"""
from __future__ import annotations

from pathlib import Path

from .categories import category_name
from .fileio import atomic_output
from .geometry import Z_UP_TO_Y_UP, z_up_to_y_up
from .meshes import load_cad_mesh
from .results import Alignment


def node_name(alignment: Alignment, index: int) -> str:
    """The name of a placed model's node (and Blender object): ``<category>.<index:03d>``."""
    return f"{category_name(alignment.catid)}.{index:03d}"


def mesh_name(alignment: Alignment) -> str:
    """The name of a model's mesh, shared by its instances: ``<category>.<id_cad[:8]>``."""
    return f"{category_name(alignment.catid)}.{alignment.id_cad[:8]}"


def write_alignments_glb(path: str | Path, alignments: list[Alignment]) -> Path:
    """Write the alignments' CAD models, posed, to ``path`` (atomically)."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ValueError(f"{path}: the export file must end in .glb")
    if not alignments:
        raise ValueError("nothing to export: no placed CAD models")
    scene = trimesh.Scene()
    meshes: dict[str, trimesh.Trimesh] = {}
    for i, a in enumerate(alignments):
        category = category_name(a.catid)
        if a.key not in meshes:
            if not a.cad_path or not Path(a.cad_path).is_file():
                raise FileNotFoundError(f"CAD model {a.catid}/{a.id_cad}: its file {a.cad_path!r} is missing")
            data = load_cad_mesh(a.cad_path)
            meshes[a.key] = trimesh.Trimesh(data.vertices @ Z_UP_TO_Y_UP[:3, :3].T, data.faces, process=False)
        extras = {"scan2cad_key": a.key, "scan2cad_index": i, "scan2cad_category": category, "scan2cad_catid": a.catid,
                  "scan2cad_id_cad": a.id_cad, "scan2cad_sym": a.sym, "scan2cad_center": [float(c) for c in a.center],
                  "scan2cad_bbox": [float(c) for c in a.bbox],
                  **{f"scan2cad_{k}": float(v) for k, v in a.scores.items()}}
        geom_name = mesh_name(a)
        if geom_name not in scene.geometry:
            scene.add_geometry(meshes[a.key], node_name=node_name(a, i), geom_name=geom_name,
                               transform=z_up_to_y_up(a.pose.matrix()), metadata=extras)
        else:  # another instance of a model: a node of its own over the same mesh
            scene.graph.update(frame_to=node_name(a, i), frame_from=scene.graph.base_frame, geometry=geom_name,
                               matrix=z_up_to_y_up(a.pose.matrix()), metadata=extras)
    data = scene.export(file_type="glb")
    with atomic_output(path, "wb") as f:
        f.write(data)
    return path
