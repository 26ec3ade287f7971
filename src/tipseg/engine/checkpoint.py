"""tipseg checkpoints: Lightning ``.ckpt`` files with a schema, loaded without unpickling code.

A checkpoint holds ``state_dict`` (the network's weights under ``net.``) and ``hyper_parameters``
``{"tipseg": CHECKPOINT_FORMAT, "preset": <name>, "train": <TrainConfig as JSON>}``, plus Lightning's
optimiser and loop state for ``--resume``. :func:`load_checkpoint` reads it with
``torch.load(weights_only=True)`` (tensors and plain containers only, so a file carrying pickled code is
refused), checks the schema and validates the config; every failure is one readable line.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import NamedTuple

import torch

from tipseg.config import TrainConfig, format_validation_error
from tipseg.errors import TipsegError

CHECKPOINT_FORMAT = "tipseg-checkpoint-1"


class Checkpoint(NamedTuple):
    config: TrainConfig
    preset: str
    state_dict: dict  #: the network's weights (the ``net.`` prefix removed)
    path: Path
    epoch: int | None = None  #: the 0-based epoch whose end it holds (Lightning's ``epoch``), if recorded


def load_checkpoint(path: str | Path, expect_method: str | None = None, expect_preset: str | None = None) -> Checkpoint:
    path = Path(path)
    if path.is_dir():
        raise TipsegError("is a folder, not a checkpoint file (pass e.g. RUN/checkpoints/best.ckpt)", path)
    if not path.is_file():
        raise TipsegError("checkpoint file not found", path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        msg = str(err)
        if "Unsupported global" in msg or "GLOBAL" in msg:
            what = next((ln.strip() for ln in msg.splitlines() if "Unsupported" in ln), "")[:160]
            raise TipsegError(f"refused: the file holds pickled code or objects other than tensors ({what})", path) from None
        raise TipsegError(f"not a readable tipseg checkpoint ({msg.strip().splitlines()[0][:160]})", path) from None
    except Exception as err:  # noqa: BLE001 - truncated / foreign files raise many types
        raise TipsegError(f"not a readable tipseg checkpoint ({type(err).__name__}: {str(err)[:160]})", path) from None
    hp = raw.get("hyper_parameters") if isinstance(raw, dict) else None
    if not isinstance(hp, dict) or hp.get("tipseg") != CHECKPOINT_FORMAT or "state_dict" not in raw:
        raise TipsegError(f"not a tipseg checkpoint (no {CHECKPOINT_FORMAT!r} hyper_parameters and state_dict)", path)
    weights = raw["state_dict"]
    if not isinstance(weights, dict):
        raise TipsegError(f"state_dict is a {type(weights).__name__}, not a mapping of names to tensors", path)
    for k, v in weights.items():
        if not isinstance(k, str):
            raise TipsegError(f"state_dict has a key {k!r} ({type(k).__name__}), not a parameter name", path)
        if not isinstance(v, torch.Tensor):
            raise TipsegError(f"state_dict entry {k!r} is a {type(v).__name__}, not a tensor", path)
    from pydantic import ValidationError

    try:
        cfg = TrainConfig.model_validate(hp.get("train"))
    except ValidationError as err:
        raise TipsegError(f"checkpoint config does not validate: {format_validation_error(err)}", path) from None
    preset = str(hp.get("preset", "?"))
    if expect_method is not None and cfg.method != expect_method:
        raise TipsegError(f"checkpoint is of method {cfg.method!r}, not {expect_method!r}", path)
    if expect_preset is not None and preset != expect_preset:
        raise TipsegError(f"checkpoint is of preset {preset!r}, not {expect_preset!r}", path)
    state = {k[4:]: v for k, v in weights.items() if k.startswith("net.")}
    epoch = raw.get("epoch")
    return Checkpoint(cfg, preset, state, path, epoch if isinstance(epoch, int) else None)


def build_from_checkpoint(ckpt: Checkpoint) -> torch.nn.Module:
    """The network of a checkpoint with its weights loaded, in eval mode."""
    from tipseg.models import build_network

    # the checkpoint holds every weight: the pretrained file it started from is not needed (nor read) here
    net = build_network(ckpt.config.method, ckpt.config.model.model_copy(update={"backbone_weights": None}))
    try:
        net.load_state_dict(ckpt.state_dict)
    except RuntimeError as err:
        raise TipsegError(f"weights do not fit the network of its own config: {str(err).splitlines()[0]}",
                          ckpt.path) from None
    return net.eval()
