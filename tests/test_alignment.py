"""Alignment (LM on heatmaps), pruning, CAD sets and the end-to-end pipeline."""
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import DEMO
from scan2cad.bench.oracle import OraclePredictor
from scan2cad.core.alignment import (UPRIGHT, AlignSettings, ModelCorrespondences, _yaw, align_models, heatmap_peaks,
                                    two_point_starts)
from scan2cad.core.cad_df import DF_VOXEL, cad_to_df_grid, distance_field
from scan2cad.core.cad_sets import cads_from_files, cads_from_library, name_of, random_pool
from scan2cad.core.candidate_ranker import FEATURES
from scan2cad.core.datasets import Dataset
from scan2cad.core.evaluate import evaluate
from scan2cad.core.geometry import Z_UP_TO_Y_UP, Pose, matrix_to_quat, quat_angle_deg, transform_points
from scan2cad.core.meshes import MeshData, cad_box, load_cad_mesh
from scan2cad.core.pipeline import Cancelled, align_scene, load_cad_model
from scan2cad.core.pruning import (PruneSettings, ScanSurface, cad_surface_points, explained_shares, fits_in_scan,
                                  front_openness, prune, select, suppress)
from scan2cad.core.refinement import RefineSettings, distinct, refine_on_scan, shortlist
from scan2cad.core.results import read_predictions_csv, read_result_json, write_predictions_csv
from scan2cad.core.room_structure import structure_voxels
from scan2cad.core.scan_sdf import ScanSDF, load_scan_sdf


_GRID = np.indices((32,) * 3).astype(np.float32)
SCAN_ID = "scene0000_00"


def gaussian_heatmap(point_cad, sigma=2.0):
    v = cad_to_df_grid(np.asarray(point_cad)[None])[0]
    return np.exp(-sum((_GRID[a] - v[a]) ** 2 for a in range(3)) / (2 * sigma ** 2)).astype(np.float32)


def posed_pairs(cad_points, pose: Pose, rng, noise=0.01):
    scan = pose.apply(cad_points) + rng.normal(0, noise, cad_points.shape)
    return scan, np.stack([gaussian_heatmap(p) for p in cad_points])


def upright_pose(yaw_deg, t, s):
    return Pose(t, matrix_to_quat(_yaw(np.array([np.radians(yaw_deg)]))[0] @ UPRIGHT), s)


def test_lm_recovers_a_9dof_pose_from_heatmaps():
    rng = np.random.default_rng(0)
    cad = rng.uniform(-0.4, 0.4, (12, 3)) * [1, 0.8, 0.6]
    truth = upright_pose(37, [2.0, 1.0, 0.4], [0.8, 1.1, 0.9])
    scan, heat = posed_pairs(cad, truth, rng)
    # The predicted scale is 10 % off. The default prior mostly keeps it (the network's scale
    # is steadier than its heatmaps), but the heatmaps pull it towards the truth; under a
    # weak prior they win.
    predicted = np.array([0.88, 1.21, 0.99])
    m = ModelCorrespondences(scan, heat, np.tile(predicted, (12, 1)), rng.uniform(0.5, 1, 12))
    # The four fixed headings and no two-point starts: the LM and the prior on their own.
    settings = AlignSettings(headings=4, two_point_starts=0)
    candidates = align_models([m], settings)
    assert len(candidates) == 12 * 4
    best = min(candidates, key=lambda c: c.energy)
    assert np.linalg.norm(best.pose.t - truth.t) < 0.02
    assert quat_angle_deg(best.pose.q, truth.q) < 2.0
    assert np.all(np.abs(best.pose.s - truth.s) < np.abs(predicted - truth.s))
    weak = min(align_models([m], replace(settings, scale_prior=1.0)), key=lambda c: c.energy)
    assert np.all(np.abs(weak.pose.s / truth.s - 1) < 0.05)
    assert best.support == 12 and best.compatibility == pytest.approx(m.compatibility.mean(), rel=1e-5)
    # Upright: every candidate keeps the CAD's +Y on the scan's +Z.
    for c in candidates:
        assert np.allclose(c.pose.R @ [0, 1, 0], [0, 0, 1], atol=1e-5)


def test_where_the_file_leaves_the_origin_does_not_change_the_placement():
    # The same model twice: once with its origin in its middle, once with the origin 8 voxels
    # above it (a multiple of every pyramid level's voxel, so the heatmaps are exact shifts).
    rng = np.random.default_rng(4)
    middle = rng.uniform(-0.25, 0.25, (16, 3)) * [1, 0.6, 0.6]
    d = np.array([0.0, -8 * DF_VOXEL, 0.0])
    truth = upright_pose(-20, [1.0, 2.0, 0.5], [1.2, 0.9, 1.0])
    scan, heat = posed_pairs(middle, truth, rng, noise=0.03)
    scales, compat = np.tile([1.1, 1.0, 0.95], (16, 1)), rng.uniform(0.5, 1, 16)
    centre = (middle.min(0) + middle.max(0)) / 2
    as_is = align_models([ModelCorrespondences(scan, heat, scales, compat, centre)])
    moved = align_models([ModelCorrespondences(scan, np.stack([gaussian_heatmap(p) for p in middle + d]), scales,
                                               compat, centre + d)])
    assert len(as_is) == len(moved) > 50
    shift = np.eye(4)
    shift[:3, 3] = d
    apart = np.array([np.abs(b.pose.matrix() @ shift - a.pose.matrix()).max() for a, b in zip(as_is, moved)])
    # A few restarts may part at a tie that float rounding breaks the other way; turned and
    # scaled about the origin, most placements differed by millimetres.
    assert np.mean(apart < 1e-4) > 0.9, np.round(apart, 4)
    best = [min(range(len(c)), key=lambda i: c[i].energy) for c in (as_is, moved)]
    assert best[0] == best[1] and apart[best[0]] < 1e-4


def test_starts_from_every_high_peak_of_multimodal_heatmaps():
    rng = np.random.default_rng(3)
    cad = rng.uniform(-0.4, 0.4, (12, 3)) * [0.35, 0.8, 0.6]
    truth = upright_pose(-20, [1.0, 2.0, 0.5], [0.9, 1.0, 1.1])
    scan, heat = posed_pairs(cad, truth, rng)
    # Each heatmap's highest peak is a decoy 0.3 along the CAD's x, as on models the network
    # never saw (a cabinet corner taken for its neighbour); the decoys agree on a wrong pose, and
    # the true point is each heatmap's second peak.
    decoys = cad + [0.3, 0, 0]
    heat = np.stack([0.8 * h + gaussian_heatmap(d) for h, d in zip(heat, decoys)])
    peaks = heatmap_peaks(heat, 3)
    assert all(len(p) == 2 for p in peaks)  # two local maxima each; the flat rest is not a peak
    assert np.allclose(peaks[0][0], decoys[0], atol=1 / 32) and np.allclose(peaks[0][1], cad[0], atol=1 / 32)
    m = ModelCorrespondences(scan, heat, np.tile(truth.s, (12, 1)), np.ones(12))

    def best_error(settings):
        candidates = align_models([m], settings)
        return len(candidates), min(np.linalg.norm(c.pose.t - truth.t) for c in candidates)

    # Four headings: none of them starts near the truth's -20 degrees from the decoys' point.
    count, error = best_error(AlignSettings(peaks=2, two_point_starts=0, headings=4))
    assert count == 12 * 2 * 4 and error < 0.02
    _, argmax_only = best_error(AlignSettings(peaks=1, two_point_starts=0, headings=4))  # every start on the decoys' pose
    assert argmax_only > 0.04


def test_pairs_of_correspondences_start_where_no_single_point_start_reaches():
    # A case where the single-point starts all end on the decoys or short of the truth (in most
    # seeds of this set-up some single-point start gets there anyway).
    rng = np.random.default_rng(7)
    cad = rng.uniform(-0.4, 0.4, (12, 3)) * [0.35, 0.8, 0.6]
    truth = upright_pose(45, [1.0, 2.0, 0.5], [0.9, 1.0, 1.1])  # halfway between the fixed headings
    scan, heat = posed_pairs(cad, truth, rng)
    decoys = cad + [0.3, 0, 0]   # the highest peaks agree on a wrong pose, as in the test above
    heat = np.stack([0.8 * h + gaussian_heatmap(d) for h, d in zip(heat, decoys)])
    m = ModelCorrespondences(scan, heat, np.tile(truth.s, (12, 1)), np.ones(12))

    def best(settings):
        candidates = align_models([m], settings)
        c = min(candidates, key=lambda c: np.linalg.norm(c.pose.t - truth.t))
        return len(candidates), np.linalg.norm(c.pose.t - truth.t), quat_angle_deg(c.pose.q, truth.q)

    _, single, _ = best(AlignSettings(two_point_starts=0, headings=4))
    assert single > 0.04
    count, error, angle = best(AlignSettings(two_point_starts=4, headings=4))
    assert 12 * 4 < count <= 12 * 4 + 4
    assert error < 0.02 and angle < 2.0
    # The hypotheses themselves: upright, one of them near the truth before any LM step.
    starts = two_point_starts(m, truth.s, AlignSettings(two_point_starts=4))
    assert 2 <= len(starts) <= 4
    assert min(np.linalg.norm(t - truth.t) for _, t in starts) < 0.05
    assert all(np.allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-6) for R, _ in starts)
    # Correspondences that cannot agree (a single scan point) give no hypothesis.
    lone = ModelCorrespondences(scan[:1], heat[:1], np.tile(truth.s, (1, 1)), np.ones(1))
    assert two_point_starts(lone, truth.s, AlignSettings(two_point_starts=4)) == []


def test_one_model_in_two_places_and_models_solved_together():
    rng = np.random.default_rng(1)
    cad = rng.uniform(-0.4, 0.4, (10, 3)) * [1, 0.8, 0.6]
    a, b = upright_pose(0, [0, 0, 0.4], [1, 1, 1]), upright_pose(120, [3, 1, 0.4], [1.2, 1.2, 1.2])
    sa, ha = posed_pairs(cad, a, rng)
    sb, hb = posed_pairs(cad, b, rng)
    other = upright_pose(-60, [-2, 2, 0.5], [0.7, 0.9, 0.7])
    so, ho = posed_pairs(cad[:6], other, rng)
    models = [ModelCorrespondences(np.vstack([sa, sb]), np.vstack([ha, hb]), np.ones((20, 3)), np.ones(20)),
              ModelCorrespondences(np.zeros((0, 3)), np.zeros((0, 32, 32, 32), np.float32), np.zeros((0, 3)), np.zeros(0)),
              ModelCorrespondences(so, ho, np.tile(other.s, (6, 1)), np.ones(6))]
    candidates = align_models(models)
    assert {c.model for c in candidates} == {0, 2}
    for truth, model in ((a, 0), (b, 0), (other, 2)):
        near = [c for c in candidates if c.model == model and np.linalg.norm(c.pose.t - truth.t) < 0.03]
        assert near and min(quat_angle_deg(c.pose.q, truth.q) for c in near) < 2.0
        assert max(c.support for c in near) >= (6 if model == 2 else 10)


def _box_scan(tmp_lo=-1.0, size=80, voxel=0.03, axis=2, level=0.0, side=1.0):
    """A scan SDF of one plane, by default a floor at z = 0: the side ``side`` (+1 or -1) of
    ``axis`` = ``level`` seen and free, the other side unseen."""
    idx = np.indices((size, size, size)).astype(np.float64)
    g2w = np.eye(4)
    g2w[:3, :3] *= voxel
    g2w[:3, 3] = tmp_lo
    height = side * (idx[axis] * voxel + tmp_lo - level)
    sdf = np.clip(height, -0.15, 0.15).astype(np.float32)
    known = height > -0.05
    return ScanSDF(np.where(known, sdf, -0.15).astype(np.float32), known, g2w)


def test_pruning_uses_observed_space_ranks_suppresses_and_caps():
    scan = _box_scan()
    # A flat plate near the bottom of the CAD box (CAD y = -0.5 + 1/60): the distance to it, in voxels.
    df = np.broadcast_to(np.abs(np.arange(32) - 1.0)[None, :, None], (32, 32, 32)).astype(np.float32)
    surface = cad_surface_points(df)
    assert len(surface) == 32 * 32 and np.allclose(surface[:, 1], -0.5 + 1 / 60)
    on_floor = upright_pose(0, [0, 0, 0.5 - 1 / 60], [1, 1, 1]).matrix()  # the plate lies on the floor
    floating = upright_pose(0, [0, 0, 0.62], [1, 1, 1]).matrix()    # 12 cm above it, in free space
    buried = upright_pose(0, [0, 0, -0.5], [1, 1, 1]).matrix()      # under the floor, unseen
    fits = fits_in_scan(scan, [surface], [on_floor, floating, buried], [0, 0, 0])
    assert fits[0].confidence > 0.9 and fits[0].observed_share > 0.99 and fits[0].inlier_share > 0.99
    assert fits[1].confidence < 0.3 and fits[1].inlier_share == 0.0 and fits[2].observed_share == 0.0
    # The scan's floor inside the plate's box lies on the plate; none of it is in the floating one's box.
    box = (np.array([0.0, -0.5 + 1 / 60, 0.0]), np.array([0.5, 0.1, 0.5]))
    floor = ScanSurface(scan)
    shares = explained_shares(floor, [df], [box], [on_floor, floating], [0, 0])
    assert shares[0] > 0.99 and shares[1] == 0.0
    # Ranked by surface fit; the buried one is rejected; the floating one is within 0.3 m of the
    # plate on the floor and is suppressed, unless the radius is smaller.
    candidates = [floating, buried, on_floor]
    kept, fits = prune(scan, candidates, [0, 0, 0], [surface], [box], [df])
    assert kept == [2] and fits[2].surface_fit > 0.99
    loose = PruneSettings(suppression_radius=0.05, min_surface_fit=0.0)
    kept, _ = prune(scan, candidates, [0, 0, 0], [surface], [box], [df], loose)
    assert kept == [2, 0]
    kept, _ = prune(scan, candidates, [0, 0, 0], [surface], [box], [df], loose, caps=[1])
    assert kept == [2]
    # The default acceptance drops the floating plate, which fits no surface, even when not suppressed.
    kept, _ = prune(scan, candidates, [0, 0, 0], [surface], [box], [df], PruneSettings(suppression_radius=0.05))
    assert kept == [2]
    # Two plates that fit the floor equally well: the one more correspondences support goes first.
    beside = upright_pose(0, [0, 0.35, 0.5 - 1 / 60], [1, 1, 1]).matrix()
    for supports, order in (([1, 9], [1, 0]), ([9, 1], [0, 1])):
        kept, _ = prune(scan, [on_floor, beside], [0, 0], [surface], [box], [df], supports=supports)
        assert kept == order


def test_selection_swaps_a_model_off_the_wrong_object_of_its_class():
    """Two monitors, A at x = 0 and B at x = 1 m, each model allowed once. A's model fits best
    on B: greedy keeps it there, which suppresses B's own model on B and uses up A's model, so
    one monitor of two is placed. The swap gives each object its own model."""
    centres = np.array([[1.0, 0, 0], [1.05, 0, 0], [0.0, 0, 0], [0.02, 0, 0]])
    models, caps = [0, 1, 0, 1], [1, 1, 1, 1]   # candidate 3: B's model on A, weak
    ranks = np.array([1.0, 0.9, 0.8, 0.1])
    order = np.argsort(-ranks)
    assert suppress(centres, order, 0.3, models, caps) == [0, 3]
    assert select(centres, order, ranks, 0.3, models, caps) == [1, 2]
    # Where the best candidate is worth more than what it blocks, it stays.
    ranks = np.array([1.0, 0.5, 0.4, 0.1])
    assert select(centres, np.argsort(-ranks), ranks, 0.3, models, caps) == [0, 3]
    # No caps, no groups: only the radius decides; a swap that frees nothing better is no swap.
    ranks = np.array([1.0, 0.9, 0.8, 0.1])
    assert select(centres, np.argsort(-ranks), ranks, 0.3) == [0, 2]
    assert select(centres[:1], [0], ranks[:1], 0.3) == [0] and select(centres, [], ranks, 0.3) == []


def test_pruning_figures_of_many_candidates_are_each_candidates_own(monkeypatch):
    """The figures come out of chunks of candidates grouped by model: each must be what that
    candidate alone gives, computed point by point here."""
    import scan2cad.core.pruning as pruning
    from scipy.ndimage import map_coordinates

    monkeypatch.setattr(pruning, "_POINTS_PER_CHUNK", 3000)     # several chunks a model
    scan = _box_scan()
    rng = np.random.default_rng(4)
    plate = np.broadcast_to(np.abs(np.arange(32) - 1.0)[None, :, None], (32, 32, 32)).astype(np.float32)
    ball = np.abs(np.linalg.norm(np.indices((32,) * 3) - 15.5, axis=0) - 9).astype(np.float32)
    dfs = [plate, ball]
    surfaces = [cad_surface_points(df) for df in dfs]
    boxes = [(np.array([0.0, -0.5 + 1 / 60, 0.0]), np.array([0.5, 0.1, 0.5])), (np.zeros(3), np.full(3, 0.3))]
    models = [1, 0, 0, 1, 0, 1, 0, 0]
    poses = []
    for m in models:   # resting on the floor, give or take a few centimetres: partial fits
        scale = rng.uniform(0.8, 1.25, 3)
        height = (0.5 - 1 / 60 if m == 0 else 0.3) * scale[1] + rng.uniform(-0.05, 0.05)
        poses.append(upright_pose(rng.uniform(0, 360), [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), height],
                                  scale).matrix())
    structure = structure_voxels(scan)
    fits = fits_in_scan(scan, surfaces, poses, models, structure=structure)
    shares = explained_shares(ScanSurface(scan), dfs, boxes, poses, models)
    openness = front_openness(scan, boxes, poses, models)
    surface_voxels = scan.grid_to_world(scan.surface_voxels())
    for M, m, fit, share, open_share in zip(poses, models, fits, shares, openness):
        values, known = scan.sample(surfaces[m] @ M[:3, :3].T + M[:3, 3])
        seen = known & (values > -scan.truncation)
        assert fit.observed_share == pytest.approx(seen.mean())
        assert fit.misfit == pytest.approx(np.mean(np.where(seen, values, 0.0) ** 2))
        fitting = seen & (np.abs(values) < 1.5 * scan.voxel)
        assert fit.inlier_share == pytest.approx(np.mean(fitting))
        on_floor = scan.sample_mask(structure, scan.nearest_voxels(surfaces[m] @ M[:3, :3].T + M[:3, 3]))
        assert fit.structure_share == pytest.approx((on_floor & fitting).sum() / max(fitting.sum(), 1))
        centre, half = boxes[m]
        local = (surface_voxels - M[:3, 3]) @ np.linalg.inv(M[:3, :3]).T
        scale = np.linalg.norm(M[:3, :3], axis=0)
        inner = np.maximum(half - 1.5 * scan.voxel / scale, 0.5 * half)
        local = local[np.all(np.abs(local - centre) <= inner, axis=1)]
        metres = map_coordinates(dfs[m], cad_to_df_grid(local).T, order=1, mode="nearest") * scale.mean() * DF_VOXEL
        assert share == pytest.approx(np.mean(metres < 1.5 * scan.voxel) if len(local) else 0.0)
        front = np.array([[x, y, 0.0] for x in np.linspace(-0.8, 0.8, 7) for y in np.linspace(-0.8, 0.8, 7)])
        slab = np.concatenate([centre + front * half - [0, 0, half[2] + d / scale[2]] for d in np.linspace(0.05, 0.3, 5)])
        values, known = scan.sample(slab @ M[:3, :3].T + M[:3, 3])
        assert open_share == pytest.approx(np.mean(known & (values > scan.voxel)))
    # Figures that tell the candidates apart, so that a mix-up would show.
    assert len({(round(f.inlier_share, 6), round(x, 6), round(y, 6)) for f, x, y in zip(fits, shares, openness)}) >= 5
    # The scan is a floor alone: whatever fits, fits on it.
    assert all(f.structure_share == (1.0 if f.inlier_share > 0 else 0.0) for f in fits)
    assert sum(f.inlier_share > 0 for f in fits) >= 3


def test_of_two_equally_fitting_turns_the_one_facing_observed_space_goes_first():
    scan = _box_scan(axis=1, level=0.5, side=-1.0)   # a wall at y = 0.5: the room (y < 0.5) seen and free
    # A thin upright plate (a screen) at CAD z = 1/30, flat against the wall in both poses:
    # facing the room (its CAD -Z front towards -y) and turned 180 degrees about the vertical.
    df = np.broadcast_to(np.abs(np.arange(32) - 16.0)[None, None, :], (32, 32, 32)).astype(np.float32)
    surface = cad_surface_points(df)
    box = (np.array([0.0, 0.0, 1 / 30]), np.array([0.5, 0.5, 0.05]))
    poses = []
    for yaw in (0.0, 180.0):
        R = upright_pose(yaw, [0, 0, 0], [1, 1, 1]).R
        poses.append(upright_pose(yaw, np.array([0.0, 0.5, 0.2]) - R @ box[0], [1, 1, 1]).matrix())
    facing = [P[1, :3] @ np.array([0, 0, -1.0]) < 0 for P in poses]   # front towards -y: the room
    room, wall = (0, 1) if facing[0] else (1, 0)
    openness = front_openness(scan, [box], [poses[room], poses[wall]], [0, 0])
    assert openness[0] > 0.99 and openness[1] == 0.0
    fits = fits_in_scan(scan, [surface], poses, [0, 0])
    assert all(f.inlier_share > 0.99 for f in fits)
    ordered = [poses[wall], poses[room]]   # the wall-facing one first: only the tie-break moves it
    kept, fits = prune(scan, ordered, [0, 0], [surface], [box], [df])
    assert kept == [1] and fits[1].front_openness > 0.99
    kept, _ = prune(scan, ordered, [0, 0], [surface], [box], [df], PruneSettings(front_weight=0.0))
    assert kept == [0]
    # It weighs less than a clear lead in heatmap support (sqrt(9 / 4) = 1.5 against exp(0.3)),
    # more than a slight one.
    kept, _ = prune(scan, ordered, [0, 0], [surface], [box], [df], supports=[9, 4])
    assert kept == [0]
    kept, _ = prune(scan, ordered, [0, 0], [surface], [box], [df], supports=[4, 3])
    assert kept == [1]
    # A display's front counts; a chair's does not (pushed in at a desk, it faces the desk).
    kept, _ = prune(scan, ordered, [0, 0], [surface], [box], [df], catids=["03211117"])
    assert kept == [1]
    kept, _ = prune(scan, ordered, [0, 0], [surface], [box], [df], catids=["03001627"])
    assert kept == [0]


@pytest.fixture(scope="module")
def demo_scan():
    data = Dataset(DEMO)
    return load_scan_sdf(data.scan_mesh_path(SCAN_ID))


def _demo_poses_off_the_truth():
    """The demo room's true poses, and starts 10 cm off, turned 8 degrees and 10 % too big
    (the heatmap poses' typical errors on new models), with each model's surface points."""
    data = Dataset(DEMO)
    annotation, library = data.annotation(SCAN_ID), data.library()
    truths, starts, surfaces = [], [], []
    for m in annotation.models:
        cad = load_cad_model(library.get(m.catid, m.id_cad).path, m.catid, m.id_cad)
        truth = Pose.from_matrix(annotation.cad_to_scan(m) @ np.linalg.inv(cad.to_cad))  # of the CAD frame
        truths.append(truth)
        starts.append(Pose(truth.t + [0.08, -0.06, 0.02], matrix_to_quat(_yaw(np.radians([8.0]))[0] @ truth.R),
                           truth.s * 1.1))
        surfaces.append(cad_surface_points(cad.df))
    return truths, starts, surfaces


def test_refinement_moves_perturbed_poses_onto_the_scan(demo_scan):
    truths, starts, surfaces = _demo_poses_off_the_truth()
    models = list(range(len(truths)))
    refined = refine_on_scan(demo_scan, starts, models, surfaces)
    before = np.array([np.linalg.norm(p.t - t.t) for p, t in zip(starts, truths)])
    after = np.array([np.linalg.norm(p.t - t.t) for p, t in zip(refined, truths)])
    assert np.all(after < before) and np.median(after) < 0.05, after.round(3)
    turned = [quat_angle_deg(p.q, t.q) for p, t in zip(refined, truths)]  # symmetric tables may stay turned
    assert np.median(turned) < 4.0, np.round(turned, 1)
    assert np.median([np.abs(p.s / t.s - 1).max() for p, t in zip(refined, truths)]) < 0.09
    unchanged = refine_on_scan(demo_scan, starts, models, surfaces, RefineSettings(iterations=0))
    assert [p.as_dict() for p in unchanged] == [p.as_dict() for p in starts]


def test_refinement_does_not_depend_on_where_the_file_leaves_the_origin(demo_scan):
    _, starts, surfaces = _demo_poses_off_the_truth()
    models = list(range(len(starts)))
    d = np.array([0.1, 0.3, -0.2])                 # every model's origin moved the same way
    moved_to_stored = np.eye(4)
    moved_to_stored[:3, 3] = -d
    as_is = refine_on_scan(demo_scan, starts, models, surfaces)
    moved = refine_on_scan(demo_scan, [Pose.from_matrix(p.matrix() @ moved_to_stored) for p in starts], models,
                           [s + d for s in surfaces])
    for a, b in zip(as_is, moved):
        np.testing.assert_allclose(b.matrix() @ np.linalg.inv(moved_to_stored), a.matrix(), atol=1e-4)


def test_refinement_gradient_is_the_central_difference_of_the_trilinear_sdf(demo_scan):
    from scipy.ndimage import map_coordinates

    from scan2cad.core.refinement import _ScanVolume

    rng = np.random.default_rng(3)
    surface = demo_scan.surface_voxels()
    # Near the surface (where the gradient matters) and at the grid's border (the zero padding).
    ijk = np.vstack([surface[rng.choice(len(surface), 400)] + rng.uniform(-2, 2, (400, 3)),
                     rng.uniform(-0.5, 1.0, (50, 3)) * np.array(demo_scan.shape)]).astype(np.float32)
    residual, gradient, seen = _ScanVolume(demo_scan).residuals(torch.from_numpy(
        demo_scan.grid_to_world(ijk)).float()[None])
    sdf = np.where(demo_scan.known, demo_scan.sdf, -demo_scan.truncation)

    def trilinear(points):
        return map_coordinates(sdf, points.T.astype(np.float64), order=1, mode="constant", cval=0.0)

    scale = demo_scan.truncation
    expected_gradient = np.stack([trilinear(ijk + 0.5 * e) - trilinear(ijk - 0.5 * e) for e in np.eye(3)], 1)
    seen = seen[0].numpy().astype(bool)
    assert 300 < seen.sum() < len(ijk)
    np.testing.assert_allclose(residual[0].numpy()[seen], trilinear(ijk)[seen] / scale, atol=1e-5)
    np.testing.assert_allclose(gradient[0].numpy()[seen], expected_gradient[seen] / (demo_scan.voxel * scale),
                               atol=2e-3)
    assert np.all(residual[0].numpy()[~seen] == 0) and np.all(gradient[0].numpy()[~seen] == 0)


def test_shortlist_keeps_everything_within_budget_and_else_each_models_best():
    models = [0, 0, 0, 1, 1, 0, 1]
    supports = [3, 9, 3, 1, 0, 7, 2]
    energies = [2.0, 5.0, 1.0, 0.5, 0.1, 9.0, 3.0]
    assert shortlist(models, supports, energies, 7) == list(range(7))
    # 2 a model: model 0's supports 9 and 7, model 1's 2 and 1; in input order.
    assert shortlist(models, supports, energies, 4) == [1, 3, 5, 6]
    # 3 a model: model 0's tie at support 3 goes to the lower energy (index 2).
    assert shortlist(models, supports, energies, 6) == [1, 2, 3, 4, 5, 6]


def test_distinct_drops_the_worse_of_near_copies_of_one_model_only():
    def pose(x, yaw_deg=0.0, s=1.0):
        half = np.radians(yaw_deg) / 2
        return Pose(np.array([x, 0.0, 0.0]), np.array([np.cos(half), 0, 0, np.sin(half)]), np.full(3, s))

    poses = [pose(0.0), pose(0.01), pose(0.0, yaw_deg=1.0), pose(0.0, s=1.01),  # copies of the first
             pose(0.05), pose(0.0, yaw_deg=5.0), pose(0.0, s=1.05),             # apart in one figure each
             pose(0.0)]                                                          # the same pose, another model
    models = [0, 0, 0, 0, 0, 0, 0, 1]
    supports = [5, 9, 5, 5, 1, 1, 1, 1]
    energies = [1.0, 2.0, 0.5, 3.0, 1.0, 1.0, 1.0, 1.0]
    # Index 1 has the most support, so it stands for the copies 0, 2 and 3.
    assert distinct(models, poses, supports, energies) == [1, 4, 5, 6, 7]
    assert distinct(models, poses, supports, energies, translation=0) == list(range(8))


def _scene_cads(data):
    counts = data.appearances()[SCAN_ID]
    syms = {m.key: m.sym for m in data.annotation(SCAN_ID).models}
    library = data.library()
    return [load_cad_model(library.get(*k.split("_", 1)).path, *k.split("_", 1), syms[k], n) for k, n in counts.items()]


def test_pipeline_with_true_correspondences_places_the_demo_objects(demo_scan, tmp_path):
    data = Dataset(DEMO)
    cads = _scene_cads(data)
    oracle = OraclePredictor(data.annotation(SCAN_ID), cads)
    stages = []
    result = align_scene(demo_scan, cads, oracle, id_scan=SCAN_ID, progress=lambda s, f: stages.append((s, f)))
    assert [s for s, _ in stages] == ["voxelize", "keypoints", "correspondences", "alignment", "refinement", "pruning"]
    assert stages[-1][1] == 1.0
    counts = data.appearances()[SCAN_ID]
    placed = [a.key for a in result.alignments]
    assert all(placed.count(k) <= counts[k] for k in placed)  # never more than the scan holds
    write_predictions_csv(tmp_path / f"{SCAN_ID}.csv", result.alignments)
    score = evaluate({SCAN_ID: data.annotation(SCAN_ID)}, {SCAN_ID: read_predictions_csv(tmp_path / f"{SCAN_ID}.csv")},
                     data.appearances())
    assert score.instance_average >= 0.5, score.per_class_counts
    for a in result.alignments:
        assert {"confidence", "observed_share", "surface_fit", "compatibility", "energy"} <= set(a.scores)
        assert a.scores["observed_share"] >= 0.3
        assert 0 <= a.scores["right_probability"] <= 1                   # the learned ranker's
    # Deterministic (keeping every ranked candidate too changes nothing), and cancellable between stages.
    again = align_scene(demo_scan, cads, oracle, id_scan=SCAN_ID, keep_candidates=True)
    assert [a.pose.as_dict() for a in again.alignments] == [a.pose.as_dict() for a in result.alignments]
    assert result.candidates == [] and result.candidate_features is None
    ranked = [(a.key, tuple(a.pose.t)) for a in again.candidates]
    assert len(ranked) > len(result.alignments) and all((a.key, tuple(a.pose.t)) in ranked for a in result.alignments)
    assert again.candidate_features.shape == (len(again.candidates), len(FEATURES))
    compatibility = again.candidate_features[:, FEATURES.index("compatibility")]
    assert np.allclose(compatibility, [a.scores["compatibility"] for a in again.candidates])
    with pytest.raises(Cancelled, match="keypoints"):
        align_scene(demo_scan, cads, oracle, progress=lambda s, f: stages.append(s), cancel=lambda: stages[-1] == "keypoints")


def test_pipeline_rejects_an_empty_scan_and_no_models(demo_scan):
    empty = ScanSDF(np.full((10, 10, 10), -0.15, np.float32), np.zeros((10, 10, 10), bool), np.eye(4))
    cads = _scene_cads(Dataset(DEMO))[:1]
    with pytest.raises(ValueError, match="no observed surface"):
        align_scene(empty, cads, None)
    with pytest.raises(ValueError, match="no CAD models"):
        align_scene(demo_scan, [], None)


def test_cad_sets_from_a_library_files_and_pools(tmp_path):
    root = DEMO / "shapenet"
    every = cads_from_library(root)
    assert len(every) == len(Dataset(DEMO).library())
    assert any(c.sym != "__SYM_NONE" for c in every)  # symmetries from the library's library.json
    pool = random_pool(root, 5, seed=3)
    assert len({c.key for c in pool}) == 5 and [c.key for c in pool] == [c.key for c in random_pool(root, 5, seed=3)]
    with pytest.raises(ValueError, match=f"only {len(every)}"):
        random_pool(root, len(every) + 1)
    path = every[0].path
    assert name_of(path) == (every[0].catid, every[0].id_cad)
    flat = tmp_path / "chairs" / "my_chair.obj"
    flat.parent.mkdir()
    flat.write_bytes(open(path, "rb").read())
    (model,) = cads_from_files([flat], cache_dir=tmp_path / "cache")
    assert (model.catid, model.id_cad) == ("chairs", "my_chair") and np.array_equal(model.df, every[0].df)
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        cads_from_files([tmp_path / "nope.obj"])


def _write_obj(path, vertices, faces):
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    return path


def test_cad_files_of_any_size_and_up_axis_are_mapped_into_the_shapenet_frame(tmp_path):
    chair = next(e for e in Dataset(DEMO).library().entries() if e.catid == "03001627")
    original = load_cad_model(chair.path, chair.catid, chair.id_cad, cache_dir=tmp_path / "cache")
    raw = load_cad_mesh(chair.path)
    # A ShapeNet-frame file keeps its size and turn; only its box centre moves to the origin.
    raw_centre, _ = cad_box(raw.vertices)
    assert np.linalg.norm(raw_centre) > 0.02  # the demo chair's origin is off its box centre (3.3 cm)
    assert np.allclose(original.to_cad, [[1, 0, 0, -raw_centre[0]], [0, 1, 0, -raw_centre[1]],
                                         [0, 0, 1, -raw_centre[2]], [0, 0, 0, 1]], atol=1e-12)
    assert np.allclose(original.center, 0, atol=1e-12)
    # Millimetres, +Z up: turned, scaled and centred into the same frame exactly.
    mm = _write_obj(tmp_path / "mm" / "chair.obj", raw.vertices @ Z_UP_TO_Y_UP[:3, :3] * 1000, raw.faces)
    model = load_cad_model(mm, "03001627", "mm", up="z", cache_dir=tmp_path / "cache")
    assert np.allclose(model.df, original.df, atol=1e-3)
    assert np.allclose(model.center, original.center, atol=1e-6) and np.allclose(model.bbox, original.bbox, atol=1e-6)
    # Metres with the origin at a corner of the box: scaled and centred.
    lo, hi = raw.vertices.min(0), raw.vertices.max(0)
    corner = _write_obj(tmp_path / "m" / "chair.obj", (raw.vertices - lo) * 0.9, raw.faces)
    model = load_cad_model(corner, "03001627", "corner", cache_dir=tmp_path / "cache")
    centred = distance_field(MeshData(raw.vertices - (lo + hi) / 2, raw.faces))
    assert np.allclose(model.df, centred, atol=1e-3) and np.allclose(model.center, 0, atol=1e-9)
    # A placement comes back in the file's own frame: the file's vertices land where the
    # CAD-frame vertices do, and the box is the file's.
    pose = Pose(np.array([1.0, 2.0, 0.5]), matrix_to_quat(UPRIGHT @ Pose([0, 0, 0], [np.cos(0.3), 0, np.sin(0.3), 0],
                                                                          [1, 1, 1]).R), np.array([1.2, 0.9, 1.1]))
    placed = model.alignment(pose, {"confidence": 0.5})
    in_file = load_cad_mesh(corner).vertices
    assert np.allclose(placed.pose.apply(in_file), pose.apply(model.mesh().vertices), atol=1e-9)
    assert np.allclose(placed.center, (hi - lo) * 0.45, atol=1e-6)
    assert np.allclose(placed.bbox, (hi - lo) * 0.45, atol=1e-6)
    assert np.allclose(placed.pose.apply(placed.center), pose.apply(model.center), atol=1e-9)
    with pytest.raises(ValueError, match="up axis 'x'"):
        load_cad_model(corner, "03001627", "corner", up="x")
    # The command line's --cad-up reaches the models.
    from scan2cad.cli import _cad_set, build_parser

    args = build_parser().parse_args(["align", "--scan", "s.ply", "--out", "o.json", "--cads", str(mm), "--cad-up", "z"])
    (model,) = _cad_set(args)
    assert np.allclose(model.df, original.df, atol=1e-3)


def test_pipeline_places_cad_files_in_millimetres_and_z_up_where_it_places_their_originals(demo_scan, tmp_path):
    data = Dataset(DEMO)
    cads = _scene_cads(data)
    oracle = OraclePredictor(data.annotation(SCAN_ID), cads)
    variants = []
    for i, c in enumerate(cads):
        raw = load_cad_mesh(c.path)
        up = "z" if i % 2 else "y"
        turned = raw.vertices @ Z_UP_TO_Y_UP[:3, :3] if up == "z" else raw.vertices
        path = _write_obj(tmp_path / c.key / "model.obj", turned * 1000, raw.faces)
        variants.append(load_cad_model(path, c.catid, c.id_cad, c.sym, c.max_count, tmp_path / "cache", up=up))
    expected = align_scene(demo_scan, cads, oracle, id_scan=SCAN_ID).alignments
    got = align_scene(demo_scan, variants, oracle, id_scan=SCAN_ID).alignments
    assert expected and [a.key for a in got] == [a.key for a in expected]
    for a, b in zip(got, expected):
        assert np.allclose(a.pose.apply(load_cad_mesh(a.cad_path).vertices),
                           b.pose.apply(load_cad_mesh(b.cad_path).vertices), atol=1e-4)


def test_align_cli_says_what_is_wrong(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(400, 300, 250)).export(tmp_path / "cm.ply")

    def run(*args):
        return subprocess.run([sys.executable, "-m", "scan2cad", "align", *args], capture_output=True, text=True)

    cm = run("--scan", str(tmp_path / "cm.ply"), "--cad-dir", str(DEMO / "shapenet"), "--out", str(tmp_path / "r.json"))
    assert cm.returncode == 2 and "centimetres" in cm.stderr and "--units cm" in cm.stderr
    big_pool = run("--scan", str(tmp_path / "cm.ply"), "--pool", "1000", "--library", str(DEMO / "shapenet"),
                   "--out", str(tmp_path / "r.json"))
    assert big_pool.returncode == 2 and "pool of 1000" in big_pool.stderr
    missing = run("--scan", str(tmp_path / "cm.ply"), "--cads", str(tmp_path / "gone.obj"), "--out", str(tmp_path / "r.json"))
    assert missing.returncode == 2 and "gone.obj" in missing.stderr
    assert not (tmp_path / "r.json").exists()


def test_align_cli_reads_a_y_up_scan_into_the_same_poses(tmp_path):
    import json
    import shutil

    import trimesh

    from builders import model_on_floor

    chair = next(e for e in Dataset(DEMO).library().entries() if e.catid == "03001627")
    shutil.copytree(chair.path.parents[1], tmp_path / "cads" / chair.catid / chair.id_cad)
    mesh, _ = model_on_floor(chair.path, 30, (0.8, 0.4))
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(tmp_path / "z_up.obj")
    # The same room written +Y up, as Blender's OBJ writer does by default: (x, y, z) -> (x, z, -y).
    y_up = mesh.vertices[:, [0, 2, 1]] * [1, 1, -1]
    trimesh.Trimesh(y_up, mesh.faces, process=False).export(tmp_path / "y_up.obj")

    def poses(scan, *extra):
        out = tmp_path / f"{scan}.json"
        proc = subprocess.run([sys.executable, "-m", "scan2cad", "align", "--scan", str(tmp_path / f"{scan}.obj"),
                               "--cad-dir", str(tmp_path / "cads"), "--out", str(out), *extra],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return [a["pose"] for a in json.loads(out.read_text())["alignments"]]

    z_up = poses("z_up")
    assert z_up and poses("y_up", "--up", "y") == z_up
    # The result says how the file's numbers map into its frame, so a pose can go back to them.
    back = read_result_json(tmp_path / "y_up.json")
    assert np.allclose(transform_points(back.file_to_scan, y_up), mesh.vertices)
    assert np.allclose(read_result_json(tmp_path / "z_up.json").file_to_scan, np.eye(4))


def test_pose_from_keypoint_pairs_by_cma_es():
    from scan2cad.core.keypoint_alignment import align_from_pairs

    rng = np.random.default_rng(4)
    cad = rng.uniform(-0.5, 0.5, (8, 3))
    truth = Pose([1.5, -2.0, 0.7], matrix_to_quat(_yaw(np.array([2.1]))[0] @ UPRIGHT), [0.9, 1.3, 1.1])
    scan = truth.apply(cad) + rng.normal(0, 0.003, cad.shape)
    fit = align_from_pairs(cad, scan)
    assert np.linalg.norm(fit.pose.t - truth.t) < 0.01 and quat_angle_deg(fit.pose.q, truth.q) < 1.0
    assert np.all(np.abs(fit.pose.s / truth.s - 1) < 0.02) and fit.rms < 0.006
    assert align_from_pairs(cad, scan).pose.as_dict() == fit.pose.as_dict()  # seeded
    with pytest.raises(ValueError, match="at least 6"):
        align_from_pairs(cad[:5], scan[:5])
    flat = cad.copy()
    flat[:, 2] = 0
    with pytest.raises(ValueError, match="plane"):
        align_from_pairs(flat, scan)


def test_bench_writes_the_report_contract(tmp_path):
    import json

    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "bench", "--data", str(DEMO), "--out", str(out), "--oracle"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert {"instance_average", "class_average", "per_class", "n_scenes", "time_per_scene_s", "peak_memory_mb"} <= set(report)
    assert report["n_scenes"] == 1 and set(report["time_per_scene_s"]) >= {"median", "min", "max"}
    assert 0 <= report["instance_average"] <= 1 and report["peak_memory_mb"] > 0
    # The acceptance sweep starts from every placed model (the benchmark's own count) and
    # loses placements and correct ones as the threshold rises.
    sweep = report["acceptance_sweep"]["support"]
    assert sweep[0]["placed"] == sum(s["placed"] for s in report["scenes"]) and sweep[0]["correct"] == report["n_correct"]
    assert all(a["placed"] >= b["placed"] and a["correct"] >= b["correct"] for a, b in zip(sweep, sweep[1:]))
    assert (out / "predictions" / f"{SCAN_ID}.csv").is_file() and (out / "thresholds.png").stat().st_size > 5000
    # The CSVs score the same with scan2cad evaluate.
    again = subprocess.run([sys.executable, "-m", "scan2cad", "evaluate", "--data", str(DEMO), "--predictions",
                            str(out / "predictions"), "--json", str(tmp_path / "e.json")], capture_output=True, text=True)
    assert again.returncode == 0
    assert json.loads((tmp_path / "e.json").read_text())["instance_average"] == report["instance_average"]


def test_the_report_names_the_processor_exactly(tmp_path):
    from scan2cad.bench.host import _processor

    # Hosts that all say "AMD EPYC" differ several times in speed; family and model tell them apart.
    (tmp_path / "cpuinfo").write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\n"
                                      "model\t\t: 1\nmodel name\t: AMD EPYC\n\nprocessor\t: 1\n")
    assert _processor(tmp_path / "cpuinfo") == "AMD EPYC (family 23, model 1)"
    assert _processor(tmp_path / "missing") != ""  # elsewhere: what the platform module says


def test_align_options_reach_the_pose_settings_and_bad_ones_are_named(tmp_path):
    from scan2cad.cli import _with_acceptance, build_parser
    from scan2cad.core.pipeline import PipelineSettings

    args = build_parser().parse_args(["bench", "--data", "D", "--out", "R", "--align", "scale_prior=5",
                                      "--align", "headings=8", "--min-support", "3", "--refine", "iterations=0",
                                      "--prune", "front_weight=0", "--prune", "suppression_radius=0.2",
                                      "--prune", "front_exempt=", "--prune", "ranker=",
                                      "--min-compatibility", "0.35"])
    settings = _with_acceptance(PipelineSettings(), args)
    assert settings.min_compatibility == 0.35 != PipelineSettings().min_compatibility
    assert (settings.align.scale_prior, settings.align.headings, settings.prune.min_support) == (5.0, 8, 3)
    assert settings.refine.iterations == 0
    assert (settings.prune.front_weight, settings.prune.suppression_radius) == (0.0, 0.2)
    assert settings.prune.front_exempt == () != PruneSettings().front_exempt   # a list option, emptied
    assert settings.prune.ranker == "" != PipelineSettings().prune.ranker        # a text option: the ranker off
    assert PipelineSettings().prune.front_weight == PruneSettings().front_weight > 0
    assert PipelineSettings().align.scale_prior == AlignSettings().scale_prior  # the defaults stay untouched
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "bench", "--data", str(DEMO), "--out", str(tmp_path),
                           "--align", "prior=5"], capture_output=True, text=True)
    assert proc.returncode == 2 and "--align 'prior=5'" in proc.stderr and "scale_prior" in proc.stderr
    with pytest.raises(ValueError, match="between 0 and 1"):
        _with_acceptance(PipelineSettings(), build_parser().parse_args(["bench", "--data", "D", "--out", "R",
                                                                         "--min-compatibility", "50"]))
