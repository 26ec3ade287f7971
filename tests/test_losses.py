"""Losses: the node contrastive loss (equation 3) by hand, missing parts, the total's terms."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from tipseg.config import MODEL_PRESETS
from tipseg.losses import VKGLLoss, node_contrastive_loss, part_presence
from tipseg.models import VKGLOutput, build_model

TINY = MODEL_PRESETS["tiny"]


def test_contrastive_loss_equals_a_hand_computed_value():
    # 1 x 3 x 2: nodes e1, e2 and 0 in both graphs, tau = 1, raw dot products.
    h = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    # anchors e1, e2: logits (1, 0, 0) -> -log(e / (e + 2)); anchor 0: logits (0, 0, 0) -> log 3;
    # the same from the other graph, so the mean over 6 anchors is:
    expected = (2 * math.log(1 + 2 / math.e) + math.log(3)) / 3
    assert node_contrastive_loss(h, h.clone(), tau=1.0, normalize=False).item() == pytest.approx(expected, rel=1e-6)
    # tau = 0.5 doubles the logits: -log(e^2 / (e^2 + 2)).
    expected_half = (2 * math.log(1 + 2 / math.e**2) + math.log(3)) / 3
    assert node_contrastive_loss(h, h.clone(), tau=0.5, normalize=False).item() == pytest.approx(expected_half, rel=1e-6)


def _loop_reference(h_img, h_kin, tau):
    """Equation 3 written out anchor by anchor, in both directions."""
    terms = []
    for a, b in ((h_img, h_kin), (h_kin, h_img)):
        for n in range(a.shape[0]):
            for v in range(3):
                s = [float(a[n, v] @ b[n, u]) / tau for u in range(3)]
                terms.append(-math.log(math.exp(s[v]) / sum(math.exp(x) for x in s)))
    return sum(terms) / len(terms)


def test_contrastive_loss_matches_the_equation_on_an_asymmetric_batch():
    g = torch.Generator().manual_seed(3)
    h_img, h_kin = torch.randn(2, 3, 5, generator=g), torch.randn(2, 3, 5, generator=g)
    got = node_contrastive_loss(h_img, h_kin, tau=0.7, normalize=False).item()
    assert got == pytest.approx(_loop_reference(h_img, h_kin, 0.7), rel=1e-5)
    def unit(x):
        return x / x.norm(dim=-1, keepdim=True)

    got = node_contrastive_loss(h_img, h_kin, tau=0.1).item()
    assert got == pytest.approx(_loop_reference(unit(h_img), unit(h_kin), 0.1), rel=1e-5)
    # normalize=True ignores the node norms; raw dot products do not.
    assert node_contrastive_loss(3 * h_img, h_kin, 0.1).item() == pytest.approx(got, rel=1e-5)
    assert node_contrastive_loss(3 * h_img, h_kin, 0.7, normalize=False).item() != pytest.approx(
        node_contrastive_loss(h_img, h_kin, 0.7, normalize=False).item(), rel=1e-3)


def test_absent_parts_are_no_anchors():
    h = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    present = torch.tensor([[True, True, False]])  # the tip is in neither the label nor R
    got = node_contrastive_loss(h, h.clone(), 1.0, normalize=False, present=present)
    assert got.item() == pytest.approx(math.log(1 + 2 / math.e), rel=1e-6)  # tip still a negative
    none = node_contrastive_loss(h, h.clone(), 1.0, present=torch.zeros(1, 3, dtype=torch.bool))
    assert none.item() == 0.0
    # The absent tip's own node gets no pull towards its counterpart: its gradient as an anchor is gone.
    h_img = h.clone().requires_grad_(True)
    node_contrastive_loss(h_img, h.clone(), 1.0, normalize=False, present=present).backward()
    h_ref = h.clone().requires_grad_(True)
    node_contrastive_loss(h_ref, h.clone(), 1.0, normalize=False).backward()
    assert not torch.allclose(h_img.grad[0, 2], h_ref.grad[0, 2])


def test_part_presence_reads_label_and_render():
    target = torch.zeros(2, 4, 4, dtype=torch.long)
    render = torch.zeros(2, 4, 4, dtype=torch.long)
    target[0, 0, 0] = 1
    render[0, 1, 1] = 3
    target[1, 2, 2] = 2
    assert part_presence(target, render).tolist() == [[True, False, True], [False, True, False]]


def _random_batch(seed=0, s=64):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(2, 3, s, s, generator=g), torch.randint(0, 4, (2, s, s), generator=g),
            torch.randint(0, 4, (2, s, s), generator=g))


@pytest.mark.parametrize(("name", "has_ds", "has_nc"),
                         [("vis", False, False), ("vis+gcn", True, False), ("vis+kin", False, False),
                          ("vis+kin+gcn", True, False), ("full", True, True)])
def test_total_loss_terms_per_variant(name, has_ds, has_nc):
    cfg = TINY.model_copy(update={"variant": name})
    image, render, target = _random_batch()
    torch.manual_seed(0)
    terms = VKGLLoss(cfg)(build_model(cfg)(image, render), target, render)
    assert (terms.ds.item() > 0) == has_ds and (terms.nc.item() > 0) == has_nc
    expected = terms.seg + cfg.lambda_nc * terms.nc * has_nc + cfg.lambda_ds * terms.ds
    assert terms.total.item() == pytest.approx(expected.item(), rel=1e-6)


def test_full_loss_masks_a_part_missing_from_label_and_render():
    image, render, target = _random_batch(1)
    render[render == 3] = 2
    target[target == 3] = 1  # no tip anywhere
    out = build_model(TINY)(image, render)
    nc = VKGLLoss(TINY)(out, target, render).nc
    cosine = TINY.similarity == "cosine"  # the paper's dot product by default
    masked = node_contrastive_loss(out.nodes_img, out.nodes_kin, TINY.tau, normalize=cosine,
                                   present=torch.tensor([[True, True, False]] * 2))
    assert nc.item() == pytest.approx(masked.item(), rel=1e-6)
    assert nc.item() != pytest.approx(
        node_contrastive_loss(out.nodes_img, out.nodes_kin, TINY.tau, normalize=cosine).item(), rel=1e-4)


def test_segmentation_and_deep_supervision_reward_the_right_answer():
    blocks = torch.tensor([[[0, 1], [2, 3]]])
    target = blocks.repeat_interleave(16, 1).repeat_interleave(16, 2)  # (1, 32, 32), one part per 16x16 block
    good = (torch.nn.functional.one_hot(target, 4).permute(0, 3, 1, 2).float() * 2 - 1) * 20
    parts = good[:, 1:, ::16, ::16]  # (1, 3, 2, 2): the heads' stride-16 logits
    loss = VKGLLoss(TINY)
    good_out = VKGLOutput(good, ds_img=parts)
    bad_out = VKGLOutput(good.roll(1, dims=1), ds_img=-parts)
    assert loss(good_out, target, target).seg < 0.1 < loss(bad_out, target, target).seg
    assert loss(good_out, target, target).ds < loss(bad_out, target, target).ds


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="node states"):
        node_contrastive_loss(torch.zeros(1, 3, 2), torch.zeros(1, 3, 4), 0.1)
    with pytest.raises(ValueError, match="present"):
        node_contrastive_loss(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), 0.1, present=torch.ones(1, 2, dtype=bool))


# --- nc_negatives "frames" (FrameContrast, beyond the paper) ------------------------------------------------
def _identity_frame_contrast(memory=0, duplicate_iou=0.5, tau=1.0):
    from tipseg.losses import FrameContrast

    fc = FrameContrast(2, tau=tau, memory=memory, duplicate_iou=duplicate_iou, grid=(4, 4))
    fc.project_img, fc.project_kin = torch.nn.Identity(), torch.nn.Identity()  # z = h / |h|, to compute by hand
    return fc


def _renders(shift_base: bool):
    """Two 8x8 renders: base in the left half (frame 1: the right half when shifted), wrist and tip elsewhere."""
    r = torch.zeros(2, 8, 8, dtype=torch.long)
    r[:, :4, :4], r[:, 4:, :4], r[:, 4:, 4:] = 1, 2, 3
    if shift_base:
        r[1] = 0
        r[1, :4, 4:], r[1, 4:, :4], r[1, 4:, 4:] = 1, 2, 3
    return r


def _reference_frames(h_img, h_kin, tau, cross_parts):
    """FrameContrast written out: own frame's 3 nodes, plus node v of the other frame for v in cross_parts."""
    terms = []
    for a, c in ((h_img, h_kin), (h_kin, h_img)):
        a, c = torch.nn.functional.normalize(a, dim=-1), torch.nn.functional.normalize(c, dim=-1)
        for n in range(2):
            for v in range(3):
                cands = [float(a[n, v] @ c[n, u]) / tau for u in range(3)]
                if v in cross_parts:
                    cands.append(float(a[n, v] @ c[1 - n, v]) / tau)
                terms.append(-math.log(math.exp(cands[v]) / sum(math.exp(x) for x in cands)))
    return sum(terms) / len(terms)


def test_frame_contrast_equals_the_equation_and_leaves_out_duplicate_frames():
    g = torch.Generator().manual_seed(3)
    h_img, h_kin = torch.randn(2, 3, 2, generator=g), torch.randn(2, 3, 2, generator=g)
    present = torch.ones(2, 3, dtype=torch.bool)
    fc = _identity_frame_contrast(tau=0.5)
    # base moved between the frames: only base takes the other frame as a negative (wrist and tip overlap fully)
    got = fc(h_img, h_kin, _renders(shift_base=True), present).item()
    assert got == pytest.approx(_reference_frames(h_img, h_kin, 0.5, cross_parts={0}), rel=1e-5)
    # identical renders: every other frame is a duplicate, so the loss is the paper's candidates on z
    got_same = fc(h_img, h_kin, _renders(shift_base=False), present).item()
    assert got_same == pytest.approx(_reference_frames(h_img, h_kin, 0.5, cross_parts=set()), rel=1e-5)
    # an IoU threshold of 1 keeps every other frame
    keep_all = _identity_frame_contrast(tau=0.5, duplicate_iou=1.0)
    assert keep_all(h_img, h_kin, _renders(shift_base=False), present).item() == pytest.approx(
        _reference_frames(h_img, h_kin, 0.5, cross_parts={0, 1, 2}), rel=1e-5)


def test_fixed_part_slots_solve_the_papers_loss_but_not_frame_contrast():
    """Node states that ignore the image (one fixed direction per part) drive equation 3 with the paper's
    candidates to ~0, which is what train_nc showed; with other frames as negatives they cannot go below log 2."""
    slots = torch.eye(3, 2 + 1)[None].repeat(2, 1, 1) * 50.0  # (2, 3, 3): the same three slots in both frames
    present = torch.ones(2, 3, dtype=torch.bool)
    assert node_contrastive_loss(slots, slots.clone(), tau=0.1, normalize=True).item() < 1e-3
    from tipseg.losses import FrameContrast

    fc = FrameContrast(3, tau=0.1, memory=0, grid=(4, 4))
    fc.project_img, fc.project_kin = torch.nn.Identity(), torch.nn.Identity()
    r = _renders(shift_base=True)
    r[1] = torch.roll(r[1], shifts=4, dims=0)  # frame 1: every part elsewhere, so every part has a negative
    assert fc(slots, slots.clone(), r, present).item() >= math.log(2) - 1e-6


def test_frame_contrast_memory_fills_wraps_and_travels_with_the_training_state():
    from tipseg.losses import FrameContrast

    fc = FrameContrast(2, tau=0.1, memory=3, grid=(4, 4)).train()
    r, present = _renders(shift_base=True), torch.ones(2, 3, dtype=torch.bool)
    h = torch.randn(2, 3, 2)
    fc(h, h, r, present)
    assert int(fc.memory_filled.sum()) == 2 and int(fc.memory_next) == 2
    fc(h, h, r, present)
    assert int(fc.memory_filled.sum()) == 3 and int(fc.memory_next) == 1  # wrapped round
    fc.eval()(h, h, r, present)
    assert int(fc.memory_next) == 1  # evaluation does not write the memory
    state = fc.state_dict()
    assert {"memory_img", "memory_kin", "memory_grid", "memory_filled", "memory_next"} <= set(state)
    # the module's optimiser gets the projection head; the inference checkpoint keeps only net.*
    from tipseg.config import train_config
    from tipseg.engine.module import SegmentationModule

    module = SegmentationModule(train_config("tiny", method="vkgl", nc_negatives="frames").model_dump())
    opt = module.configure_optimizers()["optimizer"]
    n_opt = sum(p.numel() for g in opt.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for p in module.net.parameters()) + sum(p.numel() for p in module.loss.parameters())
    assert any(k.startswith("loss.frame_contrast.memory") for k in module.state_dict())


def test_frame_contrast_in_the_total_loss():
    cfg = TINY.model_copy(update={"nc_negatives": "frames"})
    image, render, target = _random_batch(2)
    torch.manual_seed(0)
    loss = VKGLLoss(cfg)
    assert loss.frame_contrast is not None and VKGLLoss(TINY).frame_contrast is None
    terms = loss(build_model(cfg)(image, render), target, render)
    assert terms.nc.item() > 0
    assert terms.total.item() == pytest.approx((terms.seg + terms.nc + cfg.lambda_ds * terms.ds).item(), rel=1e-6)


def test_the_trust_loss_is_bce_against_the_renders_own_dice():
    """+trustsup: t_v is taught the Dice of R's part v against the label, only where R has part v."""
    from tipseg.config import ModelConfig

    target = torch.zeros(2, 8, 8, dtype=torch.long)
    render = torch.zeros(2, 8, 8, dtype=torch.long)
    target[0, :4, :4] = 3  # sample 0: the tip, R right on half of it
    render[0, :4, :2] = 3
    target[1, 4:, 4:] = 1  # sample 1: R's base misses the label's entirely
    render[1, :2, :2] = 1
    trust = torch.tensor([[0.5, 0.5, 0.7], [0.2, 0.5, 0.5]], requires_grad=True)
    got = VKGLLoss.trust_loss(trust, render, target)
    d_tip = 2 * 8 / (8 + 16)  # |R & Y| = 8, |R| = 8, |Y| = 16
    want = torch.stack([F.binary_cross_entropy(torch.tensor(0.7), torch.tensor(d_tip)),
                        F.binary_cross_entropy(torch.tensor(0.2), torch.tensor(0.0))]).mean()
    assert torch.allclose(got, want, atol=1e-6)
    got.backward()
    assert trust.grad[0, 2] != 0 and trust.grad[1, 0] != 0 and trust.grad[0, 0] == 0  # parts R lacks: no gradient
    # in the total only with the modifier
    logits = torch.zeros(2, 4, 8, 8)
    out = VKGLOutput(logits, trust=trust.detach())
    plain = VKGLLoss(ModelConfig(variant="vis+kin")).forward(out, target, render).total
    sup = VKGLLoss(ModelConfig(variant="vis+kin", trust_supervision=0.5)).forward(out, target, render).total
    assert torch.allclose(sup - plain, 0.5 * want, atol=1e-6)
