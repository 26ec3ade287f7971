"""Models: the visual-kinematics graph network (VKGL), its parts and the benchmark's baselines.

``build_model(cfg)`` gives the VKGL network for a :class:`tipseg.config.ModelConfig` (its ``variant``
picks the Table III ablation); ``build_network(method, cfg)`` any of :data:`METHODS` (VKGL or a
baseline: ``unet``, ``deeplabv3``, ``swin``, ``colleoni``). Every network is called as
``model(image, render)`` and returns a :class:`VKGLOutput`; ``uses_kinematics(method, cfg)`` says
whether it needs ``render``.
"""

from __future__ import annotations

from torch import nn

from tipseg.config import MODEL_PRESETS, ModelConfig, preset
from tipseg.errors import TipsegError
from tipseg.models.colleoni import Colleoni
from tipseg.models.decoder import CascadedDecoder
from tipseg.models.deeplabv3 import DeepLabV3
from tipseg.models.encoder import HybridEncoder
from tipseg.models.part_graph import PART_EDGES, PartGraph, PartGraphOutput
from tipseg.models.swin import Swin
from tipseg.models.unet import UNet, UnetBaseline
from tipseg.models.vkgl import NUM_CLASSES, VKGL, VKGLOutput, count_parameters, render_one_hot

METHODS = ("vkgl", "unet", "deeplabv3", "swin", "colleoni")
"""The benchmark's methods, the names ``build_network`` takes."""

KINEMATICS_METHODS = ("vkgl", "colleoni")
"""Methods that can take the rendered mask R: colleoni always, vkgl when its variant has the
kinematics branch (see :func:`uses_kinematics`)."""

_NETWORKS: dict[str, type[nn.Module]] = {
    "vkgl": VKGL, "unet": UNet, "deeplabv3": DeepLabV3, "swin": Swin, "colleoni": Colleoni,
}


def _model_config(cfg: ModelConfig | str) -> ModelConfig:
    return preset(MODEL_PRESETS, cfg, "model preset") if isinstance(cfg, str) else cfg


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise TipsegError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")


def build_model(cfg: ModelConfig | str = "cpu") -> VKGL:
    """The VKGL network for ``cfg`` (a :class:`ModelConfig` or a preset name: paper, cpu, realtime, tiny)."""
    if isinstance(cfg, str):
        cfg = preset(MODEL_PRESETS, cfg, "model preset")
    return VKGL(cfg)


def build_network(method: str, cfg: ModelConfig | str = "cpu") -> nn.Module:
    """The network of ``method`` (one of :data:`METHODS`) for ``cfg`` (a :class:`ModelConfig` or a
    preset name); ``vkgl`` is :class:`VKGL` (``cfg.variant`` picks the ablation), the baselines use
    ``cfg.backbone`` and ``cfg.input_hw`` (Swin) and ignore the VKGL-specific fields."""
    _check_method(method)
    return _NETWORKS[method](_model_config(cfg))


def uses_kinematics(method: str, cfg: ModelConfig | str = "cpu") -> bool:
    """Whether ``method``'s network needs the rendered part mask R (vkgl: ``cfg.uses_kinematics``)."""
    _check_method(method)
    if method == "vkgl":
        return _model_config(cfg).uses_kinematics
    return method in KINEMATICS_METHODS


__all__ = [
    "KINEMATICS_METHODS",
    "METHODS",
    "NUM_CLASSES",
    "PART_EDGES",
    "VKGL",
    "CascadedDecoder",
    "Colleoni",
    "DeepLabV3",
    "HybridEncoder",
    "PartGraph",
    "PartGraphOutput",
    "Swin",
    "UNet",
    "UnetBaseline",
    "VKGLOutput",
    "build_model",
    "build_network",
    "count_parameters",
    "render_one_hot",
    "uses_kinematics",
]
