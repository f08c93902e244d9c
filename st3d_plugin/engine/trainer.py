"""The one training loop: epochs x iterations, hooks, named losses, checkpoints, exact resume.

Per iteration: schedule the lr, move the batch to the device, ``before_step`` hooks, forward,
``model.losses(batch)`` (times ``model_loss_weight``) plus every hook's ``losses(batch)`` summed
(names must not clash), one backward, gradient clipping, optimiser step, ``after_step`` hooks.
After each epoch: a checkpoint ``checkpoint_epoch_N.pth`` (rank 0 only), keeping the newest
``max_ckpt_save_num``. After the last epoch, before its checkpoint, BatchNorm statistics are
re-estimated on training batches (:mod:`st3d_plugin.engine.precise_bn`; ``precise_bn_batches=0``
turns it off; in configs ``OPTIMIZATION.PRECISE_BN_BATCHES``, read by :func:`loop_options`),
so a short run's final model is consistent in eval mode. ``train`` first resumes from the newest
readable checkpoint in ``ckpt_dir``; since the checkpoint carries the optimiser, the schedule,
hook states and every rank's random state, a killed and resumed run ends with the same weights
as an uninterrupted one. On the CPU the process flushes denormal floats to zero (faster steps).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from st3d_plugin.engine.checkpoint import (checkpoint_name, newest_checkpoint, prune_checkpoints,
                                           rng_state, save_checkpoint, set_rng_state)
from st3d_plugin.engine.distributed import DistContext, all_gather_objects, barrier
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.optimization import IterationSchedule
from st3d_plugin.engine.precise_bn import DEFAULT_BATCHES, PreciseBNHook
from st3d_plugin.errors import InputError

LOGGER = logging.getLogger(__name__)


def batch_to_device(batch: Dict[str, Any], device: torch.device) -> Dict[str, Any]:
    """Tensors of the batch dict onto ``device``; other entries (frame ids, records) as they are."""
    return {key: value.to(device, non_blocking=True) if isinstance(value, torch.Tensor) else value
            for key, value in batch.items()}


def loop_options(optim_cfg: Mapping[str, Any]) -> Dict[str, Any]:
    """The Trainer's keywords read from a config's OPTIMIZATION block: GRAD_NORM_CLIP and ours,
    PRECISE_BN_BATCHES (the training batches the final BatchNorm statistics average; 0: off)."""
    batches = optim_cfg.get("PRECISE_BN_BATCHES", DEFAULT_BATCHES)
    if isinstance(batches, bool) or not isinstance(batches, int) or batches < 0:
        raise InputError("OPTIMIZATION.PRECISE_BN_BATCHES should be an integer >= 0 (0: no "
                         f"re-estimation), not {batches!r}")
    return {"grad_norm_clip": optim_cfg.get("GRAD_NORM_CLIP"), "precise_bn_batches": batches}


def hook_key(index: int, hook: HookBase) -> str:
    return f"{index}:{type(hook).__name__}"


class Trainer:
    """Runs ``total_epochs`` over ``loader``; construct, then call ``train()``."""

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                 scheduler: IterationSchedule, loader: Iterable, total_epochs: int, *,
                 ckpt_dir: Optional[Path] = None, tensorboard_dir: Optional[Path] = None,
                 hooks: Sequence[HookBase] = (),
                 grad_norm_clip: Optional[float] = None, max_ckpt_save_num: int = 30,
                 context: DistContext = DistContext(0, 1, torch.device("cpu")),
                 progress: bool = True, model_loss_weight: float = 1.0,
                 precise_bn_batches: int = DEFAULT_BATCHES) -> None:
        self.model = model
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.loader = loader
        self.total_epochs = total_epochs
        self.ckpt_dir = Path(ckpt_dir) if ckpt_dir is not None else None
        self.tensorboard_dir = Path(tensorboard_dir) if tensorboard_dir is not None else None
        self.hooks: List[HookBase] = list(hooks)
        if precise_bn_batches > 0:  # last: after the other hooks' end-of-epoch work
            self.hooks.append(PreciseBNHook(precise_bn_batches))
        self.grad_norm_clip = grad_norm_clip
        self.max_ckpt_save_num = max_ckpt_save_num
        self.context = context
        self.progress = progress
        self.model_loss_weight = model_loss_weight  # ST3D's TAR.LOSS_WEIGHT on the model's terms
        self.epoch = 0  # index of the running epoch; after train(), the number of epochs done
        self.iteration = 0  # optimiser steps taken so far, over all epochs
        self.last_losses: Dict[str, float] = {}
        self.epoch_means: Dict[str, float] = {}  # mean of each logged term over the last epoch
        self.resumed_from_epoch: Optional[int] = None
        if context.device.type == "cpu":
            # denormal floats (tiny gradients, BatchNorm terms) cost the CPU tens of cycles
            # each; flushed to zero, steps are faster (docs/training.md, Throughput)
            torch.set_flush_denormal(True)

    # -- state -------------------------------------------------------------------------------
    def state_dict(self) -> Dict[str, Any]:
        """The checkpoint after the running epoch (collective under DDP: every rank calls it)."""
        return {
            "model_state": self.model.state_dict(),
            "optimizer_state": self.optimizer.state_dict(),
            "scheduler_state": self.scheduler.state_dict(),
            "epoch": self.epoch + 1,
            "it": self.iteration,
            "hooks": {hook_key(i, h): h.state_dict() for i, h in enumerate(self.hooks)},
            "rng": all_gather_objects(rng_state()),
            "sampler_rng": [] if self._shuffle_generator() is None
            else [self._shuffle_generator().get_state()],
        }

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.model.load_state_dict(state["model_state"])
        self.optimizer.load_state_dict(state["optimizer_state"])
        self.scheduler.load_state_dict(state["scheduler_state"])
        self.epoch = int(state["epoch"])
        self.iteration = int(state["it"])
        hook_states = {key: value for key, value in state["hooks"].items() if value}
        hooks = {hook_key(i, h): h for i, h in enumerate(self.hooks)}
        stateful = {key for key, hook in hooks.items() if hook.state_dict()}
        if not set(hook_states) <= set(hooks) or not stateful <= set(hook_states):
            raise InputError(f"checkpoint in {self.ckpt_dir}: hooks {sorted(hook_states)} differ "
                             f"from this run's {sorted(hooks)}; resume with the same hooks or a "
                             f"new output folder")
        for key, hook_state in hook_states.items():  # a stateless hook has nothing to restore
            hooks[key].load_state_dict(hook_state)
        if state["sampler_rng"] and self._shuffle_generator() is not None:
            self._shuffle_generator().set_state(state["sampler_rng"][0])
        rngs = state["rng"]
        if len(rngs) == self.context.world_size:
            set_rng_state(rngs[self.context.rank])
        else:
            LOGGER.warning("checkpoint has random states of %d ranks, this run has %d: not "
                           "restored, so the resumed run is not bitwise that of one run",
                           len(rngs), self.context.world_size)

    def _shuffle_generator(self) -> Optional[torch.Generator]:
        """The loader's own shuffling generator (a seeded RandomSampler's), if it has one."""
        generator = getattr(getattr(self.loader, "sampler", None), "generator", None)
        return generator if isinstance(generator, torch.Generator) else None

    def resume(self) -> None:
        """Continue from the newest readable checkpoint in ``ckpt_dir``, if any."""
        state = newest_checkpoint(self.ckpt_dir) if self.ckpt_dir is not None else None
        if state is None:
            return
        self.load_state_dict(state)
        self.resumed_from_epoch = self.epoch
        LOGGER.info("resumed from %s after epoch %d, iteration %d",
                    self.ckpt_dir / checkpoint_name(self.epoch), self.epoch, self.iteration)

    # -- loop --------------------------------------------------------------------------------
    def train(self) -> None:
        for hook in self.hooks:
            hook.bind(self)
        self.resume()
        network = self.model
        if self.context.distributed:
            ids = [self.context.device.index] if self.context.device.type == "cuda" else None
            network = DistributedDataParallel(self.model, device_ids=ids)
        writer = None
        if self.context.is_main and self.tensorboard_dir is not None:
            from torch.utils.tensorboard import SummaryWriter  # slow import, only when logging
            writer = SummaryWriter(log_dir=str(self.tensorboard_dir), purge_step=self.iteration)
        try:
            for hook in self.hooks:
                hook.before_train()
            while self.epoch < self.total_epochs:
                self._train_epoch(network, writer)
                for hook in self.hooks:
                    hook.after_epoch()
                self._save_epoch()
                self.epoch += 1
            for hook in self.hooks:
                hook.after_train()
        finally:
            if writer is not None:
                writer.close()

    def _train_epoch(self, network: torch.nn.Module, writer: Optional[Any]) -> None:
        # DistributedSampler's shuffle and the dataset's augmentation are keyed by the epoch
        for target in (getattr(self.loader, "sampler", None), getattr(self.loader, "dataset", None)):
            if hasattr(target, "set_epoch"):
                target.set_epoch(self.epoch)
        network.train()
        sums: Dict[str, float] = {}
        steps = frames = 0
        start = time.perf_counter()
        bar = tqdm(self.loader, desc=f"epoch {self.epoch + 1}/{self.total_epochs}",
                   disable=not (self.progress and self.context.is_main), dynamic_ncols=True,
                   leave=False)
        for batch in bar:
            frames += int(batch.get("batch_size", 0))
            self.step(network, batch)
            steps += 1
            for name, value in self.last_losses.items():
                sums[name] = sums.get(name, 0.0) + value
            if writer is not None:
                for name, value in self.last_losses.items():
                    writer.add_scalar(f"train/{name}", value, self.iteration)
                writer.add_scalar("meta_data/learning_rate", self.scheduler.get_last_lr(),
                                  self.iteration)
            bar.set_postfix(loss=f"{self.last_losses['loss']:.4f}",
                            lr=f"{self.scheduler.get_last_lr():.2e}")
        seconds = time.perf_counter() - start
        self.epoch_means = {name: value / max(steps, 1) for name, value in sums.items()}
        means = ", ".join(f"{k}={v:.4f}" for k, v in self.epoch_means.items())
        LOGGER.info("epoch %d/%d: %d iterations, %d frames in %.1f s (%.2f frames/s per "
                    "process), mean %s", self.epoch + 1, self.total_epochs, steps, frames,
                    seconds, frames / max(seconds, 1e-9), means)

    def forward_batch(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        """The model's forward pass on one loader batch (moved to the device), as a step runs
        it but without the hooks and the loss: what re-estimating statistics needs."""
        return self.model(batch_to_device(batch, self.context.device))

    def step(self, network: torch.nn.Module, batch: Dict[str, Any]) -> None:
        """One iteration on one batch."""
        self.scheduler.step(self.iteration)
        batch = batch_to_device(batch, self.context.device)
        for hook in self.hooks:
            hook.before_step(batch)
        batch = network(batch)
        losses = {name: value * self.model_loss_weight
                  for name, value in self.model.losses(batch).items()}
        for hook in self.hooks:
            for name, value in hook.losses(batch).items():
                if name in losses:
                    raise ValueError(f"{type(hook).__name__} loss {name!r} is already a loss term")
                losses[name] = value
        total = torch.stack([value.reshape(()) for value in losses.values()]).sum()
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        logged = {name: float(value.detach()) for name, value in losses.items()}
        logged["loss"] = float(total.detach())
        if self.grad_norm_clip is not None:
            # every optimised parameter: also those a hook adds (a distillation ROI head)
            params = [p for group in self.optimizer.param_groups for p in group["params"]]
            logged["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params,
                                                                       self.grad_norm_clip))
        self.optimizer.step()
        self.iteration += 1
        self.last_losses = logged
        for hook in self.hooks:
            hook.after_step()

    def _save_epoch(self) -> None:
        if self.ckpt_dir is None:
            return
        state = self.state_dict()
        if self.context.is_main:
            save_checkpoint(self.ckpt_dir / checkpoint_name(self.epoch + 1), state)
            prune_checkpoints(self.ckpt_dir, self.max_ckpt_save_num)
        barrier()
