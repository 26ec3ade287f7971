"""``tipseg predict``: segment every frame of a procedure and write what a robot team reads back.

``<out>/labels/<frame>.png``      label map, ours (0/1/2/3) or EndoVis 2017's (0/10/20/30, ``endovis``)
``<out>/overlays/<frame>.jpg``    prediction blended over the frame, with R's outline (the kinematics)
``<out>/overlay.mp4``             the overlays as a video (H.264 through imageio-ffmpeg), at the frames' rate
``<out>/predictions.jsonl``       one JSON object per frame: frame, timestamp, per arm tip pixel count,
                                  centroid and bounding box, latency split (render, network, other)

``<out>/predict.json``            what made the folder: the checkpoint (path and sha256), ONNX file,
                                  format, matching, precision, correction config, source name and
                                  identity (absolute path and sha256 fingerprints of its files)

Resumable: a rerun with the same checkpoint and settings skips every frame whose label PNG and JSON
line are both written; files are written to a temporary name and renamed, each JSON line is flushed when
its frame is done, and a last line torn by a kill is dropped (with a warning) before the rerun appends,
so an interrupted run leaves whole files only. A rerun with another checkpoint or other settings is
refused unless ``overwrite`` (then the folder's predict outputs are removed first), and so is a rerun on
another input (another dataset root or procedure, or a changed frames.csv / kinematics.csv; another video
file or changed bytes; a folder whose files or sizes changed), so one folder never mixes two inputs' frames.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from tipseg.atomic import read_jsonl, repair_jsonl, write_json_atomic, write_png_atomic
from tipseg.errors import TipsegError
from tipseg.inference.overlay_video import OverlayVideo, frame_rate
from tipseg.inference.sources import file_sha256
from tipseg.matching import DEFAULT_TOLERANCE_S
from tipseg.parts import ENDOVIS_PARTS, PART_IDS
from tipseg.progress import track

#: Our label id -> EndoVis 2017 part value (0 background, 10, 20, 30): the inverse of ENDOVIS_PARTS.
ENDOVIS_VALUES = np.zeros(len(PART_IDS) + 1, np.uint8)
ENDOVIS_VALUES[list(ENDOVIS_PARTS.values())] = list(ENDOVIS_PARTS)
#: Warn about a frame whose unassigned tip pixels cover this share of it (150 px at 640x480).
UNASSIGNED_MIN_SHARE = 0.0005


#: what a rerun must share with the run that made the folder to resume it (predict.json)
RECORD = "predict.json"
_SAME = ("checkpoint_sha256", "onnx_sha256", "format", "match", "tolerance_s", "precision", "correction", "source",
         "source_identity")
#: the files and folders predict writes (removed by ``overwrite``; nothing else in ``out`` is touched)
OUTPUTS = ("labels", "overlays", "overlay.mp4", "predictions.jsonl", "corrected_kinematics.csv", "hand_eye.csv",
           "hand_eye.png", RECORD)


def _sha256(path) -> str | None:
    return None if path is None else file_sha256(Path(path))


def run_record(checkpoint, src, fmt: str, match: str, tolerance_s: float, precision, onnx, correction) -> dict:
    """predict.json: what made a predict folder; a rerun resumes only when the fields of ``_SAME`` agree."""
    return {"checkpoint": str(Path(checkpoint).resolve()), "checkpoint_sha256": _sha256(checkpoint),
            "onnx": None if onnx is None else str(Path(onnx).resolve()), "onnx_sha256": _sha256(onnx),
            "format": fmt, "match": match, "tolerance_s": tolerance_s, "precision": precision or "fp32",
            "correction": None if correction is None else correction.model_dump(mode="json"), "source": src.name,
            "source_identity": getattr(src, "identity", None)}


def _describe_source(identity) -> str:
    """A source identity of predict.json in a few words, for the refusal message."""
    if not isinstance(identity, dict):
        return "unknown (a predict.json of an older tipseg)"
    where = identity.get("path")
    if identity.get("kind") == "procedure":
        where = f"{where} -p {identity.get('procedure')}"
    fingerprint = next((str(v)[:12] for k, v in identity.items() if k.endswith("sha256") and v), "")
    return f"{identity.get('kind')} {where}" + (f" (sha256 {fingerprint})" if fingerprint else "")


def _difference(old: dict, new: dict, key: str) -> str:
    if key == "checkpoint_sha256":
        return (f"checkpoint {old.get('checkpoint')} (sha256 {str(old.get(key))[:12]}) -> "
                f"{new['checkpoint']} (sha256 {str(new[key])[:12]})")
    if key == "source_identity":
        return f"source {_describe_source(old.get(key))} -> {_describe_source(new.get(key))}"
    return f"{key} {old.get(key)!r} -> {new.get(key)!r}"


def _has_outputs(out: Path) -> bool:
    return (out / "predictions.jsonl").is_file() or any((out / "labels").glob("*.png"))


def prepare_folder(out: Path, record: dict, overwrite: bool, warn=None) -> None:
    """Make ``out`` ready for ``record``'s run: resume a run of the same checkpoint and settings, refuse
    another's (unless ``overwrite``: its outputs are removed), and repair a torn last JSON line."""
    old = None
    rec_path = out / RECORD
    if rec_path.is_file():
        try:
            old = json.loads(rec_path.read_text())
        except (OSError, ValueError):
            old = {}
    if not overwrite and (old is not None or _has_outputs(out)):
        if not isinstance(old, dict) or not old:
            raise TipsegError(f"holds predictions without a readable {RECORD} (an older tipseg or another tool), "
                              "so the checkpoint that made them is unknown; pass --overwrite to redo them", out)
        differ = [k for k in _SAME if old.get(k) != record.get(k)]
        if differ:
            what = ", ".join(_difference(old, record, k) for k in differ)
            raise TipsegError(f"was made by another run ({what}); pass --overwrite to replace its predictions, "
                              "or choose another --out", out)
    if overwrite:
        for name in OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    repair_jsonl(out / "predictions.jsonl", warn)
    write_json_atomic(rec_path, record)


def overlay(image: np.ndarray, labels: np.ndarray, render: np.ndarray | None) -> np.ndarray:
    """RGB: the prediction's colours over the frame, R's instrument outline in white."""
    from tipseg.render import colour_labels

    out = colour_labels(labels, image, 0.5)
    if render is not None:
        edge = cv2.morphologyEx((render > 0).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edge] = 255
    return out


def _done_frames(jsonl: Path, warn=None) -> set[str]:
    """Frames with a whole JSON line (a torn last line is ignored with a warning; other bad lines raise)."""
    if not jsonl.is_file():
        return set()
    return {r["frame"] for r in read_jsonl(jsonl, warn) if isinstance(r, dict) and "frame" in r}


def open_source(source, procedure: str | None = None, *, kinematics=None, camera=None, timestamps=None,
                fps: float | None = None, start: float = 0.0, instruments=None, tolerance_s: float = DEFAULT_TOLERANCE_S):
    """The :class:`tipseg.inference.sources.Source` for SOURCE: a dataset (with ``procedure``), a folder of
    images, or a video file."""
    from tipseg.inference import sources

    if hasattr(source, "procedures"):  # a read dataset (with a calibration attached: predict --calibration)
        if not procedure:
            raise TipsegError("is a dataset: pass --procedure P", source.root)
        return sources.procedure_source(source, procedure, tolerance_s)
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


def predict_source(checkpoint, src, out, fmt: str = "ours", match: str = "nearest", tolerance_s: float = DEFAULT_TOLERANCE_S,
                   device: str = "cpu", progress: bool | None = None, onnx=None, warn=None,
                   precision: str | None = None, compile: bool = False, correction=None,
                   overwrite: bool = False, calibration_window: int = 0) -> dict:
    """Segment every frame of ``src`` (see :func:`open_source`) into ``out``; resumable. ``correction`` (a
    CorrectionConfig) closes the loop; the corrected poses go to ``out/corrected_kinematics.csv`` and the
    hand-eye estimate to ``out/hand_eye.csv`` / ``hand_eye.png`` (of the frames segmented in this run).
    A folder made by another checkpoint or other settings (``predict.json``) is refused unless ``overwrite``."""
    from tipseg.inference.segmenter import Segmenter, tip_per_arm

    if fmt not in ("ours", "endovis"):
        raise TipsegError(f"unknown --format {fmt!r}; choose ours or endovis")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder", out)
    # full_render: the overlays draw R's outline at the frame's size
    seg = Segmenter.from_checkpoint(checkpoint, device, src.instruments, onnx, precision, compile, full_render=True)
    if seg.uses_kinematics and src.kinematics is None:
        raise TipsegError(f"{seg.config.label} needs kinematics; the source has none (a folder of images needs "
                          "kinematics.csv and camera.yaml beside them; or use an image-only checkpoint)")
    if correction is not None:
        seg.correct_kinematics(correction, calibration_window)
    record = run_record(checkpoint, src, fmt, match, tolerance_s, precision, onnx, correction)
    if calibration_window and correction is not None:  # the online calibration changes every corrected frame
        record["correction"]["calibration_window"] = calibration_window
    prepare_folder(out, record, overwrite, warn)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / "overlays").mkdir(exist_ok=True)
    jsonl = out / "predictions.jsonl"
    done = _done_frames(jsonl, warn)
    written = skipped = 0
    problems: list[str] = []
    unassigned: list[str] = []  # frames with a predicted tip far from every arm in the kinematics
    # the video is written as the frames are drawn (frames of an earlier run: read from their JPEG)
    with jsonl.open("a") as log, OverlayVideo(out / "overlay.mp4", frame_rate(src.timestamps)) as video:
        for frame_id, t, image, problem in track(src.frames, f"predicting {src.name}", total=src.count, enabled=progress):
            label_png = out / "labels" / f"{frame_id}.png"
            overlay_jpg = out / "overlays" / f"{frame_id}.jpg"
            if frame_id in done and label_png.is_file():
                skipped += 1
                video.add_file(overlay_jpg)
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
            labels = ENDOVIS_VALUES[pred.labels] if fmt == "endovis" else pred.labels
            write_png_atomic(label_png, labels)  # encoded by the suffix; a failed encode or write raises TipsegError
            drawn = overlay(image, pred.labels, pred.render)[..., ::-1]
            write_png_atomic(overlay_jpg, drawn)
            video.add(drawn)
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
        os.fsync(log.fileno())
        mp4 = video.close()
    if seg.loop is not None and seg.loop.corrected:
        seg.loop.write(out)
    return {"out": str(out), "frames": src.count, "written": written, "skipped": skipped, "problems": problems,
            "video": str(mp4) if mp4 else None, "unassigned_frames": unassigned}
