"""The FPFH + RANSAC baseline (paper appendix) and the side-by-side benchmark report."""
import json
import subprocess
import sys

import numpy as np
import pytest

from builders import model_on_floor
from conftest import DEMO
from scan2cad.core.datasets import Dataset
from scan2cad.core.fpfh_baseline import (
    FpfhSettings,
    _yaw_fit,
    align_scene_fpfh,
    class_average_scales,
    correspondences,
    ransac,
)
from scan2cad.core.geometry import quat_to_matrix
from scan2cad.core.meshes import load_cad_mesh
from scan2cad.core.pipeline import load_cad_model
from scan2cad.core.scan_sdf import scan_sdf_from_mesh

pytest.importorskip("open3d", reason="the FPFH baseline needs Open3D (pip install 'scan2cad[baselines]')")


def rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_yaw_fit_and_ransac_recover_an_upright_pose_among_outliers(rng):
    a = rng.uniform(-0.6, 0.6, (40, 3))
    t = np.array([2.0, -1.0, 0.3])
    b = a @ rz(-70).T + t + rng.normal(0, 0.01, a.shape)
    angle, trans = _yaw_fit(a[None], b[None])
    assert np.degrees(angle[0]) == pytest.approx(-70, abs=1) and np.allclose(trans[0], t, atol=0.03)
    # 25 true pairs hidden among 75 wrong ones, scan keypoints 25..99 each matched to random CAD keypoints.
    scan_kp = np.vstack([b[:25], rng.uniform(-3, 3, (75, 3))])
    pairs = np.vstack([np.stack([np.arange(25), np.arange(25)], 1),
                       np.stack([np.arange(25, 100), rng.integers(40, size=75)], 1)])
    reg = ransac(scan_kp, a, pairs, FpfhSettings(class_scales={"*": [1, 1, 1]}), np.random.default_rng(0))
    assert np.degrees(reg.angle) == pytest.approx(-70, abs=3) and np.allclose(reg.translation, t, atol=0.05)
    assert set(range(25)) <= set(reg.inliers.tolist()) and len(reg.inliers) < 35
    assert ransac(scan_kp, a, pairs[:2], FpfhSettings(class_scales={"*": [1, 1, 1]}), np.random.default_rng(0)) is None


def test_correspondences_keep_close_heights_and_the_best_k(rng):
    settings = FpfhSettings(class_scales={"*": [1, 1, 1]}, top_k=2)
    scan_desc, cad_desc = rng.uniform(0, 10, (3, 33)), rng.uniform(0, 10, (5, 33))
    cad_desc[4] = scan_desc[0] + 0.1  # the nearest descriptor of scan keypoint 0 ...
    heights_cad = np.array([0.1, 0.2, 0.3, 0.4, 2.0])  # ... but 1.9 m higher: never a pair
    pairs = correspondences(scan_desc, np.zeros(3) + 0.1, cad_desc, heights_cad, settings)
    assert len(pairs) == 6 and not np.any(pairs[:, 1] == 4)
    for i in range(3):
        cols = pairs[pairs[:, 0] == i, 1]
        dist = np.linalg.norm(cad_desc[:4] - scan_desc[i], axis=1)
        assert set(cols.tolist()) == set(np.argsort(dist)[:2].tolist())
    settings.max_descriptor_distance = 0.0
    assert len(correspondences(scan_desc, np.zeros(3), cad_desc, heights_cad, settings)) == 0


def test_class_average_scales_are_the_annotations_means():
    raw = json.loads((DEMO / "full_annotations.json").read_text())[0]
    chairs = [m["trs"]["scale"] for m in raw["aligned_models"] if m["catid_cad"] == "03001627"]
    table = class_average_scales(Dataset(DEMO).annotations().values())
    assert np.allclose(table["chair"], np.mean(chairs, axis=0), atol=1e-3)
    assert set(table) >= {"chair", "table", "*"}


def test_fpfh_places_a_sofa_in_a_clean_scan_of_it(tmp_path):
    # A clean scan of one distinctive model, so the baseline has a fair chance. (Even on clean
    # scans it often lands a quarter or half turn off on chairs and cabinets, a shelf's height
    # off on bookshelves, and a table set beside the sofa takes the sofa's keypoints: the
    # paper's Table 2 leads one to expect no better.)
    library = Dataset(DEMO).library()
    sofa = next(e for e in library.entries() if e.catid == "04256520" and e.id_cad.startswith("3eddcf"))
    scale = np.array([1.2, 1.2, 1.2])
    mesh, truth = model_on_floor(sofa.path, 35, (1.5, 0.8), scale, floor=(-0.5, -0.8, 3.5, 2.6))
    R = truth.R
    scan = scan_sdf_from_mesh(mesh)
    cads = [load_cad_model(sofa.path, sofa.catid, sofa.id_cad)]
    stages = []
    result = align_scene_fpfh(scan, cads, FpfhSettings(class_scales={"*": scale.tolist()}), id_scan="one_sofa",
                              progress=lambda s, f: stages.append(s))
    assert stages == ["voxelize", "keypoints", "descriptors", "registration"]
    first = result.alignments[0]
    # A weaker second placement may follow, on keypoints the first left over.
    assert first.key == sofa.key and all(a.scores["support"] < first.scores["support"] for a in result.alignments[1:])
    assert np.linalg.norm(first.pose.t - truth.t) < 0.2
    relative = quat_to_matrix(first.pose.q) @ R.T
    assert np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))) < 20
    assert np.allclose(first.pose.s, scale) and first.scores["support"] >= 4
    # The same inputs give the same result.
    again = align_scene_fpfh(scan, cads, FpfhSettings(class_scales={"*": scale.tolist()}))
    assert [a.pose.as_dict() for a in again.alignments] == [a.pose.as_dict() for a in result.alignments]
    # So does the file with its origin elsewhere: its mesh lands in the same places.
    import trimesh

    raw = load_cad_mesh(sofa.path)
    moved = tmp_path / "sofa.obj"
    trimesh.Trimesh(raw.vertices + [0.11, -0.23, 0.07], raw.faces, process=False).export(moved)
    elsewhere = align_scene_fpfh(scan, [load_cad_model(moved, sofa.catid, sofa.id_cad)],
                                 FpfhSettings(class_scales={"*": scale.tolist()}))
    assert len(elsewhere.alignments) == len(result.alignments)
    for a, b in zip(elsewhere.alignments, result.alignments):
        assert np.allclose(a.pose.apply(load_cad_mesh(moved).vertices), b.pose.apply(raw.vertices), atol=1e-6)


def _unsymmetric():
    return {f"{r['catid_cad']}_{r['id_cad']}" for r in json.loads((DEMO / "library.json").read_text())
            if r["sym"] == "__SYM_NONE"}


def test_bench_compares_methods_side_by_side(tmp_path):
    out = tmp_path / "compare"
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "bench", "--data", str(DEMO), "--methods", "scan2cad,fpfh",
                           "--out", str(out), "--gallery", "1"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["methods"] == ["scan2cad", "fpfh"] and report["scenes"] == ["scene0000_00"]
    for method in ("scan2cad", "fpfh"):
        own = json.loads((out / method / "report.json").read_text())
        assert own["method"] == method and (out / method / "predictions" / "scene0000_00.csv").is_file()
        assert report["per_method"][method]["instance_average"] == own["instance_average"]
        assert report["per_method"][method]["peak_memory_mb"] > 0
    assert "descriptors" in report["per_method"]["fpfh"]["time_per_stage_s"]
    table = (out / "report.md").read_text()
    assert "| Scan2CAD (ours) |" in table and "| FPFH + RANSAC (baseline) |" in table and "class avg." in table
    assert (out / "thresholds.png").stat().st_size > 5000
    try:
        import bpy  # noqa: F401
    except ImportError:
        return
    assert (out / "gallery.png").stat().st_size > 10000 and report["gallery"]["columns"] == ["annotation", "scan2cad", "fpfh"]


def test_fpfh_cli_says_what_is_wrong(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "bench", "--data", str(DEMO), "--methods", "fpfh,sift",
                           "--out", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown method sift" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "align", "--method", "fpfh", "--scan",
                           str(DEMO / "scans/scene0000_00/scene0000_00_vh_clean_2.ply"), "--cad-dir", str(DEMO / "shapenet"),
                           "--out", str(tmp_path / "r.json"), "--fpfh", "radius=3"], capture_output=True, text=True)
    assert proc.returncode == 2 and "feature_radius" in proc.stderr
