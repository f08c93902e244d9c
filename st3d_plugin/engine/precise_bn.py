"""BatchNorm statistics that match the trained weights (detectron2's PreciseBN).

BatchNorm layers keep running means and variances for inference, updated by each training step
with a small momentum (OpenPCDet's 0.01: a statistic needs a few hundred steps to forget its
start). A short run, such as a distillation stage or self-training of a few dozen steps, ends
with weights trained on batch statistics while the stored ones still describe where training
began: in eval mode such a model scores anchor-sized boxes at random (a 10-frame overfit that
reached loss 0.002 scored AP 0, and 100 once re-estimated). :func:`recompute_batchnorm` runs the
model over training batches in train mode without gradients and replaces every BatchNorm's
statistics by their plain average over those batches; :class:`PreciseBNHook` does so after the
last epoch, before its checkpoint is written, so every saved final model is consistent.

Under DDP each rank averages its own batches (as many as the others), then the ranks' averages
are averaged (all-reduce): every rank, and so the checkpoint, holds the average over all the
batches, as one process would have computed it.
"""
from __future__ import annotations

import itertools
import logging
import time
from typing import Any, Callable, Dict, Iterable, List

import torch
import torch.distributed as dist
from torch import nn

from st3d_plugin.engine.hooks import HookBase

LOGGER = logging.getLogger(__name__)

DEFAULT_BATCHES = 32  # batches averaged by default (detectron2 uses 200 iterations on a GPU)


def batchnorm_layers(model: nn.Module) -> List[nn.modules.batchnorm._BatchNorm]:
    """The model's BatchNorm layers that track running statistics."""
    return [m for m in model.modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


def _all_reduce_mean(tensor: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(tensor)
        tensor /= dist.get_world_size()
    return tensor


@torch.no_grad()
def recompute_batchnorm(model: nn.Module, batches: Iterable[Dict[str, Any]],
                        forward: Callable[[Dict[str, Any]], Any], num_batches: int) -> int:
    """Replace the running statistics of every BatchNorm in ``model`` by their average over the
    first ``num_batches`` of ``batches``, each passed through ``forward`` in train mode; returns
    the number of batches used (0: nothing changed, as for a model without BatchNorm)."""
    layers = batchnorm_layers(model)
    if not layers or num_batches <= 0:
        return 0
    was_training = model.training
    momenta = [layer.momentum for layer in layers]
    saved = [(layer.running_mean.clone(), layer.running_var.clone()) for layer in layers]
    for layer in layers:
        layer.reset_running_stats()
        layer.momentum = None  # cumulative moving average: the plain mean over the batches
    model.train()
    used = 0
    try:
        for batch in itertools.islice(batches, num_batches):
            forward(batch)
            used += 1
    finally:
        for layer, momentum in zip(layers, momenta):
            layer.momentum = momentum
        model.train(was_training)
    if used == 0:
        for layer, (mean, var) in zip(layers, saved):
            layer.running_mean.copy_(mean)
            layer.running_var.copy_(var)
        return 0
    for layer in layers:  # each rank averaged as many batches: the average of all of them
        _all_reduce_mean(layer.running_mean)
        _all_reduce_mean(layer.running_var)
    return used


class PreciseBNHook(HookBase):
    """Re-estimates BatchNorm statistics on ``num_batches`` training batches after the last
    epoch (before its checkpoint); stateless, so checkpoints of runs without it resume too."""

    def __init__(self, num_batches: int = DEFAULT_BATCHES) -> None:
        self.num_batches = int(num_batches)
        self.batches_used = 0

    def after_epoch(self) -> None:
        trainer = self.trainer
        if trainer.epoch + 1 < trainer.total_epochs:
            return
        start = time.perf_counter()
        self.batches_used = recompute_batchnorm(
            trainer.model, trainer.loader, trainer.forward_batch, self.num_batches)
        LOGGER.info("BatchNorm statistics re-estimated on %d training batches in %.1f s",
                    self.batches_used, time.perf_counter() - start)
