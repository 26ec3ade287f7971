"""The one registry of methods, built from the model classes: name -> class.

Every list of methods in tipseg (the CLI's ``--methods``, configs, cross-validation, tables and figures)
is read from :data:`METHODS`; a method's class says whether it takes R (:class:`SegmentationModel`).
Adding a baseline: its module under ``tipseg/models/``, one entry in ``_CLASSES`` below, and nothing else
(docs/extending.md; ``tests/test_baselines.py`` trains every registered method one ``tiny`` step).
"""

from __future__ import annotations

from typing import get_args

from tipseg.config import MODEL_PRESETS, ModelConfig, ModelVariant, preset, split_variant
from tipseg.errors import TipsegError
from tipseg.models.base import SegmentationModel
from tipseg.models.colleoni import Colleoni
from tipseg.models.deeplabv3 import DeepLabV3
from tipseg.models.swin import Swin
from tipseg.models.unet import UNet
from tipseg.models.vkgl import VKGL

#: in display order: our method first, then the baselines
_CLASSES: tuple[type[SegmentationModel], ...] = (VKGL, UNet, DeepLabV3, Swin, Colleoni)

METHODS: dict[str, type[SegmentationModel]] = {cls.name: cls for cls in _CLASSES}
"""The methods, ``{name: class}`` in display order (our method first); ``build_network`` takes the names."""

OURS = VKGL.name
"""Our method's name; its Table III variants are written ``vkgl[<variant>]``."""

ABLATION_LADDER: tuple[str, ...] = tuple(f"{OURS}[{v}]" if v != "full" else OURS for v in get_args(ModelVariant))
"""The ablation ladder of our method, from the image-only model to the full one (run labels)."""

EXTRA_LABELS: tuple[str, ...] = (f"{OURS}[full+batchneg]", f"{OURS}[full+skips]", f"{OURS}[full+kinaug]",
                                 f"{OURS}[full+skips+kinaug]", f"{OURS}[vis+kin+gcn+skips+kinaug]",
                                 f"{OURS}[full+skips+kinaug+ncframes]", f"{OURS}[full+skips+kinaug+ncframes+trustsup]",
                                 f"{OURS}[full+skips+kinaug+ncframes+earlyfuse]", "colleoni[kinaug]")
"""Other run labels that the CLI takes: our method's variants with modifiers beyond the paper
(:data:`tipseg.config.VARIANT_MODIFIERS`; any combination parses) and a baseline with one
(:data:`tipseg.config.BASELINE_MODIFIERS`); these have fixed colours in figures."""

KNOWN_LABELS: tuple[str, ...] = (*METHODS, *(lab for lab in ABLATION_LADDER if lab != OURS), *EXTRA_LABELS)
"""Every run label the CLI takes, methods first (figures give each a fixed colour in this order)."""


def model_config(cfg: ModelConfig | str) -> ModelConfig:
    """A ModelConfig, or a preset name: paper, cpu, realtime, tiny."""
    return preset(MODEL_PRESETS, cfg, "model preset") if isinstance(cfg, str) else cfg


def check_method(method: str) -> type[SegmentationModel]:
    """The class of ``method``, or a one-line error naming the registered methods."""
    if method not in METHODS:
        raise TipsegError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[method]


def build_network(method: str, cfg: ModelConfig | str = "cpu") -> SegmentationModel:
    """The network of ``method`` (a key of :data:`METHODS`) for ``cfg`` (a ModelConfig or a preset name);
    ``vkgl``'s ``cfg.variant`` picks the ablation, the baselines use ``cfg.backbone`` (and Swin
    ``cfg.input_hw``) and ignore the VKGL-specific fields."""
    return check_method(method)(model_config(cfg))


def uses_kinematics(method: str, cfg: ModelConfig | str = "cpu") -> bool:
    """Whether ``method``'s network for ``cfg`` needs the rendered part mask R."""
    return check_method(method).uses_kinematics(model_config(cfg))


def label_uses_kinematics(label: str) -> bool:
    """Whether the run label (``unet``, ``vkgl``, ``vkgl[vis+gcn]``, ...) is of a network that needs R."""
    method, _, variant = label.partition("[")
    cfg = MODEL_PRESETS["tiny"]
    if variant and method == OURS:  # a baseline's modifiers (colleoni[kinaug]) do not change its input
        base, fields = split_variant(variant.rstrip("]"))
        cfg = ModelConfig.model_validate(cfg.model_dump() | fields | {"variant": base})
    return uses_kinematics(method, cfg)


IMAGE_ONLY_LABELS: tuple[str, ...] = tuple(lab for lab in (*METHODS, *ABLATION_LADDER)
                                           if not label_uses_kinematics(lab))
"""The run labels of image-only networks (the flat reference of the robustness study)."""

KINEMATICS_METHODS: tuple[str, ...] = tuple(name for name, cls in METHODS.items() if cls.takes_render)
"""Methods that can take R: colleoni always, vkgl when its variant has the kinematics branch."""
