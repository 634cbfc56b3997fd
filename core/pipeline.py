"""One function from a scan and a set of CAD models to posed models: :func:`align_scene`.

Stages (each its own module, timed here): scan SDF (voxelisation) -> Harris keypoints ->
correspondences (the predictor: compatibility of every keypoint with every model, Otsu
filter, heatmaps and scales of the kept pairs) -> 9-DoF alignment (LM on heatmap pyramids,
all restarts at once) -> refinement (LM on the scan's SDF, all candidates at once) ->
pruning (observed space, ranking by surface fit, 0.3 m suppression).

The predictor is an argument (``core`` never imports ``model``): anything with
``predict(scan, keypoints, cad_dfs, min_compatibility=..., max_pairs=...)`` returning an
object with ``compatibility`` (K, M), ``pairs`` (P, 2), ``heatmaps`` (P, 32, 32, 32) and
``scales`` (P, 3). ``model.inference.Predictor`` is the network's.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from .alignment import AlignSettings, ModelCorrespondences, align_models
from .cad_df import cached_distance_field
from .candidate_ranker import candidate_features
from .geometry import SYM_NONE, Pose, affine_inverse, transform_points
from .keypoints import HarrisSettings, harris_keypoints
from .meshes import SCAN_SUFFIXES, MeshData, cad_box, cad_normaliser, load_cad_mesh, scan_file_to_scan
from .pruning import PruneSettings, cad_surface_points, facing_models, in_the_running, prune
from .refinement import RefineSettings, distinct, refine_on_scan, shortlist
from .results import Alignment, AlignmentResult
from .scan_sdf import ScanSDF, load_scan_sdf

STAGES = ("voxelize", "keypoints", "correspondences", "alignment", "refinement", "pruning")


class CorrespondencePredictor(Protocol):
    def predict(self, scan: ScanSDF, keypoints: np.ndarray, cad_dfs: np.ndarray, min_compatibility: float = 0.5,
                max_pairs: int | None = None): ...


class Cancelled(Exception):
    """Raised by :func:`align_scene` when its ``cancel`` callback says stop."""


@dataclass
class CadModel:
    """One CAD model to place: its identity, its 32^3 distance field and its box, in the CAD
    frame (ShapeNet's model_normalized orientation and size; a model file is mapped into it,
    centred on its box, by ``to_cad``)."""

    catid: str
    id_cad: str
    df: np.ndarray                  # (32, 32, 32) voxel units
    center: np.ndarray              # AABB centre of the CAD-frame vertices
    bbox: np.ndarray                # AABB half extents
    sym: str = SYM_NONE
    path: str = ""
    max_count: int | None = None    # at most this many placements (e.g. the scan's cad_appearances)
    to_cad: np.ndarray | None = None  # 4x4 from the file's own frame to the CAD frame; None: the same

    @property
    def key(self) -> str:
        return f"{self.catid}_{self.id_cad}"

    def mesh(self) -> MeshData:
        """The model's mesh in the CAD frame."""
        mesh = load_cad_mesh(self.path)
        if self.to_cad is not None:
            mesh.vertices = transform_points(self.to_cad, mesh.vertices)
        return mesh

    def alignment(self, pose: Pose, scores: dict[str, float]) -> Alignment:
        """A placement (``pose``: CAD frame -> scan) as an :class:`Alignment` of the file's own
        frame, the one its mesh file is read in (by the glTF writer, Blender, the benchmark CSV).
        The symmetry tag keeps its meaning: turns about the CAD frame's up axis."""
        if self.to_cad is None:
            return Alignment(self.catid, self.id_cad, pose, self.center, self.bbox, self.sym, scores, self.path)
        back = affine_inverse(self.to_cad)
        # to_cad turns by a quarter at most, so the CAD box maps to the file's axis-aligned box.
        center = transform_points(back, self.center[None])[0]
        bbox = np.abs(back[:3, :3]) @ self.bbox
        return Alignment(self.catid, self.id_cad, Pose.from_matrix(pose.matrix() @ self.to_cad), center, bbox,
                         self.sym, scores, self.path)


def load_cad_model(path: str | Path, catid: str, id_cad: str, sym: str = SYM_NONE, max_count: int | None = None,
                   cache_dir: str | Path | None = None, up: str = "y") -> CadModel:
    """A CAD model from its mesh file; its distance field is computed once and cached by content.

    ``up``: the axis up in the file ("y": ShapeNet's; "z"). The file is mapped into the CAD
    frame (:func:`meshes.cad_normaliser`: turned, scaled, centred on its box), and its
    placements come back in the file's own frame."""
    mesh = load_cad_mesh(path)
    try:
        to_cad = cad_normaliser(mesh.vertices, up)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    mesh.vertices = transform_points(to_cad, mesh.vertices)
    center, bbox = cad_box(mesh.vertices)
    if not np.all(bbox > 0):
        raise ValueError(f"{path}: the model is flat or a point (box half extents {bbox.round(4).tolist()})")
    df = cached_distance_field(path, cache_dir, to_cad, cad_mesh=mesh)
    return CadModel(catid, id_cad, df, center, bbox, sym, str(path), max_count, to_cad)


@dataclass
class PipelineSettings:
    keypoints: HarrisSettings = field(default_factory=HarrisSettings)
    align: AlignSettings = field(default_factory=AlignSettings)
    refine: RefineSettings = field(default_factory=RefineSettings)
    # The pipeline ranks with the learned ranker too; PruneSettings alone leave it off.
    prune: PruneSettings = field(default_factory=lambda: PruneSettings(ranker="default"))
    min_compatibility: float = 0.5   # pairs below it are never kept, whatever Otsu says
    max_pairs: int | None = 4000     # decoded pairs at most (the best by compatibility)
    scan_units: str = "m"            # unit of a scan mesh's numbers: m, cm or mm
    scan_up: str | None = None       # axis up in a scan mesh's numbers: z, y, or None (the file type's own)


class StageClock:
    """Called as each stage of a run ends: keeps its seconds, reports progress as the share of
    ``stages`` done, and raises :class:`Cancelled` when ``cancel()`` says stop."""

    def __init__(self, stages: tuple[str, ...], progress: Callable[[str, float], None] | None = None,
                 cancel: Callable[[], bool] | None = None):
        self.stages, self.progress, self.cancel = stages, progress, cancel
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = now - self._last
        self._last = now
        if self.progress:
            self.progress(stage, (self.stages.index(stage) + 1) / len(self.stages))
        if self.cancel and self.cancel():
            raise Cancelled(f"cancelled after {stage}")


def prepare_scan(scan: ScanSDF | str | Path, units: str = "m", up: str | None = None) -> tuple[ScanSDF, str, np.ndarray]:
    """The scan as an SDF (voxelising a mesh, reading a ``.vox``), its path and the 4x4 from its
    file's numbers to the scan coordinates (metres, +Z up; a ``.vox`` is in them already); an
    error for a scan with no observed surface."""
    scan_path = "" if isinstance(scan, ScanSDF) else str(scan)
    file_to_scan = np.eye(4)
    if not isinstance(scan, ScanSDF):
        scan = load_scan_sdf(scan, units=units, up=up)
        if Path(scan_path).suffix.lower() in SCAN_SUFFIXES:
            file_to_scan = scan_file_to_scan(scan_path, units, up)
    observed = int(np.count_nonzero(scan.surface_mask()))
    if observed == 0:
        raise ValueError(f"{scan_path or 'the scan'}: no observed surface (an empty or degenerate scan)")
    return scan, scan_path, file_to_scan


def align_scene(scan: ScanSDF | str | Path, cads: list[CadModel], predictor: CorrespondencePredictor,
                settings: PipelineSettings = PipelineSettings(), id_scan: str = "",
                progress: Callable[[str, float], None] | None = None,
                cancel: Callable[[], bool] | None = None, keep_candidates: bool = False) -> AlignmentResult:
    """Posed CAD models for a scan (an SDF, a release ``.vox`` or a mesh file), best first.

    With ``keep_candidates`` the result also holds every candidate that pruning ranked, placed
    or not, with its ranker features (``candidates``, ``candidate_features``): what
    ``scan2cad bench --candidates`` writes to train a ranker on.

    ``progress(stage, fraction_done)`` is called as stages finish; when ``cancel()`` returns
    True the run stops at the next stage boundary with :class:`Cancelled`. The same inputs
    give the same result (every stage is deterministic)."""
    if not cads:
        raise ValueError("no CAD models to align: give at least one")
    done = StageClock(STAGES, progress, cancel)
    seconds = done.seconds

    scan, scan_path, file_to_scan = prepare_scan(scan, settings.scan_units, settings.scan_up)
    done("voxelize")

    keypoints = harris_keypoints(scan, settings.keypoints).positions
    done("keypoints")

    dfs = np.stack([c.df for c in cads]).astype(np.float32)
    pred = predictor.predict(scan, keypoints, dfs, min_compatibility=settings.min_compatibility,
                             max_pairs=settings.max_pairs)
    pairs = np.asarray(pred.pairs).reshape(-1, 2)
    per_model = []
    for m in range(len(cads)):
        sel = np.flatnonzero(pairs[:, 1] == m)
        kp = pairs[sel, 0]
        per_model.append(ModelCorrespondences(keypoints[kp], np.asarray(pred.heatmaps)[sel], np.asarray(pred.scales)[sel],
                                              np.asarray(pred.compatibility)[kp, m], cads[m].center))
    done("correspondences")

    candidates = align_models(per_model, settings.align)
    done("alignment")

    refine = settings.refine
    candidates = [candidates[i] for i in distinct([c.model for c in candidates], [c.pose for c in candidates],
                                                  [c.support for c in candidates], [c.energy for c in candidates],
                                                  refine.copy_metres, refine.copy_degrees, refine.copy_scale)]
    candidates = [candidates[i] for i in shortlist([c.model for c in candidates], [c.support for c in candidates],
                                                   [c.energy for c in candidates], refine.max_candidates)]

    surfaces = [cad_surface_points(c.df, settings.prune.surface_level) for c in cads]
    models = [c.model for c in candidates]
    poses = refine_on_scan(scan, [c.pose for c in candidates], models, surfaces, refine)
    done("refinement")

    kept, fits = prune(scan, [p.matrix() for p in poses], models, surfaces, [(c.center, c.bbox) for c in cads],
                       [c.df for c in cads], settings.prune, caps=[c.max_count for c in cads],
                       supports=[c.support for c in candidates], catids=[c.catid for c in cads],
                       compatibilities=[c.compatibility for c in candidates], energies=[c.energy for c in candidates])

    def placed(i: int) -> Alignment:
        c, fit, cad = candidates[i], fits[i], cads[candidates[i].model]
        scores = {"confidence": fit.confidence, "observed_share": fit.observed_share, "misfit": fit.misfit,
                  "surface_fit": fit.surface_fit, "inlier_share": fit.inlier_share,
                  "explained_share": fit.explained_share, "front_openness": fit.front_openness,
                  "structure_share": fit.structure_share,
                  "compatibility": c.compatibility, "energy": c.energy,
                  "support": float(c.support)}
        if fit.right_probability is not None:
            scores["right_probability"] = fit.right_probability
        return cad.alignment(poses[i], scores)

    alignments = [placed(i) for i in kept]
    done("pruning")
    ranked, features = [], None
    if keep_candidates:
        ranked = in_the_running(fits, [c.support for c in candidates], settings.prune)
        facing = facing_models(models, [c.catid for c in cads], settings.prune)
        features = candidate_features([fits[i] for i in ranked], [candidates[i].support for i in ranked],
                                      [candidates[i].compatibility for i in ranked],
                                      [candidates[i].energy for i in ranked], facing[ranked])

    info = {"seconds": seconds, "keypoints": int(len(keypoints)), "pairs_kept": int(len(pairs)),
            "pairs_tested": int(len(keypoints) * len(cads)), "compatibility_threshold": float(pred.threshold),
            "candidates": len(candidates), "cad_models": len(cads), "scan_voxels": list(scan.shape)}
    return AlignmentResult(id_scan, alignments, scan_path, info, file_to_scan,
                           candidates=[placed(i) for i in ranked], candidate_features=features)
