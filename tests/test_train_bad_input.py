"""The error contract of train / evaluate / cv through the entry point: one readable line, exit 2."""

from __future__ import annotations

import shutil

import pytest
import torch
import yaml

FAST = ("--preset", "tiny", "--epochs", "1", "--max-batches", "1")


class Payload:  # pickled as code: a weights_only load must refuse it
    def __reduce__(self):
        return (print, ("this ran",))


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    from tipseg.config import train_config
    from tipseg.engine.train import train

    procs = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"]
    res = train(tiny_dataset, procs[:1], tmp_path_factory.mktemp("run") / "run", train_config("tiny", epochs=1),
                "tiny", progress=False, limit_train_batches=1)
    return res, procs


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = [x for x in err.strip().splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


def test_cv_with_a_single_procedure(tiny_dataset, tmp_path, tipseg_main):
    root = tmp_path / "one"
    shutil.copytree(tiny_dataset, root)
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    meta["procedures"] = meta["procedures"][:1]
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta))
    _one_line_error(*tipseg_main("cv", root, "--methods", "unet", "--out", tmp_path / "o", *FAST)[::2],
                    "at least 2 procedures")


def test_unknown_method_or_procedure(tiny_dataset, tmp_path, tipseg_main):
    _one_line_error(*tipseg_main("cv", tiny_dataset, "--methods", "segformer", "--out", tmp_path / "o", *FAST)[::2],
                    "unknown method 'segformer'", "vkgl")
    _one_line_error(*tipseg_main("cv", tiny_dataset, "--methods", "unet[vis]", "--out", tmp_path / "o", *FAST)[::2],
                    "only vkgl has variants")
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", "appendectomy", "--out", tmp_path / "t", *FAST)[::2],
                    "no procedure 'appendectomy'")
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", "cadaver_tme", "--method", "mask-rcnn",
                                 "--out", tmp_path / "t", *FAST)[::2], "unknown method")
    _one_line_error(*tipseg_main("cv", tiny_dataset, "--methods", "unet", "--fold", "nope", "--out", tmp_path / "o",
                                 *FAST)[::2], "no procedure 'nope'")


def test_train_into_an_existing_run_or_a_file(trained, tiny_dataset, tmp_path, tipseg_main):
    res, procs = trained
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", procs[0], "--out", res.out, *FAST)[::2],
                    "already holds a training run", "--resume")
    f = tmp_path / "afile"
    f.write_text("x")
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", procs[0], "--out", f, *FAST)[::2], "is a file")
    # resuming with another config is refused, not mixed
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", procs[0], "--out", res.out, "--resume",
                                 "--method", "unet", *FAST)[::2], "cannot resume", "method")


def test_checkpoint_files_that_are_not_ours(trained, tiny_dataset, tmp_path, tipseg_main):
    res, procs = trained
    ev = ("evaluate",)
    _one_line_error(*tipseg_main(*ev, tmp_path / "missing.ckpt", tiny_dataset, "-p", procs[1])[::2], "not found")
    _one_line_error(*tipseg_main(*ev, tmp_path, tiny_dataset, "-p", procs[1])[::2], "is a folder")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"\x00not a checkpoint at all")
    _one_line_error(*tipseg_main(*ev, junk, tiny_dataset, "-p", procs[1])[::2], "not a readable tipseg checkpoint")
    trunc = tmp_path / "trunc.ckpt"
    trunc.write_bytes(res.best.read_bytes()[:5000])
    _one_line_error(*tipseg_main(*ev, trunc, tiny_dataset, "-p", procs[1])[::2], "not a readable tipseg checkpoint")
    code_ckpt = tmp_path / "code.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": Payload()}, code_ckpt)
    code, out, err = tipseg_main(*ev, code_ckpt, tiny_dataset, "-p", procs[1])
    _one_line_error(code, err, "refused", "pickled")
    assert "this ran" not in out + err
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(2)}, "epoch": 3}, foreign)
    _one_line_error(*tipseg_main(*ev, foreign, tiny_dataset, "-p", procs[1])[::2], "not a tipseg checkpoint")
    _one_line_error(*tipseg_main(*ev, res.best, tiny_dataset, "-p", "nope")[::2], "no procedure 'nope'")
    _one_line_error(*tipseg_main(*ev, res.best, tiny_dataset, "-p", procs[1], "--test-time", "magic")[::2],
                    "unknown --test-time")


def test_every_new_verb_has_help_with_an_example(tipseg_main):
    for verb in ("train", "evaluate", "cv"):
        code, out, _ = tipseg_main(verb, "--help")
        assert code == 0 and "Example: tipseg " + verb in out


def test_backbone_options_train_from_a_local_file_and_refuse_bad_values(tiny_dataset, tmp_path, tipseg_main):
    """--backbone / --backbone-weights: a pretrained start that the checkpoint no longer needs; bad values one line."""
    import timm

    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint

    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    weights = tmp_path / "lite0.pth"
    torch.save(timm.create_model("efficientnet_lite0", pretrained=False).state_dict(), weights)
    run = tmp_path / "run"
    code, _, err = tipseg_main("train", tiny_dataset, "-p", proc, "--out", run, "--method", "unet",
                                 "--backbone", "efficientnet_lite0", "--backbone-weights", weights, *FAST,
                                 "--workers", "0")
    assert code == 0, err
    weights.unlink()  # the checkpoint carries every weight: building it must not read the file again
    ckpt = load_checkpoint(run / "checkpoints" / "last.ckpt")
    assert ckpt.config.model.backbone == "efficientnet_lite0" and ckpt.config.model.backbone_weights == str(weights)
    assert build_from_checkpoint(ckpt).net.encoder.model.conv_stem.weight.shape == (32, 3, 3, 3)
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", proc, "--out", tmp_path / "r2", "--backbone",
                                 "mobilenet", *FAST)[::2], "backbone")
    _one_line_error(*tipseg_main("train", tiny_dataset, "-p", proc, "--out", tmp_path / "r3", "--method", "unet",
                                 "--backbone-weights", tmp_path / "none.pt", *FAST)[::2],
                    "backbone weights file not found", "none.pt")
    _one_line_error(*tipseg_main("cv", tiny_dataset, "--methods", "unet", "--out", tmp_path / "o", "--backbone",
                                 "vgg16", *FAST)[::2], "backbone")
    for verb, method in (("train", ("-p", proc, "--method", "swin")),
                         ("cv", ("--fold", proc, "--methods", "unet", "--methods", "swin"))):
        _one_line_error(*tipseg_main(verb, tiny_dataset, *method, "--out", tmp_path / f"s-{verb}",
                                     "--backbone-weights", "imagenet", *FAST)[::2],
                        "swin has its own transformer encoder")


def test_the_cpu_preset_starts_from_imagenet_and_weights_follow_their_encoder():
    """Decision rule 4: the cpu preset's encoder is EfficientNet-Lite0 from ImageNet; another --backbone without
    --backbone-weights trains from scratch (the weights belong to their encoder); 'none' means from scratch."""
    from tipseg.config import train_config

    assert (train_config("cpu").model.backbone, train_config("cpu").model.backbone_weights) == (
        "efficientnet_lite0", "imagenet")
    assert train_config("cpu", backbone="resnet18").model.backbone_weights is None
    assert train_config("cpu", backbone="efficientnet_lite0").model.backbone_weights == "imagenet"
    assert train_config("cpu", backbone_weights="none").model.backbone_weights is None
    assert train_config("tiny").model.backbone_weights is None  # tests stay small and from scratch
