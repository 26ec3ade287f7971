"""The Lightning module: one network (VKGL or a baseline), its loss, the paper's optimiser and schedule.

    L = L_seg + lambda_nc L_nc + lambda_ds L_ds          (tipseg.losses.VKGLLoss)
    Adam(lr = 1e-3), StepLR(step = 5 epochs, gamma = 0.8)      (model.lr_schedule "step", the paper's)
    lr_e = lr (1 + cos(pi e / epochs)) / 2                     (model.lr_schedule "cosine")

Baselines return logits only, so for them the loss is L_seg alone; every method sees the same labels,
input size and schedule. Validation scores the mean per-image tip Dice on the training procedures'
held-out frames (at the network's input size: it only ranks checkpoints; test scores are computed at
the label's size by ``tipseg.engine.evaluate``).
"""

from __future__ import annotations

import lightning as L
import torch

from tipseg.config import TrainConfig
from tipseg.data.sampler import mix_seed
from tipseg.engine.checkpoint import CHECKPOINT_FORMAT
from tipseg.losses import VKGLLoss
from tipseg.overlap import overlap_of_counts
from tipseg.parts import TIP_ID


def batch_tip_dice(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-image tip Dice (B,), 1 where prediction and label both have no tip (docs/training.md)."""
    pred = logits.argmax(1) == TIP_ID
    lab = target == TIP_ID
    inter = (pred & lab).flatten(1).sum(1).float()
    dice, _ = overlap_of_counts(inter, pred.flatten(1).sum(1).float(), lab.flatten(1).sum(1).float())
    return dice


class SegmentationModule(L.LightningModule):
    def __init__(self, train: dict, preset: str = "custom"):
        super().__init__()
        self.save_hyperparameters({"tipseg": CHECKPOINT_FORMAT, "preset": preset, "train": train})
        from tipseg.models import build_network, uses_kinematics

        self.cfg = TrainConfig.model_validate(train)
        self.net = build_network(self.cfg.method, self.cfg.model)
        self.loss = VKGLLoss(self.cfg.model)
        self.uses_render = uses_kinematics(self.cfg.method, self.cfg.model)

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None):
        return self.net(image, render if self.uses_render else None)

    def on_train_batch_start(self, batch: dict, batch_idx: int) -> None:
        """The step's own random draws (dropout) come from a seed of (seed, step): a resumed run repeats them."""
        torch.manual_seed(mix_seed(self.cfg.seed, self.trainer.global_step))

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self(batch["image"], batch["render"])
        terms = self.loss(out, batch["target"], batch["render"])
        b = batch["image"].shape[0]
        self.log("train/loss", terms.total, prog_bar=True, on_step=False, on_epoch=True, batch_size=b, sync_dist=True)
        self.log_dict({"train/seg": terms.seg, "train/nc": terms.nc, "train/ds": terms.ds},
                      on_step=False, on_epoch=True, batch_size=b, sync_dist=True)
        return terms.total

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        out = self(batch["image"], batch["render"])
        dice = batch_tip_dice(out.logits, batch["target"])
        self.log("val/tip_dice", dice.mean(), prog_bar=True, on_epoch=True, batch_size=len(dice), sync_dist=True)

    def on_train_epoch_end(self) -> None:
        self.log("lr", self.trainer.optimizers[0].param_groups[0]["lr"], on_epoch=True, sync_dist=True)

    def configure_optimizers(self):
        # The loss's own parameters (the contrastive projection head of nc_negatives "frames"; none otherwise)
        # train with the network and are left out of the inference checkpoint.
        opt = torch.optim.Adam([*self.net.parameters(), *self.loss.parameters()], lr=self.cfg.lr)
        if self.cfg.model.lr_schedule == "cosine":
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=self.cfg.model.epochs)
        else:
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=self.cfg.lr_step, gamma=self.cfg.lr_gamma)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
