"""Training augmentation: geometry moves image, label and R together; colour touches the image only.

Built from ``torchvision.transforms.v2``, which applies one random draw of a geometric transform to
every input of a call and interpolates ``tv_tensors.Mask`` inputs (the label and R) with nearest
neighbour; ``ColorJitter`` leaves masks alone. R is the kinematics render of the same frame, so moving
it with the image keeps it what the robot would have rendered for the moved view; the label is never
written into R.
"""

from __future__ import annotations

import torch
from torchvision import tv_tensors
from torchvision.transforms import v2

from tipseg.config import AugmentConfig


class JointAugment:
    """``aug(image uint8 (3, H, W), label (H, W), render (H, W)) -> the same, augmented``."""

    def __init__(self, cfg: AugmentConfig):
        self.cfg = cfg
        self.geometric = v2.Compose([
            v2.RandomHorizontalFlip(cfg.hflip),
            v2.RandomAffine(degrees=cfg.rotate_deg, translate=(cfg.translate, cfg.translate), scale=cfg.scale),
        ])
        self.colour = v2.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue)

    def __call__(self, image: torch.Tensor, label: torch.Tensor, render: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not self.cfg.enabled:
            return image, label, render
        img, lab, ren = self.geometric(tv_tensors.Image(image), tv_tensors.Mask(label), tv_tensors.Mask(render))
        img = self.colour(img)
        return img.as_subclass(torch.Tensor), lab.as_subclass(torch.Tensor), ren.as_subclass(torch.Tensor)
