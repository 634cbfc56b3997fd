"""Align CADs in Blender (bpy module): the operator, its result collection, errors and cancel."""
import numpy as np
import pytest

import bpy

from conftest import DEMO
import scan2cad
from scan2cad.bench.oracle import OraclePredictor
from scan2cad.blender import align, scene
from scan2cad.core.datasets import Dataset
from scan2cad.core.alignment import UPRIGHT
from scan2cad.core.geometry import Z_UP_TO_Y_UP, Pose, matrix_to_quat, transform_points
from scan2cad.core.meshes import load_cad_mesh, load_scan_mesh
from scan2cad.core.pipeline import Cancelled, align_scene, load_cad_model
from scan2cad.core.results import Alignment, AlignmentResult, read_result_json
from scan2cad.core.scan_sdf import scan_sdf_from_mesh
from scan2cad.model.inference import Predictor

SCAN_ID = "scene0000_00"
pytestmark = pytest.mark.bpy


@pytest.fixture(scope="module", autouse=True)
def addon():
    scan2cad.register()
    yield
    scan2cad.unregister()


@pytest.fixture(autouse=True)
def demo_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scan = scene.import_scan(Dataset(DEMO).scan_mesh_path(SCAN_ID))
    props = bpy.context.scene.scan2cad
    props.scan_object = scan
    props.cad_source = "FOLDER"
    props.cad_folder = str(DEMO / "shapenet")
    yield scan


def annotated_result(n: int, scores: dict | None = None) -> AlignmentResult:
    """The first ``n`` annotated models of the demo scan as an alignment result, at their true poses."""
    data = Dataset(DEMO)
    annotation, library = data.annotation(SCAN_ID), data.library()
    return AlignmentResult(SCAN_ID, [Alignment(m.catid, m.id_cad, Pose.from_matrix(annotation.cad_to_scan(m)), m.center,
                                               m.bbox, m.sym, dict(scores or {}), str(library.get(m.catid, m.id_cad).path))
                                     for m in annotation.models[:n]])


def names():
    return {k: sorted(i.name for i in getattr(bpy.data, k)) for k in ("objects", "meshes", "collections")}


def test_align_cads_places_what_the_pipeline_finds(demo_scene):
    before = names()
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.scan2cad.align() == {"FINISHED"}
    coll = bpy.data.collections[align.RESULT_COLLECTION]
    placed = sorted(coll.objects, key=lambda o: o["scan2cad_index"])
    # The same pipeline called directly, on the same inputs, gives the same poses.
    inputs = align.gather_inputs(bpy.context)
    expected = align_scene(scan_sdf_from_mesh(inputs.scan), inputs.cads, Predictor(), inputs.settings)
    assert len(placed) == len(expected.alignments) > 0
    for obj, a in zip(placed, expected.alignments):
        assert obj["scan2cad_key"] == a.key
        assert np.allclose(np.array(obj.matrix_world), a.pose.matrix(), atol=1e-4)
        assert 0 <= obj["scan2cad_confidence"] <= 1 and "scan2cad_observed_share" in obj
    # Models of one CAD file share one mesh.
    by_key = {}
    for obj in placed:
        by_key.setdefault(obj["scan2cad_key"], set()).add(obj.data.name)
    assert all(len(meshes) == 1 for meshes in by_key.values())
    # Running again replaces the result rather than adding to it.
    assert bpy.ops.scan2cad.align() == {"FINISHED"}
    assert len(bpy.data.collections[align.RESULT_COLLECTION].objects) == len(placed)
    assert sum(c.name.startswith(align.RESULT_COLLECTION) for c in bpy.data.collections) == 1
    # One undo step takes it all back (Blender pushes the step after an UNDO operator run
    # from the interface; called from Python it is pushed here).
    bpy.ops.ed.undo_push(message="Align CADs")
    bpy.ops.ed.undo()
    assert names() == before


def test_errors_and_cancel_leave_the_scene_unchanged(demo_scene, tmp_path):
    props = bpy.context.scene.scan2cad
    before = names()
    props.cad_folder = str(tmp_path / "nothing here")
    with pytest.raises(RuntimeError, match="no such folder"):
        bpy.ops.scan2cad.align()
    props.cad_folder = str(DEMO / "shapenet")
    props.scan_object = None
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="choose the scan"):
        bpy.ops.scan2cad.align()
    # A scan object in millimetres is refused before anything is voxelised, with the fix.
    props.scan_object = demo_scene
    demo_scene.scale = (1000, 1000, 1000)
    with pytest.raises(RuntimeError, match=r"looks like millimetres: scale it by 0\.001"):
        bpy.ops.scan2cad.align()
    demo_scene.scale = (1, 1, 1)
    assert names() == before
    # A cancelled job stops between stages and never reaches the scene.
    props.scan_object = demo_scene
    inputs = align.gather_inputs(bpy.context)
    job = align.AlignJob(inputs, predictor=OraclePredictor(Dataset(DEMO).annotation(SCAN_ID), inputs.cads))
    job.cancel()
    with pytest.raises(Cancelled):
        job.run()
    assert names() == before


def test_a_folder_of_z_up_millimetre_models_is_placed_as_their_shapenet_originals(demo_scene, tmp_path):
    import trimesh

    data = Dataset(DEMO)
    chair = next(m for m in data.annotation(SCAN_ID).models if m.catid == "03001627")
    original = data.library().get(chair.catid, chair.id_cad).path
    raw = load_cad_mesh(original)
    (tmp_path / "chairs").mkdir()
    z_up_mm = raw.vertices @ Z_UP_TO_Y_UP[:3, :3] * 1000
    trimesh.Trimesh(z_up_mm, raw.faces, process=False).export(tmp_path / "chairs" / "c.obj")
    props = bpy.context.scene.scan2cad
    props.cad_folder = str(tmp_path)
    props.cad_up = "z"
    inputs = align.gather_inputs(bpy.context)
    (cad,) = inputs.cads
    shapenet = load_cad_model(original, chair.catid, chair.id_cad)
    assert cad.catid == "chairs" and np.allclose(cad.df, shapenet.df, atol=1e-3)
    # Placed at the chair's annotated pose (taken to the CAD frame), the file's mesh lands where
    # the ShapeNet original does.
    truth = data.annotation(SCAN_ID).cad_to_scan(chair)
    pose = Pose.from_matrix(truth @ np.linalg.inv(shapenet.to_cad))
    align.apply_result(bpy.context, inputs, AlignmentResult(SCAN_ID, [cad.alignment(pose, {"confidence": 0.9})]))
    (obj,) = bpy.data.collections[align.RESULT_COLLECTION].objects
    assert np.allclose(align.mesh_data_of(obj, world=True).vertices, transform_points(truth, raw.vertices), atol=1e-4)


def test_collection_objects_as_cad_models(demo_scene):
    """CAD models that are Blender objects: placed as linked duplicates of those objects."""
    data = Dataset(DEMO)
    chair = next(m for m in data.annotation(SCAN_ID).models if m.catid == "03001627")
    mesh = scene.mesh_from_arrays("chair", scene.load_cad_mesh(data.library().get(chair.catid, chair.id_cad).path))
    source = bpy.data.objects.new("My Chair", mesh)
    source["scan2cad_category"] = chair.catid
    coll = bpy.data.collections.new("Furniture")
    bpy.context.scene.collection.children.link(coll)
    coll.objects.link(source)
    props = bpy.context.scene.scan2cad
    props.cad_source = "COLLECTION"
    props.cad_collection = coll
    assert align.count_models(props) == 1
    inputs = align.gather_inputs(bpy.context)
    (model,) = inputs.cads
    assert model.catid == chair.catid and np.all(model.bbox <= 0.5)  # normalised into the unit box
    # Normalised: +Z up turned to +Y up, unit diagonal, inside the distance field's box.
    N = inputs.object_cads[model.key].normaliser
    local = np.array([v.co for v in mesh.vertices])
    cad = transform_points(N, local)
    assert np.abs(cad).max() <= 0.5 + 1 / 30
    assert np.linalg.norm(cad.max(0) - cad.min(0)) == pytest.approx(1.0)
    assert np.corrcoef(cad[:, 1], local[:, 2])[0, 1] > 1 - 1e-9  # Blender's up is the CAD frame's up
    # A result for that model is placed as a duplicate linked to the object's own mesh, at pose @ N.
    pose = Pose([1.0, 2.0, 0.3], matrix_to_quat(UPRIGHT), [1.2, 1.2, 1.2])
    result = AlignmentResult(SCAN_ID, [Alignment(model.catid, model.id_cad, pose, model.center, model.bbox,
                                                 scores={"confidence": 0.8})])
    (obj,) = align.apply_result(bpy.context, inputs, result)
    assert obj.data == mesh and obj["scan2cad_confidence"] == pytest.approx(0.8)
    assert np.allclose(np.array(obj.matrix_world), pose.matrix() @ N, atol=1e-5)


def test_batch_converts_a_folder_and_reports_a_bad_scan(tmp_path):
    import csv
    import subprocess
    import sys

    import trimesh

    from conftest import REPO

    scans = tmp_path / "scans"
    scans.mkdir()
    # The demo scan in centimetres: --units cm must reach the alignment and the scene's scan alike.
    office = trimesh.load(Dataset(DEMO).scan_mesh_path(SCAN_ID), process=False)
    office.apply_scale(100.0)
    office.export(scans / "office.ply")
    (scans / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(REPO / "batch.py"), "--scans", str(scans), "--cad-dir",
                           str(DEMO / "shapenet"), "--out", str(out), "--size", "320x240", "--units", "cm"],
                          capture_output=True, text=True)
    assert proc.returncode == 1, proc.stderr  # one scan failed
    rows = {r["scan"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert rows["broken"]["status"] == "failed" and "broken.ply" in rows["broken"]["warnings"]
    assert rows["office"]["status"] == "ok" and int(rows["office"]["objects"]) > 0
    assert (out / "office.glb").stat().st_size > 1000 and (out / "office.png").stat().st_size > 1000
    assert "[2/2]" in proc.stdout
    lo, hi = load_scan_mesh(Dataset(DEMO).scan_mesh_path(SCAN_ID)).bounds
    for a in read_result_json(out / "office.json").alignments:  # poses in metres, inside the room
        assert np.all(a.pose.t >= lo - 0.5) and np.all(a.pose.t <= hi + 0.5)


def test_align_from_keypoint_pairs_poses_the_active_object(demo_scene):
    from scan2cad.core.alignment import _yaw

    rng = np.random.default_rng(2)
    mesh = scene.mesh_from_arrays("box", scene.MeshData(rng.uniform(-0.5, 0.5, (30, 3)), np.array([[0, 1, 2]] * 10)))
    obj = bpy.data.objects.new("Box", mesh)
    bpy.context.scene.collection.objects.link(obj)
    truth = Pose([2.0, 1.0, 0.5], matrix_to_quat(_yaw(np.array([0.7]))[0] @ UPRIGHT), [1.1, 0.9, 1.2])
    for n, local in enumerate(rng.uniform(-0.5, 0.5, (7, 3)), 1):
        for name, where in ((f"CAD {n}", local), (f"Scan {n}", truth.apply(local[None])[0])):
            empty = bpy.data.objects.new(name, None)
            empty.location = where
            bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.scan2cad.align_pairs() == {"FINISHED"}
    assert np.allclose(np.array(obj.matrix_world), truth.matrix(), atol=2e-3)
    assert obj["scan2cad_pair_rms"] < 1e-3
    bpy.data.objects.remove(bpy.data.objects["Scan 7"])
    bpy.data.objects.remove(bpy.data.objects["Scan 6"])
    with pytest.raises(RuntimeError, match="at least 6"):
        bpy.ops.scan2cad.align_pairs()


def test_placed_models_export_as_benchmark_csv_and_json(demo_scene, tmp_path):
    from scan2cad.core.results import read_predictions_csv, read_result_json

    result = annotated_result(3, {"confidence": 0.7})
    inputs = align.AlignInputs(SCAN_ID, None, [])
    align.apply_result(bpy.context, inputs, result)
    assert bpy.ops.scan2cad.export_alignments(filepath=str(tmp_path / "out.csv")) == {"FINISHED"}
    rows = read_predictions_csv(tmp_path / "out.csv")
    assert [r.key for r in rows] == [a.key for a in result.alignments]
    for row, a in zip(rows, result.alignments):
        assert np.allclose(row.pose.t, a.benchmark_pose().t, atol=1e-4)
    back = read_result_json(tmp_path / "out.json")
    assert back.alignments[0].scores["confidence"] == pytest.approx(0.7)


def test_panel_defaults_are_the_pipelines():
    from dataclasses import asdict

    from scan2cad.core.pipeline import PipelineSettings

    panel, pipeline = asdict(align.pipeline_settings(bpy.context.scene.scan2cad)), asdict(PipelineSettings())
    for group in ("prune", "align", "keypoints"):
        for name, value in pipeline[group].items():
            # Blender keeps float properties in 32 bits.
            expected = pytest.approx(value, rel=1e-6) if isinstance(value, float) else value
            assert panel[group][name] == expected, (group, name)
    assert panel["min_compatibility"] == pytest.approx(pipeline["min_compatibility"], rel=1e-6)


def test_hand_aligned_models_export_as_a_scan2cad_annotation(demo_scene, tmp_path):
    from scan2cad.core.annotations import read_annotations, write_annotations

    data = Dataset(DEMO)
    annotation = data.annotation(SCAN_ID)
    models = annotation.models[:2]
    result = annotated_result(2)
    first = align.apply_result(bpy.context, align.AlignInputs(SCAN_ID, None, []), result)[0]
    # Six pairs marked where the first model already sits: posing from them keeps it there.
    M = np.array(first.matrix_world)
    rng = np.random.default_rng(0)
    local = rng.uniform(-0.3, 0.3, (6, 3))
    world = local @ M[:3, :3].T + M[:3, 3]
    for n, p in enumerate(world, 1):
        for name in (f"CAD {n}", f"Scan {n}"):
            empty = bpy.data.objects.new(name, None)
            empty.location = p
            bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = first
    assert bpy.ops.scan2cad.align_pairs() == {"FINISHED"}
    # The file already holds another scan: it is kept, and exporting twice does not duplicate.
    path = tmp_path / "full_annotations.json"
    other = read_annotations(data.annotations_path)[0]
    other.id_scan = "scene0001_00"
    write_annotations(path, [other])
    for _ in range(2):
        assert bpy.ops.scan2cad.export_annotation(filepath=str(path), scan_id=SCAN_ID) == {"FINISHED"}
    scans = {s.id_scan: s for s in read_annotations(path)}
    assert set(scans) == {"scene0001_00", SCAN_ID}
    exported = scans[SCAN_ID]
    assert [m.key for m in exported.models] == [m.key for m in models]
    for m, truth in zip(exported.models, models):
        assert np.allclose(exported.cad_to_scan(m), annotation.cad_to_scan(truth), atol=2e-3)
    assert len(exported.models[0].keypoints_scan) == 6 and len(exported.models[1].keypoints_scan) == 0
    assert np.allclose(exported.models[0].keypoints_scan, world, atol=1e-5)
    assert np.allclose(exported.models[0].keypoints_cad, world, atol=3e-3)  # posed CAD points land on the scan's
