"""tipseg: kinematics-guided surgical instrument tip segmentation."""

__version__ = "0.1.0"
