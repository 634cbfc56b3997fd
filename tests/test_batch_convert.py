"""scan2cad batch: many scans here or on a local Ray instance, nothing lost, resumable."""
import csv
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from builders import model_on_floor
from conftest import DEMO
from gltf_read import node_matrix, read_glb
from scan2cad.convert.run import run_batch
from scan2cad.convert.scans import list_scans
from scan2cad.convert.worker import FAULT_ENV
from scan2cad.core.cad_sets import cads_from_library
from scan2cad.core.datasets import Dataset
from scan2cad.core.geometry import Pose, matrix_to_quat
from scan2cad.core.results import read_result_json

ray = pytest.importorskip("ray")

Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def _posed_scan(path, cad_path, yaw_deg, t):
    """A small scan: one CAD model stood on a floor, as a mesh."""
    import trimesh

    mesh, _ = model_on_floor(cad_path, yaw_deg, t)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(path)


@pytest.fixture(scope="module")
def batch_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    library = Dataset(DEMO).library()
    chosen = [next(e for e in library.entries() if e.catid == c) for c in ("03001627", "04379243")]
    for e in chosen:  # a CAD set of two models, in ShapeNet layout
        shutil.copytree(e.path.parents[1], root / "cads" / e.catid / e.id_cad)
    (root / "scans").mkdir()
    for i, (e, yaw) in enumerate(zip([chosen[0], chosen[1], chosen[0]], (20, 70, -40))):
        _posed_scan(root / "scans" / f"room{i}.ply", e.path, yaw, (1.0 + i, 0.5))
    return root, cads_from_library(root / "cads")


def _results(out):
    return {p.stem: read_result_json(p) for p in sorted(out.glob("*.json"))}


def _summary(out):
    with open(out / "summary.csv") as f:
        return {r["scan"]: r for r in csv.DictReader(f)}


def _same(a, b):
    # The network saw the same scan the same way (its compatibility scores set the Otsu threshold) ...
    for key in ("keypoints", "pairs_kept", "candidates"):
        assert a.info[key] == b.info[key], key
    assert a.info["compatibility_threshold"] == pytest.approx(b.info["compatibility_threshold"], abs=1e-5)
    # ... and placed the same models at the same poses.
    assert [x.key for x in a.alignments] == [x.key for x in b.alignments]
    for x, y in zip(a.alignments, b.alignments):
        assert np.allclose(x.pose.matrix(), y.pose.matrix(), atol=1e-4)


@pytest.fixture
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    yield
    ray.shutdown()


def test_the_same_results_here_and_on_ray(batch_inputs, tmp_path, local_ray):
    root, cads = batch_inputs
    tasks = list_scans(root / "scans")
    here = run_batch(tasks, cads, tmp_path / "here", progress=False)
    assert here["converted"] == 3 and here["failed"] == 0
    on_ray = run_batch(tasks, cads, tmp_path / "ray", ray_address="auto", workers=2, progress=False)
    assert on_ray["converted"] == 3
    assert len({r["pid"] for r in on_ray["rows"]}) == 2  # two actors shared the scans
    a, b = _results(tmp_path / "here"), _results(tmp_path / "ray")
    assert set(a) == set(b) == {"room0", "room1", "room2"}
    for name in a:
        _same(a[name], b[name])
        assert (tmp_path / "ray" / f"{name}.csv").is_file()
        assert (tmp_path / "ray" / f"{name}.glb").is_file() == bool(b[name].alignments)
    assert all(r["status"] == "ok" for r in _summary(tmp_path / "ray").values())


def test_a_worker_killed_in_the_middle_of_a_scan_loses_nothing(batch_inputs, tmp_path):
    root, cads = batch_inputs
    marker = tmp_path / "killed.txt"
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False,
             runtime_env={"env_vars": {FAULT_ENV: f"room1:{marker}"}})
    try:
        summary = run_batch(list_scans(root / "scans"), cads, tmp_path / "out", ray_address="auto", progress=False)
    finally:
        ray.shutdown()
    assert marker.is_file()  # a worker did die in the middle of room1 ...
    assert summary["converted"] == 3 and summary["failed"] == 0  # ... and Ray's retry converted it
    assert set(_results(tmp_path / "out")) == {"room0", "room1", "room2"}
    assert not list((tmp_path / "out").glob(".*tmp*"))  # no temporary file left behind


def _batch_cli(root, out, scans, env=None, units="m"):
    return subprocess.run([sys.executable, "-m", "scan2cad", "batch", "--scans", str(scans), "--cad-dir",
                           str(root / "cads"), "--out", str(out), "--glb", "trimesh", "--units", units],
                          capture_output=True, text=True, env={**os.environ, **(env or {})})


def test_a_rerun_after_an_interruption_resumes(batch_inputs, tmp_path):
    root, _ = batch_inputs
    out = tmp_path / "out"
    # Without Ray the worker is the batch process itself: killing it mid-scan interrupts the run.
    first = _batch_cli(root, out, root / "scans", {FAULT_ENV: f"room1:{tmp_path / 'killed.txt'}"})
    assert first.returncode == 70, first.stderr[-2000:]
    assert (out / "room0.json").is_file() and (out / "room1.csv").is_file() and not (out / "room1.json").exists()
    done_at = (out / "room0.json").stat().st_mtime_ns
    second = _batch_cli(root, out, root / "scans")
    assert second.returncode == 0, second.stderr[-2000:]
    rows = _summary(out)
    assert [rows[n]["status"] for n in ("room0", "room1", "room2")] == ["skipped", "ok", "ok"]
    assert (out / "room0.json").stat().st_mtime_ns == done_at  # not redone
    assert "1 done before" in second.stdout


def test_a_corrupt_scan_is_reported_and_the_rest_converted(batch_inputs, tmp_path):
    import trimesh

    root, _ = batch_inputs
    scans = tmp_path / "scans"
    scans.mkdir()
    good = trimesh.load(root / "scans" / "room0.ply", process=False)
    good.apply_scale(1000.0)  # in millimetres, given as such
    good.export(scans / "good.ply")
    (scans / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    proc = _batch_cli(root, tmp_path / "out", scans, units="mm")
    assert proc.returncode == 1
    rows = _summary(tmp_path / "out")
    assert rows["good"]["status"] == "ok" and rows["broken"]["status"] == "failed"
    result = read_result_json(tmp_path / "out" / "good.json")
    placed = result.alignments
    assert placed and all(np.abs(a.pose.t[:2] - (1.0, 0.5)).max() < 1.2 for a in placed)  # on room0's floor, in metres
    assert np.allclose(result.file_to_scan, np.diag([0.001, 0.001, 0.001, 1.0]))  # and how to go back to millimetres
    assert "broken" in proc.stderr and rows["broken"]["error"]
    assert not (tmp_path / "out" / "broken.json").exists()


@pytest.mark.bpy
def test_the_glb_without_blender_matches_blenders(batch_inputs, tmp_path):
    pytest.importorskip("bpy")
    from scan2cad.convert.worker import glb_writer
    from scan2cad.core.results import Alignment, AlignmentResult

    _, cads = batch_inputs
    poses = [Pose([1.0, 2.0, 0.4], matrix_to_quat(Y_UP_TO_Z_UP), [1.1, 1.2, 1.3]),
             Pose([-0.5, 0.3, 0.5], [0.9, 0.1, -0.2, 0.3], [0.8, 0.8, 0.8])]
    alignments = [Alignment(c.catid, c.id_cad, p, c.center, c.bbox, c.sym, {"confidence": 0.5}, c.path)
                  for c, p in zip([cads[0], cads[1], cads[0]], poses + poses[:1])]
    result = AlignmentResult("room", alignments)
    glb_writer("blender")(result, "", tmp_path / "blender.glb")
    glb_writer("trimesh")(result, "", tmp_path / "trimesh.glb")
    blender, plain = read_glb(tmp_path / "blender.glb"), read_glb(tmp_path / "trimesh.glb")
    cad_nodes = {n["name"]: n for n in blender["nodes"] if "mesh" in n}
    plain_nodes = {n["name"]: n for n in plain["nodes"] if "mesh" in n}
    assert set(cad_nodes) == set(plain_nodes) and len(cad_nodes) == 3
    for name, node in cad_nodes.items():
        assert np.allclose(node_matrix(node), node_matrix(plain_nodes[name]), atol=1e-5)
        assert node["extras"]["scan2cad_key"] == plain_nodes[name]["extras"]["scan2cad_key"]
        assert blender["meshes"][node["mesh"]]["name"] == plain["meshes"][plain_nodes[name]["mesh"]]["name"]
    # Instances of one model share one mesh in both files.
    assert len(blender["meshes"]) == len(plain["meshes"]) == 2
