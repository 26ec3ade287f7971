"""Typed, validated configuration with named presets.

Every config is a frozen pydantic model that rejects unknown fields, so a typo in a YAML file is an
error naming the field rather than a silently ignored value. Each room of the package keeps its
config here, with its presets (``paper`` for the paper's settings, ``cpu`` for this kind of machine,
``tiny`` for tests) in a ``PRESETS`` mapping; :func:`preset` looks one up by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tipseg.errors import TipsegError

C = TypeVar("C", bound="StrictModel")


class StrictModel(BaseModel):
    """Base of every config: unknown fields are errors, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def format_validation_error(err: ValidationError) -> str:
    """One line per problem: ``field.path: message``."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "<root>"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)


def load_config(cls: type[C], data: dict, where: str | Path | None = None) -> C:
    """Validate ``data`` into ``cls``; a bad field raises one readable :class:`TipsegError`."""
    try:
        return cls.model_validate(data)
    except ValidationError as err:
        raise TipsegError(f"invalid {cls.__name__}: {format_validation_error(err)}", where) from None


def load_yaml_config(cls: type[C], path: str | Path) -> C:
    path = Path(path)
    if path.is_dir():
        raise TipsegError("is a folder, not a YAML config file", path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TipsegError("file not found", path) from None
    except UnicodeDecodeError as err:
        raise TipsegError(f"not a YAML text file (byte {err.start} is not UTF-8; a binary file?)", path) from None
    except OSError as err:
        raise TipsegError(f"cannot read the file ({err.strerror or err})", path) from None
    except yaml.YAMLError as err:
        raise TipsegError(f"not valid YAML ({' '.join(str(err).split())})", path) from None
    if not isinstance(data, dict):
        raise TipsegError("expected a mapping at the top level", path)
    return load_config(cls, data, path)


def preset(presets: dict[str, C], name: str, kind: str = "preset") -> C:
    try:
        return presets[name]
    except KeyError:
        raise TipsegError(f"unknown {kind} {name!r}; choose one of {sorted(presets)}") from None


# ---------------------------------------------------------------------------------------------------
# Kinematics rendering (paper section II-B)
# ---------------------------------------------------------------------------------------------------
class RenderConfig(StrictModel):
    """How the kinematics are rendered into the part mask R.

    ``decimation``: quadric decimation rate (triangle count divided by this; 1 = none).
    ``scale``: render at ``1/scale`` of the image size, then nearest-neighbour resize (s in the paper).
    ``cull_rays``: cast rays only where the projected decimated meshes can land (exact, faster).
    """

    decimation: float = Field(10.0, ge=1.0, le=1000.0)
    scale: int = Field(2, ge=1, le=16)
    cull_rays: bool = True


RENDER_PRESETS: dict[str, RenderConfig] = {
    "paper": RenderConfig(decimation=10.0, scale=2),
    "full": RenderConfig(decimation=1.0, scale=1),
}


# ---------------------------------------------------------------------------------------------------
# Model: the visual-kinematics graph network (paper sections II-A, II-C, II-D; docs/model.md)
# ---------------------------------------------------------------------------------------------------
ModelVariant = Literal["vis", "vis+gcn", "vis+kin", "vis+kin+gcn", "full"]


class ModelConfig(StrictModel):
    """The network, its losses and the schedule a preset was sized for.

    ``variant`` selects a row of the paper's Table III: ``vis`` (image encoder + decoder),
    ``vis+gcn`` (+ part graph), ``vis+kin`` (+ kinematics encoder and fusion, no graphs),
    ``vis+kin+gcn`` (both part graphs) and ``full`` (``vis+kin+gcn`` + node contrastive loss).
    ``embed_dim`` is C: split into 3 part partitions, so it must divide by 3 and by ``num_heads``.
    ``input_size``: the network's input width, and its height unless ``input_height`` is set (both
    multiples of 32, which the smp baselines need). Frames are letterboxed into it: resized with their
    aspect ratio kept, the rest padded (``tipseg.data.letterbox``). ``backbone``: the CNN of every method's
    encoder (ResNet-18/34, or EfficientNet-Lite0 from timm); ``backbone_weights``: pretrained weights for it,
    a local file or ``imagenet`` (EfficientNet-Lite0's packaged ImageNet weights), loaded into the image
    encoders of every method alike (:mod:`tipseg.models.pretrained`; no downloads). ``batch_size`` / ``epochs``: the training schedule the preset was
    sized for (see docs/training.md).

    Losses: ``similarity`` is s(.,.) of equation 3, ``dot`` as the paper writes it or ``cosine``;
    ``nc_negatives`` ``nodes`` takes the negatives of an anchor from the other nodes of the same sample
    (the paper), ``batch`` also from every node of the other samples in the batch, ``frames`` (beyond the
    paper, :class:`tipseg.losses.FrameContrast`) from the same part of other frames, those of the batch and a
    memory of the last ``nc_memory`` training frames, through a training-only projection head, by cosine
    similarity, and without the frames whose rendered part overlaps the anchor's by an IoU above
    ``nc_duplicate_iou`` (near-duplicates: no image can tell them apart). ``ds_kinematics``
    also puts deep supervision on the kinematics graph's partitions (the paper supervises G only).

    Beyond the paper (issue 20; docs/model.md, "Variants beyond the paper"): ``kin_skips`` gives the decoder
    R at every scale, each part's channel gated by a per-frame trust in that part's render (VKGL variants
    with the kinematics branch). ``kin_augment``: during training, R is re-rendered from the logged
    kinematics perturbed along the instrument chain and the camera, at a random scale in ``[0, kin_augment]``
    of the synthetic error model (0 = off; the cached R). ``trust_supervision`` (with ``kin_skips``): the weight
    of a loss that teaches the skips' per-part trust t_v how right this frame's R is: binary CE between t_v and
    the Dice of R's part v against the label's, over the parts R has (:meth:`tipseg.losses.VKGLLoss.trust_loss`).
    ``kin_corrected``: the share of training items whose R is rendered from their kinematics corrected against
    their own label by the per-frame fit (:mod:`tipseg.correction`, what the closed loop does at test time with the
    network's segmentation), so the network also learns from an R close to the truth; the rest keep ``kin_augment``'s
    draws (:class:`tipseg.engine.kinematics_augment.LabelCorrected`). ``trust_stride`` (with ``kin_skips``): where the trust's agreement is measured: 16, against the image graph's
    deep-supervision masks, or 4, against a stride-4 image-only head on the encoder's stride-4 skip and the graph's
    features (deep-supervised like the graph's heads, weight :data:`tipseg.losses.FINE_DS_WEIGHT`), where a tip has
    pixels. ``early_fusion`` (VKGL variants with the kinematics branch): the image encoder takes Colleoni's input, the frame
    and the one-hot R concatenated (7 channels), so R also reaches every stage of the encoder and its skips.
    ``image_fallback`` (VKGL variants with the kinematics branch, not with ``early_fusion``): a second decoder on the
    image branch alone and a per-pixel selector that mixes its answer with the R-guided one (:mod:`tipseg.models.fallback`);
    ``fallback_network`` ``unet`` makes the image-only answer a whole U-Net of the baseline's kind instead of a decoder.
    Written as run-label modifiers (:data:`VARIANT_MODIFIERS`): ``vkgl[full+skips]``, ``vkgl[full+skips+kinaug]``.
    """

    variant: ModelVariant = "full"
    input_size: int = Field(960, ge=32, le=4096, multiple_of=32)
    input_height: int | None = Field(None, ge=32, le=4096, multiple_of=32)
    backbone: Literal["resnet18", "resnet34", "efficientnet_lite0"] = "resnet34"
    backbone_weights: str | None = None
    embed_dim: int = Field(768, ge=12, le=4096)
    num_heads: int = Field(12, ge=1, le=64)
    mlp_ratio: float = Field(4.0, gt=0.0, le=16.0)
    transformer_layers: int = Field(6, ge=0, le=48)
    gcn_layers: int = Field(3, ge=1, le=16)
    decoder_channels: tuple[int, int, int, int, int] = (512, 256, 128, 64, 16)
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    tau: float = Field(0.1, gt=0.0, le=10.0)
    similarity: Literal["dot", "cosine"] = "dot"
    nc_negatives: Literal["nodes", "batch", "frames"] = "nodes"
    nc_memory: int = Field(64, ge=0, le=65536)
    nc_duplicate_iou: float = Field(0.5, gt=0.0, le=1.0)
    ds_kinematics: bool = False
    kin_skips: bool = False
    kin_augment: float = Field(0.0, ge=0.0, le=10.0)
    trust_supervision: float = Field(0.0, ge=0.0, le=10.0)
    early_fusion: bool = False
    trust_stride: Literal[4, 16] = 16
    kin_corrected: float = Field(0.0, ge=0.0, le=1.0)
    image_fallback: bool = False
    fallback_network: Literal["decoder", "unet"] = "decoder"
    lambda_nc: float = Field(1.0, ge=0.0)
    lambda_ds: float = Field(0.05, ge=0.0)
    batch_size: int = Field(4, ge=1, le=1024)
    epochs: int = Field(100, ge=1, le=100000)
    #: The learning rate over the ``epochs``: ``step`` is the paper's StepLR (TrainConfig's ``lr_step`` and
    #: ``lr_gamma``); ``cosine`` anneals from ``lr`` to 0 along half a cosine, stepped per epoch
    #: (docs/training.md, "Schedules and the fold's cost").
    lr_schedule: Literal["step", "cosine"] = "step"

    @model_validator(mode="after")
    def _check_widths(self) -> ModelConfig:
        if self.embed_dim % 3:
            raise ValueError(f"embed_dim {self.embed_dim} must divide by 3 (one partition per part)")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must divide by num_heads {self.num_heads}")
        if min(self.decoder_channels) < 1:
            raise ValueError("decoder_channels must all be >= 1")
        if self.image_fallback and not self.uses_kinematics:
            raise ValueError(f"image_fallback needs the kinematics branch; variant {self.variant!r} has none")
        if self.image_fallback and self.early_fusion:
            raise ValueError("image_fallback needs an image branch that R does not reach; early_fusion feeds R to it")
        if self.fallback_network != "decoder" and not self.image_fallback:
            raise ValueError(f"fallback_network {self.fallback_network!r} needs image_fallback")
        return self

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) of the network input."""
        return (self.input_height or self.input_size, self.input_size)

    @property
    def uses_kinematics(self) -> bool:
        return "kin" in self.variant or self.variant == "full"

    @property
    def uses_graph(self) -> bool:
        return "gcn" in self.variant or self.variant == "full"

    @property
    def uses_contrastive(self) -> bool:
        return self.variant == "full"


#: Modifiers of a VKGL variant, written after it in a run label (``vkgl[full+skips+kinaug]``):
#: name -> (ModelConfig field, value). A modifier names a change beyond the paper; the label lists the
#: modifiers whose field differs from its default, in this order.
VARIANT_MODIFIERS: dict[str, tuple[str, object]] = {
    "skips": ("kin_skips", True),
    "kinaug": ("kin_augment", 3.0),
    "batchneg": ("nc_negatives", "batch"),
    "ncframes": ("nc_negatives", "frames"),
    "trustsup": ("trust_supervision", 0.5),
    "earlyfuse": ("early_fusion", True),
    "finetrust": ("trust_stride", 4),
    "kincorr": ("kin_corrected", 0.3),
    "fallback": ("image_fallback", True),
    "fallbackunet": ("fallback_network", "unet"),
}

#: The modifiers a baseline that takes R accepts (``colleoni[kinaug]``): they change its training R only; the others
#: change VKGL's own modules or losses.
BASELINE_MODIFIERS: tuple[str, ...] = ("kinaug", "kincorr")


def split_variant(text: str) -> tuple[str, dict[str, object]]:
    """``"full+skips+kinaug"`` -> ``("full", {"kin_skips": True, "kin_augment": 3.0})``: the Table III variant
    and the ModelConfig fields its trailing modifiers set (:data:`VARIANT_MODIFIERS`)."""
    tokens = text.split("+")
    fields: dict[str, object] = {}
    while len(tokens) > 1 and tokens[-1] in VARIANT_MODIFIERS:
        name, value = VARIANT_MODIFIERS[tokens.pop()]
        fields[name] = value
    return "+".join(tokens), fields


def variant_modifiers(model: ModelConfig) -> list[str]:
    """The modifiers of ``model`` that a run label lists (those whose field is not at its default)."""
    out = []
    for mod, (name, value) in VARIANT_MODIFIERS.items():
        current = getattr(model, name)
        if current == ModelConfig.model_fields[name].default:
            continue
        if name == "nc_negatives" and not model.uses_contrastive:
            continue  # the negatives only matter with the contrastive loss
        if sum(field == name for field, _ in VARIANT_MODIFIERS.values()) > 1 and current != value:
            continue  # a field with several modifiers (batchneg, ncframes) is named by its value
        out.append(mod)
    return out


# Sized by measured training-step time so one LOPO fold of the `small` synthetic dataset (144 training
# + 16 validation frames) trains 20 epochs in about 5 minutes on 2 CPU cores: 0.33 s per step of 4 at
# 160x128 (1.1 s at 256x192), docs/training.md. 640x480 frames letterbox to 160x120 (8 rows of padding).
# The encoder is EfficientNet-Lite0 from its ImageNet weights, for every method alike, since decision rule 4
# (docs/results/decision-rules-2026-12-22.md): on the development fold it gave U-Net 46.8 against 32.8 from
# scratch with ResNet-18 and early fusion 47.2 against 34.0 (docs/model.md, "Pretrained encoders").
_RESNET18 = {"backbone": "resnet18", "backbone_weights": None}
_CPU_MODEL = ModelConfig(
    input_size=160,
    input_height=128,
    backbone="efficientnet_lite0",
    backbone_weights="imagenet",
    embed_dim=192,
    num_heads=4,
    mlp_ratio=2.0,
    transformer_layers=2,
    decoder_channels=(128, 64, 32, 16, 16),
    batch_size=4,
    epochs=20,
)

MODEL_PRESETS: dict[str, ModelConfig] = {
    # The paper's network: 960x960 input, ResNet-34 stages 1-3, C = 768, 6 transformer layers,
    # 3 GCN layers, 5 decoder stages.
    "paper": ModelConfig(),
    "cpu": _CPU_MODEL,
    # The cpu network at 96x128 (1280x960 or 640x480 frames letterbox to exactly 128x96): 40 fps network-only
    # against the cpu preset's 28-31 on this 2-core machine, for live use with headroom over 20 fps end to
    # end (docs/performance.md). Trained and scored like cpu (docs/results/cv-small-realtime).
    # It keeps ResNet-18 from scratch until its speed with EfficientNet-Lite0 is measured.
    "realtime": ModelConfig.model_validate(_CPU_MODEL.model_dump() | {"input_size": 128, "input_height": 96}
                                           | _RESNET18),
    # For tests: the cpu preset narrower and at 64 px; still every module.
    "tiny": ModelConfig.model_validate(
        _CPU_MODEL.model_dump()
        | {"input_size": 64, "input_height": None, "embed_dim": 48, "transformer_layers": 1,
           "decoder_channels": (32, 16, 16, 8, 8), "batch_size": 2, "epochs": 1} | _RESNET18
    ),
}


class TestTimeConfig(StrictModel):
    """Test-time adaptation at evaluation (docs/model.md, "Test-time BN update").

    ``mode``: ``none``; ``bn`` re-estimates BatchNorm statistics on the test batches (model otherwise
    frozen); ``tent`` also minimises prediction entropy on the BN affine parameters only (Wang et al.
    2021). ``max_batches`` caps how many test batches are used (None = all).
    """

    __test__ = False  # not a pytest class

    mode: Literal["none", "bn", "tent"] = "none"
    tent_lr: float = Field(1e-4, gt=0.0, le=1.0)
    tent_steps: int = Field(1, ge=1, le=100)
    max_batches: int | None = Field(None, ge=1)


class CorrectionConfig(StrictModel):
    """Online kinematics correction from a segmentation (tipseg.correction, docs/correction.md).

    The fit runs at ``work_width`` pixels across (the image scaled down, aspect kept). Per arm and part, the
    render gives ``contour_points_per_part`` points on its silhouette's outline and ``points_per_part`` inside
    it; every rendered point is matched to the segmentation's distance transform, and
    ``seg_points_per_part`` pixels of the segmentation's outline per part to the nearest rendered outline
    point (a two-way Chamfer term between outlines); Huber loss with ``huber_px`` (work pixels). Matching
    outline to outline keeps the second term near zero at the right pose: sparse points spread over the
    whole part (the first version) left a few pixels of nearest-point residual there, which pulled the fit
    away from the truth (docs/correction.md). Segmented pixels further than ``gate_px`` from every
    rendered point of their part at the start are ignored (a non-robotic instrument, a false positive).
    The priors are Gaussian with these standard deviations, in units of ``prior_weight`` times one
    work pixel of mean residual. ``rounds``: re-render and refit (visibility changes with the correction).
    ``camera_filter``: in a stream, the share of each frame's camera estimate taken into the slowly
    varying hand-eye estimate (0 = frozen, 1 = per frame).
    """

    work_width: int = Field(320, ge=32, le=4096)
    contour_points_per_part: int = Field(300, ge=4, le=5000)
    points_per_part: int = Field(30, ge=0, le=2000)
    seg_points_per_part: int = Field(100, ge=4, le=2000)
    iterations: int = Field(12, ge=1, le=100)
    rounds: int = Field(1, ge=1, le=5)
    huber_px: float = Field(2.0, gt=0.0)
    gate_px: float = Field(30.0, gt=0.0)
    decimation: float = Field(10.0, ge=1.0)
    camera_rotation_deg: float = Field(2.0, gt=0.0)
    camera_translation_mm: float = Field(6.0, gt=0.0)
    arm_tilt_deg: float = Field(1.0, gt=0.0)
    arm_roll_deg: float = Field(4.0, gt=0.0)
    arm_translation_mm: float = Field(2.0, gt=0.0)
    wrist_deg: float = Field(5.0, gt=0.0)
    jaw_deg: float = Field(6.0, gt=0.0)
    prior_weight: float = Field(0.3, gt=0.0)
    camera_filter: float = Field(0.3, ge=0.0, le=1.0)
    seed: int = 0


class CalibrationConfig(StrictModel):
    """Calibration of the terms that stay put over a procedure (tipseg.correction.calibration, docs/correction.md).

    Estimated jointly over ``frames`` frames: the hand-eye correction (6) and per arm a rotation about its
    remote centre of motion (2, across the shaft: the outer yaw and pitch offsets), the insertion, roll,
    wrist pitch, wrist yaw and jaw offsets and a wrist gain (cable stretch). The priors are Gaussian with
    these standard deviations (``prior_weight`` as in :class:`CorrectionConfig`); the data term is each frame's
    two-way Chamfer cost (the per-frame fit's, with its sampling settings from ``correction``) under a
    soft-L1 loss of scale ``loss_px`` (work pixels). ``rounds``: re-render the points under the estimate and
    refit. The RCM check then frees a shift of each arm's pivot (prior ``rcm_shift_mm``) and flags arms
    whose pivots disagree by more than ``flag_mm`` and three standard deviations. Frames need at least
    ``min_tip_px`` segmented tip pixels (at the dataset's size) to be chosen. ``latency_ms`` > 0 also
    estimates the kinematics clock's lag, when there are at least ``latency_min_frames`` frames: the tips are
    rendered with the kinematics read at t + dt for dt in -latency_ms ... +latency_ms (steps of
    ``latency_step_ms``, rows interpolated) and scored by their mean tip IoU against the segmentations, first as
    logged, then through a fit made at the best dt; the terms are refitted where the second search ends
    (:func:`tipseg.correction.calibration.calibrate_with_latency`). 0: no latency term, the kinematics read at
    each frame's time, as before 2026-12-22.
    """

    frames: int = Field(20, ge=1, le=1000)
    rounds: int = Field(2, ge=1, le=6)
    max_evaluations: int = Field(25, ge=2, le=500)
    loss_px: float = Field(2.0, gt=0.0)
    prior_weight: float = Field(0.3, gt=0.0)
    camera_rotation_deg: float = Field(3.0, gt=0.0)
    camera_translation_mm: float = Field(10.0, gt=0.0)
    rcm_rotation_deg: float = Field(0.5, gt=0.0)
    insertion_mm: float = Field(2.0, gt=0.0)
    roll_deg: float = Field(4.0, gt=0.0)
    wrist_deg: float = Field(5.0, gt=0.0)
    wrist_gain: float = Field(0.1, gt=0.0)
    jaw_deg: float = Field(6.0, gt=0.0)
    rcm_shift_mm: float = Field(5.0, gt=0.0)
    # 5 mm: on the development set (seed 1) two right pivots disagreed by 2.65 mm after a 20-frame fit
    flag_mm: float = Field(5.0, gt=0.0)
    min_tip_px: int = Field(20, ge=0)
    # on by decision rule 5 (docs/correction.md, "The latency term"): on the development pair it found 60 and 30 ms
    # (true 59.6 and 32.0) and lifted the held-out tip IoU of the calibration alone from 0.638 / 0.499 to 0.786 / 0.504
    latency_ms: float = Field(100.0, ge=0.0, le=1000.0)
    latency_step_ms: float = Field(10.0, gt=0.0, le=1000.0)
    # from two frames (a test on `tiny`) the searched lag took up hand-eye error (2.4 mm left, against 1.6 from the
    # plain fit); measured to help at 20 frames: below 10 frames no latency is searched
    latency_min_frames: int = Field(10, ge=1)
    correction: CorrectionConfig = Field(default_factory=CorrectionConfig)
    seed: int = 0


# ---------------------------------------------------------------------------------------------------
# Synthetic multi-procedure dataset (issue 3, tipseg.synth)
# ---------------------------------------------------------------------------------------------------
def _ordered_pair(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1] or v[0] < 0:
        raise ValueError(f"needs 0 <= low <= high, got {list(v)}")
    return v


class DeviationConfig(StrictModel):
    """Kinematics errors of a real robot, applied to the poses written to kinematics.csv.

    Per sequence: a hand-eye calibration error of the endoscope (rotation angle and translation
    magnitude drawn uniformly from the ranges; ``hand_eye_axial_share`` of the translation lies along
    the optical axis, which calibration pins down worst), slow drift of it, constant joint offsets
    (outer yaw/pitch, insertion, roll, wrist, jaw) and cable stretch (a fraction of each wrist angle
    lost), latency and per-row jitter between the video and kinematics clocks. ``scale`` multiplies
    all of it (0 = perfect kinematics).
    """

    scale: float = Field(1.0, ge=0.0, le=10.0)
    # 0.5-2 degrees rather than the 1-3: with 1-3 the rendered tips landed 35-90 px (median per
    # procedure, small preset scaled to 1280x960) from the labels, above the 10-60 px target; with
    # 0.5-2, 29-75 px (docs/synthetic-data.md).
    hand_eye_rotation_deg: tuple[float, float] = (0.5, 2.0)
    hand_eye_translation_mm: tuple[float, float] = (2.0, 8.0)
    hand_eye_axial_share: float = Field(0.9, ge=0.0, le=1.0)
    drift_rotation_deg: float = Field(0.4, ge=0.0, le=10.0)
    drift_translation_mm: float = Field(0.8, ge=0.0, le=20.0)
    outer_error_deg: float = Field(0.3, ge=0.0, le=10.0)
    insertion_error_mm: float = Field(1.0, ge=0.0, le=20.0)
    roll_error_deg: float = Field(2.0, ge=0.0, le=30.0)
    wrist_error_deg: float = Field(3.0, ge=0.0, le=30.0)
    cable_stretch: float = Field(0.06, ge=0.0, le=0.5)
    jaw_error_deg: float = Field(4.0, ge=0.0, le=30.0)
    latency_s: tuple[float, float] = (0.02, 0.08)
    jitter_s: float = Field(0.01, ge=0.0, le=0.1)

    @model_validator(mode="after")
    def _pairs(self):
        for name in ("hand_eye_rotation_deg", "hand_eye_translation_mm", "latency_s"):
            try:
                _ordered_pair(getattr(self, name))
            except ValueError as err:
                raise ValueError(f"{name}: {err}") from None
        return self


class SynthConfig(StrictModel):
    """What ``tipseg synth`` generates (docs/synthetic-data.md).

    ``procedures``: built-in profile names or YAML paths (one folder each). ``texel_mm``: tissue texture
    resolution; ``tissue_cell_mm``: tissue mesh cell size. ``max_slots_factor``: frame slots tried per
    wanted frame before giving up (slots with no visible instrument are skipped, as in the paper).
    """

    procedures: tuple[str, ...] = (
        "porcine_distal_gastrectomy", "cadaver_distal_gastrectomy", "cadaver_fundoplication",
        "cadaver_prostatectomy", "cadaver_tme",
    )
    frames_per_procedure: int = Field(190, ge=1, le=100000)
    width: int = Field(1280, ge=32, le=8192)
    height: int = Field(960, ge=32, le=8192)
    stereo: bool = True
    baseline_mm: float = Field(4.5, gt=0.0, le=20.0)
    fov_deg: float = Field(70.0, ge=20.0, le=140.0)
    kinematics_hz: float = Field(5.0, gt=0.0, le=1000.0)
    frame_fps: float = Field(0.5, gt=0.0, le=60.0)
    texel_mm: float = Field(0.1, ge=0.02, le=2.0)
    tissue_cell_mm: float = Field(1.0, ge=0.2, le=10.0)
    max_slots_factor: float = Field(3.0, ge=1.0, le=100.0)
    workers: int = Field(2, ge=1, le=64)
    seed: int = Field(0, ge=0)
    deviation: DeviationConfig = DeviationConfig()


SYNTH_PRESETS: dict[str, SynthConfig] = {
    # The paper's dataset: 5 procedures x 190 annotated left frames, 1280x960 stereo.
    "paper": SynthConfig(),
    # Quick look / benchmarks: 5 x 40 frames at half resolution.
    "small": SynthConfig(frames_per_procedure=40, width=640, height=480, texel_mm=0.15),
    # Tests: 2 procedures x 3 frames at 320x240, coarse tissue.
    "tiny": SynthConfig(procedures=("porcine_distal_gastrectomy", "cadaver_tme"), frames_per_procedure=3,
                        width=320, height=240, texel_mm=0.4, tissue_cell_mm=2.0),
}


# ---------------------------------------------------------------------------------------------------
# Training (issue 7, tipseg.engine; docs/training.md)
# ---------------------------------------------------------------------------------------------------
TestTimeMode = Literal["none", "bn", "tent"]


class AugmentConfig(StrictModel):
    """Training augmentation (torchvision.transforms.v2).

    Geometric transforms (flip, affine) move the image, the label and the rendered mask R together
    (R is a kinematics render, so it moves with the image; the label never enters R). Photometric
    ones (colour jitter) touch the image only. ``enabled: false`` switches all of it off.
    """

    enabled: bool = True
    hflip: float = Field(0.5, ge=0.0, le=1.0)
    rotate_deg: float = Field(10.0, ge=0.0, le=180.0)
    scale: tuple[float, float] = (0.85, 1.15)
    translate: float = Field(0.08, ge=0.0, le=0.5)
    brightness: float = Field(0.25, ge=0.0, le=1.0)
    contrast: float = Field(0.25, ge=0.0, le=1.0)
    saturation: float = Field(0.2, ge=0.0, le=1.0)
    hue: float = Field(0.03, ge=0.0, le=0.5)

    @model_validator(mode="after")
    def _scale(self):
        if not 0 < self.scale[0] <= self.scale[1]:
            raise ValueError(f"scale needs 0 < low <= high, got {list(self.scale)}")
        return self


class TrainConfig(StrictModel):
    """How a network is trained (the paper's schedule by default) and scored.

    ``method``: a name of the method registry (``tipseg.models.METHODS``: vkgl, whose ``model.variant``
    picks the Table III row, or a baseline), a lowercase name checked against the registry when the network
    is built (configs sit below the models, so they do not list them). Adam at ``lr``, StepLR
    multiplying it by ``lr_gamma`` every ``lr_step`` epochs. ``model.epochs`` / ``model.batch_size`` are
    the schedule's length and batch. ``val_fraction``: the last frames (in time) of each training
    procedure held out for the "best" checkpoint; never the test procedure. ``test_time``: adaptation
    before scoring a held-out procedure (``bn``: the paper's test-time BN update).
    """

    method: str = Field("vkgl", pattern=r"^[a-z][a-z0-9_]*$")
    model: ModelConfig = ModelConfig()
    lr: float = Field(1e-3, gt=0.0, le=1.0)
    lr_step: int = Field(5, ge=1)
    lr_gamma: float = Field(0.8, gt=0.0, le=1.0)
    val_fraction: float = Field(0.1, ge=0.0, lt=0.9)
    augment: AugmentConfig = AugmentConfig()
    render: RenderConfig = RenderConfig()
    test_time: TestTimeMode = "bn"
    num_workers: int = Field(0, ge=0, le=64)
    seed: int = Field(0, ge=0)

    @property
    def label(self) -> str:
        """Display name of the run: ``vkgl`` for the full model, ``vkgl[<variant>]`` for an ablation."""
        if self.method != "vkgl":
            mods = [m for m in variant_modifiers(self.model) if m in BASELINE_MODIFIERS]
            return f"{self.method}[{'+'.join(mods)}]" if mods else self.method
        extra = "".join(f"+{m}" for m in variant_modifiers(self.model))
        if self.model.variant == "full" and not extra:
            return "vkgl"
        return f"vkgl[{self.model.variant}{extra}]"


def train_config(preset_name: str = "cpu", **overrides) -> TrainConfig:
    """The training config of a model preset (paper, cpu, realtime, tiny) with overrides (see
    :func:`override_train_config`)."""
    model = preset(MODEL_PRESETS, preset_name, "preset")
    return override_train_config({"model": model.model_dump()}, "training options", **overrides)


def override_train_config(data: dict, where: str | Path | None = None, **overrides) -> TrainConfig:
    """``data`` (a TrainConfig's fields, ``model`` a dict of ModelConfig's) with flat overrides, validated.

    The one override rule of presets and YAML configs alike: an override named like a ModelConfig field
    (``epochs``, ``batch_size``, ``variant``, ...) replaces the model's, any other a TrainConfig field
    (``method``, ``seed``, ``num_workers``, ...); an override of None changes nothing. A bad value raises one
    readable :class:`TipsegError` naming ``where``.

    Pretrained weights belong to the encoder they were made for: a ``backbone`` other than the data's, with
    no ``backbone_weights`` given, trains from scratch; ``backbone_weights="none"`` does so for any backbone.
    """
    model_fields = set(ModelConfig.model_fields)
    m_over = {k: v for k, v in overrides.items() if k in model_fields and v is not None}
    t_over = {k: v for k, v in overrides.items() if k not in model_fields and v is not None}
    if "backbone" in m_over and "backbone_weights" not in m_over \
            and m_over["backbone"] != data.get("model", {}).get("backbone", ModelConfig.model_fields["backbone"].default):
        m_over["backbone_weights"] = None
    if m_over.get("backbone_weights") == "none":
        m_over["backbone_weights"] = None
    return load_config(TrainConfig, data | t_over | {"model": data.get("model", {}) | m_over}, where)
