"""Procedure profiles: what makes one surgical procedure look different from another.

A profile is a YAML file validated by :class:`ProcedureProfile` (a frozen pydantic model that rejects
unknown fields), so a missing or out-of-range field is one readable error naming the field. The
paper's five procedures are built in (``synth/profiles/*.yaml``); a user adds a sixth with
``tipseg synth --profile my.yaml`` without writing code.

The profiles vary what the *image* looks like (palette, fat, blood, gloss, lighting, working depth,
artefact rates, instrument mix) but not the robot: motion and kinematics-error statistics are the
generator's, shared by every procedure, so that kinematics stay similar across procedures while the
images do not (the premise of the paper).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, Field, field_validator

from tipseg.config import StrictModel, load_yaml_config
from tipseg.errors import TipsegError


def _check_rgb(v: tuple[float, float, float]) -> tuple[float, float, float]:
    if any(not (0.0 <= c <= 1.0) for c in v):
        raise ValueError(f"colour components must be in [0, 1], got {list(v)}")
    return v


#: RGB in [0, 1] (display space).
RGB = Annotated[tuple[float, float, float], AfterValidator(_check_rgb)]
Unit = Annotated[float, Field(ge=0.0, le=1.0)]
#: Per-channel gains (white balance).
Gain = Annotated[tuple[float, float, float], AfterValidator(lambda v: _check_rgb(tuple(c / 2.0 for c in v)) and v)]


class Range(StrictModel):
    """A closed interval ``[low, high]`` to draw a value from."""

    low: float
    high: float

    @field_validator("high")
    @classmethod
    def _ordered(cls, v, info):
        low = info.data.get("low")
        if low is not None and v < low:
            raise ValueError(f"high ({v}) is below low ({low})")
        return v

    def within(self, low: float, high: float, unit: str = "") -> Range:
        """This range, or a ValueError if it does not lie within ``[low, high]`` (for a field validator)."""
        if self.low < low or self.high > high:
            raise ValueError(f"must lie within [{low}, {high}]{unit}, got [{self.low}, {self.high}]")
        return self


class TissueProfile(StrictModel):
    """Tissue surface: colours, fat, vessels, blood, wetness and the shape of the field."""

    base_rgb: RGB
    shadow_rgb: RGB  # colour of deep, shadowed crevices (multiplied in)
    colour_variation: float = Field(ge=0.0, le=0.5)  # std of the slow albedo modulation
    organ_rgb: RGB  # a second organ (liver, prostate, bowel) in some of the field
    organ_fraction: Unit
    fat_rgb: RGB
    fat_fraction: Unit
    vessel_rgb: RGB
    vessel_density: float = Field(ge=0.0, le=3.0)  # 1 = the reference frame's dense net
    blood_rgb: RGB
    blood_fraction: Unit  # pooled / smeared blood on the tissue
    gloss: float = Field(ge=0.0, le=2.0)  # specular strength of wet tissue
    shininess: float = Field(ge=2.0, le=2000.0)  # Blinn-Phong exponent (higher: smaller, sharper spots)
    wetness: Unit  # share of the surface that is wet enough to glint
    fold_count: int = Field(ge=0, le=40)
    fold_height_mm: float = Field(ge=0.0, le=30.0)
    organ_count: int = Field(ge=0, le=10)
    organ_height_mm: float = Field(ge=0.0, le=60.0)
    roughness_mm: float = Field(ge=0.0, le=10.0)


class LightingProfile(StrictModel):
    """Endoscope headlight and sensor."""

    exposure: float = Field(gt=0.0, le=5.0)  # overall brightness gain
    white_balance: Gain  # per-channel gain in [0, 2] (a warm or cold light source / camera)
    vignetting: Unit  # corner darkening: corner/centre brightness = 1 - vignetting
    ambient: Unit  # inter-reflection light in the cavity
    noise_std: float = Field(ge=0.0, le=0.2)  # sensor noise, in [0, 1] intensity units
    jpeg_quality: int = Field(ge=10, le=100)
    sharpening: float = Field(default=0.0, ge=0.0, le=3.0)  # the processor's edge enhancement (unsharp amount)


class SceneProfile(StrictModel):
    """Where the endoscope sits and which instruments the arms hold."""

    working_distance_mm: Range  # camera to tissue along the view direction
    camera_tilt_deg: Range  # angle of the view direction from straight down onto the tissue
    instrument_mix: dict[str, float]  # instrument type -> relative frequency (arms draw from it)
    third_arm_probability: Unit
    #: the endoscope: horizontal field of view (degrees; None = the synth config's) and the angle of its
    #: view to its shaft (0 or 30 degrees on robotic scopes): the ports sit around the shaft's axis
    fov_deg: float | None = Field(default=None, ge=40.0, le=110.0)
    scope_angle_deg: float = Field(default=0.0, ge=0.0, le=45.0)
    #: the albedo of each instrument's shaft finish, drawn per arm (display space, 0-1): black painted or
    #: fibre-wound shafts near 0.04, the grey textured shafts of newer systems near 0.3
    shaft_grey: Range = Range(low=0.04, high=0.30)

    @field_validator("instrument_mix")
    @classmethod
    def _mix(cls, v):
        if not v:
            raise ValueError("needs at least one instrument type")
        if any(w < 0 for w in v.values()) or sum(v.values()) <= 0:
            raise ValueError("weights must be >= 0 with a positive sum")
        return v

    @field_validator("shaft_grey")
    @classmethod
    def _grey(cls, v):
        return v.within(0.01, 0.6)

    @field_validator("working_distance_mm")
    @classmethod
    def _distance(cls, v):
        return v.within(20, 300, " mm")


class ArtefactRates(StrictModel):
    """Per-frame probabilities of the paper's hard scenarios."""

    occlusion: Unit  # a tip is pushed into / behind tissue
    close_focus: Unit  # the endoscope comes very close: defocus blur
    smoke: Unit  # diathermy smoke
    non_robotic: Unit  # a laparoscopic (non-robotic) metal instrument in view, not in the kinematics
    blood_on_instruments: Unit
    reflections: Unit  # glare and blooming from strong speculars
    motion_blur: Unit


class DistractorProfile(StrictModel):
    """What the procedure leaves on the tissue (synth/distractors.py): unlabelled, like tissue."""

    suture_strands: float = Field(default=0.0, ge=0.0, le=10.0)  # mean number of suture threads in the field
    needle_probability: Unit = 0.0  # a curved needle (with its thread) lies in the field
    gauze_probability: Unit = 0.0  # a gauze swab lies in the field
    clips: float = Field(default=0.0, ge=0.0, le=10.0)  # mean number of clip pairs on ligated vessels
    polymer_clip_share: Unit = 0.0  # share of purple polymer clips (the rest titanium)


class ProcedureProfile(StrictModel):
    """One procedure: how its images look and how often its hard scenarios happen."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    description: str = ""
    tissue: TissueProfile
    lighting: LightingProfile
    scene: SceneProfile
    artefacts: ArtefactRates
    distractors: DistractorProfile = DistractorProfile()


#: The paper's five procedures, in its order.
BUILTIN_PROFILES = (
    "porcine_distal_gastrectomy",
    "cadaver_distal_gastrectomy",
    "cadaver_fundoplication",
    "cadaver_prostatectomy",
    "cadaver_tme",
)


def _builtin_path(name: str):
    return resources.files("tipseg.synth") / "profiles" / f"{name}.yaml"


def load_profile(path_or_name: str | Path) -> ProcedureProfile:
    """A built-in profile by name, or a user profile from a YAML file."""
    text = str(path_or_name)
    if text in BUILTIN_PROFILES:
        with resources.as_file(_builtin_path(text)) as p:
            return load_yaml_config(ProcedureProfile, p)
    path = Path(text)
    if not path.suffix and not path.exists():
        raise TipsegError(f"unknown procedure profile {text!r}; built in: {list(BUILTIN_PROFILES)} "
                          "(or give a .yaml file)")
    return load_yaml_config(ProcedureProfile, path)


def load_profiles(names_or_paths) -> list[ProcedureProfile]:
    """Several profiles; two with the same ``name`` are an error (they would share a folder)."""
    profiles = [load_profile(p) for p in names_or_paths]
    seen: dict[str, int] = {}
    for p in profiles:
        seen[p.name] = seen.get(p.name, 0) + 1
    dup = [n for n, c in seen.items() if c > 1]
    if dup:
        raise TipsegError(f"procedure profiles share a name: {dup}")
    return profiles
