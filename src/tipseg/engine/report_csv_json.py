"""csv and json text of the report's table rows: pure strings, floats rounded to 4 decimals."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tipseg.engine.report_text import one_line


def _clean(obj: Any) -> Any:
    """json-ready: floats to 4 decimals, numpy scalars to Python, dict keys to str."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, (float, np.floating)):
        return round(float(obj), 4)
    return obj


def csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows as csv text (a column per key in order of appearance, None empty, floats to 4 decimals);
    "" for no rows."""
    if not rows:
        return ""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in _clean(r).items()})
    return buf.getvalue()


def json_text(made_by: str, name: str, body: Mapping[str, Any]) -> str:
    """A json object: ``made_by`` (one line), ``table`` = ``name``, ``units``, then ``body`` (floats to 4 decimals)."""
    obj = {"made_by": one_line(made_by), "table": name,
           "units": "scores x100 (percent); shares as fractions", **body}
    return json.dumps(_clean(obj), indent=2) + "\n"
