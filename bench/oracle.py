"""A correspondence predictor that knows the answer, from a scan's annotation.

It stands in for the network where one wants to measure what comes after it (alignment and
pruning) alone, as ``scan2cad bench --oracle`` does, and in tests of the pipeline. For each
keypoint and CAD model: if the keypoint lies on an annotated instance of that model (within
its box and two DF voxels of its surface), compatibility 1, the heatmap the network is trained
to predict (a Gaussian at the keypoint's place in the CAD grid, symmetric copies included)
and the instance's scale; otherwise compatibility 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.annotations import ScanAnnotation
from ..core.cad_df import DF_DIM, cad_to_df_grid
from ..core.geometry import transform_points
from ..core.pipeline import CadModel
from ..core.scan_sdf import ScanSDF
from ..model.samples import heatmap_target


@dataclass
class OraclePairs:
    compatibility: np.ndarray
    threshold: float
    pairs: np.ndarray
    heatmaps: np.ndarray
    scales: np.ndarray


class OraclePredictor:
    def __init__(self, annotation: ScanAnnotation, cads: list[CadModel]):
        """``cads[m]``: the model whose field is the m-th passed to predict. The annotation's
        poses are of the files' frames, the fields of the CAD frame (``CadModel.to_cad``)."""
        self.annotation = annotation
        self.model_keys = [c.key for c in cads]
        self.file_to_cad = [np.eye(4) if c.to_cad is None else np.asarray(c.to_cad, dtype=np.float64) for c in cads]

    def predict(self, scan: ScanSDF, keypoints: np.ndarray, cad_dfs: np.ndarray, min_compatibility: float = 0.5,
                max_pairs: int | None = None) -> OraclePairs:
        from scipy.ndimage import map_coordinates

        keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
        compat = np.zeros((len(keypoints), len(self.model_keys)), dtype=np.float32)
        heatmaps, scales, pairs = [], [], []
        for m, key in enumerate(self.model_keys):
            for inst in (x for x in self.annotation.models if x.key == key):
                M = self.annotation.cad_to_scan(inst) @ np.linalg.inv(self.file_to_cad[m])
                local = transform_points(np.linalg.inv(M), keypoints)
                grid = cad_to_df_grid(local)
                inside = np.all((grid >= 0) & (grid <= DF_DIM - 1), axis=1)
                centre = transform_points(self.file_to_cad[m], np.asarray(inst.center, dtype=np.float64)[None])[0]
                near = np.zeros(len(keypoints), dtype=bool)
                near[inside] = map_coordinates(cad_dfs[m], grid[inside].T, order=1) < 2.0
                for k in np.flatnonzero(near & (compat[:, m] == 0)):
                    compat[k, m] = 1.0
                    heatmaps.append(heatmap_target(local[k], inst.sym, centre))
                    scales.append(np.linalg.norm(M[:3, :3], axis=0))
                    pairs.append((k, m))
        order = np.argsort([-compat[k, m] for k, m in pairs], kind="stable")
        if max_pairs is not None:
            order = order[:max_pairs]
        return OraclePairs(compat, 0.5, np.array([pairs[i] for i in order], dtype=np.int64).reshape(-1, 2),
                           np.array([heatmaps[i] for i in order], dtype=np.float32).reshape(-1, *(DF_DIM,) * 3),
                           np.array([scales[i] for i in order], dtype=np.float32).reshape(-1, 3))
