"""The one registry of methods (tipseg.models.registry, issue 19): every registered method builds from a
``tiny`` config, keeps the base class's forward contract and trains one step; nothing else lists them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import tipseg
from tipseg.config import MODEL_PRESETS, preset
from tipseg.losses import VKGLLoss
from tipseg.models import (
    IMAGE_ONLY_LABELS,
    KINEMATICS_METHODS,
    KNOWN_LABELS,
    METHODS,
    SegmentationModel,
    build_network,
    uses_kinematics,
)

SRC = Path(tipseg.__file__).resolve().parent
TINY = preset(MODEL_PRESETS, "tiny", "model preset")


@pytest.mark.parametrize("method", list(METHODS))
def test_every_registered_method_trains_one_tiny_step(method):
    torch.manual_seed(0)
    net = build_network(method, TINY)
    assert isinstance(net, SegmentationModel) and type(net) is METHODS[method] and net.name == method
    h, w = TINY.input_hw
    image = torch.randn(2, 3, h, w)
    render = torch.randint(0, 4, (2, h, w))
    target = torch.randint(0, 4, (2, h, w))
    needs_r = uses_kinematics(method, TINY)
    if needs_r:  # the base class's contract: a method that uses R refuses to run without it, or with a wrong one
        with pytest.raises(ValueError, match="needs the rendered part mask"):
            net(image, None)
        with pytest.raises(ValueError, match="does not match"):
            net(image, render[:, :-1])
    before = [p.detach().clone() for p in net.parameters()]
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net.train()
    out = net(image, render if needs_r else None)
    assert out.logits.shape == (2, 4, h, w)
    loss = VKGLLoss(TINY)(out, target, render).total
    assert torch.isfinite(loss)
    loss.backward()
    opt.step()
    changed = sum(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
    assert changed > len(before) // 2, f"{method}: only {changed} of {len(before)} tensors trained"


def test_the_registry_derives_every_list_of_methods():
    assert next(iter(METHODS)) == "vkgl" and set(KINEMATICS_METHODS) == {m for m, c in METHODS.items() if c.takes_render}
    assert set(METHODS) <= set(KNOWN_LABELS)
    assert all(not uses_kinematics(m, TINY) for m in METHODS if m in IMAGE_ONLY_LABELS)
    assert {"vkgl[vis]", "vkgl[vis+gcn]"} <= set(IMAGE_ONLY_LABELS) and "vkgl[vis+kin]" not in IMAGE_ONLY_LABELS


def test_no_module_outside_models_lists_a_baseline_by_name():
    """The registry is the only list: a baseline's name is written only in its own module under models/
    (the CLI's help and errors, configs, tables and figures read the registry)."""
    offenders = []
    for path in SRC.rglob("*.py"):
        if path.parent.name == "models":
            continue
        for k, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"""["'](deeplabv3|swin)["']""", line):
                offenders.append(f"{path.relative_to(SRC)}:{k}: {line.strip()}")
    assert not offenders, "method names listed outside the registry:\n" + "\n".join(offenders)
