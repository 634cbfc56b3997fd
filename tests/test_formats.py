"""Readers and writers of the datasets' formats: round trips and errors that name file and field."""
import json

import numpy as np
import pytest

from builders import CHAIR, TABLE, model, prediction, scan, scan_pose
from scan2cad.core.annotations import derive_appearances, read_annotations, read_appearances, write_annotations
from scan2cad.core.datasets import Dataset, ShapeNetLibrary, scannet_mesh_path
from scan2cad.core.errors import FormatError
from scan2cad.core.geometry import Pose, quat_angle_deg, transform_points
from scan2cad.core.meshes import load_cad_mesh, load_scan_mesh, scan_file_to_scan
from scan2cad.core.results import (Alignment, AlignmentResult, read_predictions_csv, read_result_json,
                                   write_predictions_csv, write_result_json)
from scan2cad.core.voxels import VoxelGrid, read_voxel_grid, write_voxel_grid


def _annotation_json(tmp_path):
    s = scan("scene0001_00", [model(CHAIR, "c", scan_pose([1, 2, 0.4], 30, (0.5, 0.9, 0.6))),
                              model(TABLE, "t", scan_pose([2, 1, 0.5], -70, (1.4, 0.8, 0.9)))])
    s.models[0].keypoints_scan = np.arange(18.0).reshape(6, 3)
    s.models[0].keypoints_cad = np.arange(18.0).reshape(6, 3) + 0.01
    path = tmp_path / "full_annotations.json"
    write_annotations(path, [s])
    return path, s


def test_annotations_round_trip(tmp_path):
    path, original = _annotation_json(tmp_path)
    (back,) = read_annotations(path)
    assert back.id_scan == "scene0001_00" and len(back.models) == 2
    for a, b in zip(original.models, back.models):
        assert a.key == b.key and a.sym == b.sym
        assert np.allclose(original.cad_to_scan(a), back.cad_to_scan(b))
    assert np.allclose(back.models[0].keypoints_cad, original.models[0].keypoints_cad)


@pytest.mark.parametrize("mutate, field, message", [
    (lambda d: d[0].pop("trs"), "[0] (scene0001_00).trs", "missing"),
    (lambda d: d[0]["aligned_models"][1].pop("id_cad"), "aligned_models[1].id_cad", "missing"),
    (lambda d: d[0]["aligned_models"][0]["trs"]["rotation"].__setitem__(0, 3.0), "aligned_models[0].trs.rotation",
     "not unit length"),
    (lambda d: d[0]["aligned_models"][0]["trs"].__setitem__("scale", [1, 2]), "aligned_models[0].trs.scale",
     "expected 3 numbers"),
    (lambda d: d[0]["aligned_models"][0]["center"].__setitem__(1, float("nan")), "aligned_models[0].center[1]",
     "not finite"),
    (lambda d: d[0]["aligned_models"][0]["keypoints_cad"].__setitem__("n_keypoints", 7),
     "aligned_models[0].keypoints_cad.position", "expected 21 numbers"),
    (lambda d: d[0]["aligned_models"][0].__setitem__("sym", "__SYM_MIRROR"), "aligned_models[0].sym", "unknown symmetry"),
    (lambda d: d.append(dict(d[0])), "[1].id_scan", "appears twice"),
])
def test_annotation_errors_name_the_file_and_field(tmp_path, mutate, field, message):
    path, _ = _annotation_json(tmp_path)
    data = json.loads(path.read_text())
    mutate(data)
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError) as info:
        read_annotations(path)
    text = str(info.value)
    assert str(path) in text and field in text and message in text


def test_malformed_json_and_missing_file(tmp_path):
    path = tmp_path / "full_annotations.json"
    path.write_text('[{"id_scan": "a", ')
    with pytest.raises(FormatError, match=r"full_annotations.json: malformed JSON at line 1"):
        read_annotations(path)
    with pytest.raises(FileNotFoundError, match="nothere.json"):
        read_annotations(tmp_path / "nothere.json")


def test_appearances_are_derived_and_read(tmp_path):
    path, s = _annotation_json(tmp_path)
    s.models.append(s.models[0])
    derived = derive_appearances([s])
    assert derived == {"scene0001_00": {s.models[0].key: 2, s.models[1].key: 1}}
    # A dataset without cad_appearances.json derives it; with one, the file wins.
    assert Dataset(tmp_path).appearances() == {"scene0001_00": {s.models[0].key: 1, s.models[1].key: 1}}
    (tmp_path / "cad_appearances.json").write_text(json.dumps({"scene0001_00": {"x_y": 3}}))
    assert Dataset(tmp_path).appearances() == {"scene0001_00": {"x_y": 3}}
    (tmp_path / "cad_appearances.json").write_text(json.dumps({"scene0001_00": {"x_y": -1}}))
    with pytest.raises(FormatError, match=r"scene0001_00.x_y: expected a non-negative integer"):
        read_appearances(tmp_path / "cad_appearances.json")


def test_catid_read_as_a_number_gets_its_zero_back(tmp_path):
    path, _ = _annotation_json(tmp_path)
    data = json.loads(path.read_text())
    data[0]["aligned_models"][0]["catid_cad"] = 3001627
    path.write_text(json.dumps(data))
    assert read_annotations(path)[0].models[0].catid == "03001627"


def test_shapenet_library_and_scannet_layout(tmp_path):
    for catid, ids in {CHAIR: ["a1", "a2"], TABLE: ["b1"]}.items():
        for i in ids:
            p = tmp_path / "shapenet" / catid / i / "models" / "model_normalized.obj"
            p.parent.mkdir(parents=True)
            p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "shapenet" / CHAIR / "broken").mkdir()  # no mesh inside: not a model
    lib = ShapeNetLibrary(tmp_path / "shapenet")
    assert len(lib) == 3 and f"{CHAIR}_a2" in lib and f"{CHAIR}_broken" not in lib
    assert [e.id_cad for e in lib.entries({TABLE})] == ["b1"]
    assert lib.get(TABLE, "b1").path.name == "model_normalized.obj"
    with pytest.raises(FileNotFoundError, match=f"CAD model {TABLE}/zz is not in the library"):
        lib.get(TABLE, "zz")
    assert scannet_mesh_path(tmp_path / "scans", "scene0000_00").as_posix().endswith(
        "scans/scene0000_00/scene0000_00_vh_clean_2.ply")


@pytest.mark.parametrize("suffix", [".vox", ".df", ".sdf", ".vox2"])
def test_voxel_grids_round_trip_in_both_matrix_orders(tmp_path, suffix, rng):
    data = rng.normal(size=(5, 4, 3)).astype(np.float32)
    g2w = np.array([[0.03, 0, 0, 1.5], [0, 0.03, 0, -2.0], [0, 0, 0.03, 0.25], [0, 0, 0, 1]])
    grid = VoxelGrid(data, 0.03, g2w, data2=(data * 2 if suffix == ".vox2" else None))
    write_voxel_grid(tmp_path / f"g{suffix}", grid)
    back = read_voxel_grid(tmp_path / f"g{suffix}")
    assert back.dims == (5, 4, 3) and np.array_equal(back.data, data)
    assert np.allclose(back.grid2world, g2w, atol=1e-6)
    assert (back.data2 is not None) == (suffix == ".vox2")


def test_voxel_layout_is_x_fastest_and_vox_matrix_column_major(tmp_path):
    dims = (3, 2, 2)
    values = np.arange(12, dtype="<f4")  # on disk, x varies fastest
    g2w = np.array([[1.0, 0, 0, 7], [0, 1, 0, 8], [0, 0, 1, 9], [0, 0, 0, 1]], dtype="<f4")
    header = np.array(dims, "<u4").tobytes() + np.array([0.03], "<f4").tobytes()
    (tmp_path / "a.vox").write_bytes(header + g2w.T.reshape(-1).tobytes() + values.tobytes())  # column-major
    (tmp_path / "a.df").write_bytes(header + g2w.reshape(-1).tobytes() + values.tobytes())     # row-major
    for name in ("a.vox", "a.df"):
        grid = read_voxel_grid(tmp_path / name)
        assert grid.data[1, 0, 0] == 1 and grid.data[0, 1, 0] == 3 and grid.data[0, 0, 1] == 6
        assert np.allclose(grid.grid2world[:3, 3], [7, 8, 9])


def test_corrupt_voxel_files_are_reported(tmp_path):
    (tmp_path / "short.df").write_bytes(b"\x01\x02")
    with pytest.raises(FormatError, match="short.df: header"):
        read_voxel_grid(tmp_path / "short.df")
    header = np.array([4, 4, 4], "<u4").tobytes() + np.array([0.03], "<f4").tobytes() + np.eye(4, dtype="<f4").tobytes()
    (tmp_path / "trunc.df").write_bytes(header + b"\0" * 100)
    with pytest.raises(FormatError, match="trunc.df: data: 100 bytes"):
        read_voxel_grid(tmp_path / "trunc.df")
    with pytest.raises(FormatError, match="unknown voxel file type"):
        read_voxel_grid(tmp_path / "x.bin")


def test_prediction_csv_round_trip_and_centre_convention(tmp_path):
    _, s = _annotation_json(tmp_path)
    a = prediction(s.models[0], s)
    write_predictions_csv(tmp_path / "p.csv", [a])
    (row,) = read_predictions_csv(tmp_path / "p.csv")
    # The written pose is the raw pose with the box centre moved to the origin.
    expected = s.benchmark_pose(s.models[0])
    assert row.key == a.key
    assert np.allclose(row.pose.t, expected.t) and quat_angle_deg(row.pose.q, expected.q) < 1e-6
    assert np.allclose(row.pose.s, expected.s)
    raw_t_csv = (tmp_path / "p.csv").read_text().split(",")[2:5]
    assert not np.allclose([float(v) for v in raw_t_csv], a.pose.t)


@pytest.mark.parametrize("line, message", [
    ("03001627,abc,1,2,3,1,0,0,0,1,1\n", "row 1: expected 12 columns"),
    ("03001627,abc,1,2,x,1,0,0,0,1,1,1\n", "row 1 tz: not a number: 'x'"),
    ("03001627,abc,1,2,3,0.5,0,0,0,1,1,1\n", "row 1 q: quaternion is not unit length"),
    ("03001627,abc,1,nan,3,1,0,0,0,1,1,1\n", "row 1 t[1]: not finite"),
    ("03001627,abc,1,2,3,1,0,0,0,1,0,1\n", "row 1 s: expected positive values"),
])
def test_prediction_csv_errors(tmp_path, line, message):
    path = tmp_path / "p.csv"
    path.write_text(line)
    with pytest.raises(FormatError, match=message.replace("(", r"\(").replace("[", r"\[")):
        read_predictions_csv(path)


def test_prediction_csv_header_is_harmless(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("catid_cad,id_cad,tx,ty,tz,qw,qx,qy,qz,sx,sy,sz\n03001627,abc,1,2,3,1,0,0,0,1,1,1\n")
    assert [r.id_cad for r in read_predictions_csv(path)] == ["abc"]


def test_result_json_round_trip_and_errors(tmp_path):
    pose = Pose([1, 2, 3], [0.5, 0.5, 0.5, 0.5], [0.4, 0.9, 0.5])
    a = Alignment(CHAIR, "abc", pose, np.array([0.1, 0.2, 0.3]), np.array([0.3, 0.4, 0.2]), "__SYM_ROTATE_UP_4",
                  {"confidence": 0.8, "compatibility": 0.9, "observed_share": 0.6, "energy": 1.5}, "x/model.obj")
    write_result_json(tmp_path / "r.json", AlignmentResult("scene0001_00", [a], "scan.ply", {"seed": 0}))
    back = read_result_json(tmp_path / "r.json")
    (b,) = back.alignments
    assert back.id_scan == "scene0001_00" and back.info == {"seed": 0}
    assert np.allclose(b.pose.matrix(), pose.matrix()) and b.sym == a.sym and b.scores == a.scores
    assert np.array_equal(back.file_to_scan, np.eye(4))
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["alignments"][0]["category"] == "chair" and data["scan_frame"]["units"] == "m"
    # Results written before the scan frame was recorded read as in the file's own frame.
    del data["scan_frame"]
    (tmp_path / "old.json").write_text(json.dumps(data))
    assert np.array_equal(read_result_json(tmp_path / "old.json").file_to_scan, np.eye(4))
    data["scan_frame"] = {"file_to_scan": [[1, 0], [0, 1]]}
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FormatError, match=r"scan_frame.file_to_scan: expected a 4x4 matrix"):
        read_result_json(tmp_path / "bad.json")
    del data["scan_frame"]
    data["alignments"][0]["pose"]["rotation"] = [1, 1, 0, 0]
    (tmp_path / "r.json").write_text(json.dumps(data))
    with pytest.raises(FormatError, match=r"r.json: alignments\[0\].pose.rotation: quaternion is not unit length"):
        read_result_json(tmp_path / "r.json")


def test_meshes_load_with_colours_and_fail_clearly(tmp_path, rng):
    import trimesh

    m = trimesh.creation.box(extents=(4, 3, 2.5))
    m.visual.vertex_colors = rng.integers(0, 255, (len(m.vertices), 4), dtype=np.uint8)
    m.export(tmp_path / "room.ply")
    data = load_scan_mesh(tmp_path / "room.ply")
    assert np.allclose(data.vertices, m.vertices) and np.array_equal(data.colors, m.visual.vertex_colors)
    # glTF is +Y up: a file's (x, y, z) is the scan's (x, -z, y), as Blender's importer reads it.
    trimesh.Scene(m).export(tmp_path / "room.glb")
    back = load_scan_mesh(tmp_path / "room.glb").vertices
    assert np.allclose(back, np.asarray(m.vertices)[:, [0, 2, 1]] * [1, -1, 1], atol=1e-6)
    # A PLY or OBJ said to be +Y up is turned the same way; a glTF said to be +Z up is not.
    trimesh.Trimesh(np.asarray(m.vertices)[:, [0, 2, 1]] * [1, 1, -1], m.faces).export(tmp_path / "y_up.obj")
    assert np.allclose(load_scan_mesh(tmp_path / "y_up.obj", up="y").vertices, m.vertices, atol=1e-6)
    assert np.allclose(load_scan_mesh(tmp_path / "room.glb", up="z").vertices, m.vertices, atol=1e-6)
    with pytest.raises(ValueError, match="unknown up axis 'x'"):
        load_scan_mesh(tmp_path / "room.ply", up="x")
    # The matrix a result records for the file agrees with how the file is read.
    for name, up in (("room.ply", None), ("room.glb", None), ("y_up.obj", "y"), ("room.glb", "z")):
        raw = np.asarray(trimesh.load(tmp_path / name, force="mesh", process=False).vertices)
        assert np.allclose(transform_points(scan_file_to_scan(tmp_path / name, up=up), raw),
                           load_scan_mesh(tmp_path / name, up=up).vertices, atol=1e-8)
    assert np.allclose(scan_file_to_scan(tmp_path / "room.ply", "mm"), np.diag([0.001, 0.001, 0.001, 1]))
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    with pytest.raises(FormatError, match="bad.ply: cannot read mesh"):
        load_scan_mesh(tmp_path / "bad.ply")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(FormatError, match="empty.obj"):
        load_cad_mesh(tmp_path / "empty.obj")
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        load_cad_mesh(tmp_path / "missing.obj")
    mm = trimesh.creation.box(extents=(4000, 3000, 2500))
    mm.export(tmp_path / "mm.ply")
    with pytest.raises(FormatError, match="millimetres"):
        load_scan_mesh(tmp_path / "mm.ply")
