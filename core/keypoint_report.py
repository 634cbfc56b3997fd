"""How well Harris keypoints cover the annotated objects of a dataset: the figures the
detector is tuned by (keypoints per scene, share of objects with at least 4 on them)."""
from __future__ import annotations

import itertools
import time
from dataclasses import asdict, replace

import numpy as np

from .datasets import Dataset
from .geometry import transform_points
from .keypoints import HarrisSettings, harris_keypoints, keypoints_on_objects
from .meshes import load_cad_mesh
from .scan_sdf import load_dataset_scan_sdf


def _object_surfaces(dataset: Dataset, id_scan: str, per_object: int = 3000) -> list[np.ndarray]:
    import trimesh

    scan = dataset.annotation(id_scan)
    library = dataset.library()
    surfaces = []
    for m in scan.models:
        cad = load_cad_mesh(library.get(m.catid, m.id_cad).path)
        pts = trimesh.sample.sample_surface(trimesh.Trimesh(cad.vertices, cad.faces, process=False), per_object, seed=0)[0]
        surfaces.append(transform_points(scan.cad_to_scan(m), pts))
    return surfaces


def keypoint_report(dataset: Dataset, scan_ids: list[str], settings_list: list[HarrisSettings]) -> list[dict]:
    """For each setting: keypoints per scene and the share of objects with >= 4 keypoints on them."""
    cache = {i: (load_dataset_scan_sdf(dataset, i), _object_surfaces(dataset, i)) for i in scan_ids}
    rows = []
    for settings in settings_list:
        counts, per_object, seconds = [], [], []
        for id_scan in scan_ids:
            sdf, surfaces = cache[id_scan]
            started = time.perf_counter()
            kp = harris_keypoints(sdf, settings)
            seconds.append(time.perf_counter() - started)
            counts.append(len(kp.positions))
            per_object.extend(keypoints_on_objects(kp.positions, surfaces).tolist())
        per_object = np.asarray(per_object)
        rows.append({"settings": asdict(settings), "scenes": len(scan_ids), "objects": int(len(per_object)),
                     "keypoints_per_scene_median": float(np.median(counts)),
                     "keypoints_per_scene_mean": float(np.mean(counts)),
                     "objects_with_4_or_more": float(np.mean(per_object >= 4)) if len(per_object) else 0.0,
                     "objects_with_1_or_more": float(np.mean(per_object >= 1)) if len(per_object) else 0.0,
                     "keypoints_on_objects_share": float(per_object.sum() / max(sum(counts), 1)),
                     "seconds_per_scene_median": float(np.median(seconds))})
    return rows


def tuning_grid(base: HarrisSettings = HarrisSettings()) -> list[HarrisSettings]:
    grid = itertools.product([1.5, 2.0], [0.0, 0.0005, 0.001, 0.003], [0.0003, 0.001, 0.01], [0.08, 0.12])
    return [replace(base, sigma=s, k=k, relative_threshold=t, min_spacing=d) for s, k, t, d in grid]
