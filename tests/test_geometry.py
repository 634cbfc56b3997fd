import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra.numpy import arrays

from scan2cad.core import geometry as g

finite = st.floats(-10, 10, allow_nan=False, width=64)
quats = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 0.1)
vec3 = arrays(np.float64, 3, elements=finite)
scales = arrays(np.float64, 3, elements=st.floats(0.05, 5, allow_nan=False))
rotvecs = arrays(np.float64, 3, elements=st.floats(-3.1, 3.1, allow_nan=False)).filter(lambda w: np.linalg.norm(w) < 3.1)


@given(quats)
def test_quaternion_matrix_round_trip(q):
    q = g.quat_normalize(q)
    R = g.quat_to_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(R), 1.0)
    assert g.quat_angle_deg(g.matrix_to_quat(R), q) < 1e-5


@given(vec3, quats, scales)
def test_trs_matrix_round_trip(t, q, s):
    q = g.quat_normalize(q)
    M = g.trs_to_matrix(t, q, s)
    t2, q2, s2 = g.matrix_to_trs(M)
    assert np.allclose(t2, t) and np.allclose(s2, s)
    assert g.quat_angle_deg(q2, q) < 1e-5
    assert np.allclose(g.Pose(t2, q2, s2).matrix(), M, atol=1e-9)


@given(vec3, quats, scales, arrays(np.float64, (3, 3), elements=st.floats(-0.3, 0.3, allow_nan=False)))
def test_affine_inverse_inverts_any_invertible_affine(t, q, s, shear):
    M = g.trs_to_matrix(t, g.quat_normalize(q), s)
    M[:3, :3] += shear * s.min()          # a sheared matrix too: the inverse is not only TRS
    if abs(np.linalg.det(M[:3, :3])) < 1e-3 * np.prod(s):
        return
    assert np.allclose(g.affine_inverse(M) @ M, np.eye(4), atol=1e-7)
    assert np.allclose(g.affine_inverse(M), np.linalg.inv(M), rtol=1e-7, atol=1e-7)


def test_affine_inverse_rejects_a_singular_matrix():
    with pytest.raises(ValueError, match="singular"):
        g.affine_inverse(np.diag([1.0, 0.0, 1.0, 1.0]))


@given(vec3, quats, scales, arrays(np.float64, (5, 3), elements=finite))
def test_pose_applies_scale_then_rotation_then_translation(t, q, s, pts):
    pose = g.Pose(t, g.quat_normalize(q), s)
    expected = (g.quat_to_matrix(q) @ (pts * s).T).T + t
    assert np.allclose(pose.apply(pts), expected, atol=1e-9)


@given(quats, quats, arrays(np.float64, 3, elements=finite))
def test_quaternion_product_composes_rotations(a, b, p):
    a, b = g.quat_normalize(a), g.quat_normalize(b)
    lhs = g.quat_to_matrix(g.quat_multiply(a, b)) @ p
    assert np.allclose(lhs, g.quat_to_matrix(a) @ (g.quat_to_matrix(b) @ p), atol=1e-9)
    assert np.allclose(g.quat_multiply(a, g.quat_conjugate(a)), [1, 0, 0, 0], atol=1e-12)


@given(rotvecs)
def test_so3_exp_log_round_trip(w):
    R = g.so3_exp(w)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.allclose(g.so3_log(R), w, atol=1e-6)
    angle = np.linalg.norm(w)
    assert np.isclose(g.quat_angle_deg(g.matrix_to_quat(R), [1, 0, 0, 0]), np.degrees(angle), atol=1e-5)


def test_so3_exp_matches_axis_angle_and_handles_zero():
    assert np.allclose(g.so3_exp(np.zeros(3)), np.eye(3))
    R = g.so3_exp(np.array([0, 0, np.pi / 2]))
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(g.so3_log(g.so3_exp(np.array([np.pi, 0, 0])))[0] ** 2, np.pi ** 2)


@given(quats)
def test_quaternion_angle_is_sign_invariant_and_symmetric(q):
    q = g.quat_normalize(q)
    assert g.quat_angle_deg(q, -q) < 1e-5
    r = g.quat_normalize(q + 0.3)
    assert np.isclose(g.quat_angle_deg(q, r), g.quat_angle_deg(r, q))


@pytest.mark.parametrize("sym, m", [(g.SYM_NONE, 1), (g.SYM_ROTATE_UP_2, 2), (g.SYM_ROTATE_UP_4, 4), (g.SYM_ROTATE_UP_INF, 36)])
def test_symmetry_rotations_are_about_plus_y(sym, m):
    R = g.symmetry_matrices(sym)
    assert R.shape == (m, 3, 3)
    assert np.allclose(R @ [0, 1, 0], [0, 1, 0])
    assert np.allclose(R[0], np.eye(3))
    if m > 1:  # the first step turns x towards -z by 2 pi / m (right-handed about +Y)
        a = 2 * np.pi / m
        assert np.allclose(R[1] @ [1, 0, 0], [np.cos(a), 0, -np.sin(a)])
    with pytest.raises(ValueError, match="unknown symmetry"):
        g.symmetry_order("__SYM_MIRROR")


def test_reflection_and_zero_scale_are_rejected():
    with pytest.raises(ValueError, match="reflection"):
        g.matrix_to_trs(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="zero scale"):
        g.matrix_to_trs(np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="zero quaternion"):
        g.quat_normalize(np.zeros(4))


def test_z_up_to_y_up_matches_the_gltf_axis_convention():
    # Blender +Z (up) becomes glTF +Y; Blender +Y (forward) becomes glTF -Z.
    C = g.Z_UP_TO_Y_UP
    assert np.allclose(C[:3, :3] @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(C[:3, :3] @ [0, 1, 0], [0, 0, -1])
    M = g.trs_to_matrix([1, 2, 3], g.axis_angle_to_quat(np.array([0, 0, 1.0]), 0.5), [1, 2, 3])
    assert np.allclose(g.transform_points(g.z_up_to_y_up(M), [[0, 0, 0]]), [[1, 3, -2]])
