"""Segmenter API and `tipseg predict` on a briefly trained `tiny` checkpoint (issue 8, first part)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import yaml

from tipseg.data import read_dataset
from tipseg.errors import TipsegError
from tipseg.inference import Segmenter
from tipseg.inference.segmenter import tip_per_arm


@pytest.fixture()
def ckpt(tiny_vkgl):
    best, _, procs = tiny_vkgl
    return best, procs


def test_segmenter_predicts_a_frame_at_its_own_size(ckpt, tiny_dataset):
    path, procs = ckpt
    seg = Segmenter.from_checkpoint(path, instruments=tiny_dataset)
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    frame = proc.load_frame(0, load_right=False)
    pred = seg.predict(frame.left, frame.kinematics, proc.camera_left, probabilities=True)
    assert pred.labels.shape == frame.left.shape[:2] and pred.labels.dtype == np.uint8
    assert pred.probabilities.shape == (4, *frame.left.shape[:2])
    np.testing.assert_allclose(pred.probabilities.sum(0), 1.0, atol=1e-4)
    assert pred.render.max() > 0 and set(pred.timings_ms) == {"render", "network", "other"}
    with pytest.raises(TipsegError, match="the frame is 160x120 but the camera is 320x240"):
        seg.predict(cv2.resize(frame.left, (160, 120)), frame.kinematics, proc.camera_left)
    with pytest.raises(TipsegError, match="needs the frame's kinematics"):
        seg.predict(frame.left)
    with pytest.raises(TipsegError, match="no instrument model"):
        Segmenter.from_checkpoint(path).predict(frame.left, frame.kinematics, proc.camera_left)


def test_bf16_autocast_gives_nearly_the_same_labels_and_bad_precisions_are_refused(ckpt, tiny_dataset, tmp_path, tipseg_main):
    path, procs = ckpt
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    frame = proc.load_frame(0, load_right=False)
    fp32 = Segmenter.from_checkpoint(path, instruments=tiny_dataset).predict(frame.left, frame.kinematics, proc.camera_left)
    bf16 = Segmenter.from_checkpoint(path, instruments=tiny_dataset, precision="bf16")
    assert bf16.precision == "bf16"
    labels = bf16.predict(frame.left, frame.kinematics, proc.camera_left).labels
    assert (labels == fp32.labels).mean() > 0.95  # bf16 keeps 8 bits of mantissa: boundary pixels may move
    with pytest.raises(TipsegError, match="precision must be fp32 or bf16"):
        Segmenter.from_checkpoint(path, precision="fp16")
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", tmp_path / "p",
                               "--precision", "int8")
    assert code == 2 and "precision must be fp32 or bf16" in err


def test_rendering_only_the_networks_pixels_gives_the_same_input_and_labels_as_the_full_render(ckpt, tiny_dataset):
    path, procs = ckpt
    seg = Segmenter.from_checkpoint(path, instruments=tiny_dataset)
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    frame = proc.load_frame(0, load_right=False)
    fast = seg.prepare(frame.left, frame.kinematics, proc.camera_left)
    full = Segmenter.from_checkpoint(path, instruments=tiny_dataset, full_render=True).prepare(
        frame.left, frame.kinematics, proc.camera_left)
    assert fast.render.shape == fast.letterbox.inner_hw and full.render.shape == frame.left.shape[:2]
    assert fast.render_input.max() > 0
    torch.testing.assert_close(fast.render_input, full.render_input, rtol=0, atol=0)
    np.testing.assert_array_equal(seg.infer(fast).labels, seg.infer(full).labels)


def test_tip_pixels_go_to_the_arm_whose_render_is_nearest():
    labels = np.zeros((10, 20), np.uint8)
    labels[2:4, 1:3] = 3  # near arm 0's render
    labels[5:7, 15:19] = 3  # near arm 1's render
    arm_ids = np.full((10, 20), -1, np.int16)
    arm_ids[0:2, 0:4] = 0
    arm_ids[8:10, 14:20] = 1
    out = tip_per_arm(labels, arm_ids, ("psm1", "psm2"))
    assert out["psm1"] == {"tip_pixels": 4, "tip_centroid": [1.5, 2.5], "tip_bbox": [1, 2, 2, 3]}
    assert out["psm2"]["tip_pixels"] == 8 and out["psm2"]["tip_bbox"] == [15, 5, 18, 6]
    assert "unassigned" not in out
    far = np.zeros((100, 200), np.uint8)
    far[90:95, 190:195] = 3  # 25 px of tip far (> 0.1 x diagonal = 22 px) from the only rendered arm
    far[2:4, 5:7] = 3
    ids = np.full((100, 200), -1, np.int16)
    ids[0:2, 0:10] = 0
    out = tip_per_arm(far, ids, ("psm1",))
    assert out["psm1"]["tip_pixels"] == 4 and out["unassigned"]["tip_pixels"] == 25
    assert out["unassigned"]["tip_bbox"] == [190, 90, 194, 94]
    nothing_rendered = tip_per_arm(far, np.full((100, 200), -1, np.int16), ("psm1",))
    assert nothing_rendered["unassigned"]["tip_pixels"] == 29 and nothing_rendered["psm1"]["tip_pixels"] == 0


def test_predict_writes_labels_overlays_and_json_lines_and_resumes(ckpt, tiny_dataset, tmp_path, tipseg_main):
    path, procs = ckpt
    out = tmp_path / "pred"
    code, stdout, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out,
                                    "--format", "endovis", "--match", "interpolate")
    assert code == 0, err
    assert "wrote 3 frames" in stdout
    lines = [json.loads(x) for x in (out / "predictions.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and set(lines[0]) == {"frame", "timestamp_s", "arms", "latency_ms"}
    lab = cv2.imread(str(out / "labels" / f"{lines[0]['frame']}.png"), cv2.IMREAD_UNCHANGED)
    assert lab.shape == (240, 320) and set(np.unique(lab)) <= {0, 10, 20, 30}
    assert len(list((out / "overlays").glob("*.jpg"))) == 3
    assert (out / "overlay.mp4").stat().st_size > 1000
    # an interrupted run: the last frame's files are gone; only it is redone
    (out / "labels" / f"{lines[-1]['frame']}.png").unlink()
    code, stdout, _ = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out,
                                  "--format", "endovis", "--match", "interpolate")
    assert code == 0 and "wrote 1 frames" in stdout and "(2 already there)" in stdout
    # a rerun with other settings would mix two kinds of label maps in one folder: refused (issue 17)
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out)
    assert code == 2 and "was made by another run (format 'endovis' -> 'ours', match 'interpolate' -> 'nearest')" in err
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out, "--match", "cubic")
    assert code == 2 and "unknown --match" in err


def test_stream_matches_kinematics_reports_stale_frames_and_adapts_bn(ckpt, tiny_dataset):
    path, procs = ckpt
    seg = Segmenter.from_checkpoint(path, instruments=tiny_dataset)
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    frames = [(rec.timestamp_s, proc.load_frame(i, load_right=False).left) for i, rec in enumerate(proc.frames)]
    t_end = proc.kinematics.time_range[1]
    frames.append((t_end + 5.0, frames[0][1]))  # long after the log ends: stale
    out = list(seg.stream(frames, proc.kinematics, proc.camera_left, match="interpolate"))
    assert [r.prediction is None for r in out] == [False, False, False, True]
    assert "no camera kinematics within 0.15 s" in out[-1].problem
    piped = list(seg.stream(frames, proc.kinematics, proc.camera_left, match="interpolate", pipelined=True))
    assert [r.problem for r in piped] == [r.problem for r in out]  # the worker-thread form: the same frames
    assert all(np.array_equal(a.prediction.labels, b.prediction.labels) for a, b in zip(piped[:3], out[:3]))
    before = {k: v.clone() for k, v in seg.net.state_dict().items() if "running_mean" in k}
    adapted = list(seg.stream(frames[:3], proc.kinematics, proc.camera_left, adapt_bn=True, warmup=1))
    assert [r.adapted for r in adapted] == [False, True, True]
    # the first frame (warm-up) is predicted with the checkpoint's statistics: the same labels as without
    assert np.array_equal(adapted[0].prediction.labels, out[0].prediction.labels)
    after = {k: v for k, v in seg.net.state_dict().items() if "running_mean" in k}
    assert any(not np.allclose(before[k], after[k]) for k in before)  # the stream's statistics are in use


@pytest.mark.parametrize("method,model", [("vkgl", {}), ("unet", {}), ("vkgl", {"kin_skips": True, "image_fallback": True})],
                         ids=["vkgl", "unet", "vkgl-skips-fallback"])
def test_onnx_export_matches_pytorch_on_real_frames_and_predicts(method, model, tiny_dataset, tmp_path, tipseg_main):
    from tipseg.config import train_config
    from tipseg.engine.train import train

    procs = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"]
    run = train(tiny_dataset, procs[:1], tmp_path / "run", train_config("tiny", method=method, epochs=1, **model), "tiny",
                progress=False, limit_train_batches=1)
    onnx = tmp_path / "m.onnx"
    code, stdout, err = tipseg_main("export", run.best, "--onnx", onnx, "--dataset", tiny_dataset, "-p", procs[1])
    assert code == 0, err
    diff = float(stdout.split("max abs logit difference ")[1].split(",")[0])
    assert diff < 1e-3 and "2 real input(s)" in stdout
    code, _, err = tipseg_main("export", run.best, "--onnx", onnx)
    assert code == 2 and "exists" in err
    out_t, out_o = tmp_path / "t", tmp_path / "o"
    assert tipseg_main("predict", run.best, tiny_dataset, "-p", procs[1], "--out", out_t)[0] == 0
    code, _, err = tipseg_main("predict", run.best, tiny_dataset, "-p", procs[1], "--out", out_o, "--backend", "onnx",
                               "--onnx", onnx)
    assert code == 0, err
    for f in sorted((out_t / "labels").glob("*.png")):
        a = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(out_o / "labels" / f.name), cv2.IMREAD_UNCHANGED)
        assert (a == b).mean() > 0.999


def test_an_onnx_file_of_another_network_is_refused(ckpt, tiny_dataset, tmp_path, tipseg_main):
    from tipseg.config import train_config
    from tipseg.engine.train import train

    path, procs = ckpt
    other = train(tiny_dataset, procs[:1], tmp_path / "run", train_config("tiny", method="unet", epochs=1), "tiny",
                  progress=False, limit_train_batches=1)
    onnx = tmp_path / "unet.onnx"
    assert tipseg_main("export", other.best, "--onnx", onnx)[0] == 0
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", tmp_path / "p",
                               "--backend", "onnx", "--onnx", onnx)
    assert code == 2 and "exported from another network (method unet" in err
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", tmp_path / "p", "--backend", "onnx")
    assert code == 2 and "needs --onnx" in err


def test_bench_pipeline_prints_one_json_object(tipseg_main):
    code, stdout, err = tipseg_main("bench", "pipeline", "--json", "-p", "tiny", "--frames", "3", "--width", "320",
                                    "--height", "240")
    assert code == 0, err
    res = json.loads(stdout)
    tiny = res["presets"]["tiny"]
    assert set(tiny) >= {"fps", "latency_ms_p50", "latency_ms_p95", "split_ms", "network_only_fps"}
    assert tiny["frames"] == 3 and tiny["fps"] > 0 and tiny["split_ms"]["render"] > 0
    assert res["provenance"]["config"]["tiny"]["input_size"] == 64


def test_resident_memory_stays_flat_over_a_stream(tipseg_main):
    code, stdout, err = tipseg_main("bench", "memory", "--json", "-p", "tiny", "--frames", "120", "--settle", "30",
                                    "--width", "320", "--height", "240")
    assert code == 0, err
    res = json.loads(stdout)
    assert res["frames"] == 120 and len(res["samples"]) >= 3
    assert res["growth_mb"] < 20, res["samples"]  # 2,000 frames at full size: docs/performance.md


def test_predict_a_folder_of_images_and_a_video_reporting_bad_frames(ckpt, tiny_dataset, tmp_path, tipseg_main):
    import shutil

    import imageio_ffmpeg

    path, procs = ckpt
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    folder = tmp_path / "live"
    folder.mkdir()
    shutil.copy(proc.folder / "camera.yaml", folder)
    shutil.copy(proc.folder / "kinematics.csv", folder)
    lines = ["file,timestamp_s"]
    for rec in proc.frames:
        shutil.copy(rec.left, folder / rec.left.name)
        lines.append(f"{rec.left.name},{rec.timestamp_s}")
    (folder / "zz_broken.png").write_bytes(b"not a png")
    lines.append(f"zz_broken.png,{proc.frames[-1].timestamp_s}")
    (folder / "timestamps.csv").write_text("\n".join(lines) + "\n")
    code, stdout, err = tipseg_main("predict", path, folder, "--out", tmp_path / "p1")
    assert code == 0, err
    assert "wrote 3 frames" in stdout and "1 frame(s) skipped" in stdout and "zz_broken.png: unreadable" in err

    video = tmp_path / "clip.mp4"
    w = imageio_ffmpeg.write_frames(str(video), (320, 240), fps=1, macro_block_size=8, ffmpeg_log_level="error")
    w.send(None)
    for rec in proc.frames:
        w.send(np.ascontiguousarray(cv2.imread(str(rec.left))[..., ::-1]).tobytes())
    w.close()
    (tmp_path / "ts.txt").write_text("\n".join(str(r.timestamp_s) for r in proc.frames) + "\n")
    code, stdout, err = tipseg_main("predict", path, video, "--out", tmp_path / "p2", "--kinematics",
                                    folder / "kinematics.csv", "--camera", folder / "camera.yaml",
                                    "--timestamps", tmp_path / "ts.txt")
    assert code == 0, err
    assert "wrote 3 frames" in stdout and (tmp_path / "p2" / "overlay.mp4").is_file()
    code, _, err = tipseg_main("predict", path, video, "--out", tmp_path / "p3")
    assert code == 2 and "needs --kinematics" in err
    # a frame of another size than camera.yaml: one line, exit 2, what was written stays
    small = tmp_path / "small"
    shutil.copytree(folder, small)
    (small / "zz_broken.png").unlink()
    first = max(small.glob("*.png"))
    cv2.imwrite(str(first), cv2.resize(cv2.imread(str(first)), (160, 120)))
    code, _, err = tipseg_main("predict", path, small, "--out", tmp_path / "p4")
    assert code == 2 and "the frame is 160x120 but the camera is 320x240" in err
    assert len(list((tmp_path / "p4" / "labels").glob("*.png"))) == 2


def _rendered_tip_columns(kinematics_csv, proc, instruments) -> np.ndarray:
    """Mean column of the rendered tip pixels of each frame of ``proc``, with the kinematics of ``kinematics_csv``."""
    from tipseg.data import read_kinematics
    from tipseg.render import KinematicsRenderer

    table, renderer = read_kinematics(kinematics_csv), KinematicsRenderer()
    cols = []
    for i in range(len(proc.frames)):
        labels = renderer.render_frame(proc.camera_left, table.match(proc.record(i).timestamp_s), instruments).labels
        cols.append(np.argwhere(labels == 3)[:, 1].mean())
    return np.asarray(cols)


def test_the_closed_loop_through_evaluate_and_predict(ckpt, tiny_dataset, tmp_path, tipseg_main, network_sees_r_shifted):
    """--correct-kinematics: the loop moves the kinematics towards what the network sees, its figures and the
    robot team's outputs are written (issue 10). The network is a stand-in that sees the instruments 15 frame
    pixels right of R (a briefly trained one sees next to nothing, and the loop rightly leaves such kinematics
    alone): the corrected kinematics must render the tip at least 5 pixels further right, in evaluate and in
    predict."""
    from tipseg.instruments import load_instrument

    path, procs = ckpt
    ds = read_dataset(tiny_dataset)
    proc = ds.procedures[procs[1]]
    instruments = {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}
    logged = _rendered_tip_columns(proc.folder / "kinematics.csv", proc, instruments)
    out = tmp_path / "ev"
    code, stdout, err = tipseg_main("evaluate", path, tiny_dataset, "-p", procs[1], "--test-time", "none",
                                    "--correct-kinematics", "--out", out, "--json")
    assert code == 0, err
    s = json.loads(stdout)["modes"]["none"]
    c = s["correction"]
    assert c["frames"] == s["images"] and 0.0 <= c["render_tip_iou_after"] <= 1.0 and "tip_dice" in s["open_loop"]
    rows = list(csv_rows(out / "per_image_tt-none.csv"))
    assert {"render_tip_iou_before", "render_tip_iou_after", "correction_ms"} <= set(rows[0])
    kin = (out / "correction-none" / "corrected_kinematics.csv").read_text().splitlines()
    assert kin[0].startswith("timestamp_s,arm,instrument_type,part,x,y,z,qx,qy,qz,qw")
    assert len((out / "correction-none" / "hand_eye.csv").read_text().splitlines()) == 1 + s["images"]
    assert (out / "correction-none" / "hand_eye.png").stat().st_size > 1000
    moved = _rendered_tip_columns(out / "correction-none" / "corrected_kinematics.csv", proc, instruments) - logged
    assert moved.mean() > 5.0, moved
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", tmp_path / "pred",
                               "--correct-kinematics")
    assert code == 0, err
    lines = [json.loads(x) for x in (tmp_path / "pred" / "predictions.jsonl").read_text().splitlines()]
    assert all("correction" in x["latency_ms"] for x in lines)
    moved = _rendered_tip_columns(tmp_path / "pred" / "corrected_kinematics.csv", proc, instruments) - logged
    assert moved.mean() > 5.0, moved


def test_the_closed_loop_refuses_an_image_only_checkpoint(tiny_dataset, tmp_path, tipseg_main):
    from tipseg.config import train_config
    from tipseg.engine.train import train

    procs = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"]
    res = train(tiny_dataset, procs[:1], tmp_path / "run", train_config("tiny", method="unet", epochs=1), "tiny",
                progress=False, limit_train_batches=1)
    code, _, err = tipseg_main("evaluate", res.best, tiny_dataset, "-p", procs[1], "--correct-kinematics")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "needs a kinematics method" in lines[0], err


def csv_rows(path):
    import csv

    with open(path) as fh:
        yield from csv.DictReader(fh)


# ---------------------------------------------------------------------------------------------------
# issue 17: a predict folder knows its checkpoint; an interrupted run resumes
# ---------------------------------------------------------------------------------------------------
def _other_checkpoint(path, to):
    """The same network with one weight changed: another checkpoint file."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    name = next(k for k, v in ck["state_dict"].items() if v.is_floating_point())
    ck["state_dict"][name] = ck["state_dict"][name] + 0.01
    torch.save(ck, to)
    return to


def test_predict_into_a_folder_of_another_checkpoint_is_refused_unless_overwrite(ckpt, tiny_dataset, tmp_path,
                                                                                  tipseg_main):
    path, procs = ckpt
    out = tmp_path / "pred"
    args = (tiny_dataset, "-p", procs[1], "--out", out)
    code, _, err = tipseg_main("predict", path, *args)
    assert code == 0, err
    record = json.loads((out / "predict.json").read_text())
    assert record["checkpoint"] == str(path.resolve()) and len(record["checkpoint_sha256"]) == 64
    before = {p.name: p.read_bytes() for p in (out / "labels").iterdir()}
    other = _other_checkpoint(path, tmp_path / "other.ckpt")
    code, _, err = tipseg_main("predict", other, *args)
    assert code == 2 and f"{out}: was made by another run (checkpoint {path.resolve()}" in err
    assert "pass --overwrite" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in (out / "labels").iterdir()} == before  # untouched
    (out / "notes.txt").write_text("the user's own file")
    code, stdout, err = tipseg_main("predict", other, *args, "--overwrite")
    assert code == 0 and "wrote 3 frames" in stdout and "(0 already there)" in stdout, err
    assert json.loads((out / "predict.json").read_text())["checkpoint"] == str(other.resolve())
    assert len((out / "predictions.jsonl").read_text().splitlines()) == 3 and (out / "notes.txt").is_file()
    code, stdout, _ = tipseg_main("predict", other, *args)  # the same checkpoint again: resumes
    assert code == 0 and "wrote 0 frames" in stdout and "(3 already there)" in stdout
    # predictions of an older tipseg (no predict.json): their checkpoint is unknown, refused
    (out / "predict.json").unlink()
    code, _, err = tipseg_main("predict", other, *args)
    assert code == 2 and "without a readable predict.json" in err


def test_predict_killed_midway_resumes_and_drops_a_torn_last_line(ckpt, tiny_dataset, tmp_path, tipseg_main,
                                                                 monkeypatch):
    from tipseg.inference.predict import open_source, predict_source

    path, procs = ckpt
    out = tmp_path / "pred"
    calls = []
    real = Segmenter.predict

    def killed_on_the_second_frame(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)
    monkeypatch.setattr(Segmenter, "predict", killed_on_the_second_frame)
    with pytest.raises(KeyboardInterrupt):
        predict_source(path, open_source(tiny_dataset, procs[1]), out, progress=False)
    monkeypatch.undo()
    jsonl = out / "predictions.jsonl"
    assert len(jsonl.read_text().splitlines()) == 1 and len(list((out / "labels").glob("*.png"))) == 1
    with jsonl.open("a") as f:
        f.write('{"frame": "000002", "timestamp_s": 0.1, "ar')  # a kill mid-line
    first = (out / "labels").iterdir().__next__()
    first_bytes = first.read_bytes()
    code, stdout, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out)
    assert code == 0, err
    assert "wrote 2 frames" in stdout and "(1 already there)" in stdout
    assert "dropped a torn last line" in err
    lines = [json.loads(x) for x in jsonl.read_text().splitlines()]  # every line whole again
    assert len(lines) == 3 and len({r["frame"] for r in lines}) == 3
    assert first.read_bytes() == first_bytes and not list(out.rglob(".*tmp*"))


def test_predict_into_a_folder_of_another_input_is_refused_unless_overwrite(ckpt, tiny_dataset, tmp_path,
                                                                             tipseg_main):
    """The same procedure name in another dataset, or a folder whose images changed, is another input: a
    rerun into the same --out must not resume and keep the first input's frames (issue 17)."""
    import shutil

    path, procs = ckpt
    out = tmp_path / "pred"
    code, _, err = tipseg_main("predict", path, tiny_dataset, "-p", procs[1], "--out", out)
    assert code == 0, err
    ident = json.loads((out / "predict.json").read_text())["source_identity"]
    assert ident["path"] == str(tiny_dataset.resolve()) and ident["procedure"] == procs[1]
    assert len(ident["frames_csv_sha256"]) == 64 and len(ident["kinematics_csv_sha256"]) == 64
    before = {p.name: p.read_bytes() for p in (out / "labels").iterdir()}
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other)
    code, _, err = tipseg_main("predict", path, other, "-p", procs[1], "--out", out)
    assert code == 2 and f"{out}: was made by another run (source procedure {tiny_dataset.resolve()} -p" in err, err
    assert f"-> procedure {other.resolve()} -p {procs[1]}" in err and "pass --overwrite" in err
    assert {p.name: p.read_bytes() for p in (out / "labels").iterdir()} == before  # untouched
    code, stdout, err = tipseg_main("predict", path, other, "-p", procs[1], "--out", out, "--overwrite")
    assert code == 0 and "(0 already there)" in stdout, err
    # a folder of images whose files changed since the first run: refused too
    proc = read_dataset(tiny_dataset).procedures[procs[1]]
    folder = tmp_path / "live"
    folder.mkdir()
    shutil.copy(proc.folder / "camera.yaml", folder)
    shutil.copy(proc.folder / "kinematics.csv", folder)
    (folder / "timestamps.csv").write_text("file,timestamp_s\n" + "".join(
        f"{r.left.name},{r.timestamp_s}\n" for r in proc.frames))
    for rec in proc.frames:
        shutil.copy(rec.left, folder / rec.left.name)
    code, _, err = tipseg_main("predict", path, folder, "--out", tmp_path / "p1")
    assert code == 0, err
    first = min(folder.glob("*.png"))
    cv2.imwrite(str(first), 255 - cv2.imread(str(first)))  # another frame under the same name
    code, _, err = tipseg_main("predict", path, folder, "--out", tmp_path / "p1")
    assert code == 2 and "was made by another run (source folder" in err, err


def test_an_image_only_checkpoint_predicts_a_bare_folder_of_images_and_a_kinematics_one_says_what_to_add(
        ckpt, tiny_dataset, tmp_path, tipseg_main):
    """A folder of images alone (no kinematics.csv, camera.yaml or timestamps): an image-only method segments
    it; VKGL is refused with one line that names the files it needs."""
    import shutil

    from tipseg.config import train_config
    from tipseg.engine.train import train

    procs = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"]
    proc = read_dataset(tiny_dataset).procedures[procs[0]]
    folder = tmp_path / "bare"
    folder.mkdir()
    for rec in proc.frames[:3]:
        shutil.copy(rec.left, folder / rec.left.name)
    res = train(tiny_dataset, procs[:1], tmp_path / "run", train_config("tiny", method="unet", epochs=1), "tiny",
                progress=False, limit_train_batches=1)
    code, _, err = tipseg_main("predict", res.best, folder, "--out", tmp_path / "p")
    assert code == 0, err
    labels = sorted((tmp_path / "p" / "labels").glob("*.png"))
    assert len(labels) == 3
    assert cv2.imread(str(labels[0]), cv2.IMREAD_UNCHANGED).shape == cv2.imread(str(proc.frames[0].left)).shape[:2]
    code, _, err = tipseg_main("predict", ckpt[0], folder, "--out", tmp_path / "q")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "kinematics.csv and camera.yaml" in lines[0], err
