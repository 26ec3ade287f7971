"""The instrument parts and their label ids: the label-id **contract** of DESIGN.md.

Every label map tipseg reads or writes (labels, renders R, predictions, the render cache) holds
0 for background, 1 base (shaft), 2 wrist and 3 tip (jaws/clasper), the order of the EndoVis 2017
parts (10, 20 and 30 in its masks). The kinematics, the meshes and the dataset's ``parts:`` list name
the parts in the same order. This module is the one place those names and ids are written down;
everything else imports them.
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
#: EndoVis 2017 part-mask value (shaft 10, wrist 20, claspers 30) -> our label id (read-only): what
#: ``tipseg import endovis`` reads and ``tipseg predict --format endovis`` writes.
ENDOVIS_PARTS: Mapping[int, int] = MappingProxyType({10: PART_IDS["base"], 20: PART_IDS["wrist"], 30: TIP_ID})

__all__ = ["ENDOVIS_PARTS", "PARTS", "PART_IDS", "PART_NAMES", "TIP_ID"]
