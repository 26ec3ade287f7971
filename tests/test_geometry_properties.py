"""Property-based tests (hypothesis) of poses, quaternions and the pinhole camera.

Identities that every kinematics file, render and correction relies on: composition is the matrix
product, a pose times its inverse is the identity, ``q`` and ``-q`` are one rotation, a near-unit
quaternion is normalised and a far one (or a non-finite one) is a QuaternionError, a kinematics row
survives ``as_row``/``from_row``, and a camera projects back onto the pixel whose ray it cast.
Deterministic: ``derandomize=True`` and no example database.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import given, settings
from hypothesis import strategies as st

from tipseg.errors import QuaternionError
from tipseg.geometry import QUATERNION_NORM_TOLERANCE, PinholeCamera, Pose, normalize_quaternion

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, database=None)
finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
positions = st.tuples(finite, finite, finite).map(lambda t: np.array(t) * 0.2)


@st.composite
def unit_quaternions(draw):
    q = np.array(draw(st.tuples(finite, finite, finite, finite)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        q, n = np.array([0.0, 0.0, 0.0, 1.0]), 1.0
    return q / n


poses = st.builds(Pose, positions, unit_quaternions())


@SETTINGS
@given(poses, poses, poses)
def test_composition_is_the_matrix_product_and_associative(a, b, c):
    np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-12)
    np.testing.assert_allclose(((a @ b) @ c).matrix, (a @ (b @ c)).matrix, atol=1e-12)


@SETTINGS
@given(poses)
def test_a_pose_times_its_inverse_is_the_identity(a):
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose((a.inverse() @ a).matrix, np.eye(4), atol=1e-12)
    t, r = a.distance_to(a.inverse().inverse())
    assert t < 1e-12 and r < 1e-7


@SETTINGS
@given(positions, unit_quaternions())
def test_q_and_minus_q_are_one_rotation(p, q):
    np.testing.assert_allclose(Pose(p, q).matrix, Pose(p, -q).matrix, atol=1e-12)
    assert Pose(p, q).distance_to(Pose(p, -q))[1] < 1e-7


@SETTINGS
@given(poses, st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=8))
def test_transform_points_matches_the_matrix(a, pts):
    pts = np.array(pts)
    homog = np.c_[pts, np.ones(len(pts))] @ a.matrix.T
    np.testing.assert_allclose(a.transform_points(pts), homog[:, :3], atol=1e-12)


@SETTINGS
@given(poses)
def test_a_kinematics_row_round_trips(a):
    b = Pose.from_row(*a.as_row())
    np.testing.assert_array_equal(b.position, a.position)
    np.testing.assert_allclose(b.matrix, a.matrix, atol=1e-15)


@SETTINGS
@given(unit_quaternions(), st.floats(-0.9, 0.9))
def test_quaternion_norm_tolerance_is_a_sharp_rule(q, f):
    scale = 1.0 + f * QUATERNION_NORM_TOLERANCE  # inside the tolerance: normalised
    np.testing.assert_allclose(np.linalg.norm(normalize_quaternion(q * scale)), 1.0, atol=1e-12)
    far = 1.0 + np.sign(f or 1.0) * (1.5 + abs(f)) * QUATERNION_NORM_TOLERANCE  # outside: an error
    with pytest.raises(QuaternionError, match="norm"):
        normalize_quaternion(q * far, where="kinematics.csv row 3")


@pytest.mark.parametrize("q", [(0, 0, 0, 0), (np.nan, 0, 0, 1), (np.inf, 0, 0, 1), (0, 0, 0, 2)])
def test_zero_non_finite_and_far_quaternions_are_errors_naming_the_row(q):
    with pytest.raises(QuaternionError, match="kinematics.csv row 7"):
        Pose.from_row(0, 0, 0, *q, where="kinematics.csv row 7")


@SETTINGS
@given(st.integers(0, 639), st.integers(0, 479), st.floats(0.01, 0.3), st.sampled_from([0.0, -0.2, 0.1]))
def test_a_pixel_ray_projects_back_onto_its_pixel_centre(u, v, depth, k1):
    cam = PinholeCamera(fx=500.0, fy=480.0, cx=320.0, cy=240.0, width=640, height=480,
                        distortion=(k1, 0.0, 0.0, 0.0, 0.0))
    ray = cam.pixel_rays(pixels=np.array([[u, v]])).astype(np.float64)[0]
    assert np.all(ray[:3] == 0) and ray[5] == 1.0  # from the centre of projection, z = 1
    uv, z = cam.project((ray[3:] * depth)[None])
    np.testing.assert_allclose(uv[0], (u + 0.5, v + 0.5), atol=2e-3)
    assert z[0] == pytest.approx(depth, rel=1e-6)
