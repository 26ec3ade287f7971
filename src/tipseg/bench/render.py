"""``tipseg bench render`` (issue 2): kinematics -> part mask R (paper section II-B)."""

from __future__ import annotations

from tipseg.bench.timing import median_ms
from tipseg.overlap import iou
from tipseg.parts import TIP_ID


def bench_render(width: int = 1280, height: int = 960, runs: int = 200, seed: int = 0) -> dict:
    """Render fps of the built-in two-instrument scene, fast (decimation 10, s = 2) vs full (none, s = 1).

    ``fps`` = 1 / median wall time of ``runs`` renders after 3 warm-up renders (full: runs / 10).
    ``fps_no_culling``: the fast settings casting every ray; ``fps_plain_full``: no decimation, s = 1,
    every ray (the naive renderer). ``tip_iou_vs_full``: IoU of the fast render's tip mask against the full
    render's. ``exact_culling``:
    whether the culled fast render equals the unculled one pixel for pixel.
    """
    import numpy as np

    from tipseg.config import RENDER_PRESETS, RenderConfig
    from tipseg.instruments.scene import two_arm_scene
    from tipseg.provenance import provenance
    from tipseg.render import ArmState, KinematicsRenderer

    camera, camera_pose, arms = two_arm_scene(width, height)
    arms = [ArmState(*a) for a in arms]
    fast_cfg, full_cfg = RENDER_PRESETS["paper"], RENDER_PRESETS["full"]
    plain_cfg = RenderConfig(decimation=fast_cfg.decimation, scale=fast_cfg.scale, cull_rays=False)
    plain_full_cfg = RenderConfig(decimation=1.0, scale=1, cull_rays=False)
    fast, full, plain, plain_full = (KinematicsRenderer(c) for c in (fast_cfg, full_cfg, plain_cfg, plain_full_cfg))

    def fps_of(renderer, n):
        return 1000.0 / median_ms(lambda: renderer.render(camera, camera_pose, arms), warmup=3, runs=n)

    fps = fps_of(fast, runs)
    fps_full = fps_of(full, max(5, runs // 10))
    fps_no_culling = fps_of(plain, max(5, runs // 10))
    fps_plain_full = fps_of(plain_full, 5)
    r_fast, r_full, r_plain = (r.render(camera, camera_pose, arms) for r in (fast, full, plain))
    a, b = r_fast.labels == TIP_ID, r_full.labels == TIP_ID
    return {
        "fps": round(fps, 1),
        "fps_full": round(fps_full, 1),
        "speedup": round(round(fps, 1) / round(fps_full, 1), 2),
        "fps_no_culling": round(fps_no_culling, 1),
        "fps_plain_full": round(fps_plain_full, 1),
        "tip_iou_vs_full": round(iou(a, b), 4),
        "exact_culling": bool(np.array_equal(r_fast.labels, r_plain.labels)),
        "rays_cast": int(r_fast.rays_cast),
        "rays_cast_full": int(r_full.rays_cast),
        "triangles": sum(arm.model.triangle_count(fast_cfg.decimation) for arm in arms),
        "triangles_full": sum(arm.model.triangle_count(1.0) for arm in arms),
        "tip_pixels_full": int(b.sum()),
        "width": width,
        "height": height,
        "runs": runs,
        "provenance": provenance({"fast": fast_cfg.model_dump(), "full": full_cfg.model_dump()}, seed),
    }
