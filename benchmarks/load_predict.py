"""The load behind docs/reliability.md's `predict` figure: a 2,000-frame video through `tipseg predict`.

    python benchmarks/load_predict.py WORK_DIR [--frames 2000] [--out docs/results/load_predict.json]

Makes a `tiny` dataset, trains `tiny` VKGL for one epoch, writes a video of FRAMES frames that cycles
through one procedure's frames at 10 fps with a kinematics log re-stamped to match (each video frame
gets the kinematics of the frame it shows), then runs `tipseg predict` on it under
benchmarks/tree_rss.py, which samples the RSS of its process tree. The network is untrained: what is
measured is memory over a long run (flat or growing), not accuracy.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
from pathlib import Path

import cv2

HERE = Path(__file__).resolve().parent
TIPSEG = str(Path(sys.executable).with_name("tipseg"))


def run(*cmd: str) -> None:
    print("+", " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=True)


def video_with_kinematics(proc: Path, work: Path, frames: int, fps: float) -> tuple[Path, Path]:
    """A video of ``frames`` frames cycling through ``proc``'s left images, and a kinematics log for it."""
    with (proc / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))
    images = [cv2.imread(str(proc / r["left"])) for r in rows]
    h, w = images[0].shape[:2]
    video = work / "load.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for k in range(frames):
        writer.write(images[k % len(images)])
    writer.release()
    with (proc / "kinematics.csv").open() as f:
        reader = csv.DictReader(f)
        fields, kin = reader.fieldnames, list(reader)
    stamps = sorted({float(r["timestamp_s"]) for r in kin})
    by_t: dict[float, list[dict]] = {}
    for r in kin:
        by_t.setdefault(float(r["timestamp_s"]), []).append(r)
    nearest = [by_t[min(stamps, key=lambda t, s=float(r["timestamp_s"]): abs(t - s))] for r in rows]
    log = work / "load_kinematics.csv"
    with log.open("w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=fields)
        out.writeheader()
        for k in range(frames):
            for r in nearest[k % len(rows)]:
                out.writerow({**r, "timestamp_s": f"{k / fps:.4f}"})
    return video, log


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a scratch folder outside the repository (data, run, video, predictions)")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=HERE.parent / "docs" / "results" / "load_predict.json")
    a = ap.parse_args()
    if a.work.resolve().is_relative_to(HERE.parent):
        ap.error(f"{a.work}: choose a scratch folder outside the repository ({HERE.parent})")
    a.work.mkdir(parents=True, exist_ok=True)
    data, run_dir = a.work / "tiny", a.work / "run"
    if not (data / "dataset.yaml").is_file():
        run(TIPSEG, "synth", str(data), "--preset", "tiny", "--workers", "1")
    if not (run_dir / "checkpoints" / "last.ckpt").is_file():
        run(TIPSEG, "train", str(data), "-p", "cadaver_tme", "--out", str(run_dir), "--preset", "tiny",
            "--method", "vkgl", "--epochs", "1")
    proc = data / "cadaver_tme"
    video, log = video_with_kinematics(proc, a.work, a.frames, 10.0)
    pred = a.work / "pred"
    shutil.rmtree(pred, ignore_errors=True)
    return subprocess.call([sys.executable, str(HERE / "tree_rss.py"), "--out", a.out, "--every", "2", "--",
                            TIPSEG, "predict", str(run_dir / "checkpoints" / "last.ckpt"), str(video),
                            "--kinematics", str(log), "--camera", str(proc / "camera.yaml"), "--fps", "10",
                            "--instruments", str(data), "--out", str(pred)])


if __name__ == "__main__":
    sys.exit(main())
