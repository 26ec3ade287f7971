"""`tipseg bench calibrate` (issue 21) on the tiny synthetic data: the estimated hand-eye against the generator's
truth, the held-out comparison with the per-frame correction, one JSON object, the --out contract."""

from __future__ import annotations

import json


def test_bench_calibrate_on_tiny(tiny_dataset, tmp_path, tipseg_main):
    out = tmp_path / "b.json"
    code, stdout, err = tipseg_main("bench", "calibrate", tiny_dataset, "--frames", "2", "--calibrate-on", "2",
                                    "--json", "--out", out, "--drift")
    assert code == 0, err
    res = json.loads(stdout)  # one JSON object on stdout, nothing else
    assert res == json.loads(out.read_text()) and res["benchmark"] == "calibrate"
    assert res["generator_version"] is not None and res["dataset_fingerprint"]
    for name, p in res["per_procedure"].items():
        assert p["truth_tip_iou"] > 0.7, name  # the replay is the generator that drew these frames
        two = p["from_labels"]["2"]
        assert two["frames_used"] == 2 and two["tip_error_frames"] == 3, two
        # from two frames: the tips (camera frame) within half the logged error, the hand-eye translation nearer
        # the truth than the log (measured: 3.7 -> 0.9 and 6.2 -> 0.7 mm; 0.6-1.3 mm left of 2.7-5.0; the
        # rotation is poorly told from the arms' own motion on so few frames, docs/correction.md)
        assert two["tip_error_mm_median"] < 0.5 * p["tip_error_mm_logged_median"], (name, two)
        assert two["vs_window_truth_mm"] < 0.6 * p["drawn_hand_eye"]["mm"], (name, two, p["drawn_hand_eye"])
        # the hand-eye scored both ways: against the frames' mean exact correction and each frame's at its time;
        # with --drift the drift term is fitted and reported over the window
        assert two["vs_frame_truth_mm"] is not None and two["vs_frame_truth_deg"] is not None, two
        assert set(two["drift_over_window"]) == {"mm", "deg"}, two
        # the best a constant / a linear hand-eye could do on those frames: a line through two frames is exact
        assert two["frame_truth_floor"]["linear"]["mm"] < 1e-3 <= two["frame_truth_floor"]["constant"]["mm"], two
        h = p["held_out"]
        assert set(h["hand_eye_vs_frame_truth"]) == {"as_applied", "mid_window", "extrapolated"}, h
        assert set(h["calibration_extrapolated"]) == {"tip_iou", "tip_offset_px_median"}, h
        assert h["frames"] == 1 and h["calibration"]["tip_iou"] > h["logged"]["tip_iou"], (name, h)
        assert h["tip_error_mm_median"]["calibration"] < 0.5 * h["tip_error_mm_median"]["logged"], (name, h)
        assert set(h) >= {"per_frame_correction", "calibration_then_per_frame"}
        assert set(p["observability"]) == {"1", "2"}
    assert set(res["summary"]["from_labels"]) == {"2"} and res["drift"]["beyond"] == "clamp"
    assert res["summary"]["from_labels"]["2"]["vs_frame_truth_mm_median"] is not None
    code, _, err = tipseg_main("bench", "calibrate", tiny_dataset, "--frames", "2", "--out", out)
    assert code == 2 and "exists" in err and len(err.strip().splitlines()) == 1, err
