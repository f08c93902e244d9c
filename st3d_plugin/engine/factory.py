"""The one place a training loop is assembled from a config: optimiser, schedule and Trainer.

Every training of the package (``train_detector``, each LD stage, the self-training, the stages
inside ST3D) builds its loop here, so the OPTIMIZATION keys, the options and the output layout
(``out_dir/ckpt``, ``out_dir/tensorboard``) mean the same everywhere.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Sequence

import torch

from st3d_plugin.checks import is_int
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.precise_bn import DEFAULT_BATCHES
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError


def loop_options(optim_cfg: Mapping[str, Any]) -> Dict[str, Any]:
    """The Trainer's keywords read from a config's OPTIMIZATION block: GRAD_NORM_CLIP and ours,
    PRECISE_BN_BATCHES (the training batches the final BatchNorm statistics average; 0: off)."""
    batches = optim_cfg.get("PRECISE_BN_BATCHES", DEFAULT_BATCHES)
    if not is_int(batches, 0):
        raise InputError("OPTIMIZATION.PRECISE_BN_BATCHES should be an integer >= 0 (0: no "
                         f"re-estimation), not {batches!r}")
    return {"grad_norm_clip": optim_cfg.get("GRAD_NORM_CLIP"), "precise_bn_batches": batches}


def build_trainer(model: torch.nn.Module, loader: Iterable, optim_cfg: Mapping[str, Any],
                  epochs: int, out_dir: Path, options: TrainOptions, *,
                  hooks: Sequence[HookBase] = (), model_loss_weight: float = 1.0) -> Trainer:
    """A Trainer of ``model`` over ``loader`` for ``epochs``: the optimiser OPTIMIZATION names
    over the model's trainable parameters, its per-iteration schedule for ``len(loader)``
    iterations an epoch, the loop's OPTIMIZATION keys (:func:`loop_options`), and the options'
    context, progress bars and checkpoint keeping; checkpoints in ``out_dir/ckpt``, TensorBoard
    in ``out_dir/tensorboard``. ``model_loss_weight`` scales the model's own terms (ST3D's
    TAR.LOSS_WEIGHT). Call ``train()`` on the result."""
    out_dir = Path(out_dir)
    optimizer = build_optimizer(model, optim_cfg)
    scheduler = build_scheduler(optimizer, len(loader), epochs, optim_cfg)
    return Trainer(model, optimizer, scheduler, loader, epochs, ckpt_dir=out_dir / "ckpt",
                   tensorboard_dir=out_dir / "tensorboard", hooks=hooks,
                   **loop_options(optim_cfg), max_ckpt_save_num=options.max_ckpt_save_num,
                   ckpt_save_interval_minutes=options.ckpt_save_interval_minutes,
                   context=options.context, progress=options.progress,
                   model_loss_weight=model_loss_weight)
