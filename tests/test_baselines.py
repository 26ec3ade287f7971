"""Benchmark baselines (UNet, DeepLabV3, Swin-UPerNet, Colleoni early fusion) and build_network."""

from __future__ import annotations

import pytest
import torch

from tipseg.config import MODEL_PRESETS, ModelConfig
from tipseg.errors import TipsegError
from tipseg.models import (
    KINEMATICS_METHODS,
    METHODS,
    VKGL,
    Colleoni,
    DeepLabV3,
    Swin,
    UNet,
    UnetBaseline,
    build_network,
    count_parameters,
    uses_kinematics,
)

TINY = MODEL_PRESETS["tiny"]
IMAGE_ONLY = ("unet", "deeplabv3", "swin")


def sized(h: int, w: int, cfg: ModelConfig = TINY) -> ModelConfig:
    return cfg.model_copy(update={"input_size": w, "input_height": h})


def inputs(b: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, h, w, generator=g), torch.randint(0, 4, (b, h, w), generator=g)


def first_conv_weight(model: torch.nn.Module) -> torch.Tensor:
    """The weight of the first conv on the input (registered first in every network here)."""
    weight = next(p for p in model.parameters() if p.ndim == 4)
    assert weight.shape[1] in (3, 7)  # image, or image + one-hot R (colleoni)
    return weight


def test_method_names_and_classes():
    assert tuple(METHODS) == ("vkgl", "unet", "deeplabv3", "swin", "colleoni")
    assert set(KINEMATICS_METHODS) == {"vkgl", "colleoni"}
    classes = {"vkgl": VKGL, "unet": UNet, "deeplabv3": DeepLabV3, "swin": Swin, "colleoni": Colleoni}
    for method in ("vkgl", "unet", "deeplabv3", "colleoni"):
        assert type(build_network(method, "tiny")) is classes[method]


def test_unet_is_the_bench_unet_with_the_configs_encoder():
    """UNet(cfg) is UnetBaseline (smp.Unet) built with cfg.backbone, not the bench's default resnet34."""
    assert TINY.backbone != "resnet34"  # else this test could not tell the two apart
    unet, same = UNet(TINY), UnetBaseline(TINY.backbone)
    shapes = {k: v.shape for k, v in unet.state_dict().items()}
    assert shapes == {k: v.shape for k, v in same.state_dict().items()}
    same.load_state_dict(unet.state_dict())
    image, render = inputs(1, 64, 64)
    with torch.no_grad():
        assert torch.equal(unet.eval()(image, render).logits, same.eval()(image).logits)


def test_uses_kinematics():
    assert uses_kinematics("colleoni", TINY)
    assert not any(uses_kinematics(m, TINY) for m in IMAGE_ONLY)
    assert uses_kinematics("vkgl", TINY)  # full
    assert not uses_kinematics("vkgl", TINY.model_copy(update={"variant": "vis+gcn"}))
    assert uses_kinematics("vkgl", "cpu")


def test_unknown_method_raises():
    with pytest.raises(TipsegError, match="unknown method 'segformer'.*vkgl, unet, deeplabv3, swin, colleoni"):
        build_network("segformer", TINY)
    with pytest.raises(TipsegError, match="unknown method"):
        uses_kinematics("segformer", TINY)
    with pytest.raises(TipsegError, match="unknown model preset"):
        build_network("unet", "huge")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("h", "w"), [(64, 64), (64, 96)])
def test_shapes_and_gradient_to_first_layer(method, h, w):
    torch.manual_seed(0)
    model = build_network(method, sized(h, w)).train()
    image, render = inputs(2, h, w)
    out = model(image, render)
    assert out.logits.shape == (2, 4, h, w)
    out.logits.square().mean().backward()
    grad = first_conv_weight(model).grad
    assert grad is not None and grad.abs().sum() > 0
    if method == "colleoni":  # the render's 4 input channels get gradient too
        assert grad[:, 3:].abs().sum() > 0


@pytest.mark.parametrize("method", ["colleoni", *IMAGE_ONLY])
def test_only_colleoni_depends_on_the_render(method):
    torch.manual_seed(0)
    model = build_network(method, sized(64, 64)).eval()
    image, render = inputs(1, 64, 64)
    other = (render + 1) % 4
    with torch.inference_mode():
        a, b = model(image, render).logits, model(image, other).logits
        c = model(image).logits if method != "colleoni" else None
    if method == "colleoni":
        assert not torch.allclose(a, b)
    else:
        assert torch.equal(a, b) and torch.equal(a, c)


def test_colleoni_needs_the_render():
    model = Colleoni(TINY).eval()
    image, render = inputs(1, 64, 64)
    with pytest.raises(ValueError, match="rendered part mask"):
        model(image)
    with pytest.raises(ValueError, match="does not match"):
        model(image, render[:, :32])


def test_swin_checks_its_input_size():
    model = Swin(sized(64, 96)).eval()
    with pytest.raises(ValueError, match="built for input 64x96"):
        model(torch.zeros(1, 3, 64, 64))


def test_parameter_counts_at_the_cpu_preset():
    cfg = MODEL_PRESETS["cpu"]
    exact = {m: count_parameters(build_network(m, cfg)) for m in METHODS}
    counts = {m: n / 1e6 for m, n in exact.items()}
    print("parameters at the cpu preset (M):", {m: round(n, 2) for m, n in counts.items()})
    assert 4 < counts["unet"] < 7  # smp Unet-tu-efficientnet_lite0: 5.2 M
    assert 25 < counts["swin"] < 50  # Swin-T 27.5 M + UPerNet decoder (256 channels)
    assert exact["colleoni"] - exact["unet"] == 4 * 32 * 3 * 3  # R's 4 input channels of the 3x3 stem conv
    r18 = cfg.model_copy(update={"backbone": "resnet18", "backbone_weights": None})
    resnet = {m: count_parameters(build_network(m, r18)) / 1e6 for m in ("unet", "deeplabv3")}
    assert 10 < resnet["unet"] < 20  # smp Unet-resnet18: 14.3 M
    assert 10 < resnet["deeplabv3"] < 20  # smp DeepLabV3-resnet18: 15.9 M
    assert 1 < counts["vkgl"] < 30
