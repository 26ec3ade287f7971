from tipseg.data import read_dataset
from tipseg.demo import DEMO_TEST_PROCEDURE, run_demo


def test_demo_runs_the_pipeline_end_to_end(tmp_path):
    res = run_demo(tmp_path / "demo", frames=2, epochs=1, preset="tiny", max_batches=1)
    ds = read_dataset(res.dataset)
    assert len(ds.procedures) == 5 and res.frames == 10
    assert res.sheet.stat().st_size > 10_000
    assert set(res.scores) == {"vkgl", "unet"}
    text = res.report.read_text()
    assert DEMO_TEST_PROCEDURE in text and "| vkgl |" in text and "qualitative.png" in text
    assert (res.report.parent / "cv" / "qualitative.png").is_file()
    tables = text.split("tables in `cv/` (")[1].split(")")[0].split(", ")
    assert len(tables) == len(set(tables)) and "table1.md" in tables  # each table once, by its path under cv/
    assert any("5 procedures" in line for line in res.summary)
