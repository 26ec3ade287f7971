"""Building blocks of the generator: noise, tissue, motion, deviation, ray cast, statistics."""

from __future__ import annotations

import numpy as np
import pytest

from tipseg.config import DeviationConfig
from tipseg.geometry import PinholeCamera, Pose, look_at
from tipseg.instruments import PSMJoints, builtin_model, forward_kinematics
from tipseg.synth.deviation import sample_deviation
from tipseg.synth.frame import instrument_surfaces
from tipseg.synth.motion import event_weight, plan_motion, shaft_angles
from tipseg.synth.noise import SmoothSignal, quantile_mask, value_noise
from tipseg.synth.profiles import load_profile
from tipseg.synth.scene import TISSUE, FrameScene, StaticScene, Surface
from tipseg.synth.stats import frame_statistics
from tipseg.synth.tissue import build_tissue

PORCINE = load_profile("porcine_distal_gastrectomy")


@pytest.fixture(scope="module")
def tissue():
    return build_tissue(PORCINE.tissue, np.random.default_rng(0), cell=0.002, texel=0.0005)


def test_noise_is_seeded_and_scaled():
    a = value_noise(np.random.default_rng(1), (64, 80), 8.0)
    b = value_noise(np.random.default_rng(1), (64, 80), 8.0)
    assert a.shape == (64, 80) and np.array_equal(a, b) and abs(a.std() - 1) < 1e-3
    m = quantile_mask(a, 0.3, softness=1e-6)
    assert abs(m.mean() - 0.3) < 0.02
    s = SmoothSignal.random(np.random.default_rng(2), 0.5, 0.1, 1.0, terms=6)
    assert abs(np.std(s(np.linspace(0, 500, 20001))) - 0.5) < 0.1


def test_tissue_height_matches_mesh(tissue):
    v = tissue.vertices[::97]
    assert np.allclose(tissue.height_at(v[:, :2]), v[:, 2], atol=1e-6)
    assert np.allclose(np.linalg.norm(tissue.vertex_normals, axis=1), 1, atol=1e-5)
    centre = tissue.height_at(np.zeros((1, 2)))[0]
    rim = tissue.height_at(np.array([[0.14, 0.0]]))[0]
    assert abs(centre) < 0.03 and rim > centre + 0.02  # a working area at z ~ 0 inside a cavity wall
    smp = tissue.maps.sample(np.array([[0.0, 0.0], [0.5, 0.5]]))  # outside the maps: mirrored, finite
    assert np.isfinite(smp["albedo"]).all() and smp["albedo"].shape == (2, 3)


def test_shaft_angles_point_the_shaft_at_the_target():
    rcm = look_at((0.1, -0.05, 0.1), (0.0, 0.0, 0.0), up=(0, 0, 1))
    target = np.array([0.02, 0.015, 0.004])
    yaw, pitch = shaft_angles(rcm, target)
    base = forward_kinematics(PSMJoints(yaw=yaw, pitch=pitch, insertion=0.1), rcm)["base"]
    shaft = base.rotation.apply([0, 0, 1])
    to_target = (target - rcm.position) / np.linalg.norm(target - rcm.position)
    assert np.dot(shaft, to_target) > 1 - 1e-9


def test_motion_keeps_jaws_on_or_above_tissue_except_in_occlusion(tissue):
    plan = plan_motion(PORCINE.scene, PORCINE.artefacts.model_copy(update={"occlusion": 0.0}), tissue,
                       np.random.default_rng(3), slots=20, frame_period=2.0, t0=1.0)
    for t in np.linspace(0, 40, 41):
        for i in range(len(plan.arms)):
            poses, _ = plan.part_poses(i, t)
            tip = poses["tip"].transform_points([[0, 0, 0.011], [0, 0, 0]])
            assert np.all(tip[:, 2] >= tissue.height_at(tip[:, :2]) - 1e-3)
    # events ramp smoothly between 0 and 1
    w = event_weight(np.array([0.0, 0.5, 0.9, 2.0]), np.array([0.0]))
    assert w[0] == 1.0 and w[-1] == 0.0 and 0 < w[2] < 1


def test_deviation_scale_zero_is_exact_and_one_is_in_range():
    cfg = DeviationConfig()
    exact = sample_deviation(cfg.model_copy(update={"scale": 0.0}), 2, np.random.default_rng(0))
    cam = Pose((0.01, 0.02, 0.08), np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9]))
    dt, dr = exact.camera(cam, 12.0).distance_to(cam)
    q = PSMJoints(0.1, -0.1, 0.12, 0.3, 0.4, -0.2, 0.5)
    assert dt < 1e-12 and dr < 1e-9 and exact.joints(1, q) == q
    assert exact.source_time(3.0, np.random.default_rng(1)) == 3.0
    dev = sample_deviation(cfg, 2, np.random.default_rng(0))
    angle = np.rad2deg(dev.hand_eye.rotation.magnitude())
    shift = np.linalg.norm(dev.hand_eye.position) * 1e3
    assert 0.5 <= angle <= 2.0 and 2.0 <= shift <= 8.0
    axial = abs(dev.hand_eye.position[2]) * 1e3
    assert axial / shift > 0.85  # mostly along the optical axis
    assert 0.02 <= dev.latency_s <= 0.08
    lags = [3.0 - dev.source_time(3.0, rng) for rng in [np.random.default_rng(k) for k in range(200)]]
    assert abs(np.mean(lags) - dev.latency_s) < 0.003 and 0.005 < np.std(lags) < 0.015


def _tiny_scene(tissue):
    cam = PinholeCamera(120.0, 120.0, 80.0, 60.0, 160, 120)
    pose = look_at((0.0, -0.03, 0.07), (0.0, 0.0, 0.0), up=(0, 1, 0))
    model = builtin_model("large_needle_driver")
    rcm = look_at((0.09, -0.04, 0.09), (0.0, 0.0, 0.01), up=(0, 0, 1))
    poses = forward_kinematics(PSMJoints(insertion=0.12, jaw=0.5), rcm)
    scene = FrameScene(StaticScene(Surface(tissue.vertices, tissue.triangles, tissue.vertex_normals, TISSUE)))
    for s in instrument_surfaces(model, poses, 0.5, arm=0):
        scene.add(s)
    return cam, pose, scene


def test_culled_cast_equals_full_cast_and_tissue_occludes(tissue, monkeypatch):
    cam, pose, scene = _tiny_scene(tissue)
    a = scene.cast(cam, pose)
    assert (a.labels == 3).any() and (a.labels == 1).any() and set(np.unique(a.arms)) == {-1, 0}
    monkeypatch.setattr(FrameScene, "_dynamic_pixels", lambda self, c, p: None)
    b = scene.cast(cam, pose)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.surface, b.surface)
    # normals face the camera and are unit
    assert np.all(np.einsum("ij,ij->i", a.normals, a.view) >= -1e-6)
    assert np.allclose(np.linalg.norm(a.normals, axis=1), 1, atol=1e-4)


def test_frame_statistics_on_a_known_image():
    rgb = np.zeros((60, 90, 3), np.uint8)
    rgb[...] = (122, 72, 78)
    rgb[:10, :10] = 255  # a white (specular) corner patch in the tissue
    labels = np.zeros((60, 90), np.uint8)
    labels[30:40, 40:50] = 3
    arms = np.where(labels > 0, 0, -1)
    s = frame_statistics(rgb, labels, arms)
    assert s["tip_area_px"] == [100] and abs(s["share"]["tip"] - 100 / 5400) < 1e-9
    assert 0 < s["specular_share"]["tissue"] < 0.03 and s["specular_share"]["tip"] == 0.0
    assert abs(s["tissue_hue_deg"] - 353) < 3
    assert s["value_corners"] > s["value_centre"]  # the white patch sits in a corner


def test_set_up_does_not_depend_on_the_number_of_frames(tissue):
    plans = [plan_motion(PORCINE.scene, PORCINE.artefacts, tissue, np.random.default_rng(4), slots=n,
                         frame_period=2.0, t0=1.0) for n in (10, 300)]
    a, b = plans
    assert [x.instrument_type for x in a.arms] == [x.instrument_type for x in b.arms]
    assert all(np.allclose(x.rcm.matrix, y.rcm.matrix) for x, y in zip(a.arms, b.arms))
    assert a.camera.tilt == b.camera.tilt


def test_highlights_roll_off_below_white_and_the_tone_curve_is_smooth_at_the_knee():
    from tipseg.synth.shading import KNEE, WHITE, sensor, tone

    x = np.linspace(0.0, 50.0, 20001, dtype=np.float32)
    y = tone(x)
    assert np.all(np.diff(y) >= 0) and y.max() <= WHITE + 1e-6  # monotone, never above white
    assert np.allclose(y[x <= KNEE], x[x <= KNEE])  # linear below the knee
    eps = 1e-3
    assert abs((tone(np.float32(KNEE + eps)) - tone(np.float32(KNEE))) / eps - 1.0) < 0.01  # slope 1 at the knee
    rng = np.random.default_rng(0)
    burnt = np.full((64, 64, 3), 8.0, np.float32)  # a highlight 8x over full scale
    out = sensor(burnt, 0.012, 90, rng, sharpening=0.8)
    assert out.max() < 255  # no clipped white, even sharpened and through JPEG


def test_sharpening_raises_the_laplacian_variance_and_the_quality_figures_measure_it():
    from tipseg.synth.shading import sharpen
    from tipseg.synth.stats import image_quality

    rng = np.random.default_rng(1)
    import cv2

    base = cv2.GaussianBlur(rng.random((480, 640, 3)).astype(np.float32), (0, 0), 1.0) * 0.6 + 0.2
    soft = (base * 255).round().astype(np.uint8)
    crisp = (np.clip(sharpen(base, 0.8), 0, 1) * 255).round().astype(np.uint8)
    assert image_quality(crisp)["laplacian_var"] > 1.5 * image_quality(soft)["laplacian_var"]
    assert sharpen(base, 0.0) is base
    # Immerkaer's estimate finds the std of white noise added to a flat frame
    flat = np.full((480, 640, 1), 120.0)
    noisy = np.clip(flat + rng.normal(0, 3.0, (480, 640, 1)), 0, 255).round().astype(np.uint8).repeat(3, axis=2)
    q = image_quality(noisy, np.zeros((480, 640), np.uint8))
    assert abs(q["noise_immerkaer"] - 3.0) < 0.3 and q["clipped_share"] == 0.0 and "laplacian_var_tissue" in q
    white = np.full((10, 10, 3), 255, np.uint8)
    assert image_quality(white)["clipped_share"] == 1.0 and image_quality(white)["value_p999"] == 255.0


def test_ports_sit_on_the_endoscopes_side_so_shafts_come_from_the_lower_image_corners(tissue):
    """Generator version 3: each arm's port is 28-50 degrees off the endoscope's axis, up in the abdominal wall,
    arm 0 to the image's right and arm 1 to its left, both towards the image bottom; the wrist stays well off
    the lens."""
    from tipseg.synth.motion import PORT_SPREAD_DEG, camera_axes

    for seed in range(6):
        plan = plan_motion(PORCINE.scene, PORCINE.artefacts, tissue, np.random.default_rng(seed), slots=4,
                           frame_period=2.0, t0=1.0)
        right, down, back = camera_axes(plan.camera)
        for k, arm in enumerate(plan.arms[:2]):
            d = arm.rcm.position - np.array([*plan.camera.centre, 0.0])
            d /= np.linalg.norm(d)
            angle = np.rad2deg(np.arccos(d @ back))
            assert PORT_SPREAD_DEG[0] - 1 <= angle <= PORT_SPREAD_DEG[1] + 3, angle
            assert d[2] >= 0.29  # above the work point, in the abdominal wall
            assert np.sign(d @ right) == (1.0 if k == 0 else -1.0)  # arm 0 right, arm 1 left
            assert d @ down >= 0.0  # from the image's lower half
            cam = plan.camera_pose(3.0)
            wrist = cam.inverse().transform_points(plan.part_poses(k, 3.0)[0]["wrist"].position[None])[0]
            assert wrist[2] > 0.25 * plan.camera_distance(3.0)  # in front of the lens, not on it


def test_metal_is_worn_and_only_the_jaws_are_serrated():
    """The albedo factor varies over a part (wear), and along the jaws far more than along the wrist (serration)."""
    from tipseg.synth.scene import METAL
    from tipseg.synth.shading import _metal_texture

    z = np.linspace(0.0, 0.01, 400)
    pts = np.stack([0 * z + 0.001, 0 * z, z], 1)
    surfaces = [Surface(np.zeros((3, 3), np.float32), np.zeros((1, 3), np.uint32), np.zeros((3, 3), np.float32), METAL,
                        label=lab, arm=0, part_pose=Pose.identity()) for lab in (2, 3)]
    wrist = _metal_texture(pts, surfaces, np.zeros(len(z), np.int64))
    jaw = _metal_texture(pts, surfaces, np.ones(len(z), np.int64))
    assert wrist.std() > 0.02  # worn, not uniform
    assert np.abs(np.diff(jaw)).mean() > 2 * np.abs(np.diff(wrist)).mean()  # fine teeth on the jaws


def test_distractors_are_painted_where_the_instruments_work_and_only_as_the_profile_asks():
    """Suture, needle, gauze and clips change the tissue maps near the field's centre; a profile without
    distractors leaves the maps untouched, and the counts follow the profile."""
    from tipseg.synth.distractors import paint_distractors
    from tipseg.synth.profiles import DistractorProfile
    from tipseg.synth.tissue import TissueMaps

    def maps():
        T = 600  # 6 cm at 0.1 mm
        return TissueMaps(0.03, 0.0001, np.full((T, T, 3), 0.5, np.float32), np.zeros((T, T), np.float32),
                          np.zeros((T, T, 2), np.float32), np.ones((T, T), np.float32))

    bare = maps()
    assert paint_distractors(bare, DistractorProfile(), np.random.default_rng(0)) == \
        {"suture": 0, "needle": 0, "gauze": 0, "clips": 0}
    assert np.all(bare.albedo == 0.5) and not bare.bump_grad.any()
    busy = maps()
    counts = paint_distractors(busy, DistractorProfile(suture_strands=3, needle_probability=1.0, gauze_probability=1.0,
                                                       clips=2, polymer_clip_share=1.0), np.random.default_rng(1))
    assert counts["needle"] == 1 and counts["gauze"] == 1 and counts["suture"] + counts["clips"] >= 1
    changed = np.any(np.abs(busy.albedo - 0.5) > 0.05, axis=-1)
    assert 0.005 < changed.mean() < 0.5  # something is there, but the field is mostly tissue
    assert busy.wet[changed].max() >= 1.2  # thread, needle and clips glint
    assert np.abs(busy.bump_grad).max() > 0  # and stand proud


def test_a_profile_fov_sets_that_procedures_camera():
    from tipseg.config import SynthConfig
    from tipseg.synth.generator import stereo_cameras

    cfg = SynthConfig()
    wide = PORCINE.model_copy(update={"scene": PORCINE.scene.model_copy(update={"fov_deg": 90.0})})
    assert stereo_cameras(cfg, wide)[0].fx < stereo_cameras(cfg, PORCINE)[0].fx == stereo_cameras(cfg)[0].fx


def test_a_close_focus_dive_stops_short_of_the_instruments(tissue):
    """The instruments come from the endoscope's side: a dive must not carry the lens past a wrist or jaw."""
    from tipseg.synth.motion import LENS_CLEARANCE_M

    plan = plan_motion(PORCINE.scene, PORCINE.artefacts.model_copy(update={"close_focus": 1.0}), tissue,
                       np.random.default_rng(2), slots=10, frame_period=2.0, t0=1.0)
    assert len(plan.camera.close_events) == 10
    for t in np.linspace(1.0, 19.0, 37):
        cam = plan.camera_pose(t)
        for k in range(len(plan.arms)):
            depth = cam.inverse().transform_points(plan._wrist_and_jaws(k, t))[:, 2]
            assert depth.min() >= LENS_CLEARANCE_M - 1e-6, (t, k, depth)


def _shaft_hits(n_per_arm: int = 300):
    """Hits of two shafts (arms 0 and 1) seen at 60 degrees: a 2 x n image, one row per arm."""
    from tipseg.synth.scene import SHAFT, Hits

    theta = np.linspace(-0.5, 0.5, n_per_arm)
    z = np.linspace(-0.05, -0.01, n_per_arm)
    pts = np.concatenate([np.stack([0.004 * np.cos(theta), 0.004 * np.sin(theta), z], 1)] * 2).astype(np.float32)
    normals = np.tile([1.0, 0.0, 0.0], (len(pts), 1)).astype(np.float32)
    view = np.tile([0.5, 0.866, 0.0], (len(pts), 1)).astype(np.float32)  # 60 degrees off: diffuse, not the glint
    surfaces = [Surface(np.zeros((3, 3), np.float32), np.zeros((1, 3), np.uint32), np.zeros((3, 3), np.float32), SHAFT,
                        label=1, arm=a, part_pose=Pose.identity()) for a in (0, 1)]
    sid = np.repeat([0, 1], n_per_arm).reshape(2, n_per_arm).astype(np.int32)
    hits = Hits(2, n_per_arm, np.ones((2, n_per_arm), bool), sid, np.full((2, n_per_arm), 0.05, np.float32), pts, normals,
                view, np.full(len(pts), 0.05, np.float32), np.ones((2, n_per_arm), np.uint8),
                sid.astype(np.int16))
    return hits, surfaces


def test_each_arms_shaft_has_its_own_textured_finish(tissue):
    """Version 4: ``shaft_grey`` sets each arm's shaft albedo (a grey textured shaft beside a black one, as in
    the reference frame), the finish is textured, and without it every shaft keeps the black default."""
    from tipseg.synth.shading import shade

    hits, surfaces = _shaft_hits()
    img = shade(hits, surfaces, tissue.maps, PORCINE, shaft_grey=np.array([0.05, 0.30]))
    black, grey = img[0].mean(), img[1].mean()
    assert grey > 2.0 * black  # the greyer finish is brighter under the same light
    assert img[1, :, 1].std() / img[1, :, 1].mean() > 0.03  # textured, not a uniform paint
    default = shade(hits, surfaces, tissue.maps, PORCINE)
    np.testing.assert_allclose(default[0].mean(), default[1].mean(), rtol=0.05)  # both black by default


def test_shaft_grey_is_validated():
    from pydantic import ValidationError

    from tipseg.synth.profiles import ProcedureProfile

    raw = PORCINE.model_dump(mode="json")
    raw["scene"]["shaft_grey"] = {"low": 0.0, "high": 0.9}
    with pytest.raises(ValidationError, match="shaft_grey"):
        ProcedureProfile.model_validate(raw)


def test_tissue_micro_relief_sits_on_the_wet_zones(tissue):
    """Version 4: the bumps that break speculars into spots are about four times stronger on wet tissue than on
    dry membrane (the reference: glints on the wet zones only, smooth membranes elsewhere)."""
    maps = tissue.maps
    slope = np.linalg.norm(maps.bump_grad, axis=-1)
    wet, dry = maps.wet > 0.9, maps.wet < 0.1
    assert wet.mean() > 0.05 and dry.mean() > 0.05
    assert np.median(slope[wet]) > 2.0 * np.median(slope[dry])
