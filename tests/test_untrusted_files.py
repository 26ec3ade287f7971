"""Untrusted files never run code: a checkpoint carrying a pickled object and YAML files with python
tags are refused with one line, and the code they carry (it would create a file) never runs."""

from __future__ import annotations

import shutil

import pytest
import torch


class WritesAFile:
    """Pickled as a call of ``open(path, "w")``: unpickling it would create ``path``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _one_line(code, err, *needles):
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize("where", ["hyper_parameters", "state_dict", "top"])
def test_a_checkpoint_with_a_pickled_object_is_refused_and_never_runs(tiny_dataset, tmp_path, tipseg_main, where):
    marker = tmp_path / "ran.txt"
    payload = WritesAFile(marker)
    ckpt = tmp_path / "evil.ckpt"
    body = {"state_dict": {"net.w": torch.zeros(1)}, "hyper_parameters": {"tipseg": "tipseg-checkpoint-1"}}
    if where == "top":
        body = payload
    else:
        body[where] = payload
    torch.save(body, ckpt)
    code, _, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", "cadaver_tme")
    _one_line(code, err, "refused", "pickled")
    assert not marker.exists(), "unpickling ran the payload"
    code, _, err = tipseg_main("predict", ckpt, tiny_dataset, "-p", "cadaver_tme", "--out", tmp_path / "pred")
    _one_line(code, err, "refused")
    assert not marker.exists()


def _tagged(marker) -> str:
    return f"!!python/object/apply:builtins.open [{str(marker)!r}, 'w']\n"


def test_yaml_with_a_python_tag_is_refused_and_never_runs(tiny_dataset, tmp_path, tipseg_main):
    marker = tmp_path / "ran.txt"
    # a TrainConfig file
    cfg = tmp_path / "train.yaml"
    cfg.write_text("seed: " + _tagged(marker))
    code, _, err = tipseg_main("train", tiny_dataset, "-p", "cadaver_tme", "--out", tmp_path / "run",
                               "--config", cfg)
    _one_line(code, err, "train.yaml")
    # a dataset.yaml and a camera.yaml
    for name in ("dataset.yaml", "cadaver_tme/camera.yaml"):
        root = tmp_path / f"ds-{name.replace('/', '-')}"
        shutil.copytree(tiny_dataset, root)
        (root / name).write_text("name: " + _tagged(marker))
        code, _, err = tipseg_main("validate", root)
        assert code == 2, err
        assert "Traceback" not in err
        assert name.split("/")[-1] in err
    # a procedure profile for the generator
    prof = tmp_path / "profile.yaml"
    prof.write_text("name: " + _tagged(marker))
    code, _, err = tipseg_main("synth", tmp_path / "syn", "--preset", "tiny", "--profile", prof)
    _one_line(code, err, "profile.yaml")
    assert not marker.exists(), "a YAML tag ran code"


def test_the_payloads_are_live(tmp_path):
    """Positive control: the same payloads do run under unsafe loaders, so the refusals above can fail."""
    import yaml

    marker = tmp_path / "ran-pickle.txt"
    torch.save({"hyper_parameters": WritesAFile(marker)}, tmp_path / "evil.ckpt")
    torch.load(tmp_path / "evil.ckpt", weights_only=False)
    assert marker.exists()
    marker = tmp_path / "ran-yaml.txt"
    yaml.unsafe_load("name: " + _tagged(marker))
    assert marker.exists()
