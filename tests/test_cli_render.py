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
