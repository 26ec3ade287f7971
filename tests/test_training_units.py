"""The pieces under training: metrics and the empty-mask convention, letterbox, joint augmentation, splits,
the render cache and its invalidation, the paper's loss options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tipseg.config import AugmentConfig, RenderConfig, override_train_config, train_config
from tipseg.data import read_dataset
from tipseg.data.augment import JointAugment
from tipseg.data.letterbox import Letterbox
from tipseg.data.render_cache import RenderCache
from tipseg.data.splits import lopo_folds, train_val_split
from tipseg.engine.metrics import image_scores, summarise
from tipseg.errors import TipsegError
from tipseg.losses import VKGLLoss, node_contrastive_loss
from tipseg.models import build_model
from tipseg.overlap import dice_iou


def test_dice_and_iou_by_hand_and_the_empty_convention():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    assert dice_iou(a, b) == (1.0, 1.0, True)  # both empty: a correct "no tip" scores 1
    a[0, :2] = True
    assert dice_iou(a, b) == (0.0, 0.0, False)  # only one empty scores 0
    b[0, 1:3] = True  # |A| = 2, |B| = 2, overlap 1
    d, i, _ = dice_iou(a, b)
    assert d == pytest.approx(0.5) and i == pytest.approx(1 / 3)


def test_the_validation_tip_dice_is_the_per_image_tip_dice():
    """batch_tip_dice (torch, a batch at once) scores each image as dice_iou does, empty tips included."""
    from tipseg.engine.module import batch_tip_dice

    g = torch.Generator().manual_seed(0)
    logits, target = torch.randn(4, 4, 9, 11, generator=g), torch.randint(0, 4, (4, 9, 11), generator=g)
    logits[0, 3], logits[1, 3] = -10.0, -10.0  # images 0 and 1 predict no tip ...
    target[0][target[0] == 3] = 0  # ... and image 0 has none either: it scores 1
    pred = logits.argmax(1).numpy()
    expected = [dice_iou(pred[k] == 3, target[k].numpy() == 3)[0] for k in range(4)]
    assert batch_tip_dice(logits, target).tolist() == pytest.approx(expected, abs=1e-7)
    assert expected[0] == 1.0 and expected[1] == 0.0


def test_presets_and_yaml_configs_take_overrides_by_one_rule():
    """Model fields go to the model, the others to the TrainConfig, None changes nothing, a bad value names where."""
    cfg = train_config("tiny", epochs=3, seed=2, variant="vis", num_workers=None)
    assert (cfg.model.epochs, cfg.seed, cfg.model.variant) == (3, 2, "vis")
    assert cfg.num_workers == train_config("tiny").num_workers
    again = override_train_config(cfg.model_dump(), "run.yaml", epochs=5, lr=0.01, batch_size=None, seed=None)
    assert (again.model.epochs, again.lr, again.model.variant, again.seed) == (5, 0.01, "vis", 2)
    assert again.model.batch_size == cfg.model.batch_size
    with pytest.raises(TipsegError, match="run.yaml"):
        override_train_config(cfg.model_dump(), "run.yaml", epochs=0)


def test_image_scores_cover_every_part_and_the_instrument():
    label = np.zeros((8, 8), np.uint8)
    label[0:2] = 3
    label[2:4] = 1
    pred = label.copy()
    pred[2:4] = 2  # base predicted as wrist: instrument still perfect
    s = image_scores(pred, label)
    assert s["tip_dice"] == 1.0 and s["base_dice"] == 0.0 and s["wrist_dice"] == 0.0
    assert s["instrument_dice"] == 1.0 and not s["tip_empty"]
    summary = summarise([s, image_scores(np.zeros_like(label), np.zeros_like(label))])
    assert summary["images"] == 2 and summary["tip_empty_share"] == 0.5
    with pytest.raises(ValueError, match="size"):
        image_scores(pred[:4], label)


def test_letterbox_keeps_the_aspect_ratio_and_maps_logits_back():
    lb = Letterbox.fit((480, 640), (128, 160))
    assert lb.inner_hw == (120, 160)  # 640x480 -> 160x120, 8 rows of padding
    img = np.full((480, 640, 3), 200, np.uint8)
    boxed = lb.image(img)
    assert boxed.shape == (128, 160, 3) and boxed[:120].min() == 200 and boxed[120:].max() == 0
    labels = np.zeros((480, 640), np.uint8)
    labels[:, 320:] = 3
    small = lb.labels(labels)
    logits = torch.nn.functional.one_hot(torch.from_numpy(small.astype(np.int64)), 4).permute(2, 0, 1)[None].float()
    back = lb.logits_back(logits).argmax(1)[0].numpy()
    assert back.shape == (480, 640)
    assert (back == labels).mean() > 0.99  # the padding rows never reach the label-size prediction


def test_geometric_augmentation_moves_image_label_and_render_together_and_colour_touches_the_image_only():
    torch.manual_seed(0)
    aug = JointAugment(AugmentConfig(hflip=1.0, rotate_deg=20, brightness=0.5))
    label = torch.zeros(64, 80, dtype=torch.int64)
    label[10:30, 5:40] = 3
    render = label.clone()  # R equal to the label before: the same transform must keep them equal
    image = torch.zeros(3, 64, 80, dtype=torch.uint8)
    image[:, label == 3] = 255
    img2, lab2, ren2 = aug(image, label, render)
    assert torch.equal(lab2, ren2) and not torch.equal(lab2, label)
    assert set(lab2.unique().tolist()) <= {0, 3}  # nearest neighbour: no invented label values
    assert ((img2.float().mean(0) > 0) == (lab2 == 3)).float().mean() > 0.95
    off = JointAugment(AugmentConfig(enabled=False))
    assert all(torch.equal(a, b) for a, b in zip(off(image, label, render), (image, label, render)))


def test_lopo_folds_and_the_validation_split(tiny_dataset):
    ds = read_dataset(tiny_dataset)
    folds = lopo_folds(ds)
    assert [f.test for f in folds] == list(ds.procedures)
    assert all(f.test not in f.train for f in folds)
    train, val = train_val_split(ds, folds[0].train, 0.34)
    assert len(val) == 1 and val[0][1] == 2  # the last frame in time
    assert not set(train) & set(val)


def test_render_cache_is_reused_and_invalidated_by_render_settings_or_kinematics(tiny_dataset, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root, ignore=shutil.ignore_patterns(".tipseg-cache"))  # other tests' renders
    ds = read_dataset(root)
    proc = next(iter(ds.procedures))
    cache = RenderCache(ds, RenderConfig())
    assert cache.fill([(proc, 0), (proc, 1)], progress=False) == 2
    assert cache.fill([(proc, 0), (proc, 1)], progress=False) == 0  # cached on disk
    r = cache.labels(proc, 0)
    assert r.dtype == np.uint8 and r.shape == (240, 320) and r.max() > 0
    other = RenderCache(ds, RenderConfig(scale=1))
    assert other.folder(proc) != cache.folder(proc)
    kin = root / proc / "kinematics.csv"
    lines = kin.read_text().splitlines()
    lines[1] = lines[1].replace(lines[1].split(",")[4], str(float(lines[1].split(",")[4]) + 1e-3), 1)
    kin.write_text("\n".join(lines) + "\n")
    assert RenderCache(read_dataset(root), RenderConfig()).folder(proc) != cache.folder(proc)


def test_lopo_needs_two_procedures(tiny_dataset, tmp_path):
    import shutil

    import yaml

    root = tmp_path / "one"
    shutil.copytree(tiny_dataset, root)
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    meta["procedures"] = meta["procedures"][:1]
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(TipsegError, match="at least 2 procedures"):
        lopo_folds(read_dataset(root))


def test_deep_supervision_follows_the_paper_by_default():
    cfg = train_config("tiny").model
    model = build_model(cfg).eval()
    x, r = torch.randn(2, 3, 64, 64), torch.randint(0, 4, (2, 64, 64))
    out = model(x, r)
    target = torch.randint(0, 4, (2, 64, 64))
    paper = VKGLLoss(cfg)(out, target, r)
    both = VKGLLoss(cfg.model_copy(update={"ds_kinematics": True}))(out, target, r)
    only_img = VKGLLoss(cfg).deep_supervision(out.ds_img, target)
    assert paper.ds.item() == pytest.approx(only_img.item())  # L_ds(F_I, y): the image graph's heads only
    assert both.ds.item() > paper.ds.item()


def test_batch_negatives_reject_fixed_per_partition_slots():
    slots = torch.randn(1, 3, 8).repeat(4, 1, 1)  # the same node states for every image
    within = node_contrastive_loss(slots, slots.clone(), 0.1, normalize=True)
    across = node_contrastive_loss(slots, slots.clone(), 0.1, normalize=True, batch_negatives=True)
    assert within.item() < 0.01  # equation 3 is met by slots that ignore the image ...
    assert across.item() > 1.0  # ... the batch's other samples as negatives are not (log 4 = 1.39)


def test_a_fold_is_claimed_by_one_process_and_a_dead_ones_lock_is_taken_over(tmp_path):
    import os
    import subprocess

    from tipseg.engine.cv_runs import claim_fold as _claim
    from tipseg.engine.cv_runs import release_fold as _release

    fdir = tmp_path / "fold"  # _claim: None when taken, else who holds it (tipseg.lockfile)
    assert _claim(fdir) is None and f'"pid": {os.getpid()},' in (fdir / ".lock").read_text()
    assert _claim(fdir) is None  # our own lock
    _release(fdir)
    assert not (fdir / ".lock").exists()
    live = subprocess.Popen(["sleep", "30"])
    try:
        fdir.mkdir(exist_ok=True)
        (fdir / ".lock").write_text(str(live.pid))  # a pid-only lock (older tipseg)
        assert _claim(fdir) is not None  # another live process holds it
    finally:
        live.kill()
        live.wait()
    assert _claim(fdir) is None  # its process is gone: the stale lock is taken over


def _logits(kind: str, hw: tuple[int, int]) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    if kind == "noisy":  # boundaries everywhere: the whole-map path
        return torch.nn.functional.avg_pool2d(torch.randn(1, 4, *hw, generator=g), 5, 1, 2)
    h, w = hw  # an instrument-like label map: a few regions, boundaries only around them
    lab = torch.zeros(hw, dtype=torch.int64)
    lab[h // 3: 2 * h // 3, w // 5: w // 2] = 1
    lab[h // 2: 2 * h // 3, w // 2: 3 * w // 4] = 2
    lab[h // 2: h // 2 + h // 8, 3 * w // 4: 9 * w // 10] = 3
    onehot = torch.nn.functional.one_hot(lab, 4).permute(2, 0, 1)[None].float() * 4
    return torch.nn.functional.avg_pool2d(onehot, 3, 1, 1) + 0.3 * torch.randn(1, 4, *hw, generator=g)


@pytest.mark.parametrize("kind", ["noisy", "instrument"])
@pytest.mark.parametrize("src_hw,dst_hw", [((960, 1280), (128, 160)), ((480, 640), (96, 96)), ((1080, 1920), (960, 960)),
                                            ((240, 320), (960, 960))])
def test_fast_labels_back_equals_the_argmax_of_the_resized_logits(src_hw, dst_hw, kind):
    lb = Letterbox.fit(src_hw, dst_hw)
    logits = _logits(kind, dst_hw)
    reference = lb.logits_back(logits).argmax(1)[0].numpy()
    fast = lb.labels_back(logits)
    assert fast.shape == src_hw and fast.dtype == np.uint8
    assert (fast == reference).mean() > 0.9999  # only float rounding at exact ties may differ


@pytest.mark.parametrize("schedule, expected", [
    ("cosine", [1e-3, 1e-3 * (1 + np.cos(np.pi / 4)) / 2, 5e-4, 1e-3 * (1 + np.cos(3 * np.pi / 4)) / 2]),
    ("step", [1e-3] * 4),  # the paper's StepLR: x0.8 only after 5 epochs
])
def test_the_learning_rate_schedules_per_epoch(schedule, expected):
    """``cosine`` anneals lr_e = lr (1 + cos(pi e / epochs)) / 2 over the run's epochs; ``step`` is the paper's."""
    from tipseg.engine.module import SegmentationModule

    cfg = train_config("tiny", epochs=4, lr_schedule=schedule)
    opt = SegmentationModule(cfg.model_dump(mode="json"), "tiny").configure_optimizers()
    lrs = []
    for _ in range(4):
        lrs.append(opt["optimizer"].param_groups[0]["lr"])
        opt["optimizer"].step()
        opt["lr_scheduler"]["scheduler"].step()
    assert lrs == pytest.approx(expected)


def test_train_refuses_an_unknown_lr_schedule(tipseg_main, tiny_dataset, tmp_path):
    code, _, err = tipseg_main("train", tiny_dataset, "-p", "cadaver_tme", "--preset", "tiny", "--out", tmp_path / "r",
                               "--lr-schedule", "linear")
    assert code != 0 and "lr_schedule" in err and "'step' or 'cosine'" in err and not (tmp_path / "r").exists()


def test_train_keeps_the_config_files_method_and_seed_unless_given(tipseg_main, tiny_dataset, tmp_path):
    """`tipseg train --config FILE` without --method / --seed trains the file's method with its seed (the options'
    defaults used to override them: a U-Net config trained VKGL)."""
    import json

    import yaml

    cfg = train_config("tiny", method="unet", seed=3).model_dump(mode="json")
    path = tmp_path / "unet.yaml"
    path.write_text(yaml.safe_dump(cfg))
    code, _, err = tipseg_main("train", tiny_dataset, "-p", "cadaver_tme", "--config", path, "--out", tmp_path / "r",
                               "--max-batches", "1")
    assert code == 0, err
    got = json.loads((tmp_path / "r" / "train.json").read_text())["provenance"]["config"]
    assert got["method"] == "unet" and got["seed"] == 3
    code, _, err = tipseg_main("train", tiny_dataset, "-p", "cadaver_tme", "--config", path, "--out", tmp_path / "s",
                               "--max-batches", "1", "--method", "colleoni", "--seed", "1")
    assert code == 0, err
    got = json.loads((tmp_path / "s" / "train.json").read_text())["provenance"]["config"]
    assert got["method"] == "colleoni" and got["seed"] == 1
