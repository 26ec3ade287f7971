import json

import cv2
import numpy as np
from typer.testing import CliRunner

from tipseg.cli import app
from tipseg.data.example import write_example_dataset

runner = CliRunner()


def test_render_writes_a_mask_and_preview_per_frame(tmp_path):
    root = write_example_dataset(tmp_path / "ds", n_frames=3)
    out = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(root), "--procedure", "cadaver_tme", "--out", str(out)])
    assert result.exit_code == 0, result.output
    masks = sorted((out / "cadaver_tme").glob("*[0-9].png"))
    previews = sorted((out / "cadaver_tme").glob("*_preview.png"))
    assert len(masks) == 3 and len(previews) == 3
    assert not (out / "porcine_distal_gastrectomy").exists()
    labels = cv2.imread(str(masks[0]), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint8 and labels.max() <= 3 and (labels > 0).any()


def test_render_unknown_procedure_is_one_line_error(tmp_path):
    root = write_example_dataset(tmp_path / "ds", n_frames=2)
    result = runner.invoke(app, ["render", str(root), "--procedure", "nope", "--out", str(tmp_path / "o")])
    assert result.exit_code != 0
    assert "no procedure 'nope'" in str(result.exception) or "no procedure 'nope'" in result.output


def test_bench_render_json_has_the_figures():
    result = runner.invoke(app, ["bench", "render", "--json", "--runs", "5", "--width", "320", "--height", "240"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout.strip().splitlines()[-1])
    for key in ("fps", "fps_full", "speedup", "tip_iou_vs_full", "width", "height"):
        assert key in data
    assert data["exact_culling"] is True and data["width"] == 320
    assert data["speedup"] == round(data["fps"] / data["fps_full"], 2)
    assert data["provenance"]["config"]["fast"]["decimation"] == 10.0


def test_a_failed_write_of_a_render_is_one_line_naming_the_file_and_leaves_no_temporary(tmp_path, tipseg_main,
                                                                                        monkeypatch):
    """A full disk while a render is written: exit 2, the file named, no temporary file left (issue 17)."""
    import errno
    import os

    root = write_example_dataset(tmp_path / "ds", n_frames=2)
    out = tmp_path / "renders"
    real = os.replace

    def disk_full(src, dst, *a, **k):
        if str(dst).endswith(".png"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "replace", disk_full)
    code, _, err = tipseg_main("render", root, "--procedure", "cadaver_tme", "--out", out)
    monkeypatch.undo()
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert str(out / "cadaver_tme") in lines[0] and ".png: cannot write (No space left on device)" in lines[0]
    assert not list(out.rglob(".*tmp*"))
