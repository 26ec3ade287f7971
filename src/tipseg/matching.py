"""How a frame finds its kinematics: the default tolerance of the match (docs/data-format.md).

A frame at time ``t`` takes, for the camera and for every arm, the kinematics row set with the nearest
timestamp (or, with ``interpolate``, the blend of the two around ``t``); a gap larger than the tolerance
is an error naming the frame. The matching itself is :meth:`tipseg.data.kinematics.KinematicsTable.match`;
its default lives here, on the ground floor, so that every layer and the CLI's option defaults share
one value without importing the data layer.
"""

from __future__ import annotations

#: The largest frame-kinematics time gap (seconds) accepted when none is configured.
DEFAULT_TOLERANCE_S = 0.15

__all__ = ["DEFAULT_TOLERANCE_S"]
