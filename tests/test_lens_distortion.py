"""Lens distortion (OpenCV k1, k2, p1, p2, k3): projection, rays, rendering and camera.yaml."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import yaml

from tipseg.config import RenderConfig
from tipseg.geometry import PinholeCamera
from tipseg.instruments.scene import two_arm_scene
from tipseg.render import ArmState, KinematicsRenderer

#: a strong barrel distortion, as a wide-angle endoscope has (corners pulled in by ~60 px at 640x480)
DIST = (-0.32, 0.12, 0.0012, -0.0008, -0.02)


def _scene(distortion=DIST):
    cam, pose, arms = two_arm_scene(640, 480)
    return PinholeCamera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, distortion), pose, [ArmState(*a) for a in arms]


def test_project_undoes_pixel_rays_and_distortion_moves_points_inwards():
    cam, _, _ = _scene()
    rays = cam.pixel_rays()[..., 3:].reshape(-1, 3).astype(np.float64)
    uv, _ = cam.project(rays * 0.07)
    v, u = np.mgrid[0:480, 0:640]
    np.testing.assert_allclose(uv, np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=1), atol=1e-3)
    corner = np.array([[0.4, 0.3, 1.0]])
    assert np.abs(cam.project(corner)[0] - (cam.cx, cam.cy)).sum() < np.abs(cam.undistorted.project(corner)[0] - (cam.cx, cam.cy)).sum()


def test_distorted_render_equals_a_ray_cast_through_each_pixels_true_ray():
    """Reference: the full meshes ray cast along each pixel's undistorted ray, no culling, no canvas."""
    cam, pose, arms = _scene()
    res = KinematicsRenderer(RenderConfig(decimation=1, scale=1)).render(cam, pose, arms)
    pieces = [(pc, v, f, T) for arm in arms for pc, v, f, T in arm.model.piece_transforms(arm.part_poses, arm.jaw)]
    scene = o3d.t.geometry.RaycastingScene()
    labels_of = []
    world_to_cam = pose.inverse().matrix
    for pc, v, f, T in pieces:
        T = world_to_cam @ T
        scene.add_triangles(o3d.core.Tensor((v @ T[:3, :3].T + T[:3, 3]).astype(np.float32)),
                            o3d.core.Tensor(f.astype(np.uint32)))
        labels_of.append({"base": 1, "wrist": 2, "tip": 3}[pc.part])
    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.zeros((480 * 640, 3)), cam.pixel_rays()[..., 3:].reshape(-1, 3)],
                                                         axis=1).astype(np.float32)))
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    ref = np.where(gid != o3d.t.geometry.RaycastingScene.INVALID_ID, np.asarray(labels_of + [0])[np.minimum(gid, len(labels_of))], 0)
    ref = ref.reshape(480, 640)
    assert (ref == 3).sum() > 500
    agree = np.mean(res.labels == ref)
    assert agree > 0.997, agree  # differences only on part edges, half a canvas pixel wide
    for k in (1, 2, 3):
        a, b = res.labels == k, ref == k
        assert (a & b).sum() / (a | b).sum() > 0.95, k


def test_distortion_moves_the_render_and_zero_coefficients_change_nothing():
    cam, pose, arms = _scene()
    r = KinematicsRenderer()
    plain = r.render(cam.undistorted, pose, arms).labels
    assert (r.render(_scene((0, 0, 0, 0, 0))[0], pose, arms).labels == plain).all()
    bent = r.render(cam, pose, arms)
    assert bent.labels.shape == plain.shape and bent.arm_ids.shape == plain.shape and bent.depth.shape == plain.shape
    a, b = bent.labels == 3, plain == 3
    assert (a & b).sum() / (a | b).sum() < 0.9  # the tips sit off-centre: barrel distortion pulls them in
    rows, cols = np.arange(0, 480, 4), np.arange(0, 640, 4)
    sampled = r.render_sampled(cam, pose, arms, rows, cols)
    np.testing.assert_array_equal(sampled.labels, bent.labels[np.ix_(rows, cols)])


@pytest.mark.parametrize("bad", [[0.1, 0.2], [0.1, 0.0, 0.0, "x", 0.0], [float("nan")] * 5])
def test_bad_coefficients_are_refused(bad):
    with pytest.raises((ValueError, TypeError)):
        PinholeCamera(500, 500, 320, 240, 640, 480, tuple(bad))


def test_a_folding_model_is_refused_with_the_likely_cause():
    with pytest.raises(ValueError, match="coefficients are wrong"):
        PinholeCamera(500, 500, 320, 240, 640, 480, (-1.0, 0, 0, 0, 0)).pinhole_canvas()


def test_camera_yaml_carries_the_coefficients(tiny_dataset, tmp_path, tipseg_main):
    import shutil

    from tipseg.data import read_dataset

    root = tmp_path / "d"
    shutil.copytree(tiny_dataset, root)
    # the procedure with the narrowest field (largest fx): DIST is a 70-degree endoscope's, and a wider scope's
    # field (cadaver_tme's 80 degrees, generator version 3) folds under it, as it should
    proc = max((p for p in root.iterdir() if (p / "camera.yaml").is_file()),
               key=lambda p: yaml.safe_load((p / "camera.yaml").read_text())["left"]["fx"])
    cam = yaml.safe_load((proc / "camera.yaml").read_text())
    cam["left"]["distortion"] = list(DIST)
    (proc / "camera.yaml").write_text(yaml.safe_dump(cam))
    ds = read_dataset(root)
    assert ds.procedures[proc.name].camera_left.distortion == DIST
    assert PinholeCamera.from_dict(ds.procedures[proc.name].camera_left.to_dict()) == ds.procedures[proc.name].camera_left
    code, out, err = tipseg_main("validate", str(root))
    assert code == 0, out + err
    cam["left"]["distortion"] = [0.1, 0.2, 0.3]
    (proc / "camera.yaml").write_text(yaml.safe_dump(cam))
    code, out, err = tipseg_main("validate", str(root))
    assert code != 0 and "k1, k2, p1, p2" in out + err and "camera.yaml" in out + err
    cam["left"]["distortion"] = [-1.0, 0.0, 0.0, 0.0, 0.0]
    (proc / "camera.yaml").write_text(yaml.safe_dump(cam))
    code, out, err = tipseg_main("validate", str(root))
    assert code != 0 and "folds over" in out + err, out + err
