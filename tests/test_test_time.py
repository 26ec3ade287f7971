"""Test-time BatchNorm adaptation: re-estimation changes BN buffers only; TENT also BN affine only."""

from __future__ import annotations

import pytest
import torch
from torch.nn.modules.batchnorm import _BatchNorm

from tipseg.config import MODEL_PRESETS, TestTimeConfig
from tipseg.engine import adapt, adapt_bn_statistics, batchnorm_layers, tent_adapt
from tipseg.errors import TipsegError
from tipseg.models import build_model

TINY = MODEL_PRESETS["tiny"].model_copy(update={"dropout": 0.5})


def _model():
    torch.manual_seed(0)
    model = build_model(TINY)
    model.train()
    with torch.no_grad():  # give the BN buffers training-like values to move away from
        model(*_batches(1, shift=0.0)[0])
    return model.eval()


def _batches(n=2, shift=2.0, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(2, 3, 64, 64, generator=g) * 1.5 + shift, torch.randint(0, 4, (2, 64, 64), generator=g))
            for _ in range(n)]


def _changed(before: dict, model) -> set[str]:
    after = model.state_dict()
    return {k for k in before if not torch.equal(before[k], after[k])}


def _bn_names(model, kinds=("running_mean", "running_var", "num_batches_tracked", "weight", "bias")):
    return {f"{name}.{k}" for name, m in model.named_modules() if isinstance(m, _BatchNorm) for k in kinds}


def test_bn_reestimation_changes_bn_buffers_and_nothing_else():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    momenta = [bn.momentum for bn in batchnorm_layers(model)]
    assert adapt_bn_statistics(model, _batches()) == 2
    changed = _changed(before, model)
    buffers = _bn_names(model, ("running_mean", "running_var", "num_batches_tracked"))
    assert changed and changed <= buffers
    assert "image_encoder.stem.1.running_mean" in changed and "kin_encoder.stem.1.running_var" in changed
    assert not model.training and all(not m.training for m in model.modules())
    assert [bn.momentum for bn in batchnorm_layers(model)] == momenta


def test_bn_reestimation_gives_the_test_batch_statistics():
    model = _model()
    batch = _batches(1)
    adapt_bn_statistics(model, batch)
    conv1_out = model.image_encoder.stem[0](batch[0][0])
    bn = model.image_encoder.stem[1]
    assert torch.allclose(bn.running_mean, conv1_out.mean(dim=(0, 2, 3)), atol=1e-5)
    assert torch.allclose(bn.running_var, conv1_out.var(dim=(0, 2, 3), unbiased=True), rtol=1e-4)


def test_dropout_stays_off_while_adapting():
    model = _model()
    seen = []
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.register_forward_pre_hook(lambda m, _: seen.append(m.training))
    adapt_bn_statistics(model, _batches(1))
    tent_adapt(model, _batches(1))
    assert seen and not any(seen)


def test_tent_changes_bn_affine_and_buffers_only_and_lowers_entropy():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    grads = {n: p.requires_grad for n, p in model.named_parameters()}
    batch = _batches(1)
    entropies = tent_adapt(model, batch * 4, steps=2, lr=1e-2)
    changed = _changed(before, model)
    assert changed <= _bn_names(model)
    assert any(k.endswith(".weight") for k in changed) and any(k.endswith(".running_mean") for k in changed)
    assert len(entropies) == 8 and entropies[-1] < entropies[0]
    assert {n: p.requires_grad for n, p in model.named_parameters()} == grads
    assert not model.training


def test_adapt_dispatches_on_the_config():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert adapt(model, _batches(), TestTimeConfig()) == {"mode": "none"}
    assert not _changed(before, model)
    assert adapt(model, _batches(3), TestTimeConfig(mode="bn", max_batches=2)) == {"mode": "bn", "batches": 2}
    summary = adapt(model, [{"image": x, "render": r} for x, r in _batches(1)], TestTimeConfig(mode="tent"))
    assert summary["mode"] == "tent" and summary["steps"] == 1


def test_no_test_batches_is_an_error():
    with pytest.raises(TipsegError, match="no test batches"):
        adapt_bn_statistics(_model(), [])
    with pytest.raises(TipsegError, match="no test batches"):
        tent_adapt(_model(), [])


def test_a_module_that_does_not_adapt_at_test_time_keeps_its_batchnorm(monkeypatch):
    """The +fallback selector can be left out of the test-time BN update (OutputSelect.adapts_at_test_time)."""
    from tipseg.config import MODEL_PRESETS
    from tipseg.models.fallback import OutputSelect
    from tipseg.models.registry import build_network

    net = build_network("vkgl", MODEL_PRESETS["tiny"].model_copy(update={"kin_skips": True, "image_fallback": True}))
    selector_bn = net.select.net[1]
    assert any(bn is selector_bn for bn in batchnorm_layers(net))  # today's default: adapted like every other
    monkeypatch.setattr(OutputSelect, "adapts_at_test_time", False)
    layers = batchnorm_layers(net)
    assert all(bn is not selector_bn for bn in layers) and len(layers) > 10
    before = selector_bn.running_mean.clone()
    batches = [(torch.randn(2, 3, 64, 64) * 3 + 1, torch.randint(0, 4, (2, 64, 64))) for _ in range(2)]
    adapt_bn_statistics(net, batches)
    assert torch.equal(selector_bn.running_mean, before) and not net.training
