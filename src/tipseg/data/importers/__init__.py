"""Importers of real data into our format (``tipseg import``): EndoVis 2017-style part masks, dVRK joint logs."""

from tipseg.data.importers.dvrk import import_dvrk, read_joint_log
from tipseg.data.importers.endovis import import_endovis

__all__ = ["import_dvrk", "import_endovis", "read_joint_log"]
