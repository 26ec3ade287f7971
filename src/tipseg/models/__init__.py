"""Models: the visual-kinematics graph network (VKGL), its parts and baselines.

``build_model(cfg)`` gives the network for a :class:`tipseg.config.ModelConfig` (its ``variant``
picks the Table III ablation); every model is called as ``model(image, render)`` and returns a
:class:`VKGLOutput`.
"""

from __future__ import annotations

from tipseg.config import MODEL_PRESETS, ModelConfig, preset
from tipseg.models.baselines import UnetBaseline
from tipseg.models.decoder import CascadedDecoder
from tipseg.models.encoder import HybridEncoder
from tipseg.models.part_graph import PART_EDGES, PartGraph, PartGraphOutput
from tipseg.models.vkgl import NUM_CLASSES, VKGL, VKGLOutput, count_parameters, render_one_hot


def build_model(cfg: ModelConfig | str = "cpu") -> VKGL:
    """The VKGL network for ``cfg`` (a :class:`ModelConfig` or a preset name: paper, cpu, tiny)."""
    if isinstance(cfg, str):
        cfg = preset(MODEL_PRESETS, cfg, "model preset")
    return VKGL(cfg)


__all__ = [
    "NUM_CLASSES",
    "PART_EDGES",
    "VKGL",
    "CascadedDecoder",
    "HybridEncoder",
    "PartGraph",
    "PartGraphOutput",
    "UnetBaseline",
    "VKGLOutput",
    "build_model",
    "count_parameters",
    "render_one_hot",
]
