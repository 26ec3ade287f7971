"""Importers of real data into our format (``tipseg import``): EndoVis 2017-style part masks so far."""

from tipseg.data.importers.endovis import import_endovis

__all__ = ["import_endovis"]
