"""The instrument parts and their label ids: the label-id **contract** of DESIGN.md.

Every label map tipseg reads or writes (labels, renders R, predictions, the render cache) holds
0 for background, 1 base (shaft), 2 wrist and 3 tip (jaws/clasper), the order of the EndoVis 2017
parts. The kinematics, the meshes and the dataset's ``parts:`` list name the parts in the same order.
This module is the one place those names and ids are written down; everything else imports them.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

#: The part names, in label-id order (kinematics rows, meshes, ``dataset.yaml``'s ``parts``).
PARTS: tuple[str, ...] = ("base", "wrist", "tip")
#: Label id of each part in every label map (read-only).
PART_IDS: Mapping[str, int] = MappingProxyType({"base": 1, "wrist": 2, "tip": 3})
#: Part name of each label id (read-only; the background has none).
PART_NAMES: Mapping[int, str] = MappingProxyType({i: p for p, i in PART_IDS.items()})
#: Label id of the tip, the metric's target.
TIP_ID = PART_IDS["tip"]

__all__ = ["PARTS", "PART_IDS", "PART_NAMES", "TIP_ID"]
