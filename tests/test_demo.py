from tipseg.data import read_dataset
from tipseg.demo import run_demo


def test_demo_runs_the_pipeline_end_to_end(tmp_path):
    res = run_demo(tmp_path / "demo", frames=1)
    ds = read_dataset(res.dataset)
    assert len(ds.procedures) == 5 and res.frames == 5
    for name in ds.procedures:
        assert len(list((res.renders / name).glob("*_preview.png"))) == 1
    assert res.sheet.stat().st_size > 10_000
    assert any("5 procedures" in line for line in res.summary)
