"""Models: the visual-kinematics graph network (VKGL), its parts and the benchmark's baselines.

Every method is a :class:`SegmentationModel` (``model(image, render) -> VKGLOutput``;
:mod:`tipseg.models.base`) registered in :data:`METHODS` (:mod:`tipseg.models.registry`, the only list of
methods). ``build_network(method, cfg)`` builds any of them; ``build_model(cfg)`` the VKGL network (its
``variant`` picks the Table III ablation); ``uses_kinematics(method, cfg)`` says whether it needs R.
"""

from __future__ import annotations

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, ImageOnlyModel, SegmentationModel, VKGLOutput, render_one_hot
from tipseg.models.colleoni import Colleoni
from tipseg.models.decoder import CascadedDecoder
from tipseg.models.deeplabv3 import DeepLabV3
from tipseg.models.encoder import HybridEncoder
from tipseg.models.part_graph import PART_EDGES, PartGraph, PartGraphOutput
from tipseg.models.registry import (
    ABLATION_LADDER,
    IMAGE_ONLY_LABELS,
    KINEMATICS_METHODS,
    KNOWN_LABELS,
    METHODS,
    OURS,
    build_network,
    check_method,
    label_uses_kinematics,
    model_config,
    uses_kinematics,
)
from tipseg.models.swin import Swin
from tipseg.models.unet import UNet, UnetBaseline
from tipseg.models.vkgl import VKGL, count_parameters


def build_model(cfg: ModelConfig | str = "cpu") -> VKGL:
    """The VKGL network for ``cfg`` (a :class:`ModelConfig` or a preset name: paper, cpu, realtime, tiny)."""
    return VKGL(model_config(cfg))


__all__ = [
    "ABLATION_LADDER",
    "IMAGE_ONLY_LABELS",
    "KINEMATICS_METHODS",
    "KNOWN_LABELS",
    "METHODS",
    "NUM_CLASSES",
    "OURS",
    "PART_EDGES",
    "VKGL",
    "CascadedDecoder",
    "Colleoni",
    "DeepLabV3",
    "HybridEncoder",
    "ImageOnlyModel",
    "PartGraph",
    "PartGraphOutput",
    "SegmentationModel",
    "Swin",
    "UNet",
    "UnetBaseline",
    "VKGLOutput",
    "build_model",
    "build_network",
    "check_method",
    "count_parameters",
    "label_uses_kinematics",
    "model_config",
    "render_one_hot",
    "uses_kinematics",
]
