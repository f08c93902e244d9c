"""ST3D's self-training as training-loop hooks: pseudo-label refresh, curriculum, source mixing.

The loop has no ``before_epoch``: what epoch e needs is done in ``after_epoch`` of epoch e - 1
(before that epoch's checkpoint is written) and, for the first epoch of a run or a resume, in
``before_train``. So a bank refreshed for epoch e is on disk before checkpoint e, and a resumed
run finds it instead of labelling again.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Dict, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader

from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.engine.device import batch_to_device
from st3d_plugin.engine.distributed import barrier
from st3d_plugin.engine.evaluation import predict
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.errors import InputError
from st3d_plugin.selftrain.curriculum import updates_before
from st3d_plugin.selftrain.memory_ensemble import memory_ensemble
from st3d_plugin.selftrain.pseudo_labels import (FramePseudoLabels, PseudoLabelBank, bank_path,
                                                 latest_bank, score_bands)
from st3d_plugin.selftrain.target_dataset import PseudoLabelSource

LOGGER = logging.getLogger(__name__)


def frame_pseudo_labels(pred: Mapping[str, np.ndarray], score_thresh: Sequence[float],
                        neg_thresh: Sequence[float]) -> FramePseudoLabels:
    """One frame's post-processed prediction (numpy) -> its score-banded pseudo labels."""
    return score_bands(pred["pred_boxes"], pred["pred_labels"], pred["pred_scores"],
                       score_thresh, neg_thresh, cls_scores=pred.get("pred_cls_scores"),
                       iou_scores=pred.get("pred_iou_scores"))


class PseudoLabelHook(HookBase):
    """Labels the target with the current model at every epoch of ``update_epochs``.

    Each update predicts over ``label_loader`` (the target frames without augmentation) in eval
    mode, applies the score bands (SCORE_THRESH, NEG_THRESH: the detector's post-processing
    score, which its SCORE_TYPE makes the IoU, the class or a mix), merges with the previous
    bank by the memory ensemble (after the first update), saves ``ps_label_e{epoch}.npz`` and
    hands the bank to ``target`` as its label source. On resume the newest bank at or before the
    start epoch is loaded; an update due at the start epoch whose bank exists is not redone.
    ``init_bank`` (ST3D's INIT_PS, our .npz format) replaces the first labelling of a fresh run.
    """

    def __init__(self, label_loader: DataLoader, target: KittiDataset, ps_label_dir: Path,
                 score_thresh: Sequence[float], neg_thresh: Sequence[float],
                 update_epochs: Sequence[int], ensemble_cfg: Optional[Mapping] = None,
                 init_bank: Optional[Path] = None, progress: bool = True) -> None:
        self.label_loader = label_loader
        self.target = target
        self.ps_label_dir = Path(ps_label_dir)
        self.score_thresh = list(score_thresh)
        self.neg_thresh = list(neg_thresh)
        self.update_epochs = sorted(int(e) for e in update_epochs)
        self.ensemble_cfg = ensemble_cfg
        self.init_bank = Path(init_bank) if init_bank is not None else None
        self.progress = progress
        self.bank_: Optional[PseudoLabelBank] = None
        self.bank_epoch_: Optional[int] = None
        self._resumed_bank_epoch: Optional[int] = None  # what the checkpoint was trained with

    # -- the loop's calls --------------------------------------------------------------------
    def before_train(self) -> None:
        loader = self.trainer.loader
        if getattr(loader, "persistent_workers", False):
            raise InputError("the self-training loader has persistent workers, which would keep "
                             "the first pseudo labels; build it with persistent_workers=False")
        start = self.trainer.epoch
        if start >= self.trainer.total_epochs:
            return
        found = latest_bank(self.ps_label_dir, start)
        expected = self._resumed_bank_epoch
        if expected is not None and (found is None or found[0] < expected):
            raise InputError(f"{bank_path(self.ps_label_dir, expected)}: the pseudo labels this "
                             f"checkpoint was trained with are missing; restore the file or "
                             f"start the self-training afresh")
        if found is None and start == 0 and self.init_bank is not None:
            self._use(PseudoLabelBank.load(self.init_bank), 0, save=True)
            LOGGER.info("initial pseudo labels from INIT_PS %s", self.init_bank)
            return
        if found is not None:
            epoch, path = found
            self._use(PseudoLabelBank.load(path), epoch, save=False)
            LOGGER.info("resumed pseudo labels from %s", path)
            if epoch == start:
                return
        if found is None or start in self.update_epochs:
            self.update(start)

    def after_epoch(self) -> None:
        following = self.trainer.epoch + 1
        if following < self.trainer.total_epochs and following in self.update_epochs:
            self.update(following)

    def state_dict(self) -> Dict[str, Any]:
        return {"bank_epoch": self.bank_epoch_}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self._resumed_bank_epoch = state["bank_epoch"]

    # -- labelling ---------------------------------------------------------------------------
    def update(self, epoch: int) -> PseudoLabelBank:
        """Label the target with the current model for ``epoch`` and switch to the new bank."""
        device = self.trainer.context.device
        merge = self.ensemble_cfg is not None and self.bank_ is not None
        bank = PseudoLabelBank()
        for frame_id, pred in predict(self.trainer.model, self.label_loader, device,
                                      self.progress):
            new = frame_pseudo_labels(pred, self.score_thresh, self.neg_thresh)
            if merge and frame_id in self.bank_:
                new = memory_ensemble(self.bank_[frame_id], new, self.ensemble_cfg)
            bank[frame_id] = new
        self._use(bank, epoch, save=True)
        positive, ignored = bank.counts()
        LOGGER.info("pseudo labels for epoch %d: %d positive, %d ignored boxes over %d frames "
                    "(%s)", epoch, positive, ignored, len(bank),
                    bank_path(self.ps_label_dir, epoch))
        return bank

    def _use(self, bank: PseudoLabelBank, epoch: int, save: bool) -> None:
        if save and self.trainer.context.is_main:
            bank.save(bank_path(self.ps_label_dir, epoch))
        if save:
            barrier()
        self.bank_, self.bank_epoch_ = bank, epoch
        self.target.set_label_source(PseudoLabelSource(bank))


class CurriculumHook(HookBase):
    """ST3D's PROG_AUG: the curriculum ops' ranges times SCALE ** (UPDATE_AUG epochs reached),
    set on the training dataset before every epoch (a pure function of the epoch, so resume
    needs no state)."""

    def __init__(self, dataset: Any, update_aug: Sequence[int], scale: float) -> None:
        if scale <= 0:
            raise InputError(f"PROG_AUG.SCALE={scale} should be > 0")
        self.dataset = dataset
        self.update_aug = [int(e) for e in update_aug]
        self.scale = float(scale)

    def intensity(self, epoch: int) -> float:
        return self.scale ** updates_before(epoch, self.update_aug)

    def before_train(self) -> None:
        self.dataset.set_augmentation_intensity(self.intensity(self.trainer.epoch))

    def after_epoch(self) -> None:
        self.dataset.set_augmentation_intensity(self.intensity(self.trainer.epoch + 1))


class SourceMixHook(HookBase):
    """ST3D's SRC.USE_DATA: each step also trains on one labelled source batch, its losses
    (``src_loss_*``) times LOSS_WEIGHT. With USE_GRAD False the source batch only runs forward
    (ST3D discards its gradient, so it moves normalisation statistics alone). The source order is
    reseeded per epoch, so a resumed run sees the same source batches."""

    def __init__(self, loader: DataLoader, loss_weight: float, use_grad: bool, seed: int) -> None:
        self.loader = loader
        self.loss_weight = float(loss_weight)
        self.use_grad = bool(use_grad)
        self.seed = int(seed)
        self._batches: Optional[Iterator] = None

    def _restart(self, epoch: int) -> None:
        sampler = self.loader.sampler
        generator = getattr(sampler, "generator", None)
        if isinstance(generator, torch.Generator):
            generator.manual_seed(self.seed + epoch)
        if hasattr(sampler, "set_epoch"):  # DistributedSampler
            sampler.set_epoch(epoch)
        if hasattr(self.loader.dataset, "set_epoch"):
            self.loader.dataset.set_epoch(epoch)
        self._batches = iter(self.loader)

    def before_train(self) -> None:
        self._restart(self.trainer.epoch)

    def after_epoch(self) -> None:
        self._restart(self.trainer.epoch + 1)

    def _next(self) -> Dict[str, Any]:
        try:
            return next(self._batches)
        except StopIteration:  # fewer source than target batches: go round again
            self._batches = iter(self.loader)
            return next(self._batches)

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        model = self.trainer.model
        source = batch_to_device(self._next(), self.trainer.context.device)
        if not self.use_grad:
            with torch.no_grad():
                model(source)
            return {}
        source = model(source)
        return {f"src_{name}": value * self.loss_weight
                for name, value in model.losses(source).items()}
