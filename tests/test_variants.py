"""The VKGL variants beyond the paper (issue 20): run-label modifiers, R at every decoder scale gated per
part (``+skips``), and R re-rendered from perturbed kinematics in training (``+kinaug``); each also trains one
`tiny` cv fold through the entry point."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tipseg.config import MODEL_PRESETS, TrainConfig, split_variant, train_config
from tipseg.errors import TipsegError

FAST = ("--preset", "tiny", "--epochs", "1", "--max-batches", "1")


@pytest.fixture(autouse=True)
def _dirty_tree_allowed(monkeypatch):
    monkeypatch.setenv("TIPSEG_ALLOW_DIRTY", "1")


def test_modifiers_parse_into_config_fields_and_the_label_round_trips():
    from tipseg.engine.cv_runs import parse_method

    assert split_variant("vis+kin+gcn") == ("vis+kin+gcn", {})
    assert split_variant("full+skips+kinaug") == ("full", {"kin_skips": True, "kin_augment": 3.0})
    base = train_config("tiny")
    for label in ("vkgl[full+skips]", "vkgl[full+skips+kinaug]", "vkgl[vis+kin+gcn+skips+kinaug]",
                  "vkgl[full+batchneg]", "vkgl[full+skips+kinaug+ncframes]", "vkgl[full+ncframes]", "vkgl[vis+kin]",
                  "vkgl[full+skips+kinaug+ncframes+earlyfuse]"):
        cfg = parse_method(label, base)
        assert cfg.label == label
        assert TrainConfig.model_validate(cfg.model_dump()).label == label  # survives a save and load
    assert parse_method("vkgl[full+skips]", base).model.kin_skips is True
    assert parse_method("vkgl[full+ncframes]", base).model.nc_negatives == "frames"
    with pytest.raises(TipsegError):
        parse_method("vkgl[full+shortcut]", base)
    # a baseline that takes R accepts the kinematics-error augmentation, and only that
    control = parse_method("colleoni[kinaug]", base)
    assert control.label == "colleoni[kinaug]" and control.model.kin_augment == 3.0
    assert TrainConfig.model_validate(control.model_dump()).label == "colleoni[kinaug]"
    assert parse_method("colleoni", base).label == "colleoni"
    for bad in ("unet[kinaug]", "colleoni[skips]", "colleoni[full+kinaug]"):
        with pytest.raises(TipsegError, match="a baseline that takes R"):
            parse_method(bad, base)
    from tipseg.models.registry import label_uses_kinematics

    assert label_uses_kinematics("colleoni[kinaug]") and not label_uses_kinematics("unet")


def test_gated_render_reaches_every_decoder_scale_and_trust_scales_each_part():
    from tipseg.models.registry import build_network
    from tipseg.models.render_gate import RenderTrust, gate_render

    blocks = torch.randint(0, 4, (2, 8, 8)).repeat_interleave(4, 1).repeat_interleave(4, 2)  # parts in 4x4 cells
    blocks[:, 0:4, 0:4], blocks[:, 0:4, 4:8], blocks[:, 4:8, 0:4] = 1, 2, 3  # every part present
    one_hot = torch.nn.functional.one_hot(blocks, 4).permute(0, 3, 1, 2).float()
    gated = gate_render(one_hot, torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0]]))
    assert torch.equal(gated[:, 0], one_hot[:, 0])  # background kept
    assert torch.allclose(gated[0, 2], 0.5 * one_hot[0, 2]) and not gated[0, 3].any() and not gated[1, 1:].any()
    # agreement: 1 for a mask the image graph predicts exactly, ~0 for one it does not see at all
    ds = torch.where(torch.nn.functional.adaptive_avg_pool2d(one_hot[:, 1:], (8, 8)) > 0.5, 20.0, -20.0)
    agree = RenderTrust.agreement(one_hot, ds)
    assert agree.min() > 0.6
    assert RenderTrust.agreement(one_hot, torch.full_like(ds, -20.0)).max() < 0.01

    cfg = MODEL_PRESETS["tiny"].model_copy(update={"kin_skips": True})
    net = build_network("vkgl", cfg).eval()
    assert net.trust is not None and net.decoder.guide_channels == 4
    image, render = torch.randn(1, 3, 64, 64), torch.randint(0, 4, (1, 64, 64))
    seen = []
    hooks = [b.register_forward_pre_hook(lambda m, a, k: seen.append(k["skip_connection"].shape[1]), with_kwargs=True)
             for b in net.decoder.blocks]
    with torch.no_grad():
        a = net(image, render).logits
        b = net(image, torch.zeros_like(render)).logits
    for h in hooks:
        h.remove()
    assert seen[:4] == [128 + 4, 64 + 4, 64 + 4, 4]  # the image skips (s3, s2, s1) and full resolution, each with R~
    assert not torch.allclose(a, b)  # R reaches the logits
    plain = build_network("vkgl", MODEL_PRESETS["tiny"])
    assert plain.trust is None and plain.decoder.guide_channels == 0  # the paper's network is unchanged


def test_kinematics_error_augmentation_moves_r_by_its_scale_and_is_seeded(tiny_dataset):
    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.kinematics_augment import KinematicsErrorAugment, random_error
    from tipseg.overlap import iou

    ds = read_dataset(tiny_dataset)
    proc = next(iter(ds.procedures))
    cache = RenderCache(ds, root=tiny_dataset.parent / "cache-kinaug")
    logged = cache.labels(proc, 0)
    same = cache.render_changed(proc, 0, lambda k: random_error(k, 0.0, np.random.default_rng(0)).apply(k))
    np.testing.assert_array_equal(same, logged)  # scale 0: the logged R exactly
    moved = [cache.render_changed(proc, 0, lambda k, s=s: random_error(k, 3.0, np.random.default_rng(s)).apply(k))
             for s in range(4)]
    ious = [iou(m > 0, logged > 0) for m in moved]
    assert max(ious) < 0.95, ious  # three times the error model visibly moves the instruments

    aug = KinematicsErrorAugment(cache, 3.0, probability=1.0)
    r1, r2 = aug(proc, 0, np.random.default_rng(5)), aug(proc, 0, np.random.default_rng(5))
    np.testing.assert_array_equal(r1, r2)  # the item's seed decides the draw
    assert KinematicsErrorAugment(cache, 3.0, probability=0.0)(proc, 0, np.random.default_rng(5)) is None


@pytest.mark.parametrize("variant", ["full+skips", "full+kinaug", "full+ncframes", "full+earlyfuse", "full+skips+finetrust",
                                     "full+skips+fallback"])
def test_each_new_variant_trains_one_tiny_cv_fold(variant, tiny_dataset, tmp_path, tipseg_main, monkeypatch):
    import yaml

    from tipseg.data.render_cache import RenderCache

    rerendered = []
    original = RenderCache.render_changed
    monkeypatch.setattr(RenderCache, "render_changed", lambda self, *a: rerendered.append(a[:2]) or original(self, *a))

    fold = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    out = tmp_path / "cv"
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", f"vkgl[{variant}]", *FAST)
    assert code == 0, err
    metrics = json.loads(next((out / "runs").glob("vkgl-*/*/metrics.json")).read_text())
    model = metrics["provenance"]["config"]["model"]
    assert model.get("kin_skips", False) == ("skips" in variant)
    assert model.get("kin_augment", 0.0) == (3.0 if "kinaug" in variant else 0.0)
    assert f"vkgl[{variant}]" in (out / "table3.md").read_text()
    assert bool(rerendered) == ("kinaug" in variant)  # training re-rendered R from perturbed kinematics
    assert model.get("nc_negatives", "nodes") == ("frames" if "ncframes" in variant else "nodes")
    assert model.get("early_fusion", False) == ("earlyfuse" in variant)
    assert model.get("trust_stride", 16) == (4 if "finetrust" in variant else 16)
    assert model.get("image_fallback", False) == ("fallback" in variant)


def test_fine_trust_reads_a_stride_4_image_only_head_that_is_deep_supervised():
    from tipseg.config import train_config
    from tipseg.losses import VKGLLoss
    from tipseg.models.registry import build_network
    from tipseg.models.render_gate import RenderTrust

    cfg = train_config("tiny", kin_skips=True, trust_stride=4).model
    net = build_network("vkgl", cfg).eval()
    image, render = torch.randn(2, 3, 64, 64), torch.randint(0, 4, (2, 64, 64))
    with torch.no_grad():
        out = net(image, render)
    assert out.ds_fine.shape == (2, 3, 16, 16) and out.ds_img.shape[-1] == 4
    one_hot = torch.nn.functional.one_hot(render, 4).permute(0, 3, 1, 2).float()
    agree = RenderTrust.agreement(one_hot, out.ds_fine)
    with torch.no_grad():
        want = torch.sigmoid(net.trust.agree_weight * agree + net.trust.bias)  # node weights start at 0
    assert torch.allclose(out.trust, want, atol=1e-6)  # the trust's agreement is the stride-4 head's
    # the head is image-only: R does not change it
    with torch.no_grad():
        assert torch.allclose(net(image, torch.zeros_like(render)).ds_fine, out.ds_fine)
    # and it is trained: its deep supervision enters the loss
    target = torch.randint(0, 4, (2, 64, 64))
    net.train()
    loss = VKGLLoss(cfg)(net(image, render), target, render).total
    loss.backward()
    assert net.fine_head.out.weight.grad.abs().sum() > 0
    from tipseg import losses

    with torch.no_grad():
        fixed = net(image, render)
        with_head = VKGLLoss(cfg)(fixed, target, render).total
        weight, losses.FINE_DS_WEIGHT = losses.FINE_DS_WEIGHT, 0.0
        try:
            without = VKGLLoss(cfg)(fixed, target, render).total
        finally:
            losses.FINE_DS_WEIGHT = weight
    assert with_head > without  # the head's own deep-supervision term
    assert build_network("vkgl", cfg.model_copy(update={"trust_stride": 16})).fine_head is None


def test_early_fusion_feeds_r_to_the_image_encoder_and_keeps_the_pretrained_image_stem(tmp_path):
    from tipseg.models.base import render_one_hot
    from tipseg.models.registry import build_network

    cfg = MODEL_PRESETS["tiny"].model_copy(update={"early_fusion": True})
    net = build_network("vkgl", cfg).eval()
    assert net.image_encoder.stem[0].in_channels == 7 and net.kin_encoder.stem[0].in_channels == 4
    image = torch.randn(1, 3, 64, 64)
    render = torch.zeros(1, 64, 64, dtype=torch.long)
    moved = render.clone()
    moved[:, 20:40, 20:40] = 3
    with torch.no_grad():
        def first_skip(r):
            return net.image_encoder(torch.cat([image, render_one_hot(r, image.dtype)], 1))[1][0]

        skips_a, skips_b = [first_skip(render)], [first_skip(moved)]
        assert not torch.allclose(skips_a[0], skips_b[0])  # R changes the image branch's first skip
        out = net(image, moved)
    assert out.logits.shape == (1, 4, 64, 64)
    # without the kinematics branch the flag does nothing: the image encoder sees the image only
    vis = build_network("vkgl", cfg.model_copy(update={"variant": "vis"}))
    assert vis.image_encoder.stem[0].in_channels == 3
    # ResNet weights from a local file fill the stem's image channels
    import torchvision

    state = torchvision.models.resnet18(weights=None).state_dict()
    torch.save(state, tmp_path / "r18.pth")
    loaded = build_network("vkgl", cfg.model_copy(update={"backbone": "resnet18", "backbone_weights": str(tmp_path / "r18.pth")}))
    stem = loaded.image_encoder.stem[0].weight
    assert stem.shape[1] == 7 and torch.equal(stem[:, :3], state["conv1.weight"])
    assert not torch.equal(stem[:, 3:6], state["conv1.weight"])


def test_colleoni_with_the_kinematics_error_augmentation_trains_one_tiny_cv_fold(tiny_dataset, tmp_path, tipseg_main,
                                                                                 monkeypatch):
    import yaml

    from tipseg.data.render_cache import RenderCache

    rerendered = []
    original = RenderCache.render_changed
    monkeypatch.setattr(RenderCache, "render_changed", lambda self, *a: rerendered.append(a[:2]) or original(self, *a))
    fold = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    out = tmp_path / "cv"
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", "colleoni[kinaug]", *FAST)
    assert code == 0, err
    metrics = json.loads(next((out / "runs").glob("colleoni-kinaug-*/*/metrics.json")).read_text())
    assert metrics["label"] == "colleoni[kinaug]" and metrics["provenance"]["config"]["model"]["kin_augment"] == 3.0
    assert rerendered  # its training saw R re-rendered from perturbed kinematics
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", tmp_path / "bad", "--fold", fold, "--methods", "unet[kinaug]", *FAST)
    assert code == 2 and "a baseline that takes R" in err and not (tmp_path / "bad" / "runs").exists()


def test_label_corrected_r_is_closer_to_the_label_and_replaces_a_share_of_the_draws(tiny_dataset):
    """+kincorr: a frame's R re-rendered from its kinematics corrected against its own label overlaps the label's tip
    better than the logged R; KinematicsErrorAugment hands it out for about ``corrected_share`` of the items."""
    import cv2
    import yaml

    from tipseg.config import RenderConfig
    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.kinematics_augment import KinematicsErrorAugment, LabelCorrected

    ds = read_dataset(tiny_dataset)
    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    cache = RenderCache(ds, RenderConfig(), root=tiny_dataset.parent / "cache-kincorr")
    corrected = LabelCorrected(cache)
    gains = []
    for i in range(len(ds.procedures[proc].frames)):
        label = ds.procedures[proc].load_frame(i, load_left=False, load_right=False).labels
        logged, fixed = cache.labels(proc, i), corrected(proc, i)
        small = cv2.resize(label, logged.shape[::-1], interpolation=cv2.INTER_NEAREST)

        def tip_iou(r, small=small):
            a, b = r == 3, small == 3
            return (a & b).sum() / max((a | b).sum(), 1)

        gains.append(tip_iou(fixed) - tip_iou(logged))
        assert corrected(proc, i) is fixed  # fitted once, then kept
    assert np.mean(gains) > 0.1, gains
    aug = KinematicsErrorAugment(cache, 0.0, corrected=corrected, corrected_share=0.5)
    rng = np.random.default_rng(0)
    picked = [aug(proc, 0, rng) is not None for _ in range(200)]
    assert 0.35 < np.mean(picked) < 0.65  # the others keep the logged R (no kinaug here)


def test_train_refuses_an_unknown_modifier_naming_the_variants_and_modifiers(tiny_dataset, tmp_path, tipseg_main):
    import yaml

    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    code, _, err = tipseg_main("train", tiny_dataset, "-p", proc, "--out", tmp_path / "run", "--preset", "tiny",
                               "--variant", "full+shortcut")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1, err
    assert "full+shortcut" in lines[0] and "+skips" in lines[0] and "+kinaug" in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


def test_fallback_mixes_an_image_only_answer_with_the_r_guided_one_as_the_selector_says():
    from tipseg.config import ModelConfig
    from tipseg.losses import FALLBACK_BRANCH_WEIGHT, VKGLLoss
    from tipseg.models.fallback import mix_logits
    from tipseg.models.registry import build_network

    cfg = MODEL_PRESETS["tiny"].model_copy(update={"kin_skips": True, "image_fallback": True})
    net = build_network("vkgl", cfg).eval()
    image, render = torch.randn(2, 3, 64, 64), torch.randint(0, 4, (2, 64, 64))
    with torch.no_grad():
        out = net(image, render)
        other_r = net(image, torch.zeros_like(render))
    assert out.select.shape == (2, 1, 64, 64) and torch.allclose(out.select, torch.full_like(out.select, 0.5))
    p = 0.5 * out.logits_kin.softmax(1) + 0.5 * out.logits_img.softmax(1)
    assert torch.allclose(out.logits.softmax(1), p, atol=1e-5)  # logits = log of the mixture
    assert torch.allclose(other_r.logits_img, out.logits_img)  # the image branch never sees R
    assert not torch.allclose(other_r.logits_kin, out.logits_kin)
    # s = 1 gives the R-guided answer, s = 0 the image-only one, even where a branch is certain
    big = torch.zeros(1, 4, 1, 1)
    big[0, 1] = 80.0
    assert torch.allclose(mix_logits(big, -big, torch.ones(1, 1, 1, 1)).softmax(1), big.softmax(1), atol=1e-5)
    assert torch.isfinite(mix_logits(big, -big, torch.zeros(1, 1, 1, 1))).all()
    # both branches are trained on their own beside the mixture
    loss = VKGLLoss(cfg)
    plain = loss(out._replace(logits_img=None), render, render).total
    with_branches = loss(out, render, render).total
    expected = FALLBACK_BRANCH_WEIGHT * (loss.seg_loss(out.logits_kin, render[:, None])
                                         + loss.seg_loss(out.logits_img, render[:, None]))
    assert torch.allclose(with_branches - plain, expected, atol=1e-5)
    # the selector chooses, it does not reshape the branches: no gradient reaches them through s
    net.train()
    out = net(image, render)
    out.select.sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in net.image_head.parameters())
    assert all(p.grad is None or not p.grad.any() for p in net.head.parameters())
    net.zero_grad()
    # the selector learns: one step of its loss moves s
    net.train()
    opt = torch.optim.SGD(net.select.parameters(), lr=1.0)
    loss(net(image, render), render, render).total.backward()
    opt.step()
    with torch.no_grad():
        assert not torch.allclose(net.eval()(image, render).select, out.select)
    for bad in ({"variant": "vis+gcn"}, {"early_fusion": True}):
        with pytest.raises(ValueError, match="image_fallback"):
            ModelConfig.model_validate(cfg.model_dump() | bad)
    assert build_network("vkgl", MODEL_PRESETS["tiny"]).select is None
    # +fallbackunet: the image-only answer is a whole U-Net of the baseline's kind
    from tipseg.engine.cv_runs import parse_method

    label = "vkgl[full+skips+fallback+fallbackunet]"
    run = parse_method(label, train_config("tiny"))
    assert run.label == label and run.model.fallback_network == "unet"
    net = build_network("vkgl", run.model).eval()
    assert net.image_decoder is None and type(net.image_net).__name__ == "UNet"
    with torch.no_grad():
        out = net(image, render)
        assert torch.allclose(out.logits_img, net.image_net(image).logits)
    with pytest.raises(ValueError, match="needs image_fallback"):
        ModelConfig.model_validate(MODEL_PRESETS["tiny"].model_dump() | {"fallback_network": "unet"})
