"""``tipseg predict``: segment every frame of a procedure and write what a robot team reads back.

``<out>/labels/<frame>.png``      label map, ours (0/1/2/3) or EndoVis 2017's (0/10/20/30, ``endovis``)
``<out>/overlays/<frame>.jpg``    prediction blended over the frame, with R's outline (the kinematics)
``<out>/overlay.mp4``             the overlays as a video (H.264 through imageio-ffmpeg), at the frames' rate
``<out>/predictions.jsonl``       one JSON object per frame: frame, timestamp, per arm tip pixel count,
                                  centroid and bounding box, latency split (render, network, other)

Resumable: a frame whose label PNG and JSON line are both written is skipped; files are written to a
temporary name and renamed, and each JSON line is flushed when its frame is done, so an interrupted run
leaves whole files only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from tipseg.errors import TipsegError
from tipseg.progress import track

ENDOVIS_VALUES = np.array([0, 10, 20, 30], np.uint8)
#: Warn about a frame whose unassigned tip pixels cover this share of it (150 px at 640x480).
UNASSIGNED_MIN_SHARE = 0.0005


def _atomic_png(path: Path, img: np.ndarray, ext: str = ".png") -> None:
    tmp = path.with_name(f".{path.stem}.tmp{ext}")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)


def overlay(image: np.ndarray, labels: np.ndarray, render: np.ndarray | None) -> np.ndarray:
    """RGB: the prediction's colours over the frame, R's instrument outline in white."""
    from tipseg.render import colour_labels

    out = colour_labels(labels, image, 0.5)
    if render is not None:
        edge = cv2.morphologyEx((render > 0).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edge] = 255
    return out


def write_video(frames: list[Path], timestamps: list[float], path: Path) -> Path | None:
    """The overlay JPEGs as an MP4 at the median frame rate of ``timestamps`` (1 fps when unknown)."""
    import imageio_ffmpeg

    if not frames:
        return None
    dt = np.diff(np.asarray(timestamps, float))
    fps = float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 1.0
    first = cv2.imread(str(frames[0]))
    h, w = first.shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    writer = imageio_ffmpeg.write_frames(str(tmp), (w + w % 2, h + h % 2), fps=max(fps, 0.1), quality=7,
                                         macro_block_size=2, ffmpeg_log_level="error")
    writer.send(None)
    for f in frames:
        img = cv2.imread(str(f))
        if img is None or img.shape[:2] != (h, w):
            continue
        img = np.pad(img[..., ::-1], ((0, h % 2), (0, w % 2), (0, 0)))
        writer.send(np.ascontiguousarray(img).tobytes())
    writer.close()
    os.replace(tmp, path)
    return path


def _done_frames(jsonl: Path) -> set[str]:
    if not jsonl.is_file():
        return set()
    done = set()
    for line in jsonl.read_text().splitlines():
        try:
            done.add(json.loads(line)["frame"])
        except (ValueError, KeyError):
            continue  # a line cut by an interruption: that frame is redone
    return done


def open_source(source, procedure: str | None = None, *, kinematics=None, camera=None, timestamps=None,
                fps: float | None = None, start: float = 0.0, instruments=None, tolerance_s: float = 0.15):
    """The :class:`tipseg.inference.sources.Source` for SOURCE: a dataset (with ``procedure``), a folder of
    images, or a video file."""
    from tipseg.inference import sources

    path = Path(source)
    if not path.exists():
        raise TipsegError("source not found (a dataset folder, a folder of images, or a video file)", path)
    if path.is_dir() and (path / "dataset.yaml").is_file():
        if not procedure:
            raise TipsegError("is a dataset: pass --procedure P", path)
        return sources.procedure_source(path, procedure, tolerance_s)
    if procedure:
        raise TipsegError("--procedure is for a dataset folder (with dataset.yaml)", path)
    if path.is_dir():
        return sources.folder_source(path, fps, start, instruments)
    if kinematics is None or camera is None:
        raise TipsegError("a video needs --kinematics kinematics.csv and --camera camera.yaml", path)
    return sources.video_source(path, Path(kinematics), Path(camera), Path(timestamps) if timestamps else None, fps,
                                start, instruments)


def predict_source(checkpoint, src, out, fmt: str = "ours", match: str = "nearest", tolerance_s: float = 0.15,
                   device: str = "cpu", progress: bool | None = None, onnx=None, warn=None,
                   precision: str | None = None, compile: bool = False, correction=None) -> dict:
    """Segment every frame of ``src`` (see :func:`open_source`) into ``out``; resumable. ``correction`` (a
    CorrectionConfig) closes the loop; the corrected poses go to ``out/corrected_kinematics.csv`` and the
    hand-eye estimate to ``out/hand_eye.csv`` / ``hand_eye.png`` (of the frames segmented in this run)."""
    from tipseg.inference.segmenter import Segmenter, tip_per_arm

    if fmt not in ("ours", "endovis"):
        raise TipsegError(f"unknown --format {fmt!r}; choose ours or endovis")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder", out)
    seg = Segmenter.from_checkpoint(checkpoint, device, onnx=onnx, precision=precision, compile=compile)
    seg.instruments = src.instruments
    seg.full_render = True  # the overlays draw R's outline at the frame's size
    if seg.uses_kinematics and src.kinematics is None:
        raise TipsegError(f"{seg.config.label} needs kinematics; the source has none")
    if correction is not None:
        seg.correct_kinematics(correction)
    corrected: list = []
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / "overlays").mkdir(exist_ok=True)
    jsonl = out / "predictions.jsonl"
    done = _done_frames(jsonl)
    written = skipped = 0
    problems: list[str] = []
    unassigned: list[str] = []  # frames with a predicted tip far from every arm in the kinematics
    kept: list[tuple[Path, float]] = []
    with jsonl.open("a") as log:
        for frame_id, t, image, problem in track(src.frames, f"predicting {src.name}", total=src.count, enabled=progress):
            label_png = out / "labels" / f"{frame_id}.png"
            overlay_jpg = out / "overlays" / f"{frame_id}.jpg"
            if frame_id in done and label_png.is_file():
                skipped += 1
                kept.append((overlay_jpg, t))
                continue
            if image is None:
                problems.append(problem)
                if warn:
                    warn(problem)
                continue
            from tipseg.errors import DataFormatError

            try:
                kin = src.kinematics.match(t, tolerance_s, f"frame {frame_id}", mode=match) if seg.uses_kinematics else None
            except DataFormatError as err:
                problems.append(f"frame {frame_id}: {err.problem}; not segmented")
                if warn:
                    warn(problems[-1])
                log.write(json.dumps({"frame": frame_id, "timestamp_s": t, "skipped": err.problem}) + "\n")
                log.flush()
                continue
            if seg.uses_kinematics:
                missing = sorted(set(src.arms) - set(kin.arms))
                if missing:
                    raise TipsegError(f"frame {frame_id}: kinematics miss arm(s) {', '.join(missing)}")
            pred = seg.predict(image, kin, src.camera)
            if pred.corrected_kinematics is not None:
                corrected.append(pred.corrected_kinematics)
            labels = ENDOVIS_VALUES[pred.labels] if fmt == "endovis" else pred.labels
            _atomic_png(label_png, labels)
            _atomic_png(overlay_jpg, overlay(image, pred.labels, pred.render)[..., ::-1], ".jpg")
            arms = tip_per_arm(pred.labels, pred.render_arm_ids, src.arms if seg.uses_kinematics else ())
            stray = arms.get("unassigned", {}).get("tip_pixels", 0)
            if stray >= UNASSIGNED_MIN_SHARE * image.shape[0] * image.shape[1]:
                unassigned.append(frame_id)
                if warn and len(unassigned) == 1:
                    warn(f"frame {frame_id}: {stray} predicted tip pixels far from every arm in the kinematics: an "
                         "instrument in view that the kinematics miss? ('unassigned' in predictions.jsonl)")
            log.write(json.dumps({"frame": frame_id, "timestamp_s": t, "arms": arms, "latency_ms": pred.timings_ms}) + "\n")
            log.flush()
            written += 1
            kept.append((overlay_jpg, t))
    if correction is not None and corrected:
        from tipseg.engine.closed_loop import CorrectionRun, kinematics_rows, write_correction_outputs

        write_correction_outputs(out, CorrectionRun(None, [], seg.corrector.history, kinematics_rows(corrected), 0.0))
    kept = [(p, t) for p, t in kept if p.is_file()]
    video = write_video([p for p, _ in kept], [t for _, t in kept], out / "overlay.mp4")
    return {"out": str(out), "frames": src.count, "written": written, "skipped": skipped, "problems": problems,
            "video": str(video) if video else None, "unassigned_frames": unassigned}


def predict_procedure(checkpoint, dataset, procedure: str, out, fmt: str = "ours", match: str = "nearest",
                      tolerance_s: float = 0.15, device: str = "cpu", progress: bool | None = None,
                      onnx=None) -> dict:
    """:func:`predict_source` on a dataset procedure."""
    return predict_source(checkpoint, open_source(dataset, procedure, tolerance_s=tolerance_s), out, fmt, match,
                          tolerance_s, device, progress, onnx)
