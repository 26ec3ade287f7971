"""``tipseg synth``: write a synthetic multi-procedure visual-kinematics dataset.

Per procedure (a profile) the generator draws a tissue field, a robot set-up and its motion, and a
set of kinematics errors, all from the seed and the procedure's index. Frames are rendered in frame
*slots* (one every ``1 / frame_fps`` s); a slot whose left image shows no instrument part is left out,
as in the paper, and the next slot is tried. Slots are rendered in small chunks by worker processes
(both cores), the main process writes them in slot order through :class:`tipseg.data.DatasetWriter`,
so the dataset appears at its path only once it is complete.

Interruptions: the workers ignore SIGINT and SIGTERM (a Ctrl-C or a scheduler's signal to the process
group reaches only the main process, which then kills them and waits for them); each has its own pipe,
so no worker can die holding a lock another needs. Each procedure is marked finished as soon as it is
written; an interrupted run (or a killed one) keeps its finished procedures in
``.<out>.partial-<config key>`` and a rerun of the same config reuses them and redoes the rest
(:func:`config_key`). One run per output at a time (the writer's lock file).

Every random draw comes from ``numpy.random.default_rng([seed, procedure, stream, ...])``: the bytes
written do not depend on the number of workers or on scheduling.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import json
import multiprocessing as mp
import signal
import sys
import time
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait as wait_connections
from pathlib import Path

import numpy as np

from tipseg.config import SynthConfig
from tipseg.errors import TipsegError
from tipseg.geometry import PinholeCamera, Pose, default_endoscope_camera
from tipseg.parts import PARTS
from tipseg.progress import track
from tipseg.synth.profiles import ProcedureProfile, load_profiles

#: The generator's version, written to dataset.yaml (``meta.generator_version``) and recorded by every result
#: (:func:`tipseg.data.fingerprint.dataset_identity`). Bumped whenever the bytes a seed gives change on purpose;
#: docs/synthetic-data.md ("Versions") lists what each one changed. 1: the generator of the committed benchmark
#: before versions were recorded (datasets without the field were written by it or earlier code). 2: the look
#: against real frames (issue 18): highlights roll off instead of clipping, the processor's edge enhancement,
#: closer instruments nearer the view's centre, flatter ports, smoother tissue. 3: ports on the endoscope's side
#: of the field (shafts from the image's lower corners, as in a robotic set-up), longer working distances,
#: wider jaws, worn dull steel with serrated jaws, hover kept off the lens, per-procedure scopes (field of view,
#: 0 or 30 degrees) and distractors on the tissue (suture, needle, gauze, clips), softer edge enhancement.
#: 4: each arm's own shaft finish (grey to black, textured), satin shafts, brighter worn steel, tissue
#: micro-relief on the wet zones only with fibrous striation. 4.1: version 4's worlds, images and labels, with
#: kinematics.csv rounded to 1e-9 (``tipseg.data.kinematics.POSE_DECIMALS``), so that a seed gives the same
#: bytes on every CPU (4's full-precision poses differed in their last bits between OpenBLAS kernels).
GENERATOR_VERSION = "4.1"
#: The versions whose worlds (motion, deviations, truth) this code rebuilds (:func:`tipseg.synth.scenarios.replay`).
SAME_WORLD_VERSIONS = ("4", "4.1")
#: Random streams per procedure (the third seed word).
_TISSUE, _MOTION, _DEVIATION, _KINEMATICS, _SLOT, _DISTRACTORS, _FINISH = 0, 1, 2, 3, 4, 5, 6
#: First frame time (s): leaves kinematics rows before the first frame.
T0 = 1.0
#: Frame slots per pool task.
CHUNK = 3


def stereo_cameras(cfg: SynthConfig, profile: ProcedureProfile | None = None) -> tuple[PinholeCamera, Pose | None]:
    """The left camera (same intrinsics on the right) and T_left_right (right camera in the left frame); the
    field of view is the procedure's scope's where its profile gives one."""
    fov = profile.scene.fov_deg if profile is not None and profile.scene.fov_deg is not None else cfg.fov_deg
    cam = default_endoscope_camera(cfg.width, cfg.height, fov)
    return cam, (Pose([cfg.baseline_mm * 1e-3, 0.0, 0.0]) if cfg.stereo else None)


def max_slots(cfg: SynthConfig) -> int:
    return int(np.ceil(cfg.frames_per_procedure * cfg.max_slots_factor))


def slot_time(cfg: SynthConfig, slot: int) -> float:
    return round(T0 + slot / cfg.frame_fps, 6)


# ---------------------------------------------------------------------------------------------------
# Worker side: one procedure's world, built once per process and cached
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProcedureJob:
    index: int
    profile: ProcedureProfile
    config: SynthConfig


class ProcedureWorld:
    """Tissue, motion, kinematics errors and the frame renderer of one procedure."""

    def __init__(self, job: ProcedureJob):
        from tipseg.instruments import builtin_model
        from tipseg.synth.deviation import sample_deviation
        from tipseg.synth.distractors import paint_distractors
        from tipseg.synth.frame import FrameRenderer
        from tipseg.synth.motion import plan_motion
        from tipseg.synth.tissue import build_tissue

        cfg, p = job.config, job.profile
        self.job = job
        seed = lambda stream: np.random.default_rng([cfg.seed, job.index, stream])
        self.tissue = build_tissue(p.tissue, seed(_TISSUE), cell=cfg.tissue_cell_mm * 1e-3, texel=cfg.texel_mm * 1e-3)
        self.distractors = paint_distractors(self.tissue.maps, p.distractors, seed(_DISTRACTORS))
        self.plan = plan_motion(p.scene, p.artefacts, self.tissue, seed(_MOTION), max_slots(cfg), 1 / cfg.frame_fps, T0)
        self.deviation = sample_deviation(cfg.deviation, len(self.plan.arms), seed(_DEVIATION))
        self.camera, self.T_left_right = stereo_cameras(cfg, p)
        models = {a.instrument_type: builtin_model(a.instrument_type) for a in self.plan.arms}
        shaft_grey = seed(_FINISH).uniform(p.scene.shaft_grey.low, p.scene.shaft_grey.high, len(self.plan.arms))
        self.renderer = FrameRenderer(p, self.tissue, self.plan, models, self.camera,
                                      self.T_left_right or Pose.identity(), shaft_grey=shaft_grey)

    def render_slot(self, slot: int):
        from tipseg.synth.frame import draw_effects

        cfg = self.job.config
        rng = np.random.default_rng([cfg.seed, self.job.index, _SLOT, slot])
        effects = draw_effects(self.job.profile.artefacts, len(self.plan.arms), rng)
        return self.renderer.render(slot_time(cfg, slot), effects, rng, stereo=cfg.stereo)

    def kinematics_rows(self, t_end: float) -> list[tuple]:
        """``(timestamp, arm, instrument_type, part, pose, jaw)`` rows at ``kinematics_hz`` up to ``t_end``,
        with the deviation model applied (what a real robot would log)."""
        from tipseg.instruments import forward_kinematics

        cfg = self.job.config
        rng = np.random.default_rng([cfg.seed, self.job.index, _KINEMATICS])
        rows = []
        for k in range(int(np.floor(t_end * cfg.kinematics_hz)) + 1):
            t_row = round(k / cfg.kinematics_hz, 6)
            t = self.deviation.source_time(t_row, rng)
            rows.append((t_row, "camera", "endoscope", "camera", self.deviation.camera(self.plan.camera_pose(t), t), None))
            for i, arm in enumerate(self.plan.arms):
                q = self.deviation.joints(i, self.plan.joints(i, t))
                poses = forward_kinematics(q, arm.rcm)
                for part in PARTS:
                    rows.append((t_row, arm.name, arm.instrument_type, part, poses[part], q.jaw if part == "tip" else None))
        return rows


_WORLDS: dict[int, ProcedureWorld] = {}


def _world(job: ProcedureJob) -> ProcedureWorld:
    w = _WORLDS.get(job.index)
    if w is None or w.job != job:
        if len(_WORLDS) >= 2:  # keep memory bounded: the two most recent procedures
            _WORLDS.pop(next(iter(_WORLDS)))
        w = _WORLDS[job.index] = ProcedureWorld(job)
    return w


def _task_slots(job: ProcedureJob, slots: list[int]):
    w = _world(job)
    return [(s, w.render_slot(s)) for s in slots]


def _task_kinematics(job: ProcedureJob, t_end: float):
    w = _world(job)
    return w.kinematics_rows(t_end), [a.instrument_type for a in w.plan.arms]


class _Inline:
    """A pool stand-in that runs tasks in this process (``workers=1``)."""

    class _Done:
        def __init__(self, value):
            self._v = value

        def ready(self):
            return True

        def get(self):
            return self._v

    def apply_async(self, fn, args):
        return self._Done(fn(*args))

    def close(self):
        pass

    def kill(self):
        pass


_GROUP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _worker_loop(conn) -> None:
    """A worker: run ``(fn, args)`` tasks from ``conn`` until ``None`` or until the main process is gone."""
    for s in _GROUP_SIGNALS:  # ended by the main process alone (blocked since it was started, see _Workers)
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _GROUP_SIGNALS)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return  # the main process is gone
        if task is None:
            return
        fn, args = task
        try:
            reply = ("ok", fn(*args), None)
        except BaseException as e:  # noqa: BLE001 (sent to the main process, which raises it)
            reply = ("err", e, traceback.format_exc())
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception:  # noqa: BLE001 (an unpicklable result or exception)
            conn.send(("err", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}"), reply[2]))


class _Task:
    def __init__(self, workers: _Workers):
        self._workers = workers
        self._reply = None

    def ready(self) -> bool:
        if self._reply is None:
            self._workers.poll(0)
        return self._reply is not None

    def get(self):
        while self._reply is None:
            self._workers.poll(None)
        status, value, tb = self._reply
        if status == "ok":
            return value
        if tb and not isinstance(value, TipsegError):
            raise value from RuntimeError(f"in a synth worker process:\n{tb}")
        raise value


class _Workers:
    """``n`` spawned worker processes, one pipe each; tasks go to idle workers, replies are matched to tasks.

    Unlike :class:`multiprocessing.pool.Pool`, nothing is shared between workers: a worker that dies
    (killed, out of memory) cannot leave a queue lock held and hang the main process, and is reported
    as an error. The workers are started with SIGINT and SIGTERM blocked (inherited through the spawn)
    and then ignore them, so a signal to the process group ends only the main process, whose
    :meth:`kill` (SIGKILL) ends them. A worker whose main process is gone exits on its own.
    """

    def __init__(self, n: int):
        ctx = mp.get_context("spawn")
        self._procs: list = []
        self._conns: list = []
        self._idle: deque[int] = deque()
        self._queue: deque = deque()
        self._busy: dict[int, _Task] = {}
        atexit.register(self.kill)
        try:
            for k in range(n):
                here, there = ctx.Pipe()
                p = ctx.Process(target=_worker_loop, args=(there,), name=f"tipseg-synth-{k}", daemon=True)
                old = signal.pthread_sigmask(signal.SIG_BLOCK, _GROUP_SIGNALS)
                try:
                    p.start()
                finally:
                    signal.pthread_sigmask(signal.SIG_SETMASK, old)
                there.close()
                self._procs.append(p)
                self._conns.append(here)
                self._idle.append(k)
        except BaseException:
            self.kill()
            raise

    def apply_async(self, fn, args) -> _Task:
        task = _Task(self)
        self._queue.append((task, fn, args))
        self._dispatch()
        return task

    def _dispatch(self) -> None:
        while self._idle and self._queue:
            k = self._idle.popleft()
            task, fn, args = self._queue.popleft()
            self._busy[k] = task
            self._conns[k].send((fn, args))

    def poll(self, timeout: float | None) -> None:
        """Take the replies that are there (waiting up to ``timeout`` s, None: until one comes)."""
        if not self._busy:
            raise RuntimeError("waiting for a synth task that was never sent")
        busy = {self._conns[k]: k for k in self._busy}
        sentinels = {p.sentinel: k for k, p in enumerate(self._procs)}
        ready = wait_connections([*busy, *sentinels], timeout)
        for obj in ready:
            k = busy.get(obj)
            if k is None:
                continue
            try:
                reply = obj.recv()
            except (EOFError, OSError):
                self._died(k)
            self._busy.pop(k)._reply = reply
            self._idle.append(k)
        for obj in ready:
            if obj in sentinels:
                self._died(sentinels[obj])
        self._dispatch()

    def _died(self, k: int):
        p = self._procs[k]
        p.join(1)
        code = p.exitcode
        why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        raise TipsegError(f"a worker process died ({why}; out of memory?); the procedures finished so far are "
                          "kept for a rerun of the same command")

    def close(self) -> None:
        """Let the workers exit, then wait for them (killing any that does not end)."""
        for c in self._conns:
            try:
                c.send(None)
            except OSError:
                pass
        for p in self._procs:
            p.join(10)
        self.kill()

    def kill(self) -> None:
        """End every worker now (SIGKILL) and wait for it."""
        for p in self._procs:
            if p.exitcode is None:
                try:
                    p.kill()
                except (OSError, ValueError):
                    pass
        for p in self._procs:
            try:
                p.join()
            except (OSError, ValueError, AssertionError):
                pass
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []
        atexit.unregister(self.kill)


# ---------------------------------------------------------------------------------------------------
# Main side
# ---------------------------------------------------------------------------------------------------
@dataclass
class ProcedureReport:
    name: str
    frames: int = 0
    slots_tried: int = 0
    empty_slots: int = 0
    kinematics_rows: int = 0
    instruments: list[str] = field(default_factory=list)
    tip_area_px: list[int] = field(default_factory=list)

    def summary(self) -> dict:
        return {"frames": self.frames, "slots_tried": self.slots_tried, "empty_slots_left_out": self.empty_slots,
                "kinematics_rows": self.kinematics_rows, "instruments": self.instruments,
                "mean_visible_tip_area_px": round(float(np.mean(self.tip_area_px)), 1) if self.tip_area_px else None}


@dataclass
class SynthReport:
    root: str
    config: dict
    seconds: float = 0.0
    procedures: dict[str, ProcedureReport] = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return sum(p.frames for p in self.procedures.values())

    def summary(self) -> dict:
        return {"root": self.root, "frames": self.frames, "seconds": round(self.seconds, 2),
                "frames_per_second": round(self.frames / self.seconds, 3) if self.seconds else None,
                "procedures": {n: p.summary() for n, p in self.procedures.items()}}


def _instrument_types(profiles: list[ProcedureProfile]) -> dict[str, str]:
    from tipseg.instruments import BUILTIN_MODELS

    types: dict[str, str] = {}
    for p in profiles:
        for t in p.scene.instrument_mix:
            if t not in BUILTIN_MODELS:
                raise TipsegError(f"scene.instrument_mix: unknown instrument type {t!r}; built in: {list(BUILTIN_MODELS)}",
                                  f"profile {p.name}")
            types[t] = f"builtin:{t}"
    return dict(sorted(types.items()))


@functools.cache
def _code_fingerprint() -> str:
    """Hash of tipseg's own source and the versions of the libraries the written bytes depend on."""
    from importlib.metadata import PackageNotFoundError, version

    import tipseg

    h = hashlib.sha256()
    src = Path(tipseg.__file__).parent
    for p in sorted(src.rglob("*.py")):
        h.update(str(p.relative_to(src)).encode() + b"\0" + p.read_bytes())
    for dist in ("numpy", "scipy", "opencv-python-headless", "open3d-cpu", "open3d", "pillow"):
        try:
            h.update(f"{dist}=={version(dist)}".encode())
        except PackageNotFoundError:
            pass
    return h.hexdigest()


def config_key(config: SynthConfig, profiles: list[ProcedureProfile], instruments: dict[str, str]) -> str:
    """What the bytes of a dataset depend on, hashed: the config (but the number of workers), the profiles'
    contents, tipseg's code and the numeric libraries' versions. Names the partial folder an interrupted
    run leaves for a rerun (so a rerun never reuses procedures another config or other code wrote)."""
    doc = {"config": config.model_dump(mode="json", exclude={"workers"}),
           "profiles": [p.model_dump(mode="json") for p in profiles], "instruments": instruments,
           "code": _code_fingerprint()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _warn_stderr(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def generate(root: str | Path, config: SynthConfig, extra_profiles=(), overwrite: bool = False,
             progress: bool | None = None, warn=None) -> SynthReport:
    """Write the dataset to ``root``; ``extra_profiles``: more profile names / YAML paths to add.

    Procedures finished by an interrupted run of the same config are reused (see the module doc);
    ``warn`` receives the messages about that (default: ``warning: ...`` lines on stderr).
    """
    from tipseg.data import DatasetWriter
    from tipseg.provenance import provenance

    profiles = load_profiles([*config.procedures, *map(str, extra_profiles)])
    instruments = _instrument_types(profiles)
    jobs = [ProcedureJob(i, p, config) for i, p in enumerate(profiles)]
    report = SynthReport(str(root), config.model_dump(mode="json"))
    meta = {"generator": "tipseg synth", "generator_version": GENERATOR_VERSION, "provenance": provenance(config.model_dump(mode="json"), config.seed),
            "profiles": {p.name: p.model_dump(mode="json") for p in profiles}}
    meta = json.loads(json.dumps(meta, default=str))  # plain types only (dataset.yaml is safe-dumped)
    start = time.perf_counter()
    with DatasetWriter(root, name="synthetic", instruments=instruments, overwrite=overwrite, meta=meta,
                       resume_key=config_key(config, profiles, instruments), warn=warn or _warn_stderr) as dw:
        reports, todo = {}, []
        for j in jobs:  # procedures an interrupted run finished are reused as they are
            done = dw.finished(j.profile.name)
            reports[j.index] = ProcedureReport(**done) if done else ProcedureReport(j.profile.name)
            if not done:
                todo.append(j)
        writers = {}
        for j in todo:
            camera, T_lr = stereo_cameras(config, j.profile)
            writers[j.index] = dw.procedure(j.profile.name, camera, camera if T_lr else None, T_lr)

        def finish(i: int) -> None:
            r = reports[i]
            if r.frames == 0:
                raise TipsegError(f"no frame slot in {max_slots(config)} showed an instrument", f"procedure {r.name}")
            dw.finish_procedure(r.name, asdict(r))

        n_workers = min(config.workers, max(1, mp.cpu_count()))
        pool = _Workers(n_workers) if n_workers > 1 and todo else _Inline()
        try:
            total = config.frames_per_procedure * len(todo)
            for _ in track(_run(pool, n_workers, todo, writers, reports, finish), "synth", total=total,
                           enabled=progress):
                pass
            pool.close()
        finally:
            pool.kill()  # an interrupt must not leave workers running (a no-op after close)
    report.seconds = time.perf_counter() - start
    report.procedures = {r.name: r for r in reports.values()}
    return report


def _run(pool, n_workers: int, jobs: list[ProcedureJob], writers, reports, finish):
    """Schedule slot chunks, write finished slots in order, ``finish(index)`` each procedure once its
    frames and kinematics are written; yields once per frame written."""
    if not jobs:
        return
    cfg = jobs[0].config
    by_index = {j.index: j for j in jobs}
    want, limit = cfg.frames_per_procedure, max_slots(cfg)
    next_slot = {j.index: 0 for j in jobs}
    done_slots: dict[int, dict[int, object]] = {j.index: {} for j in jobs}
    written_upto = {j.index: 0 for j in jobs}  # next slot to write
    finished: set[int] = set()
    tasks: deque = deque()
    kin_tasks: dict[int, object] = {}
    max_in_flight = 2 * n_workers + 1

    def need(i: int) -> int:  # frames still wanted beyond the slots already submitted (no wasted renders)
        return want - reports[i].frames - (next_slot[i] - written_upto[i])

    def submit() -> bool:
        for j in jobs:
            i = j.index
            if i in finished or next_slot[i] >= limit or need(i) <= 0:
                continue
            slots = list(range(next_slot[i], min(limit, next_slot[i] + min(CHUNK, need(i)))))
            next_slot[i] = slots[-1] + 1
            tasks.append((i, pool.apply_async(_task_slots, (j, slots))))
            return True
        return False

    def write_kinematics(block: bool) -> None:  # procedures whose kinematics are computed: write, finish
        for i in list(kin_tasks):
            if block or kin_tasks[i].ready():
                rows, types = kin_tasks.pop(i).get()
                for t, arm, itype, part, pose, jaw in rows:
                    writers[i].add_kinematics(t, arm, itype, part, pose, jaw)
                reports[i].kinematics_rows = len(rows)
                reports[i].instruments = types
                finish(i)

    while True:
        while len(tasks) < max_in_flight and submit():
            pass
        if not tasks:
            break
        # wait for the oldest task (results are written in slot order anyway)
        i, res = tasks.popleft()
        for slot, frame in res.get():
            done_slots[i][slot] = frame
        # write contiguous finished slots
        while written_upto[i] in done_slots[i] and reports[i].frames < want:
            slot = written_upto[i]
            frame = done_slots[i].pop(slot)
            written_upto[i] += 1
            reports[i].slots_tried += 1
            if frame is None:
                reports[i].empty_slots += 1
                continue
            writers[i].add_frame(reports[i].frames, slot_time(cfg, slot), frame.left, frame.right, frame.labels,
                                 frame.arms)
            reports[i].tip_area_px.extend(_tip_areas(frame.labels, frame.arms))
            reports[i].frames += 1
            yield
        if i not in finished and (reports[i].frames >= want or written_upto[i] >= limit):
            finished.add(i)
            done_slots[i].clear()
            t_end = slot_time(cfg, max(written_upto[i] - 1, 0)) + 1.0
            kin_tasks[i] = pool.apply_async(_task_kinematics, (by_index[i], t_end))
        write_kinematics(block=False)
    write_kinematics(block=True)


def _tip_areas(labels: np.ndarray, arms: np.ndarray) -> list[int]:
    tip = labels == 3
    return [int(n) for n in np.bincount(arms[tip].astype(np.int64) + 1)[1:] if n > 0]
