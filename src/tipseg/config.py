"""Typed, validated configuration with named presets.

Every config is a frozen pydantic model that rejects unknown fields, so a typo in a YAML file is an
error naming the field rather than a silently ignored value. Each room of the package keeps its
config here, with its presets (``paper`` for the paper's settings, ``cpu`` for this kind of machine,
``tiny`` for tests) in a ``PRESETS`` mapping; :func:`preset` looks one up by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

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
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise TipsegError("file not found", path) from None
    except yaml.YAMLError as err:
        raise TipsegError(f"not valid YAML ({err})", path) from None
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
