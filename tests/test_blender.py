"""Scenes in Blender, on the PyPI bpy module: import, placement, glTF export, preview, batch."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bpy

from conftest import DEMO, REPO
from gltf_read import node_matrix, read_glb
import scan2cad
from scan2cad.blender import scene
from scan2cad.core.datasets import Dataset
from scan2cad.core.errors import FormatError
from scan2cad.core.geometry import Z_UP_TO_Y_UP, z_up_to_y_up
from scan2cad.core.meshes import load_cad_mesh, load_scan_mesh

SCAN_ID = "scene0000_00"
DEMO_ANNOTATION = Dataset(DEMO).annotation(SCAN_ID)
N_MODELS = len(DEMO_ANNOTATION.models)
N_MESHES = len({m.key for m in DEMO_ANNOTATION.models})
pytestmark = pytest.mark.bpy


@pytest.fixture(scope="module", autouse=True)
def addon():
    scan2cad.register()
    yield
    scan2cad.unregister()


@pytest.fixture(autouse=True)
def empty_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


def snapshot():
    """Everything a failed call must leave as it was."""
    return {kind: sorted(i.name for i in getattr(bpy.data, kind))
            for kind in ("objects", "meshes", "collections", "materials", "cameras", "worlds")} | {
        "selected": sorted(o.name for o in bpy.context.view_layer.objects if o.select_get()),
        "matrices": Matrices(np.array([np.array(o.matrix_world) for o in bpy.data.objects]))}


class Matrices:
    """Object transforms, equal when they agree to float32 precision (Blender re-derives
    matrix_world from location, rotation and scale when the depsgraph updates)."""

    def __init__(self, values):
        self.values = values

    def __eq__(self, other):
        return self.values.shape == other.values.shape and np.allclose(self.values, other.values, atol=1e-5)

    def __repr__(self):
        return f"Matrices({len(self.values)})"


def add_user_cube():
    """Something of the user's that must survive every call."""
    mesh = bpy.data.meshes.new("user_cube")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("user_cube", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    return obj


def test_import_scan_keeps_coordinates_and_colours():
    path = Dataset(DEMO).scan_mesh_path(SCAN_ID)
    obj = scene.import_scan(path)
    expected = load_scan_mesh(path)
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    assert np.allclose(co.reshape(-1, 3), expected.vertices, atol=1e-6)
    assert obj.users_collection[0].name == "Scan" and np.allclose(scene.matrix_world_array(obj), np.eye(4))
    colours = obj.data.color_attributes["Col"]
    rgba = np.empty(4 * len(obj.data.vertices), dtype=np.float32)
    colours.data.foreach_get("color_srgb", rgba)
    assert np.allclose(rgba.reshape(-1, 4) * 255, expected.colors, atol=1.0)


def test_annotation_places_every_model_at_its_exact_pose():
    created = scene.import_annotation(DEMO, SCAN_ID)
    annotation = Dataset(DEMO).annotation(SCAN_ID)
    cads = [o for o in created if scene.PROP_KEY in o]
    assert len(cads) == len(annotation.models) == N_MODELS
    for obj, m in zip(cads, annotation.models):
        assert np.allclose(scene.matrix_world_array(obj), annotation.cad_to_scan(m), atol=1e-5)
        assert obj["scan2cad_catid"] == m.catid and obj["scan2cad_id_cad"] == m.id_cad
        assert obj["scan2cad_sym"] == m.sym and obj.users_collection[0].name == "CAD"
        assert np.allclose(obj["scan2cad_center"], m.center, atol=1e-6)
    repeated = max(annotation.appearances().items(), key=lambda kv: kv[1])
    chairs = [o for o in cads if o[scene.PROP_KEY] == repeated[0]]
    assert repeated[1] > 1 and len(chairs) == repeated[1]
    assert len({o.data.name for o in chairs}) == 1  # instances of one model share one mesh
    # The mesh holds the raw CAD vertices (no axis conversion): the pose does all the work.
    raw = load_cad_mesh(Dataset(DEMO).library().get(chairs[0]["scan2cad_catid"], chairs[0]["scan2cad_id_cad"]).path)
    co = np.empty(3 * len(chairs[0].data.vertices), dtype=np.float32)
    chairs[0].data.vertices.foreach_get("co", co)
    assert np.allclose(co.reshape(-1, 3), raw.vertices, atol=1e-6)


@pytest.mark.parametrize("with_scan", [False, True])
def test_glb_holds_every_pose_in_y_up(tmp_path, with_scan):
    scene.import_annotation(DEMO, SCAN_ID)
    add_user_cube()
    path = scene.export_glb(tmp_path / "scene.glb", with_scan=with_scan)
    gltf = read_glb(path)
    annotation = Dataset(DEMO).annotation(SCAN_ID)
    nodes = {n["name"]: n for n in gltf["nodes"]}
    assert "user_cube" not in nodes  # only what the add-on made is exported
    assert (SCAN_ID in nodes) == with_scan
    cad_nodes = [n for n in gltf["nodes"] if "scan2cad_key" in n.get("extras", {})]
    assert len(cad_nodes) == N_MODELS and len({n["mesh"] for n in cad_nodes}) == N_MESHES
    for node, m in zip(sorted(cad_nodes, key=lambda n: n["extras"]["scan2cad_index"]), annotation.models):
        assert node["extras"]["scan2cad_key"] == m.key
        assert np.allclose(node_matrix(node), z_up_to_y_up(annotation.cad_to_scan(m)), atol=1e-5)
    # The exporter also turns vertices to +Y up: check one mesh's bounds against the raw CAD.
    node = cad_nodes[0]
    raw = load_cad_mesh(Dataset(DEMO).library().get(node["extras"]["scan2cad_catid"], node["extras"]["scan2cad_id_cad"]).path)
    position = gltf["accessors"][gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]["POSITION"]]
    y_up = raw.vertices @ Z_UP_TO_Y_UP[:3, :3].T
    assert np.allclose(position["min"], y_up.min(0), atol=1e-5) and np.allclose(position["max"], y_up.max(0), atol=1e-5)


def test_export_keeps_the_users_selection(tmp_path):
    scene.import_annotation(DEMO, SCAN_ID)
    cube = add_user_cube()
    scene.export_glb(tmp_path / "scene.glb")
    assert cube.select_get() and bpy.context.view_layer.objects.active == cube
    assert not any(o.select_get() for o in scene.cad_objects())


def _broken_dataset(tmp_path, damage):
    copy = tmp_path / "data"
    shutil.copytree(DEMO, copy)
    damage(copy)
    return copy


def _annotated_model_dir(root, index):
    m = DEMO_ANNOTATION.models[index]
    return root / "shapenet" / m.catid / m.id_cad


def _remove_a_model(root):
    shutil.rmtree(_annotated_model_dir(root, -1))


def _corrupt_a_model(root):
    (_annotated_model_dir(root, 0) / "models" / "model_normalized.obj").write_text("v 1 2\nf 9 9 9\n")


def _corrupt_the_scan(root):
    (root / "scans" / SCAN_ID / f"{SCAN_ID}_vh_clean_2.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")


def _bad_annotation(root):
    text = (root / "full_annotations.json").read_text()
    (root / "full_annotations.json").write_text(text.replace('"rotation": [', '"rotation": [7, ', 1))


@pytest.mark.parametrize("damage, error, message", [
    (_remove_a_model, FileNotFoundError, "is not in the library"),
    (_corrupt_a_model, FormatError, "model_normalized.obj"),
    (_corrupt_the_scan, FormatError, "_vh_clean_2.ply"),
    (_bad_annotation, FormatError, "full_annotations.json"),
])
def test_bad_inputs_leave_the_scene_as_it_was(tmp_path, damage, error, message):
    scene.import_annotation(DEMO, SCAN_ID)  # a scene with content already
    add_user_cube()
    before = snapshot()
    with pytest.raises(error, match=message):
        scene.import_annotation(_broken_dataset(tmp_path, damage), SCAN_ID)
    assert snapshot() == before


def test_unknown_scan_and_empty_export_are_reported(tmp_path):
    add_user_cube()
    before = snapshot()
    with pytest.raises(KeyError, match="scene9999_00"):
        scene.import_annotation(DEMO, "scene9999_00")
    with pytest.raises(ValueError, match="nothing to export"):
        scene.export_glb(tmp_path / "x.glb")
    assert snapshot() == before and not (tmp_path / "x.glb").exists()


def test_operators_run_and_report_errors(tmp_path):
    assert bpy.ops.scan2cad.import_annotation(dataset_dir=str(DEMO), scan_id=SCAN_ID) == {"FINISHED"}
    assert len(scene.cad_objects()) == N_MODELS and len(scene.scan_objects()) == 1
    before = snapshot()
    with pytest.raises(RuntimeError, match="not annotated"):
        bpy.ops.scan2cad.import_annotation(dataset_dir=str(DEMO), scan_id="nope")
    with pytest.raises(RuntimeError, match="millimetres"):
        import trimesh
        trimesh.creation.box(extents=(3000, 3000, 3000)).export(tmp_path / "mm.ply")
        bpy.ops.scan2cad.import_scan(filepath=str(tmp_path / "mm.ply"))
    assert snapshot() == before
    assert bpy.ops.scan2cad.export_scene(filepath=str(tmp_path / "out.glb"), with_scan=True) == {"FINISHED"}
    assert len(read_glb(tmp_path / "out.glb")["nodes"]) == N_MODELS + 1
    # Given its unit, the same file comes in at its size in metres; given its up axis, +Z up.
    assert bpy.ops.scan2cad.import_scan(filepath=str(tmp_path / "mm.ply"), units="mm") == {"FINISHED"}
    obj = bpy.context.scene.objects["mm"]
    assert np.allclose(np.ptp([v.co[:] for v in obj.data.vertices], axis=0), 3.0)
    trimesh.creation.box(extents=(4, 2.5, 3)).export(tmp_path / "y_up.obj")  # 2.5 m tall along +Y
    assert bpy.ops.scan2cad.import_scan(filepath=str(tmp_path / "y_up.obj"), up_axis="Y") == {"FINISHED"}
    obj = bpy.context.scene.objects["y_up"]
    assert np.allclose(np.ptp([v.co[:] for v in obj.data.vertices], axis=0), (4, 3, 2.5))


def test_preview_renders_and_restores_the_scene(tmp_path):
    from PIL import Image

    scene.import_annotation(DEMO, SCAN_ID)
    before = snapshot()
    engine = bpy.context.scene.render.engine
    path = scene.render_preview(tmp_path / "p.png", 320, 240)
    img = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
    assert img.shape == (240, 320, 3) and img.std() > 10  # a picture, not a blank frame
    assert snapshot() == before and bpy.context.scene.render.engine == engine and bpy.context.scene.camera is None
    assert not any(m.name.startswith("scan2cad_preview") for o in scene.scan_objects() for m in o.modifiers)


def _run(args, **kw):
    env = {k: v for k, v in os.environ.items()}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=kw.get("cwd", REPO), env=env)


def test_batch_script_writes_the_scene_and_fails_clearly(tmp_path):
    proc = _run([str(REPO / "batch.py"), "--data", str(DEMO), "--scan", SCAN_ID, "--glb", str(tmp_path / "s.glb"),
                 "--png", str(tmp_path / "s.png"), "--blend", str(tmp_path / "s.blend"), "--size", "160x120"],
                cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"placed {N_MODELS} CAD models" in proc.stdout
    assert len(read_glb(tmp_path / "s.glb")["nodes"]) == N_MODELS
    assert (tmp_path / "s.png").stat().st_size > 1000 and (tmp_path / "s.blend").is_file()
    proc = _run([str(REPO / "batch.py"), "--data", str(DEMO), "--scan", "scene9999_00", "--glb", str(tmp_path / "t.glb")])
    assert proc.returncode == 2 and "error: scan 'scene9999_00' is not annotated" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "t.glb").exists()


def test_batch_places_an_alignment_result(tmp_path):
    from scan2cad.blender.scene import annotation_alignments
    from scan2cad.core.results import AlignmentResult, write_result_json

    alignments = annotation_alignments(Dataset(DEMO), SCAN_ID)[:2]
    alignments[0].scores = {"confidence": 0.75}
    write_result_json(tmp_path / "r.json", AlignmentResult(SCAN_ID, alignments))
    proc = _run([str(REPO / "batch.py"), "--data", str(DEMO), "--scan", SCAN_ID, "--result", str(tmp_path / "r.json"),
                 "--glb", str(tmp_path / "r.glb"), "--with-scan"])
    assert proc.returncode == 0, proc.stderr
    nodes = read_glb(tmp_path / "r.glb")["nodes"]
    assert len(nodes) == 3 and any(n.get("extras", {}).get("scan2cad_confidence") == 0.75 for n in nodes)


INSTALL = """
import os, sys
import bpy
zip_path, demo, scan_id, n_models = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
bpy.ops.extensions.package_install_files(filepath=zip_path, repo='user_default', enable_on_install=True)
modules = [a.module for a in bpy.context.preferences.addons]
assert 'bl_ext.user_default.scan2cad' in modules, modules
for op in ('import_scan', 'import_annotation', 'export_scene', 'align', 'align_pairs', 'export_alignments'):
    assert hasattr(bpy.ops.scan2cad, op), op
assert hasattr(bpy.types, 'SCAN2CAD_PT_main')
assert bpy.ops.scan2cad.import_annotation(dataset_dir=demo, scan_id=scan_id) == {'FINISHED'}
placed = [o for o in bpy.data.objects if 'scan2cad_key' in o]
assert len(placed) == n_models, len(placed)
import torch, scipy, trimesh, embreex, cma
print('DEPENDENCIES', *sorted({os.path.dirname(os.path.dirname(m.__file__)) for m in (torch, scipy, trimesh, embreex, cma)}))

from bl_ext.user_default.scan2cad.blender import scene
props = bpy.context.scene.scan2cad
props.scan_object = scene.scan_objects(bpy.context.scene)[0]  # the annotation's scan
props.cad_source = 'FOLDER'
props.cad_folder = os.path.join(demo, 'shapenet')
assert bpy.ops.scan2cad.align() == {'FINISHED'}
print('ALIGNED', len(bpy.data.collections['Scan2CAD Result'].objects))
import bl_ext.user_default.scan2cad as installed
print('INSTALLED', os.path.dirname(installed.__file__))
"""


def _blender_like_site(folder):
    """A site folder with what Blender's own Python holds (bpy, numpy, requests and their
    kind) and none of the add-on's dependencies, which must then come from the zip's wheels."""
    import importlib.metadata

    folder.mkdir()
    for name in ("bpy", "numpy", "requests", "urllib3", "idna", "certifi", "charset_normalizer", "zstandard"):
        # Where the distribution installed the package (bpy.__file__ names an inner module).
        source = Path(importlib.metadata.distribution(name.replace("_", "-")).locate_file(name))
        (folder / name).symlink_to(source)
        if (source.parent / f"{name}.libs").is_dir():
            (folder / f"{name}.libs").symlink_to(source.parent / f"{name}.libs")
    return folder


def test_extension_zip_with_its_wheels_installs_and_aligns_in_a_bare_blender(tmp_path):
    from scan2cad.blender.extension import build_extension, download_wheels, pinned_requirements

    wheels = download_wheels("linux-x64", tmp_path / "wheels", pinned_requirements())
    assert not [w for w in wheels if w.name.startswith("numpy-")]  # Blender ships numpy
    zip_path = build_extension(REPO, tmp_path / "dist", wheels, "linux-x64")
    assert zip_path.name == "scan2cad-0.1.0-linux_x64.zip"
    # -S -s: none of this environment's site-packages, as in a Blender that lacks torch and scipy.
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender"),
               PYTHONPATH=str(_blender_like_site(tmp_path / "site")))
    proc = subprocess.run([sys.executable, "-S", "-s", "-c", INSTALL, str(zip_path), str(DEMO), SCAN_ID, str(N_MODELS)],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = dict(line.split(" ", 1) for line in proc.stdout.splitlines() if line.split(" ", 1)[0].isupper() and " " in line)
    assert out["INSTALLED"].startswith(str(tmp_path / "blender"))  # the zip's copy ran, not this checkout
    assert all(d.startswith(str(tmp_path / "blender")) for d in out["DEPENDENCIES"].split())  # from the wheels
    assert int(out["ALIGNED"]) > 0


def test_unregister_leaves_nothing_behind_and_register_again_works():
    from scan2cad.blender import registration

    exposed = [cls.__name__ for cls in registration.CLASSES if cls.__name__.startswith("SCAN2CAD_")]
    scan2cad.unregister()
    try:
        assert not hasattr(bpy.types.Scene, "scan2cad")
        assert not [cls for cls in registration.CLASSES if cls.is_registered]
        assert not [n for n in exposed if hasattr(bpy.types, n)]  # operators and the panel
    finally:
        scan2cad.register()
    assert all(cls.is_registered for cls in registration.CLASSES) and all(hasattr(bpy.types, n) for n in exposed)
    assert bpy.context.scene.scan2cad.cad_source == "FOLDER"
