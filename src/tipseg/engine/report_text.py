"""Short texts that every report output shares: the "made by" note, the no-runs line, an error scale's name."""

from __future__ import annotations

NO_RUNS = "No runs yet."


def one_line(made_by: str) -> str:
    """``made_by`` on one line (whitespace runs collapsed) that cannot close an HTML comment."""
    return " ".join(str(made_by).split()).replace("-->", "-- >")


def scale_name(s: float) -> str:
    """The display name of a kinematics-error scale: ``×1``, ``×0.5``."""
    return f"×{float(s):g}"
