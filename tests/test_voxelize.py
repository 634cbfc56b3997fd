"""Scan SDFs, CAD distance fields, Harris keypoints and training samples, on analytic shapes
and on the project's data."""
import json
import time

import numpy as np
import pytest
import trimesh

from conftest import DEMO
from scan2cad.core import cad_df
from scan2cad.core.datasets import Dataset
from scan2cad.core.keypoints import harris_keypoints, keypoints_on_objects
from scan2cad.core.meshes import MeshData, load_scan_mesh
from scan2cad.core.scan_sdf import ScanSDF, load_scan_sdf, scan_sdf_from_mesh
from scan2cad.core.voxels import read_voxel_grid, write_voxel_grid
from scan2cad.model.samples import SampleStore, heatmap_target, iterate_samples, make_samples, scan_crop
from scan2cad.synth.dataset import SynthSettings, make_dataset
from scan2cad.synth.rooms import Room, shell_mesh

SPHERE_C, SPHERE_R = np.array([2.0, 1.5, 0.8]), 0.4
BOX_C, BOX_HALF = np.array([1.0, 1.0, 0.2]), np.array([0.3, 0.25, 0.2])


def room_with_shapes(flip=False, hole=False):
    sphere = trimesh.creation.icosphere(4, radius=SPHERE_R)
    sphere.apply_translation(SPHERE_C)
    if hole:  # a scan's hole: the sphere's faces around its equator facing -y are missing
        keep = ~((np.abs(sphere.triangles_center[:, 2] - SPHERE_C[2]) < 0.1) & (sphere.triangles_center[:, 1] < SPHERE_C[1]))
        sphere.update_faces(keep)
    box = trimesh.creation.box(2 * BOX_HALF)
    box.apply_translation(BOX_C)
    scene = trimesh.util.concatenate([shell_mesh(Room([(0, 0, 4, 3)], 2.6, True)), sphere, box])
    faces = scene.faces[:, ::-1] if flip else scene.faces
    return MeshData(np.asarray(scene.vertices), np.asarray(faces))


def true_sdf_sphere(p):
    return np.linalg.norm(p - SPHERE_C, axis=1) - SPHERE_R


def true_sdf_box(p):
    q = np.abs(p - BOX_C) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


@pytest.fixture(scope="module")
def room_sdf():
    return scan_sdf_from_mesh(room_with_shapes())


def _voxels(sdf: ScanSDF):
    ijk = np.indices(sdf.shape).reshape(3, -1).T
    return sdf.grid_to_world(ijk), sdf.sdf.reshape(-1), sdf.known.reshape(-1)


@pytest.mark.parametrize("shape, truth, centre, up_facing", [
    ("sphere", true_sdf_sphere, SPHERE_C, True), ("box", true_sdf_box, BOX_C, True)])
def test_scan_sdf_sign_and_magnitude_on_analytic_shapes(room_sdf, shape, truth, centre, up_facing):
    p, values, known = _voxels(room_sdf)
    d = truth(p)
    # Near the surfaces the viewpoints see (the upper side): right sign, millimetre distances.
    seen = (np.abs(d) < 0.06) & (p[:, 2] > centre[2] + 0.05)
    assert known[seen].mean() > 0.95
    k = seen & known
    assert np.mean(np.sign(values[k]) == np.sign(d[k])) > 0.97
    assert np.median(np.abs(values[k] - d[k])) < 0.005


def test_scan_sdf_leaves_the_inside_of_objects_unknown(room_sdf):
    p, values, known = _voxels(room_sdf)
    # Well behind every surface a view sees nothing was observed; the release marks it -truncation.
    inside = true_sdf_sphere(p) < -0.25
    assert inside.any() and not known[inside].any() and np.all(values[inside] == -0.15)


def test_scan_sdf_free_space_and_unknown(room_sdf):
    p, values, known = _voxels(room_sdf)
    free = (true_sdf_sphere(p) > 0.3) & (true_sdf_box(p) > 0.3) & \
        np.all((p > [0.3, 0.3, 0.3]) & (p < [3.7, 2.7, 2.3]), axis=1)
    assert known[free].all() and np.all(values[free] == pytest.approx(0.15))


def test_flipped_normals_and_holes_do_not_change_the_sign(room_sdf):
    flipped = scan_sdf_from_mesh(room_with_shapes(flip=True))
    # Only the surface samples differ (a face's corner order moves its sample points).
    assert np.mean(flipped.known != room_sdf.known) < 1e-4
    both = flipped.known & room_sdf.known
    assert np.mean(np.abs(flipped.sdf[both] - room_sdf.sdf[both]) < 0.005) > 0.995
    holed = scan_sdf_from_mesh(room_with_shapes(hole=True))
    p, values, known = _voxels(holed)
    d = true_sdf_sphere(p)
    top = (np.abs(d) < 0.06) & (p[:, 2] > SPHERE_C[2] + 0.15) & known
    assert np.mean(np.sign(values[top]) == np.sign(d[top])) > 0.97


def test_vox_files_keep_unknown_space(tmp_path, room_sdf):
    write_voxel_grid(tmp_path / "s.vox", room_sdf.to_voxel_grid())
    back = load_scan_sdf(tmp_path / "s.vox")
    assert np.array_equal(back.known, room_sdf.known)
    assert np.allclose(back.sdf[back.known], room_sdf.sdf[room_sdf.known])
    assert np.allclose(back.grid2world, room_sdf.grid2world, atol=1e-6)


def test_cad_distance_field_convention_and_cache(tmp_path, monkeypatch):
    cube = trimesh.creation.box((0.6, 0.6, 0.6))
    cube.export(tmp_path / "cube.obj")
    df = cad_df.cached_distance_field(tmp_path / "cube.obj", tmp_path / "cache")
    assert df.shape == (32, 32, 32)
    centres = cad_df.df_centres()
    assert np.allclose(centres.min(0), -0.5 - 1 / 60) and np.allclose(centres.max(0), 0.5 + 1 / 60)
    q = np.abs(centres) - 0.3
    exact = np.linalg.norm(np.maximum(q, 0), axis=1) + np.abs(np.minimum(q.max(1), 0))  # unsigned
    assert np.max(np.abs(df.reshape(-1) - exact * 30)) < 0.25  # voxel units, within a quarter voxel
    # Cached by content: the second call reads the file; another mesh gets its own entry.
    monkeypatch.setattr(cad_df, "distance_field", lambda mesh: (_ for _ in ()).throw(AssertionError("recomputed")))
    assert np.array_equal(cad_df.cached_distance_field(tmp_path / "cube.obj", tmp_path / "cache"), df)
    trimesh.creation.box((0.5, 0.6, 0.6)).export(tmp_path / "other.obj")
    with pytest.raises(AssertionError, match="recomputed"):
        cad_df.cached_distance_field(tmp_path / "other.obj", tmp_path / "cache")
    cached = list((tmp_path / "cache").rglob("*.df"))
    assert len(cached) == 1 and read_voxel_grid(cached[0]).res == pytest.approx(1 / 30)


def _cube_sdf():
    v, n = 0.03, 50
    p = np.indices((n, n, n)).reshape(3, -1).T * v - 0.75 + v / 2
    q = np.abs(p) - 0.3
    d = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    g2w = np.diag([v, v, v, 1.0])
    g2w[:3, 3] = -0.75 + v / 2
    return ScanSDF(np.clip(d, -0.15, 0.15).reshape(n, n, n).astype(np.float32), np.ones((n, n, n), bool), g2w)


CORNERS = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (-0.3, 0.3)])


@pytest.mark.parametrize("source", ["analytic", "mesh"])
def test_harris_finds_a_cubes_corners(source):
    if source == "analytic":
        sdf = _cube_sdf()
    else:
        box = trimesh.creation.box((0.6, 0.6, 0.6))
        sdf = scan_sdf_from_mesh(MeshData(np.asarray(box.vertices), np.asarray(box.faces)))
    kp = harris_keypoints(sdf)
    dist = np.linalg.norm(kp.positions[:, None] - CORNERS[None], axis=2)
    assert len(kp.positions) == 8
    assert np.all(dist.min(1) < 0.05) and np.all(dist.min(0) < 0.05)  # one keypoint at each corner


def test_harris_ignores_flat_walls_and_the_edge_of_unknown_space(room_sdf):
    kp = harris_keypoints(room_sdf)
    p = kp.positions
    on_shapes = (np.abs(true_sdf_sphere(p)) < 0.06) | (np.abs(true_sdf_box(p)) < 0.08)
    room_corner = np.min(np.linalg.norm(p[:, None, :2] - np.array([[0, 0], [4, 0], [0, 3], [4, 3]])[None], axis=2), 1) < 0.15
    assert np.all(on_shapes | room_corner | (p[:, 2] < 0.12) | (p[:, 2] > 2.45))  # shapes, corners, where walls meet
    box_corners = BOX_C + CORNERS / 0.3 * BOX_HALF
    top = box_corners[box_corners[:, 2] > BOX_C[2]]
    assert np.all(np.min(np.linalg.norm(top[:, None] - p[None], axis=2), 1) < 0.06)  # the box's seen corners


@pytest.mark.parametrize("sym, peaks", [("__SYM_NONE", 1), ("__SYM_ROTATE_UP_2", 2), ("__SYM_ROTATE_UP_4", 4)])
def test_heatmap_peaks_at_the_keypoint_and_its_symmetric_copies(sym, peaks):
    from scipy.ndimage import maximum_filter

    centre = np.array([0.02, -0.05, 0.01])
    point = np.array([0.32, 0.11, 0.15])
    heat = heatmap_target(point, sym, centre)
    maxima = np.argwhere((heat == maximum_filter(heat, size=3)) & (heat > 0.5))
    assert len(maxima) == peaks
    expected = [point]
    for k in range(1, peaks):
        a = 2 * np.pi * k / peaks
        x, z = point[0] - centre[0], point[2] - centre[2]
        expected.append([np.cos(a) * x + np.sin(a) * z + centre[0], point[1], -np.sin(a) * x + np.cos(a) * z + centre[2]])
    grid = cad_df.cad_to_df_grid(np.asarray(expected))
    for g in grid:
        assert np.min(np.linalg.norm(maxima - g, axis=1)) <= 0.87  # the nearest voxel
    # sigma 2 voxels: half the peak about 2.35 voxels away.
    i, j, k = np.round(grid[0]).astype(int)
    assert heat[i, j, k] > 0.85 and 0.3 < heat[i + 2, j, k] < 0.7


def test_scan_crop_is_centred_and_padded():
    sdf = _cube_sdf()
    crop = scan_crop(sdf, np.array([0.3, 0.0, 0.0]))  # on the +x face
    assert crop.shape == (64, 64, 64)
    c = np.round(sdf.world_to_grid(np.array([[0.3, 0, 0]]))[0]).astype(int)
    beyond = sdf.shape[0] - c[0] + 31  # the first crop index past the grid's end
    assert crop[31, 31, 31] == sdf.sdf[tuple(c)]
    assert crop[31 + 5, 31, 31] == sdf.sdf[c[0] + 5, c[1], c[2]]
    assert np.all(crop[63] == -0.15)  # the padding plane
    assert np.all(crop[21:41, 21:41, 36] == sdf.sdf[c[0] - 10:c[0] + 10, c[1] - 10:c[1] + 10, c[2] + 5])
    assert crop[beyond - 1, 31, 31] == sdf.sdf[-1, c[1], c[2]]
    assert np.all(crop[beyond:, 31, 31] == -0.15)  # beyond the scan's grid: unknown


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("vox_synth")
    make_dataset(out, SynthSettings(scenes=2, seed=4, models_per_family=3, frames=40, image_width=96),
                 workers=1, progress=False)
    return out


def test_training_samples_from_the_synthetic_dataset(tiny_dataset, tmp_path):
    data = Dataset(tiny_dataset)
    ids = list(data.annotations())
    report = make_samples(tiny_dataset, tmp_path / "s", ids, workers=2, progress=False, cache_dir=tmp_path / "c")
    kinds = report["by_kind"]
    positives = kinds["annotated"] + kinds["augmented"]
    assert kinds["annotated"] == sum(len(data.annotation(i).models[j].keypoints_scan)
                                     for i in ids for j in range(len(data.annotation(i).models)))
    assert kinds["random_negative"] == positives and abs(kinds["other_class_negative"] - positives) <= 1
    assert report["bytes_per_sample"] < 200_000 and report["samples_per_second"] > 0
    assert json.loads((tmp_path / "s" / "report.json").read_text())["samples"] == report["samples"]
    seen, centre_sdf = {0: 0, 1: 0}, []
    for sample in iterate_samples(tmp_path / "s", seed=1):
        assert sample["scan"].shape == (64, 64, 64) and sample["cad"].shape == (32, 32, 32)
        seen[sample["label"]] += 1
        if sample["label"] == 1:
            peak = np.unravel_index(np.argmax(sample["heatmap"]), (32, 32, 32))
            assert sample["cad"][peak] < 1.5  # the target lies on the CAD surface
            assert np.all(sample["scale"] > 0)
            centre_sdf.append(abs(sample["scan"][31, 31, 31]))
        else:
            assert sample["heatmap"].max() == 0
    assert abs(seen[0] - 2 * seen[1]) <= 2
    # The crops are centred on the scan's surface (a fused, noisy one).
    assert np.median(centre_sdf) < 0.03 and np.percentile(centre_sdf, 90) < 0.07
    other = [s for s in iterate_samples(tmp_path / "s", kinds=(3,))]
    assert other and all(s["label"] == 0 for s in other)
    # The in-memory store used for training holds the very same samples.
    store = SampleStore(tmp_path / "s")
    assert len(store) == report["samples"]
    streamed = {}  # one crop can pair with one model twice (a keypoint near two instances of it)
    for s in iterate_samples(tmp_path / "s", shuffle=False):
        streamed.setdefault((s["cad_key"], s["scan"].tobytes()), []).append(s)
    for i in range(0, len(store), 7):
        s = store.sample(i)
        twins = streamed[(s["cad_key"], s["scan"].tobytes())]
        assert any(s["label"] == t["label"] and np.array_equal(s["heatmap"], t["heatmap"]) for t in twins)


def test_stages_run_on_a_real_format_scan_mesh():
    """The demo dataset has no .vox: its ScanNet-style mesh is voxelised like a user's scan."""
    data = Dataset(DEMO)
    id_scan = next(iter(data.annotations()))
    mesh_path = data.scan_mesh_path(id_scan)
    sdf = load_scan_sdf(mesh_path)
    assert 0.3 < sdf.known.mean() < 1.0
    kp = harris_keypoints(sdf)
    assert 20 <= len(kp.positions) <= 400
    annotation = data.annotation(id_scan)
    scan = load_scan_mesh(mesh_path)
    assert np.all(kp.positions.min(0) > scan.vertices.min(0) - 0.1) and np.all(kp.positions.max(0) < scan.vertices.max(0) + 0.1)
    from scan2cad.core.keypoint_report import _object_surfaces

    counts = keypoints_on_objects(kp.positions, _object_surfaces(data, id_scan))
    assert np.mean(counts >= 4) > 0.5 and len(counts) == len(annotation.models)


@pytest.mark.parametrize("radius", [0.0, 1.0, 2.5, 6.5])
def test_ball_dilation_is_the_thresholded_distance_transform(radius):
    from scipy.ndimage import distance_transform_edt

    from scan2cad.core.scan_sdf import ball_dilation

    rng = np.random.default_rng(int(radius * 10))
    mask = rng.random((23, 17, 30)) < 0.004
    mask[0, 16, 29] = mask[22, 0, 0] = True  # at the corners, where the shifts are clipped
    expected = distance_transform_edt(~mask) <= radius
    assert 0 < expected.sum() < mask.size
    np.testing.assert_array_equal(ball_dilation(mask, radius), expected)


def test_threaded_work_keeps_to_torchs_thread_budget():
    import threading

    import torch

    from scan2cad.core.threads import map_in_threads

    def where(i):
        time.sleep(0.05)  # long enough that one thread cannot take every item
        return i * i, threading.get_ident()

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        results = map_in_threads(where, range(6))
        assert [r for r, _ in results] == [i * i for i in range(6)]
        assert {t for _, t in results} == {threading.get_ident()}
        torch.set_num_threads(2)
        results = map_in_threads(where, range(6))
        assert [r for r, _ in results] == [i * i for i in range(6)]
        assert len({t for _, t in results}) == 2 and threading.get_ident() not in {t for _, t in results}
    finally:
        torch.set_num_threads(before)


def test_fusion_of_a_wall_gives_the_signed_distance_to_it_where_the_views_saw_it():
    from scan2cad.core.fusion import TRUNCATION, Camera, DepthRenderer, fuse, look_at

    wall_x = 2.0
    wall = trimesh.creation.box(extents=(0.02, 8.0, 8.0))
    wall.apply_translation([wall_x + 0.01, 0.0, 1.0])
    camera = Camera()
    renderer = DepthRenderer(wall, camera)
    # Two views along +x from different places, whose voxel blocks start inside the volume on
    # every axis, at different corners.
    frames = []
    for eye in (np.array([0.6, -0.3, 0.9]), np.array([0.9, 0.4, 1.2])):
        R = look_at(eye, eye + [1.0, 0.0, 0.0])
        depth, _ = renderer.depth_and_normals(R, eye)
        frames.append((depth.astype(np.float32), np.full((camera.height, camera.width, 3), 0.25, np.float32), R, eye))
    volume = fuse(frames, camera, np.array([0.0, -4.0, -3.0]), np.array([3.0, 4.0, 4.0]))
    centres = volume.origin + np.indices(volume.tsdf.shape).reshape(3, -1).T * volume.voxel
    tsdf, weight = volume.tsdf.reshape(-1), volume.weight.reshape(-1)
    seen = weight > 0
    distance = wall_x - centres[:, 0]
    # Looking straight at the wall, the projective distance is the distance along x, truncated.
    assert np.abs(tsdf[seen] - np.minimum(distance[seen], TRUNCATION)).max() < 1e-4
    assert distance[seen].min() > -TRUNCATION - volume.voxel       # nothing fused deep behind the wall
    assert weight.max() == 2 and (weight == 1).any()               # both views overlap, and not everywhere
    near = seen & (np.abs(distance) < 2 * volume.voxel)
    assert near.any() and np.allclose(volume.colour.reshape(-1, 3)[near], 0.25)
    # A voxel just in front of the wall, seen by both views, and one nobody saw.
    in_front = np.argmin(np.abs(distance - 0.05) + np.linalg.norm(centres[:, 1:] - [0.0, 1.0], axis=1))
    assert weight[in_front] == 2 and abs(tsdf[in_front] - distance[in_front]) < 1e-4
    behind = np.argmin(np.abs(distance + 0.5) + np.linalg.norm(centres[:, 1:] - [0.0, 1.0], axis=1))
    assert weight[behind] == 0
