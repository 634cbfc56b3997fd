"""The synthetic data: CAD library, rooms, scanning, and the dataset in the real formats."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from scan2cad.core.datasets import Dataset
from scan2cad.core.evaluate import evaluate
from scan2cad.core.fileio import write_json
from scan2cad.core.geometry import SYM_NONE, SYM_ROTATE_UP_2, SYM_ROTATE_UP_4, SYM_ROTATE_UP_INF, transform_points
from scan2cad.core.meshes import load_cad_mesh, load_scan_mesh
from scan2cad.core.results import PredictionRow
from scan2cad.core.voxels import read_voxel_grid
from scan2cad.synth import dataset as synth_dataset
from scan2cad.synth.cad_library import FAMILIES, SYMMETRY_TOLERANCE, make_model, rotation_deviation
from scan2cad.synth.dataset import SynthSettings, make_dataset
from scan2cad.synth.rooms import make_room, overlaps, shell_mesh

TINY = dict(scenes=2, seed=3, models_per_family=3, frames=30, image_width=96)


def occupancy_agreement(mesh, angle, res=40):
    """An independent look at symmetry: the share of the rotated copy's occupied voxels
    (at 1/40 of the diagonal) that the model itself occupies or touches."""
    pts, _ = trimesh.sample.sample_surface(mesh, 60_000, seed=11)
    lo, hi = mesh.bounds
    axis = (lo + hi) / 2
    c, s = np.cos(angle), np.sin(angle)
    x, z = pts[:, 0] - axis[0], pts[:, 2] - axis[2]
    rot = np.stack([c * x + s * z + axis[0], pts[:, 1], -s * x + c * z + axis[2]], 1)

    def cells(p):
        return {tuple(v) for v in np.floor((p - lo) * res).astype(int)}

    own = cells(pts)
    grown = {(a + i, b + j, k + l) for a, b, k in own for i in (-1, 0, 1) for j in (-1, 0, 1) for l in (-1, 0, 1)}
    moved = cells(rot)
    return len(moved & grown) / len(moved)


@pytest.mark.parametrize("family", [f.name for f in FAMILIES])
def test_symmetry_tags_agree_with_the_geometry(family):
    for index in range(5):
        m = make_model(family, 0, index)
        required = {SYM_NONE: [], SYM_ROTATE_UP_2: [180], SYM_ROTATE_UP_4: [90, 180],
                    SYM_ROTATE_UP_INF: [23, 90, 161]}[m.sym]
        for deg in required:  # other samples than the tagging used, and another measure
            assert rotation_deviation(m.mesh, np.radians(deg), seed=7) <= 1.5 * SYMMETRY_TOLERANCE, (family, index, m.sym)
            assert occupancy_agreement(m.mesh, np.radians(deg)) > 0.99, (family, index, m.sym, deg)
        if m.sym == SYM_NONE:
            assert rotation_deviation(m.mesh, np.pi, seed=7) > 0.8 * SYMMETRY_TOLERANCE, (family, index)
        if m.sym == SYM_ROTATE_UP_2:
            assert rotation_deviation(m.mesh, np.pi / 2, seed=7) > 0.8 * SYMMETRY_TOLERANCE, (family, index)


def test_symmetry_of_shapes_whose_answer_is_known():
    lamps = [make_model("lamp", 0, i) for i in range(8)]
    assert all(m.sym == SYM_ROTATE_UP_INF for m in lamps if m.style in ("floor", "table"))
    assert all(make_model("piano", 0, i).sym == SYM_NONE for i in range(3))
    chairs = [make_model("chair", 0, i) for i in range(10)]
    assert all(m.sym == SYM_NONE for m in chairs if m.style in ("four_legged", "slatted", "armchair", "swivel"))
    tables = [make_model("table", 0, i) for i in range(30)]
    assert {m.sym for m in tables if m.style == "square"} <= {SYM_ROTATE_UP_4}
    assert {m.sym for m in tables if m.style == "rectangular"} <= {SYM_ROTATE_UP_2}


@pytest.mark.parametrize("family", [f.name for f in FAMILIES])
def test_models_follow_the_shapenet_convention(family):
    models = [make_model(family, 0, i) for i in range(6)]
    for m in models:
        assert np.isclose(np.linalg.norm(m.mesh.extents), 1.0)
        assert np.all(m.real_size > 0.02) and np.all(m.real_size < 3.0)
        assert np.allclose(m.scale_to_real * m.mesh.extents, m.real_size)
    centres = np.array([m.mesh.bounds.mean(0) for m in models])
    assert np.mean(np.linalg.norm(centres, axis=1) > 0.01) >= 0.5  # origins are not forced to the box centre


@pytest.mark.parametrize("family", ["chair", "sofa", "bed"])
def test_backs_are_at_plus_z_and_fronts_face_minus_z(family):
    for i in range(6):
        m = make_model(family, 0, i)
        if m.style == "stool":
            continue
        v = np.asarray(m.mesh.vertices)
        lo, hi = m.mesh.bounds
        top = v[v[:, 1] > lo[1] + 0.85 * (hi[1] - lo[1])]
        assert top[:, 2].mean() > (lo[2] + hi[2]) / 2, (family, i, m.style)


def test_real_sizes_are_plausible():
    heights = {"chair": (0.45, 1.3), "table": (0.3, 0.85), "sofa": (0.6, 1.1), "trash bin": (0.3, 0.9),
               "bed": (0.75, 1.3), "bathtub": (0.45, 0.85)}
    for family, (lo, hi) in heights.items():
        for i in range(5):
            assert lo <= make_model(family, 0, i).real_size[1] <= hi, (family, i)


def test_models_are_reproducible_and_distinct():
    a, b = make_model("chair", 4, 2), make_model("chair", 4, 2)
    assert a.id_cad == b.id_cad and np.array_equal(a.mesh.vertices, b.mesh.vertices)
    sizes = {tuple(np.round(make_model("table", 4, i).real_size, 4)) for i in range(25)}
    assert len(sizes) == 25


def test_rooms_are_plausible():
    models = [make_model(f.name, 1, i) for f in FAMILIES for i in range(3)]
    for k in range(8):
        room = make_room(models, np.random.default_rng(k))
        assert 4 <= len(room.placements) <= 30
        floor = [p for p in room.placements if p.pose.t[2] < 2.0 and _lowest(p) < 0.01]
        for p in room.placements:
            assert room.contains(p.footprint, margin=0.0).all()
            low = _lowest(p)
            assert low == pytest.approx(0.0, abs=1e-6) or any(
                low == pytest.approx(q.top, abs=1e-6) for q in room.placements), "rests on the floor or a top"
        for i, p in enumerate(floor):
            for q in floor[i + 1:]:
                assert not overlaps(p.footprint, q.footprint, 0.0)


def test_single_kind_sets_one_model_on_a_bare_floor(tmp_path):
    models = [make_model(f.name, 1, i) for f in FAMILIES for i in range(3)]
    families = set()
    for k in range(12):
        room = make_room(models, np.random.default_rng(k), kind="single")
        assert len(room.placements) == 1 and not room.clutter
        p = room.placements[0]
        families.add(p.model.family)
        assert room.contains(p.footprint).all() and _lowest(p) == pytest.approx(0.0, abs=1e-6)
        assert np.allclose(shell_mesh(room).vertices[:, 2], 0.0), "a floor, no walls"
    assert len(families) >= 5
    # The simulated sensor walks around it as in a room (its path does not need walls to look at).
    make_dataset(tmp_path / "single", SynthSettings(**{**TINY, "kinds": ["single"]}), workers=1, progress=False)
    data = Dataset(tmp_path / "single")
    assert len(data.annotations()) == TINY["scenes"]
    for id_scan, annotation in data.annotations().items():
        assert len(annotation.models) == 1
        v = np.asarray(load_scan_mesh(data.scan_mesh_path(id_scan)).vertices)
        raised = v[v[:, 2] > 0.05]
        assert len(raised) and (np.ptp(raised[:, :2], 0) < np.ptp(v[:, :2], 0) - 0.5).all(), "no wall at the floor's edge"


def _lowest(p):
    return transform_points(p.pose.matrix(), np.asarray(p.model.mesh.vertices))[:, 2].min()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    make_dataset(out, SynthSettings(**TINY), workers=2, progress=False)
    return out


def test_dataset_loads_through_the_format_readers(tiny):
    data = Dataset(tiny)
    annotations = data.annotations()
    assert list(annotations) == ["scene0000_00", "scene0001_00"]
    library = data.library()
    assert len(library) == 3 * len(FAMILIES)
    for id_scan, scan in annotations.items():
        assert scan.models, id_scan
        mesh = load_scan_mesh(data.scan_mesh_path(id_scan))
        assert mesh.colors is not None and len(mesh.vertices) > 1000
        grid = read_voxel_grid(tiny / "scans" / id_scan / f"{id_scan}.vox")
        assert grid.res == pytest.approx(0.03)
        unknown = np.mean(grid.data == -0.15)
        assert 0.05 < unknown < 0.95 and grid.data.max() == pytest.approx(0.15)
        for m in scan.models:
            cad = load_cad_mesh(library.get(m.catid, m.id_cad).path)
            assert np.allclose(m.center, (cad.vertices.min(0) + cad.vertices.max(0)) / 2, atol=1e-6)
            kp_scan, kp_cad = scan.keypoints_in_scan(m)
            assert len(kp_scan) >= 4
            # The clicked scan keypoints sit near their CAD keypoints, as real annotators' do (3.5 cm).
            assert np.mean(np.linalg.norm(kp_scan - kp_cad, axis=1)) < 0.08
            # CAD keypoints lie on the posed model's surface.
            on_cad = transform_points(np.linalg.inv(scan.cad_to_scan(m)), kp_cad)
            dist = np.min(np.linalg.norm(cad.vertices[None] - on_cad[:, None], axis=2), axis=1)
            assert np.all(dist < 0.6)


def test_own_annotations_score_100_percent(tiny):
    data = Dataset(tiny)
    annotations = data.annotations()
    predictions = {i: [PredictionRow(m.catid, m.id_cad, s.benchmark_pose(m)) for m in s.models]
                   for i, s in annotations.items()}
    ev = evaluate(annotations, predictions, data.appearances())
    assert ev.instance_average == 1.0 and ev.n_objects == sum(len(s.models) for s in annotations.values())


def test_splits_partition_scenes_and_keep_models_apart(tiny):
    splits = {name: (tiny / "splits" / f"{name}.txt").read_text().split() for name in ("train", "val", "test")}
    scenes = sorted(sum(splits.values(), []))
    assert scenes == ["scene0000_00", "scene0001_00"]
    model_split = {r["id_cad"]: r["split"] for r in json.loads((tiny / "library.json").read_text())}
    scene_split = {s: name for name, ids in splits.items() for s in ids}
    for id_scan, scan in Dataset(tiny).annotations().items():
        assert {model_split[m.id_cad] for m in scan.models} == {scene_split[id_scan]}


def test_realism_report_shows_partial_scans(tiny):
    report = json.loads((tiny / "realism.json").read_text())["summary"]
    assert 0.1 < report["completeness_mean"] < 0.95  # objects are seen in part, as in real scans
    assert report["accuracy_median_cm"] < 3.0
    assert "| class |" in (tiny / "realism.md").read_text()


def test_same_seed_same_bytes_whatever_the_workers(tmp_path, tiny):
    again = tmp_path / "again"
    make_dataset(again, SynthSettings(**TINY), workers=1, progress=False)
    for path in sorted(tiny.rglob("*")):
        if path.is_file():
            assert (again / path.relative_to(tiny)).read_bytes() == path.read_bytes(), path.relative_to(tiny)


def test_an_interrupted_run_leaves_no_half_dataset_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "d"
    real = synth_dataset.generate_scene

    def dies_on_the_second(out_dir, index, split, settings):
        if index == 1:
            raise KeyboardInterrupt
        return real(out_dir, index, split, settings)

    monkeypatch.setattr(synth_dataset, "generate_scene", dies_on_the_second)
    settings = SynthSettings(**{**TINY, "frames": 15})
    with pytest.raises(KeyboardInterrupt):
        make_dataset(out, settings, workers=1, progress=False)
    assert not (out / "full_annotations.json").exists()
    assert sorted(p.name for p in (out / "scans").iterdir()) == ["scene0000_00"]
    first = (out / "scans" / "scene0000_00" / "scene0000_00_vh_clean_2.ply").stat().st_mtime_ns
    monkeypatch.setattr(synth_dataset, "generate_scene", real)
    make_dataset(out, settings, workers=1, progress=False)
    assert (out / "scans" / "scene0000_00" / "scene0000_00_vh_clean_2.ply").stat().st_mtime_ns == first
    assert len(Dataset(out).annotations()) == 2


def test_bad_arguments_are_refused_clearly(tmp_path):
    with pytest.raises(ValueError, match="--scenes must be at least 1"):
        make_dataset(tmp_path / "x", SynthSettings(scenes=0))
    with pytest.raises(ValueError, match="unknown room kinds"):
        make_dataset(tmp_path / "x", SynthSettings(kinds=["garage"]))
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "synth", "--out", str(tmp_path / "mine"), "--scenes", "1",
                           "--overwrite"], capture_output=True, text=True)
    assert proc.returncode == 2 and "not a dataset this command made" in proc.stderr
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_clean_scans_are_the_whole_scene_and_go_through_the_same_readers(tmp_path, tiny):
    out = tmp_path / "clean"
    make_dataset(out, SynthSettings(**{**TINY, "scan_style": "clean"}), workers=1, progress=False)
    realism = json.loads((out / "realism.json").read_text())
    # Every object is seen whole, and a clean scan's vertices lie on the true surfaces.
    assert realism["summary"]["completeness_mean"] > 0.98
    assert all(o["annotated"] for scene in realism["scenes"] for o in scene["objects"])
    assert realism["summary"]["accuracy_median_cm"] < 1.0
    data = Dataset(out)
    for id_scan, scan in data.annotations().items():
        mesh = load_scan_mesh(data.scan_mesh_path(id_scan))
        assert mesh.colors is not None and len(mesh.vertices) > 1000
        assert np.max(np.linalg.norm(np.diff(mesh.vertices[mesh.faces], axis=1, append=mesh.vertices[mesh.faces][:, :1]),
                                     axis=2)) <= 0.03 + 1e-9  # as dense as a 3 cm reconstruction
        grid = read_voxel_grid(out / "scans" / id_scan / f"{id_scan}.vox")
        assert 0.02 < np.mean(grid.data == -0.15) < 0.95  # inside walls and furniture stays unseen
        assert len(scan.models) >= len(Dataset(tiny).annotations()[id_scan].models)  # the same rooms, all of them seen
    # A dataset made before the setting existed (no scan_style in synth.json) resumes as sensor scans.
    marker = json.loads((tiny / "synth.json").read_text())
    old = tmp_path / "old"
    shutil.copytree(tiny, old)
    write_json(old / "synth.json", {k: v for k, v in marker.items() if k != "scan_style"}, indent=1)
    make_dataset(old, SynthSettings(**TINY), workers=1, progress=False)
    with pytest.raises(ValueError, match="unknown scan style"):
        make_dataset(tmp_path / "x", SynthSettings(scan_style="perfect"))
