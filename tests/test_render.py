import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tipseg.config import RenderConfig
from tipseg.geometry import PinholeCamera, Pose, look_at
from tipseg.instruments import BUILTIN_MODELS, PSMJoints, builtin_model, forward_kinematics
from tipseg.instruments.scene import insertion_to_reach, rcm_towards, two_arm_scene
from tipseg.render import ArmState, KinematicsRenderer

CAM = PinholeCamera(300.0, 300.0, 160.0, 120.0, 320, 240)


def random_arm(rng, model: str) -> ArmState:
    side = rng.choice([-1.0, 1.0])
    rcm = rcm_towards((side * rng.uniform(0.03, 0.09), rng.uniform(-0.05, 0.01), rng.uniform(-0.02, 0.02)),
                      (rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(0.03, 0.12)))
    q = PSMJoints(*rng.uniform(-0.3, 0.3, 2), rng.uniform(0.03, 0.15), *rng.uniform(-1.4, 1.4, 3), rng.uniform(0, 1.2))
    return ArmState(builtin_model(model), forward_kinematics(q, rcm), q.jaw)


@pytest.mark.parametrize("decimation,scale", [(10.0, 2), (1.0, 1)])
def test_ray_culling_is_exact(decimation, scale):
    """The culled render equals the plain one pixel for pixel, for random arms (some partly behind the camera)."""
    rng = np.random.default_rng(3)
    culled = KinematicsRenderer(RenderConfig(decimation=decimation, scale=scale))
    plain = KinematicsRenderer(RenderConfig(decimation=decimation, scale=scale, cull_rays=False))
    seen = 0
    for _ in range(12):
        arms = [random_arm(rng, m) for m in rng.choice(BUILTIN_MODELS, 2, replace=False)]
        a, b = culled.render(CAM, Pose.identity(), arms), plain.render(CAM, Pose.identity(), arms)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.arm_ids, b.arm_ids)
        cast = np.isfinite(a.depth)
        np.testing.assert_allclose(a.depth[cast], b.depth[cast], rtol=1e-6)
        assert a.rays_cast < b.rays_cast
        seen += int((a.labels == 3).any())
    assert seen >= 6  # the random scenes do show tips


def test_fast_render_tip_close_to_full_render():
    cam, pose, arms = two_arm_scene(640, 480)
    arms = [ArmState(*a) for a in arms]
    fast = KinematicsRenderer(RenderConfig(decimation=10, scale=2)).render(cam, pose, arms).labels == 3
    full = KinematicsRenderer(RenderConfig(decimation=1, scale=1)).render(cam, pose, arms).labels == 3
    assert full.sum() > 1000
    assert (fast & full).sum() / (fast | full).sum() > 0.9


def test_behind_camera_or_outside_view_gives_empty_map():
    r = KinematicsRenderer()
    arm = random_arm(np.random.default_rng(0), "large_needle_driver")
    behind = look_at((0, 0, 0.3), (0, 0, 1.0))  # the instruments are all behind this camera
    res = r.render(CAM, behind, [arm])
    assert res.labels.shape == (240, 240 * 4 // 3) and not res.labels.any() and res.rays_cast == 0
    assert np.isinf(res.depth).all() and (res.arm_ids == -1).all() and res.depth.shape == (240, 320)
    aside = look_at((0, 0, 0), (1.0, 0, 0))  # looking away to the side
    assert not r.render(CAM, aside, [arm]).labels.any()
    assert not r.render(CAM, Pose.identity(), []).labels.any()


def test_labels_arms_and_depth_of_a_known_pose():
    """A straight instrument across the view at 8 cm: shaft on the left, jaws at the centre, depth = 8 cm - r."""
    rcm = Pose((-0.2, 0.0, 0.08), Rotation.from_euler("y", 90, degrees=True).as_quat())  # shaft along +x
    target = np.array([-0.012, 0.0, 0.08])
    q = PSMJoints(insertion=insertion_to_reach(rcm, target), jaw=0.0)
    arm = ArmState(builtin_model("large_needle_driver"), forward_kinematics(q, rcm), 0.0)
    res = KinematicsRenderer(RenderConfig(decimation=1, scale=1, cull_rays=False)).render(CAM, Pose.identity(), [arm])
    row = res.labels[124]  # 0.5 mm below the axis (the closed jaws leave a 0.3 mm slit along it)
    px = lambda x_m: int(160 + 300 * x_m / 0.08)
    assert row[5] == 1 and row[px(-0.012)] == 2 and row[px(0.004)] == 3 and row[px(0.009)] == 0
    assert res.depth[120, 40] == pytest.approx(0.08 - 0.004, abs=2e-4)  # shaft surface facing the camera
    assert set(np.unique(res.arm_ids)) == {-1, 0}


def test_render_frame_orders_arms_by_name():
    from tipseg.data import ArmKinematics, FrameKinematics

    cam, pose, arms = two_arm_scene(320, 240)
    kin = FrameKinematics(0.0, pose, {
        "psm2": ArmKinematics("psm2", arms[1][0].name, arms[1][1], arms[1][2], 0.0),
        "psm1": ArmKinematics("psm1", arms[0][0].name, arms[0][1], arms[0][2], 0.0)})
    instruments = {a[0].name: a[0] for a in arms}
    res = KinematicsRenderer().render_frame(cam, kin, instruments)
    direct = KinematicsRenderer().render(cam, pose, [ArmState(*a) for a in arms])
    np.testing.assert_array_equal(res.arm_ids, direct.arm_ids)  # psm1 -> 0, psm2 -> 1
    assert set(np.unique(res.arm_ids)) == {-1, 0, 1}


@pytest.mark.parametrize("camera_wh,inner_hw,scale", [((1280, 960), (120, 160), 2), ((640, 480), (120, 160), 2),
                                                       ((1280, 960), (720, 960), 2), ((640, 480), (96, 128), 1)])
def test_rendering_only_the_network_inputs_pixels_equals_reading_them_from_the_full_render(camera_wh, inner_hw, scale):
    from tipseg.geometry import nearest_index

    cam, pose, arms = two_arm_scene(*camera_wh)
    states = [ArmState(m, p, j) for m, p, j in arms]
    renderer = KinematicsRenderer(RenderConfig(scale=scale))
    rows, cols = nearest_index(cam.height, inner_hw[0]), nearest_index(cam.width, inner_hw[1])
    full = renderer.render(cam, pose, states)
    sampled = renderer.render_sampled(cam, pose, states, rows, cols)
    assert sampled.labels.shape == inner_hw and (sampled.labels == 3).any()
    np.testing.assert_array_equal(sampled.labels, full.labels[np.ix_(rows, cols)])
    np.testing.assert_array_equal(sampled.arm_ids, full.arm_ids[np.ix_(rows, cols)])
    if inner_hw == (120, 160) and camera_wh == (1280, 960):
        assert sampled.rays_cast < full.rays_cast / 8  # only the sampled pixels were rendered
