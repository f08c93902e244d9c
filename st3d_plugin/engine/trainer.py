"""The one training loop: epochs x iterations, hooks, named losses, checkpoints, exact resume.

Per iteration: schedule the lr, move the batch to the device, ``before_step`` hooks, the
``prefetch`` hooks with the epoch's next batch (only when a hook has one: the loader is then
read one batch ahead), forward, ``model.losses(batch)`` (times ``model_loss_weight``) plus every
hook's ``losses(batch)`` summed (names must not clash), one backward, gradient clipping,
optimiser step, ``after_step`` hooks. Modules a hook trains (``HookBase.add_trainable``, e.g.
the distillation ROI head) join the one optimiser as param groups, so the clip, the schedule,
DDP averaging and the checkpoint cover them too. A non-finite loss term or gradient norm stops
the run with :class:`~st3d_plugin.errors.NonFiniteLossError` before the optimiser step: no
weights, checkpoint or result of that step exist.

After each epoch: a checkpoint ``checkpoint_epoch_N.pth`` (rank 0 only), keeping the newest
``max_ckpt_save_num``. Inside an epoch, every ``ckpt_save_interval_minutes`` (rank 0's clock; 0:
never), OpenPCDet's ``latest_model.pth``, which the epoch's checkpoint then replaces. After the
last epoch, before its checkpoint, BatchNorm statistics are re-estimated on training batches
(:mod:`st3d_plugin.engine.precise_bn`; ``precise_bn_batches=0`` turns it off; in configs
``OPTIMIZATION.PRECISE_BN_BATCHES``, read by :func:`st3d_plugin.engine.factory.loop_options`),
so a short run's final model is consistent in eval mode. ``train`` first resumes from the furthest readable checkpoint in
``ckpt_dir``; since the checkpoint carries the optimiser, the schedule, hook states, every rank's
random state and (mid-epoch) the epoch's starting random states and the batches done, a killed
and resumed run ends with the same weights as an uninterrupted one. On the CPU the process
flushes denormal floats to zero (faster steps).
"""
from __future__ import annotations

import itertools
import logging
import math
import time
from pathlib import Path
from typing import (Any, Callable, Dict, Iterable, Iterator, List, Mapping, NamedTuple,
                    Optional, Sequence, Tuple)

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from st3d_plugin.engine.checkpoint import (LATEST_NAME, checkpoint_name, prune_checkpoints,
                                           resume_checkpoint, rng_state, save_checkpoint,
                                           set_rng_state)
from st3d_plugin.engine.device import batch_to_device
from st3d_plugin.engine.distributed import DistContext, all_gather_objects, barrier
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.optimization import IterationSchedule
from st3d_plugin.engine.options import DEFAULT_CKPT_SAVE_INTERVAL_MINUTES
from st3d_plugin.engine.precise_bn import DEFAULT_BATCHES, PreciseBNHook
from st3d_plugin.errors import InputError, NonFiniteLossError
from st3d_plugin.malloc import keep_freed_memory

LOGGER = logging.getLogger(__name__)


def _prefetches(hook: HookBase) -> bool:
    """Whether ``hook`` overrides ``HookBase.prefetch`` (its loop then reads one batch ahead)."""
    return type(hook).prefetch is not HookBase.prefetch


def hook_key(index: int, hook: HookBase) -> str:
    return f"{index}:{type(hook).__name__}"


def gradient_norm(params: Sequence[torch.Tensor]) -> torch.Tensor:
    """The 2-norm of all gradients together, as ``clip_grad_norm_`` returns it, without clipping."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))


def _broadcast_from_rank0(params: Sequence[torch.Tensor]) -> None:
    """Rank 0's values of ``params`` on every rank, as DDP does for the model it wraps."""
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    dist.broadcast(flat, src=0)
    with torch.no_grad():
        for param, value in zip(params, flat.split([p.numel() for p in params])):
            param.copy_(value.view_as(param))


def _average_gradients(params: Sequence[torch.Tensor]) -> None:
    """Gradients of ``params`` averaged over the ranks in one all-reduce (a missing one counts
    as zero), as DDP averages those of the model it wraps."""
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                      for p in params])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    for param, grad in zip(params, flat.split([p.numel() for p in params])):
        param.grad = grad.view_as(param)


class _EpochPosition(NamedTuple):
    """Where a mid-epoch checkpoint resumes: batches done, their logged sums, and this rank's
    random states at the epoch's start, at the checkpoint and, in a loop that reads ahead,
    before it read the next batch (None: another world size, or not read ahead)."""

    batches: int
    sums: Dict[str, float]
    epoch_rng: Optional[Dict[str, Any]]
    rng: Optional[Dict[str, Any]]
    upcoming_rng: Optional[Dict[str, Any]]


class Trainer:
    """Runs ``total_epochs`` over ``loader``; construct (from a config:
    :func:`st3d_plugin.engine.factory.build_trainer`), then call ``train()``. Its hooks see it
    as a :class:`~st3d_plugin.engine.hooks.TrainerView`."""

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                 scheduler: IterationSchedule, loader: Iterable, total_epochs: int, *,
                 ckpt_dir: Optional[Path] = None, tensorboard_dir: Optional[Path] = None,
                 hooks: Sequence[HookBase] = (),
                 grad_norm_clip: Optional[float] = None, max_ckpt_save_num: int = 30,
                 context: DistContext = DistContext(0, 1, torch.device("cpu")),
                 progress: bool = True, model_loss_weight: float = 1.0,
                 precise_bn_batches: int = DEFAULT_BATCHES,
                 ckpt_save_interval_minutes: float = DEFAULT_CKPT_SAVE_INTERVAL_MINUTES,
                 clock: Callable[[], float] = time.monotonic) -> None:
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
        self.ckpt_save_interval_minutes = ckpt_save_interval_minutes
        self.clock = clock  # seconds; injectable so a test can place mid-epoch checkpoints
        self.context = context
        self.progress = progress
        self.model_loss_weight = model_loss_weight  # ST3D's TAR.LOSS_WEIGHT on the model's terms
        self.epoch = 0  # index of the running epoch; after train(), the number of epochs done
        self.iteration = 0  # optimiser steps taken so far, over all epochs
        self.last_losses: Dict[str, float] = {}
        self.epoch_means: Dict[str, float] = {}  # mean of each logged term over the last epoch
        self.resumed_from_epoch: Optional[int] = None
        self.hook_modules: List[nn.Module] = []  # the hooks' add_trainable, in the optimiser
        self._hook_params: List[torch.Tensor] = []
        self._resume_at: Optional[_EpochPosition] = None
        self._epoch_rng: Dict[str, Any] = {}  # this rank's random states at the epoch's start
        self._epoch_sampler_rng: Optional[torch.Tensor] = None
        self._upcoming_rng: Optional[Dict[str, Any]] = None  # before the last batch read ahead
        self._last_save = 0.0
        if context.device.type == "cpu":
            # denormal floats (tiny gradients, BatchNorm terms) cost the CPU tens of cycles
            # each; flushed to zero, steps are faster (docs/training.md, Throughput)
            torch.set_flush_denormal(True)
            keep_freed_memory()  # the step's feature maps reuse the last step's memory

    # -- state -------------------------------------------------------------------------------
    def state_dict(self, epoch_batches: int = 0,
                   epoch_sums: Optional[Mapping[str, float]] = None) -> Dict[str, Any]:
        """The checkpoint after the running epoch or, with ``epoch_batches`` > 0, after that many
        of its batches (``latest_model.pth``). That one's ``sampler_rng`` and ``epoch_rng`` are
        the states the epoch started from, so a resume draws the same batches in the same
        order. Collective under DDP: every rank calls it."""
        generator = self._shuffle_generator()
        sampler_rng = self._epoch_sampler_rng if epoch_batches else \
            None if generator is None else generator.get_state()
        state = {
            "model_state": self.model.state_dict(),
            "optimizer_state": self.optimizer.state_dict(),
            "scheduler_state": self.scheduler.state_dict(),
            "epoch": self.epoch if epoch_batches else self.epoch + 1,  # epochs done
            "it": self.iteration,
            "hooks": {hook_key(i, h): h.state_dict() for i, h in enumerate(self.hooks)},
            "rng": all_gather_objects(rng_state()),
            "sampler_rng": [] if sampler_rng is None else [sampler_rng],
        }
        if epoch_batches:
            state.update(epoch_batches=epoch_batches, epoch_sums=dict(epoch_sums or {}),
                         epoch_rng=all_gather_objects(self._epoch_rng))
            if self._upcoming_rng is not None:
                state["upcoming_rng"] = all_gather_objects(self._upcoming_rng)
        return state

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.model.load_state_dict(state["model_state"])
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
            hooks[key].load_state_dict(hook_state)  # restored modules join the optimiser first
        self.optimizer.load_state_dict(state["optimizer_state"])
        self.scheduler.load_state_dict(state["scheduler_state"])
        if state["sampler_rng"] and self._shuffle_generator() is not None:
            self._shuffle_generator().set_state(state["sampler_rng"][0])
        rngs = state["rng"]
        same_world = len(rngs) == self.context.world_size
        if same_world:
            set_rng_state(rngs[self.context.rank])
        else:
            LOGGER.warning("checkpoint has random states of %d ranks, this run has %d: not "
                           "restored, so the resumed run is not bitwise that of one run",
                           len(rngs), self.context.world_size)
        batches = int(state.get("epoch_batches", 0))
        if batches:
            if not batches < len(self.loader):
                raise InputError(f"checkpoint in {self.ckpt_dir} is {batches} batches into epoch "
                                 f"{self.epoch + 1}, but this loader has {len(self.loader)}; "
                                 "resume with the same data and batch size")
            rank = self.context.rank
            upcoming = state.get("upcoming_rng")
            self._resume_at = _EpochPosition(
                batches, dict(state["epoch_sums"]),
                state["epoch_rng"][rank] if same_world else None,
                rngs[rank] if same_world else None,
                upcoming[rank] if same_world and upcoming else None)

    def _shuffle_generator(self) -> Optional[torch.Generator]:
        """The loader's own shuffling generator (a seeded RandomSampler's), if it has one."""
        generator = getattr(getattr(self.loader, "sampler", None), "generator", None)
        return generator if isinstance(generator, torch.Generator) else None

    def resume(self) -> None:
        """Continue from the furthest readable checkpoint in ``ckpt_dir`` (an epoch's, or a
        later ``latest_model.pth``), if any."""
        found = resume_checkpoint(self.ckpt_dir) if self.ckpt_dir is not None else None
        if found is None:
            return
        path, state = found
        self.load_state_dict(state)
        self.resumed_from_epoch = self.epoch
        LOGGER.info("resumed from %s after epoch %d, iteration %d", path, self.epoch,
                    self.iteration)

    def add_trainable(self, module: nn.Module) -> None:
        """Train a hook's ``module`` with the model (see ``HookBase.add_trainable``): one param
        group with group 0's settings (the schedule's current lr and momenta), on the device;
        under DDP with rank 0's weights, as DDP starts the model (gradients: ``step``)."""
        if any(module is known for known in self.hook_modules):
            raise ValueError(f"{type(module).__name__} is already trained by this trainer")
        module.to(self.context.device).train()
        params = [p for p in module.parameters() if p.requires_grad]
        if self.context.distributed and params:
            _broadcast_from_rank0(params)
        settings = {key: value for key, value in self.optimizer.param_groups[0].items()
                    if key != "params"}
        self.optimizer.add_param_group({**settings, "params": params})
        self.hook_modules.append(module)
        self._hook_params.extend(params)

    # -- loop --------------------------------------------------------------------------------
    def train(self) -> None:
        if not self.ckpt_save_interval_minutes >= 0:
            raise InputError(f"ckpt_save_interval_minutes={self.ckpt_save_interval_minutes} "
                             "should be >= 0 (0: no mid-epoch checkpoints)")
        for hook in self.hooks:
            hook.bind(self)
        self.resume()
        self._last_save = self.clock()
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
        for module in self.hook_modules:
            module.train()
        position, self._resume_at = self._resume_at, None
        if position is not None and position.epoch_rng is not None:
            set_rng_state(position.epoch_rng)  # the loader's iterator draws its seeds from it
        if self._saves_latest():
            generator = self._shuffle_generator()
            self._epoch_rng = rng_state()
            self._epoch_sampler_rng = None if generator is None else generator.get_state()
        batches = iter(self.loader)
        done, sums, read = 0, {}, []
        reads_ahead = any(_prefetches(hook) for hook in self.hooks)
        if position is not None:
            # the batches done before the kill, loaded again and dropped: the loader continues
            # with the same batches an uninterrupted run gets; then the random states at the kill
            for _ in itertools.islice(batches, position.batches):
                pass
            done, sums = position.batches, position.sums
            if reads_ahead and position.upcoming_rng is not None:
                # the run had read the next batch before the step of the checkpoint: read it
                # again from the states it was read from
                set_rng_state(position.upcoming_rng)
                read = list(itertools.islice(batches, 1))
            if position.rng is not None:
                set_rng_state(position.rng)
        steps = frames = 0
        start = time.perf_counter()
        pairs = self._with_upcoming(itertools.chain(read, batches)) if reads_ahead else \
            ((batch, None) for batch in batches)
        bar = tqdm(pairs, total=len(self.loader), initial=done,
                   desc=f"epoch {self.epoch + 1}/{self.total_epochs}",
                   disable=not (self.progress and self.context.is_main), dynamic_ncols=True,
                   leave=False)
        for batch, upcoming in bar:
            frames += int(batch.get("batch_size", 0))
            self.step(network, batch, upcoming)
            steps += 1
            done += 1
            for name, value in self.last_losses.items():
                sums[name] = sums.get(name, 0.0) + value
            if writer is not None:
                for name, value in self.last_losses.items():
                    writer.add_scalar(f"train/{name}", value, self.iteration)
                writer.add_scalar("meta_data/learning_rate", self.scheduler.get_last_lr(),
                                  self.iteration)
            bar.set_postfix(loss=f"{self.last_losses['loss']:.4f}",
                            lr=f"{self.scheduler.get_last_lr():.2e}")
            if done < len(self.loader) and self._latest_due():
                self._save_latest(done, sums)
        seconds = time.perf_counter() - start
        self.epoch_means = {name: value / max(done, 1) for name, value in sums.items()}
        means = ", ".join(f"{k}={v:.4f}" for k, v in self.epoch_means.items())
        LOGGER.info("epoch %d/%d: %d iterations, %d frames in %.1f s (%.2f frames/s per "
                    "process), mean %s", self.epoch + 1, self.total_epochs, steps, frames,
                    seconds, frames / max(seconds, 1e-9), means)

    def _with_upcoming(self, batches: Iterator[Dict[str, Any]]
                       ) -> Iterator[Tuple[Dict[str, Any], Optional[Dict[str, Any]]]]:
        """Each batch with the one after it (None after the last), the random states before
        each read kept for a mid-epoch checkpoint. A loader whose batches draw from the global
        generators in this process (augmentation without its own generator, no workers) draws
        them in another order than a loop that does not read ahead; a resumed run still
        equals an uninterrupted one."""
        current = next(batches, None)
        while current is not None:
            if self._saves_latest():
                self._upcoming_rng = rng_state()
            upcoming = next(batches, None)
            yield current, upcoming
            current = upcoming
        self._upcoming_rng = None

    def forward_batch(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        """The model's forward pass on one loader batch (moved to the device), as a step runs
        it but without the hooks and the loss: what re-estimating statistics needs."""
        return self.model(batch_to_device(batch, self.context.device))

    def step(self, network: torch.nn.Module, batch: Dict[str, Any],
             upcoming: Optional[Dict[str, Any]] = None) -> None:
        """One iteration on one batch; ``upcoming``, the batch the next step will get (None
        for an epoch's last), goes to the hooks' ``prefetch``."""
        self.scheduler.step(self.iteration)
        batch = batch_to_device(batch, self.context.device)
        for hook in self.hooks:
            hook.before_step(batch)
        if upcoming is not None:
            for hook in self.hooks:
                hook.prefetch(upcoming)
        batch = network(batch)
        losses = {name: value * self.model_loss_weight
                  for name, value in self.model.losses(batch).items()}
        for hook in self.hooks:
            for name, value in hook.losses(batch).items():
                if name in losses:
                    raise ValueError(f"{type(hook).__name__} loss {name!r} is already a loss term")
                losses[name] = value
        total = torch.stack([value.reshape(()) for value in losses.values()]).sum()
        logged = {name: float(value.detach()) for name, value in losses.items()}
        logged["loss"] = float(total.detach())
        if not math.isfinite(logged["loss"]):  # a NaN or inf term makes the sum non-finite
            raise self._non_finite(logged)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.context.distributed and self._hook_params:
            _average_gradients(self._hook_params)  # DDP averages only the model's
        # every optimised parameter: also those of the hooks' modules (a distillation ROI head)
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        if self.grad_norm_clip is not None:
            norm = float(torch.nn.utils.clip_grad_norm_(params, self.grad_norm_clip))
            logged["grad_norm"] = norm
        else:
            norm = float(gradient_norm(params))
        if not math.isfinite(norm):
            raise self._non_finite({**logged, "grad_norm": norm})
        self.optimizer.step()
        self.iteration += 1
        self.last_losses = logged
        for hook in self.hooks:
            hook.after_step()

    def _non_finite(self, terms: Mapping[str, float]) -> NonFiniteLossError:
        run = str(self.ckpt_dir) if self.ckpt_dir is not None else "a run without ckpt_dir"
        return NonFiniteLossError(run, self.epoch + 1, self.iteration + 1, terms)

    def _saves_latest(self) -> bool:
        return self.ckpt_dir is not None and self.ckpt_save_interval_minutes > 0

    def _latest_due(self) -> bool:
        """Whether ``ckpt_save_interval_minutes`` passed since the last checkpoint by rank 0's
        clock, broadcast so that every rank joins the (collective) save."""
        if not self._saves_latest():
            return False
        due = self.clock() - self._last_save >= 60.0 * self.ckpt_save_interval_minutes
        if not self.context.distributed:
            return due
        flag = torch.tensor(float(due), device=self.context.device)
        dist.broadcast(flag, src=0)
        return bool(flag)

    def _save_latest(self, batches: int, sums: Mapping[str, float]) -> None:
        state = self.state_dict(batches, sums)
        if self.context.is_main:
            save_checkpoint(self.ckpt_dir / LATEST_NAME, state)
        self._last_save = self.clock()

    def _save_epoch(self) -> None:
        if self.ckpt_dir is None:
            return
        state = self.state_dict()
        if self.context.is_main:
            save_checkpoint(self.ckpt_dir / checkpoint_name(self.epoch + 1), state)
            (self.ckpt_dir / LATEST_NAME).unlink(missing_ok=True)  # the epoch's supersedes it
            prune_checkpoints(self.ckpt_dir, self.max_ckpt_save_num)
        self._last_save = self.clock()
        barrier()
