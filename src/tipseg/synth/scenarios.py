"""Which hard scenarios a synthetic frame shows, replayed from the dataset's recorded generator config.

``tipseg synth`` draws every frame's effects and motion from seeded streams (tipseg.synth.generator), and
dataset.yaml records the config and the profiles it ran with. So the scenarios need not be stored: the
effects of a frame are redrawn from its slot's stream, and the true (error-free) kinematics are recomputed
from the motion plan. Per frame:

* the image effects: smoke density, a non-robotic instrument, blood on an instrument, glare, motion blur;
* ``tip_occluded``: per arm, the share of its true tip (rendered from the true kinematics, other arms
  included, tissue not) that the labels do not show, because tissue or a non-robotic instrument covers it;
  the frame's value is the largest over its arms;
* ``tip_out_of_view``: an arm whose true tip is cut by the image border or lies wholly outside it while
  the rest of the arm is in view.

Used to break results down by scenario (docs/correction.md); it works on any dataset written by
``tipseg synth`` and refuses others.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from tipseg.errors import TipsegError

#: a tip counts as occluded in :meth:`FrameScenario.names` when more than this share of it is hidden
OCCLUDED_SHARE = 0.2


@dataclass(frozen=True)
class FrameScenario:
    smoke: float
    non_robotic: bool
    blood: bool
    reflections: bool
    motion_blur: bool
    tip_occluded: float
    tip_out_of_view: bool

    def names(self) -> list[str]:
        """The scenarios this frame shows (``clear`` if none): smoke, non_robotic, blood, reflections,
        motion_blur, occlusion (``tip_occluded`` > :data:`OCCLUDED_SHARE`), tip_out_of_view."""
        out = [n for n in ("non_robotic", "blood", "reflections", "motion_blur") if getattr(self, n)]
        if self.smoke > 0:
            out.insert(0, "smoke")
        if self.tip_occluded > OCCLUDED_SHARE:
            out.append("occlusion")
        if self.tip_out_of_view:
            out.append("tip_out_of_view")
        return out or ["clear"]

    def as_row(self) -> dict:
        return asdict(self) | {"scenarios": " ".join(self.names())}


@dataclass(frozen=True)
class Replay:
    """A synthetic procedure's generator world, rebuilt from dataset.yaml: ``truth(t)`` gives the error-free
    kinematics of time ``t`` (what the images were rendered from), ``effects(t)`` the frame's drawn effects."""

    world: object  #: tipseg.synth.generator.ProcedureWorld
    config: object  #: tipseg.config.SynthConfig
    index: int  #: the procedure's index in the generator's random streams

    def truth(self, t: float):
        from tipseg.data.kinematics import ArmKinematics, FrameKinematics

        plan = self.world.plan
        arms = {}
        for k, arm in enumerate(plan.arms):
            poses, jaw = plan.part_poses(k, t)
            arms[arm.name] = ArmKinematics(arm.name, arm.instrument_type, dict(poses), jaw, t)
        return FrameKinematics(t, plan.camera_pose(t), dict(sorted(arms.items())))

    def effects(self, t: float):
        from tipseg.synth.frame import draw_effects
        from tipseg.synth.generator import _SLOT, T0

        cfg = self.config
        slot = round((t - T0) * cfg.frame_fps)
        rng = np.random.default_rng([cfg.seed, self.index, _SLOT, slot])
        return draw_effects(self.world.job.profile.artefacts, len(self.world.plan.arms), rng)


def replay(dataset, procedure: str) -> Replay:
    """Rebuild ``procedure``'s generator world from a dataset written by ``tipseg synth`` (a clear error for
    any other dataset or an unknown procedure)."""
    from tipseg.config import SynthConfig
    from tipseg.synth.generator import GENERATOR_VERSION, SAME_WORLD_VERSIONS, ProcedureJob, ProcedureWorld
    from tipseg.synth.profiles import ProcedureProfile

    meta = dataset.meta or {}
    where = f"dataset {dataset.root}"
    if meta.get("generator") != "tipseg synth" or "profiles" not in meta:
        raise TipsegError("scenarios can only be replayed for a dataset written by tipseg synth "
                          "(dataset.yaml has no generator config)", where)
    if str(meta.get("generator_version")) not in SAME_WORLD_VERSIONS:  # the motion code is these versions'
        written = meta.get("generator_version") or "a version before versions were recorded"
        raise TipsegError(f"written by generator version {written}; this tipseg replays version {GENERATOR_VERSION} "
                          f"(and {', '.join(SAME_WORLD_VERSIONS[:-1])}, the same worlds) only (its motion differs): regenerate the dataset with tipseg synth", where)
    names = list(meta["profiles"])
    if procedure not in names:
        raise TipsegError(f"unknown procedure {procedure!r}; this dataset has {names}", where)
    cfg = SynthConfig.model_validate(meta["provenance"]["config"])
    index = names.index(procedure)
    profile = ProcedureProfile.model_validate(meta["profiles"][procedure])
    return Replay(ProcedureWorld(ProcedureJob(index, profile, cfg)), cfg, index)


def frame_scenarios(dataset, procedure: str, progress: bool | None = None) -> dict[str, FrameScenario]:
    """``{frame_id: FrameScenario}`` for every frame of ``procedure`` of a dataset read by
    :func:`tipseg.data.read_dataset` and written by ``tipseg synth``."""
    from tipseg.config import RenderConfig
    from tipseg.instruments import load_instrument
    from tipseg.progress import track
    from tipseg.render import KinematicsRenderer

    rp = replay(dataset, procedure)
    proc = dataset.procedures[procedure]
    cam = proc.camera_left
    instruments = {t: load_instrument(s, dataset.root) for t, s in dataset.instruments.items()}
    renderer = KinematicsRenderer(RenderConfig(decimation=1, scale=1))
    out = {}
    for i in track(range(len(proc.frames)), f"scenarios {procedure}", enabled=progress):
        frame = proc.load_frame(i, load_right=False)
        t = frame.timestamp_s
        fx, true_kinematics = rp.effects(t), rp.truth(t)
        truth = renderer.render_frame(cam, true_kinematics, instruments)
        hidden, cut = 0.0, False
        border = np.zeros(truth.labels.shape, bool)
        border[[0, -1], :] = border[:, [0, -1]] = True
        for a in range(len(true_kinematics.arms)):
            tip = (truth.labels == 3) & (truth.arm_ids == a)
            if tip.any():
                shown = tip & (frame.labels == 3)
                hidden = max(hidden, 1.0 - shown.sum() / tip.sum())
                cut |= bool((tip & border).any())
            elif ((truth.arm_ids == a) & (truth.labels > 0)).any():
                cut = True  # the arm is in view, its tip is not
        out[frame.frame_id] = FrameScenario(fx.smoke, fx.non_robotic, bool(fx.blood_arms), fx.reflections > 0,
                                            fx.motion_blur > 0, round(float(hidden), 4), cut)
    return out
