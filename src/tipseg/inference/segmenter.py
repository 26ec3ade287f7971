"""``Segmenter``: a trained checkpoint as a per-frame function of the image and the kinematics.

    seg = Segmenter.from_checkpoint("run/checkpoints/best.ckpt", instruments="data/synthetic")
    pred = seg.predict(image_rgb, frame_kinematics, camera)      # pred.labels (H, W) uint8 0..3

Per frame: render R from the kinematics (``tipseg.render``, the checkpoint's render settings) at the pixels
the network's input takes, letterbox image and R into that input, run the network
(``torch.inference_mode``), and map the logits back to the image's size (``Letterbox.labels_back``: the
argmax of the bilinearly resized logits, computed only near label boundaries). The same steps and the same
numbers as ``tipseg evaluate``, one frame at a time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from tipseg.config import TrainConfig
from tipseg.correction.closed_loop import ClosedLoop
from tipseg.data.letterbox import Letterbox
from tipseg.data.torch_dataset import normalise
from tipseg.errors import TipsegError
from tipseg.inference.onnx_network import OnnxNetwork
from tipseg.inference.sources import instrument_models
from tipseg.matching import DEFAULT_TOLERANCE_S
from tipseg.parts import TIP_ID


class Prediction:
    """One segmented frame.

    ``labels``: (H, W) uint8, 0 background, 1 base, 2 wrist, 3 tip. ``render`` / ``render_arm_ids``: R
    rendered from the kinematics at the frame's size (uint8 labels; int16 arm index, arms sorted by name,
    -1 none), or None for image-only methods. Unless the segmenter renders at full size
    (``Segmenter.full_render``), R was rendered only at the pixels the network takes and these two are its
    nearest-neighbour enlargement, made on first read. ``probabilities``: (4, H, W) float32 softmax, on
    request. ``timings_ms``: render, network, other (and correction, in the closed loop, with render and
    network summed over both passes). ``corrected_kinematics``: the corrected FrameKinematics in the closed
    loop, else None.
    """

    def __init__(self, labels: np.ndarray, render: np.ndarray | None, render_arm_ids: np.ndarray | None,
                 probabilities: np.ndarray | None = None, timings_ms: dict | None = None):
        self.labels = labels
        self._render, self._arm_ids = render, render_arm_ids
        self.probabilities = probabilities
        self.timings_ms = timings_ms or {}
        self.corrected_kinematics = None

    def _full(self, a: np.ndarray | None) -> np.ndarray | None:
        if a is None or a.shape == self.labels.shape:
            return a
        return cv2.resize(a, self.labels.shape[::-1], interpolation=cv2.INTER_NEAREST)

    @property
    def render(self) -> np.ndarray | None:
        self._render = self._full(self._render)
        return self._render

    @property
    def render_arm_ids(self) -> np.ndarray | None:
        self._arm_ids = self._full(self._arm_ids)
        return self._arm_ids


class Segmenter:
    def __init__(self, net: torch.nn.Module, config: TrainConfig, instruments: dict | None = None,
                 device: str = "cpu", preset: str = "custom", precision: str | None = None, compile: bool = False,
                 full_render: bool = False):
        """``instruments``: ``{type: InstrumentModel}`` (kinematics methods); ``precision``: ``fp32``, or
        ``bf16`` autocast (default on CUDA, where the network also runs channels-last); ``compile``:
        ``torch.compile`` the network (PyTorch backend; the first frames pay the compilation);
        ``full_render``: render R at the frame's size (e.g. to draw it), not only at the network's input
        pixels (the same network input either way)."""
        from tipseg.models import uses_kinematics

        self.device = torch.device(device)
        self.precision = precision or ("bf16" if self.device.type == "cuda" else "fp32")
        if self.precision not in ("fp32", "bf16"):
            raise TipsegError(f"precision must be fp32 or bf16, not {self.precision!r}")
        self.net = net.eval().to(device)
        if isinstance(net, torch.nn.Module):
            if self.device.type == "cuda":
                self.net = self.net.to(memory_format=torch.channels_last)
            if compile:
                self.net = torch.compile(self.net)
        elif self.precision != "fp32" or compile:
            raise TipsegError("bf16 and compile apply to the PyTorch backend, not to an ONNX network")
        self.config = config
        self.preset = preset
        self.instruments = instruments or {}
        self.uses_kinematics = uses_kinematics(config.method, config.model)
        self.full_render = full_render
        self._renderer = None
        self.loop = None  #: a tipseg.correction.ClosedLoop while the loop is closed (None: open loop)

    def correct_kinematics(self, config=None, calibration_window: int = 0) -> None:
        """Close the loop (docs/correction.md): each :meth:`predict` segments, corrects the kinematics from
        that segmentation (warm-started, hand-eye filtered over the frames), re-renders R and segments
        again; the prediction carries the corrected kinematics. ``self.loop = None`` opens the loop again.
        ``calibration_window``: also keep a calibration of the constant terms up to date over that many of the
        last frames' first-pass segmentations, and start each frame's correction from it."""
        if not self.uses_kinematics:
            raise TipsegError(f"--correct-kinematics needs a kinematics method; {self.config.label} uses no R")
        self.loop = ClosedLoop(self.instruments, self.config.render, config, calibration_window=calibration_window)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", instruments=None, onnx: str | Path | None = None,
                        precision: str | None = None, compile: bool = False, full_render: bool = False) -> Segmenter:
        """Load a checkpoint; ``instruments``: a dataset folder (its dataset.yaml's models), or a
        ``{type: InstrumentModel or spec}`` mapping, needed only for methods that use the kinematics.
        ``onnx``: run the network exported from this checkpoint with onnxruntime instead of PyTorch."""
        from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint

        ckpt = load_checkpoint(path)
        if onnx is not None:
            net = OnnxNetwork(onnx, ckpt.config, ckpt.preset)
        else:
            net = build_from_checkpoint(ckpt)
        return cls(net, ckpt.config, instrument_models(instruments), device, ckpt.preset, precision, compile, full_render)

    def stream(self, frames, kinematics_log, camera, **kw):
        """Segment a stream of ``(timestamp_s, image)`` frames; see :func:`stream`."""
        return stream(self, frames, kinematics_log, camera, **kw)

    def render(self, kinematics, camera, pixels: tuple[np.ndarray, np.ndarray] | None = None):
        """R of one frame (a :class:`tipseg.render.RenderResult`), at the frame's size, or read only at the
        full-size ``pixels`` = (rows, cols) (the same labels there; see ``KinematicsRenderer.render_sampled``)."""
        from tipseg.render import ArmState, KinematicsRenderer

        missing = sorted({a.instrument_type for a in kinematics.arms.values()} - set(self.instruments))
        if missing:
            raise TipsegError(f"no instrument model for type(s) {', '.join(missing)}; pass instruments= "
                              f"(known: {', '.join(sorted(self.instruments)) or 'none'})")
        if self._renderer is None:
            self._renderer = KinematicsRenderer(self.config.render)
        if pixels is None:
            return self._renderer.render_frame(camera, kinematics, self.instruments)
        arms = [ArmState(self.instruments[a.instrument_type], a.parts, a.jaw) for _, a in sorted(kinematics.arms.items())]
        return self._renderer.render_sampled(camera, kinematics.camera, arms, *pixels)

    def prepare(self, image: np.ndarray, kinematics=None, camera=None) -> Prepared:
        """The CPU side of a frame: check, render R, letterbox, normalise (runs beside the network in streams).

        R is rendered only at the pixels the letterbox reads into the network's input (unless
        ``full_render``): the same input as rendering the whole frame and resizing it, as in training."""
        t0 = time.perf_counter()
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise TipsegError(f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
        h, w = image.shape[:2]
        lb = Letterbox.fit((h, w), self.config.model.input_hw)
        render = arm_ids = None
        t_render = 0.0
        if self.uses_kinematics:
            if kinematics is None or camera is None:
                raise TipsegError(f"{self.config.label} needs the frame's kinematics and camera")
            if (camera.width, camera.height) != (w, h):
                raise TipsegError(f"the frame is {w}x{h} but the camera is {camera.width}x{camera.height}")
            tr = time.perf_counter()
            res = self.render(kinematics, camera, None if self.full_render else lb.sampled_pixels())
            render, arm_ids = res.labels, res.arm_ids
            t_render = time.perf_counter() - tr
        x = normalise(torch.from_numpy(lb.image(image)).permute(2, 0, 1))[None]
        if render is None:
            r = np.zeros(lb.dst_hw, np.uint8)
        else:
            r = lb.labels(render) if self.full_render else lb.pad_labels(render)
        r = torch.from_numpy(r.astype(np.int64))[None]
        return Prepared(x, r, lb, render, arm_ids, 1000 * t_render, 1000 * (time.perf_counter() - t0 - t_render))

    def infer(self, prep: Prepared, probabilities: bool = False) -> Prediction:
        """The network side of a frame: forward, crop and resize the logits back, argmax."""
        tn = time.perf_counter()
        with torch.inference_mode(), torch.autocast(self.device.type, torch.bfloat16, enabled=self.precision == "bf16"):
            logits = self.net(prep.image.to(self.device), prep.render_input.to(self.device)).logits
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            t_net = time.perf_counter() - tn
            labels = prep.letterbox.labels_back(logits)
            probs = torch.softmax(prep.letterbox.logits_back(logits), 1)[0].cpu().numpy() if probabilities else None
        other = prep.prepare_ms + 1000 * (time.perf_counter() - tn - t_net)
        timings = {"render": prep.render_ms, "network": 1000 * t_net, "other": other}
        return Prediction(labels, prep.render, prep.arm_ids, probs, {k: round(v, 2) for k, v in timings.items()})

    def predict(self, image: np.ndarray, kinematics=None, camera=None, probabilities: bool = False) -> Prediction:
        """Segment one RGB frame (H, W, 3) uint8, with its matched kinematics and camera (closed loop: see
        :meth:`correct_kinematics`)."""
        first = self.infer(self.prepare(image, kinematics, camera), probabilities and self.loop is None)
        if self.loop is None:
            return first
        tc = time.perf_counter()
        fixed = self.loop.correct(camera, kinematics, first.labels)  # R is re-rendered by prepare, at its pixels
        ms = 1000 * (time.perf_counter() - tc)
        out = self.infer(self.prepare(image, fixed, camera), probabilities)
        out.corrected_kinematics = fixed
        out.timings_ms = {k: round(first.timings_ms[k] + out.timings_ms[k], 2) for k in out.timings_ms} | {
            "correction": round(ms, 2)}
        return out


@dataclass
class Prepared:
    image: torch.Tensor  #: (1, 3, H, W) network input
    render_input: torch.Tensor  #: (1, H, W) int64 letterboxed R (zeros for image-only methods)
    letterbox: Letterbox
    render: np.ndarray | None  #: R at the frame's size, or at the network's input pixels (inner region)
    arm_ids: np.ndarray | None
    render_ms: float
    prepare_ms: float


@dataclass
class StreamResult:
    timestamp_s: float
    prediction: Prediction | None  #: None when the frame was not segmented (``problem`` says why)
    kinematics: object | None  #: the matched FrameKinematics
    problem: str | None = None  #: e.g. stale kinematics: reported, never silently used
    adapted: bool = False  #: the prediction used BN statistics updated over the stream


def stream(segmenter: Segmenter, frames, kinematics_log, camera, match: str = "nearest", tolerance_s: float = DEFAULT_TOLERANCE_S,
           adapt_bn: bool = False, warmup: int = 20, momentum: float = 0.05, pipelined: bool | None = None):
    """Segment ``frames`` (an iterable of ``(timestamp_s, RGB image)``) against ``kinematics_log`` (a
    :class:`tipseg.data.KinematicsTable`, e.g. 5 Hz while frames come at any rate).

    Each frame takes the kinematics ``match``ed to its timestamp (``nearest`` as in the paper, or
    ``interpolate``: linear position, slerp rotation). A frame whose kinematics are more than
    ``tolerance_s`` old is yielded with ``prediction=None`` and the reason in ``problem``.

    ``adapt_bn``: streaming test-time BN update. Every frame first updates each BatchNorm's running
    statistics (``momentum``: the weight of the new frame), then is predicted with eval-mode BN. During the
    first ``warmup`` frames the predictions use the checkpoint's own statistics (the running estimate is
    still noisy); from then on the adapted ones (``adapted=True``).

    ``pipelined`` (without ``adapt_bn``): the next frame is matched, rendered and letterboxed in a worker
    thread while the network runs on this one (Open3D and torch release the GIL). Default: on for a GPU
    network, off on a CPU, where the worker steals cores from torch's threads: on 2 cores the pipelined
    stream ran 12.4 fps against 21.8 fps one frame after the other (docs/performance.md).
    """
    if pipelined is None:
        pipelined = segmenter.device.type != "cpu"
    from tipseg.errors import DataFormatError

    bn_layers = []
    if adapt_bn and not isinstance(segmenter.net, torch.nn.Module):
        raise TipsegError("streaming BN adaptation needs the PyTorch backend (an ONNX network's statistics are constants)")
    if adapt_bn:
        from tipseg.engine.test_time import batchnorm_layers

        bn_layers = batchnorm_layers(segmenter.net)
        original = {id(b): (b.running_mean.clone(), b.running_var.clone()) for b in bn_layers}
        stream_stats = {id(b): (b.running_mean.clone(), b.running_var.clone()) for b in bn_layers}
    def matched(t):
        return kinematics_log.match(t, tolerance_s, f"frame at t={t:g} s", mode=match) if segmenter.uses_kinematics else None

    if not adapt_bn and pipelined and segmenter.loop is None:  # the closed loop runs frame by frame
        yield from _pipelined(segmenter, frames, matched, camera)
        return
    for n, (t, image) in enumerate(frames):
        try:
            kin = matched(t)
        except DataFormatError as err:
            yield StreamResult(float(t), None, None, err.problem)
            continue
        adapted = False
        if bn_layers:
            for b in bn_layers:  # update the stream's statistics with this frame
                b.running_mean.copy_(stream_stats[id(b)][0])
                b.running_var.copy_(stream_stats[id(b)][1])
                b.momentum = momentum
                b.train()
            try:
                segmenter.predict(image, kin, camera)
            except ValueError as err:
                raise TipsegError(f"streaming BN adaptation does not work for {segmenter.config.label}: {err}") from None
            finally:
                for b in bn_layers:
                    b.eval()
            stream_stats = {id(b): (b.running_mean.clone(), b.running_var.clone()) for b in bn_layers}
            adapted = n + 1 > warmup
            use = stream_stats if adapted else original
            for b in bn_layers:
                b.running_mean.copy_(use[id(b)][0])
                b.running_var.copy_(use[id(b)][1])
        yield StreamResult(float(t), segmenter.predict(image, kin, camera), kin, None, adapted)


def _pipelined(segmenter: Segmenter, frames, matched, camera):
    """Prepare frame n + 1 in a thread while the network runs frame n."""
    from concurrent.futures import ThreadPoolExecutor

    from tipseg.errors import DataFormatError

    def prep(t, image):
        try:
            kin = matched(t)
        except DataFormatError as err:
            return float(t), None, err.problem
        return float(t), (kin, segmenter.prepare(image, kin, camera)), None

    it = iter(frames)
    with ThreadPoolExecutor(max_workers=1) as pool:
        first = next(it, None)
        pending = pool.submit(prep, *first) if first is not None else None
        while pending is not None:
            t, ready, problem = pending.result()
            nxt = next(it, None)
            pending = pool.submit(prep, *nxt) if nxt is not None else None
            if ready is None:
                yield StreamResult(t, None, None, problem)
                continue
            kin, prepared = ready
            yield StreamResult(t, segmenter.infer(prepared), kin, None, False)


#: A predicted tip farther than this share of the image diagonal from every rendered arm is nobody's: 0.1 is
#: 80 px at 640x480, over 3x the median tip offset that the synthetic kinematics errors cause (25 px).
UNASSIGNED_DISTANCE = 0.1


def tip_per_arm(labels: np.ndarray, arm_ids: np.ndarray | None, arms: tuple[str, ...]) -> dict:
    """Per arm: tip pixel count, centroid (x, y) and bounding box (x0, y0, x1, y1) of the predicted tip.

    A predicted tip pixel belongs to the arm whose rendered instrument pixel is nearest (the prediction has
    no instances; R's arm ids do). Tip pixels farther than UNASSIGNED_DISTANCE x the image diagonal (at least
    10 px) from
    every rendered arm (or any tip pixel when nothing rendered) go to ``"unassigned"``: an instrument in
    view that the kinematics miss. Without kinematics (``arms`` empty) all tip pixels go to ``"all"``."""
    from scipy import ndimage

    tip = labels == TIP_ID
    if not arms:
        owner = np.where(tip, 0, -1)
        names: tuple[str, ...] = ("all",)
    else:
        names = (*arms, "unassigned")
        owner = np.where(tip, len(arms), -1)
        if arm_ids is not None and (arm_ids >= 0).any():
            dist, (iy, ix) = ndimage.distance_transform_edt(arm_ids < 0, return_indices=True)
            near = tip & (dist <= max(UNASSIGNED_DISTANCE * float(np.hypot(*labels.shape)), 10.0))
            owner[near] = arm_ids[iy, ix][near]
    out = {}
    for k, name in enumerate(names):
        ys, xs = np.nonzero(owner == k)
        if len(xs) == 0:
            if name != "unassigned":
                out[name] = {"tip_pixels": 0, "tip_centroid": None, "tip_bbox": None}
            continue
        out[name] = {"tip_pixels": len(xs), "tip_centroid": [round(float(xs.mean()), 1), round(float(ys.mean()), 1)],
                     "tip_bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]}
    return out
