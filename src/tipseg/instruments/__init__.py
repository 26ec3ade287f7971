"""Instrument models: part meshes (procedural da Vinci-style or user CAD) and forward kinematics."""

from tipseg.instruments.builtin import BUILTIN_MODELS, JawShape, builtin_model
from tipseg.instruments.cad import InstrumentSpec, load_cad_instrument, load_instrument, write_cad_instrument
from tipseg.instruments.kinematics import JAW_RANGE, PSMJoints, forward_kinematics
from tipseg.instruments.model import DEFAULT_JAW, InstrumentModel, MeshPiece, decimate

__all__ = [
    "BUILTIN_MODELS", "DEFAULT_JAW", "JAW_RANGE", "InstrumentModel", "InstrumentSpec",
    "JawShape", "MeshPiece", "PSMJoints", "builtin_model", "decimate", "forward_kinematics",
    "load_cad_instrument", "load_instrument", "write_cad_instrument",
]
