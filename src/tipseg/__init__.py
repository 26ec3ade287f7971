"""tipseg: kinematics-guided surgical instrument tip segmentation."""

import os as _os

# torch's OpenMP threads spin-wait by default; on a shared 2-core machine (two pytest workers, a
# generator pool beside a training run) that spinning cost 3-60x in measured latency
# (docs/performance.md). Passive waiting must be chosen before torch is imported; a user's own
# setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
