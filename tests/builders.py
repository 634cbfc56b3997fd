"""Hand-built Scan2CAD data for the tests: scans, models and predictions at chosen poses."""
from __future__ import annotations

import hashlib

import numpy as np

from scan2cad.core.annotations import AnnotatedModel, ScanAnnotation
from scan2cad.core.geometry import Pose, axis_angle_to_quat, quat_multiply
from scan2cad.core.results import Alignment

CHAIR, TABLE, BED = "03001627", "04379243", "02818832"
# Annotation worlds are not the scan frame: a rotation and offset like the real release's.
SCAN_TO_WORLD = Pose([0.4, -1.2, 0.3], axis_angle_to_quat(np.array([1.0, 0.2, 0.1]), -1.4), [1, 1, 1])


def cad_id(name: str) -> str:
    return hashlib.md5(name.encode()).hexdigest()


def yaw(deg: float) -> np.ndarray:
    """Rotation about the CAD +Y axis."""
    return axis_angle_to_quat(np.array([0, 1.0, 0]), np.radians(deg))


def scan_pose(t, yaw_deg=0.0, s=(1.0, 1.0, 1.0)) -> Pose:
    """A raw-CAD-to-scan pose: upright (CAD +Y to scan +Z), turned by yaw about the up axis."""
    up = axis_angle_to_quat(np.array([1.0, 0, 0]), np.pi / 2)
    return Pose(t, quat_multiply(up, yaw(yaw_deg)), s)


def model(catid: str, name: str, pose_in_scan: Pose, sym="__SYM_NONE", center=(0.05, 0.1, -0.02),
          bbox=(0.3, 0.4, 0.3)) -> AnnotatedModel:
    world = Pose.from_matrix(SCAN_TO_WORLD.matrix() @ pose_in_scan.matrix())
    return AnnotatedModel(catid, cad_id(name), sym, world, np.asarray(center, float), np.asarray(bbox, float))


def scan(id_scan: str, models: list[AnnotatedModel]) -> ScanAnnotation:
    return ScanAnnotation(id_scan, SCAN_TO_WORLD, models)


def prediction(m: AnnotatedModel, scan_annotation: ScanAnnotation, dt=(0, 0, 0), dyaw=0.0, s_factor=(1, 1, 1),
               catid=None, id_cad=None) -> Alignment:
    """An alignment of model ``m``'s CAD, perturbed from its ground truth in raw-frame terms."""
    gt = Pose.from_matrix(scan_annotation.cad_to_scan(m))
    pose = Pose(gt.t + np.asarray(dt, float), quat_multiply(gt.q, yaw(dyaw)), gt.s * np.asarray(s_factor, float))
    return Alignment(catid or m.catid, id_cad or m.id_cad, pose, m.center, m.bbox, m.sym)


def model_on_floor(cad_path, yaw_deg: float, xy, scale=(1.2, 1.2, 1.2), floor=None):
    """A clean scan mesh of one CAD model stood on a floor rectangle (x0, y0, x1, y1; default
    a 2.4 m square around it): (MeshData, the model's true Pose)."""
    from scan2cad.core.geometry import matrix_to_quat
    from scan2cad.core.meshes import MeshData, load_cad_mesh

    mesh = load_cad_mesh(cad_path)
    a = np.radians(yaw_deg)
    y_up_to_z_up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ y_up_to_z_up
    scale = np.asarray(scale, dtype=np.float64)
    lifted = (mesh.vertices * scale) @ R.T
    pose = Pose(np.array([xy[0], xy[1], -lifted[:, 2].min()]), matrix_to_quat(R), scale)
    x0, y0, x1, y1 = floor or (xy[0] - 1.2, xy[1] - 1.2, xy[0] + 1.2, xy[1] + 1.2)
    floor = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
    n = len(mesh.vertices)
    return MeshData(np.vstack([pose.apply(mesh.vertices), floor]),
                    np.vstack([mesh.faces, [[n, n + 1, n + 2], [n, n + 2, n + 3]]])), pose
