import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tipseg.errors import QuaternionError
from tipseg.geometry import PinholeCamera, Pose, default_endoscope_camera, look_at


def random_pose(rng) -> Pose:
    return Pose(rng.normal(size=3), Rotation.random(random_state=rng.integers(1 << 31)).as_quat())


def test_composition_and_inverse_match_matrices():
    rng = np.random.default_rng(0)
    a, b = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-12)
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)
    pts = rng.normal(size=(5, 3))
    np.testing.assert_allclose(a.transform_points(pts), pts @ a.matrix[:3, :3].T + a.matrix[:3, 3], atol=1e-12)
    np.testing.assert_allclose(Pose.from_matrix(a.matrix).matrix, a.matrix, atol=1e-12)


def test_quaternion_near_unit_is_normalised_far_raises_naming_the_row():
    p = Pose.from_row(0, 0, 0, 0, 0, 0, 1.0005, where="k.csv:7")
    assert np.isclose(np.linalg.norm(p.quaternion), 1.0)
    with pytest.raises(QuaternionError, match="k.csv:7"):
        Pose.from_row(0, 0, 0, 0, 0, 0, 1.01, where="k.csv:7")
    with pytest.raises(QuaternionError):
        Pose.from_row(0, 0, 0, np.nan, 0, 0, 1.0)


def test_rays_through_pixel_centres_project_back_to_them():
    cam = PinholeCamera(500.0, 510.0, 320.5, 239.0, 640, 480)
    pose = look_at((0.1, 0.2, -0.3), (0.0, 0.0, 0.5))
    pixels = np.array([[0, 0], [639, 479], [320, 240], [17, 401]])
    rays = cam.pixel_rays(pose, pixels)
    pts_world = rays[:, :3] + 0.37 * rays[:, 3:]
    uv, z = cam.project(pose.inverse().transform_points(pts_world))
    np.testing.assert_allclose(uv, pixels + 0.5, atol=1e-4)
    np.testing.assert_allclose(z, 0.37, atol=1e-5)  # z = 1 directions: t is the depth


def test_scaled_camera_and_look_at_axes():
    cam = default_endoscope_camera(1280, 960)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (640, 480)
    assert np.isclose(half.fx, cam.fx / 2) and np.isclose(half.cx, cam.cx / 2)
    pose = look_at((0, 0, 0), (0, 0, 1), up=(0, -1, 0))
    np.testing.assert_allclose(pose.rotation.apply([0, 0, 1]), [0, 0, 1], atol=1e-12)  # z forward
    np.testing.assert_allclose(pose.rotation.apply([0, 1, 0]), [0, 1, 0], atol=1e-12)  # image down = -up
    with pytest.raises(ValueError):
        PinholeCamera(0.0, 1.0, 0.0, 0.0, 10, 10)
