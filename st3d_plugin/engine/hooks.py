"""Extension points of the training loop, after detectron2's hooks plus a loss term.

A hook may add named loss terms (``losses``), which the loop sums with the model's and logs by
name; it never calls backward itself. A hook that trains parameters of its own (a distillation
ROI head) hands their module to ``add_trainable``; the trainer puts it in its one optimiser, so
it is clipped, scheduled, averaged over DDP ranks and checkpointed with the rest.
Heavy work (pseudo labelling, teacher updates) belongs in ``after_step`` so it does not sit
between the data and the forward pass.

What a hook may read of its trainer is :class:`TrainerView`, and nothing else: the engine's
``Trainer`` is one, and a hook types against the view, so this module does not import it.
"""
from __future__ import annotations

import weakref
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Protocol

import torch
from torch import nn

from st3d_plugin.engine.distributed import DistContext


class TrainerView(Protocol):
    """The part of a trainer that hooks see (``HookBase.trainer``). Read-only, except the two
    calls: ``add_trainable`` and ``forward_batch``.

    Who reads what: every hook ``epoch`` and ``total_epochs`` (which epoch comes next: pseudo
    labels, curriculum, source mixing, PreciseBN); ``model`` (pseudo labelling, source mixing,
    PreciseBN); ``loader`` (PseudoLabelHook's worker check, PreciseBN); ``context`` (the device,
    rank 0 writes); ``iteration`` and ``last_losses`` in ``after_step`` (this step counted, its
    logged terms); ``ckpt_dir`` (where this run's checkpoints go, None without); ``optimizer``
    to observe its param groups (lr), never to step or change it.
    """

    @property
    def epoch(self) -> int:
        """Index of the running epoch (0-based); after the last, the number of epochs done."""

    @property
    def total_epochs(self) -> int: ...

    @property
    def iteration(self) -> int:
        """Optimiser steps taken so far, over all epochs."""

    @property
    def model(self) -> nn.Module:
        """The model being trained (not its DDP wrapper)."""

    @property
    def loader(self) -> Iterable: ...

    @property
    def context(self) -> DistContext: ...

    @property
    def ckpt_dir(self) -> Optional[Path]: ...

    @property
    def last_losses(self) -> Mapping[str, float]:
        """The last step's logged terms: every loss by name, ``loss`` (their sum), ``grad_norm``
        when clipping."""

    @property
    def optimizer(self) -> torch.optim.Optimizer: ...

    def add_trainable(self, module: nn.Module) -> None:
        """Train a hook's module with the model (see ``HookBase.add_trainable``)."""

    def forward_batch(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        """The model's forward pass on one loader batch, as a step runs it, without the hooks
        and the loss."""


class HookBase:
    """Do-nothing hook; subclasses override what they need. State goes in the checkpoint."""

    _trainer_ref: Optional["weakref.ReferenceType[TrainerView]"] = None

    def bind(self, trainer: TrainerView) -> None:
        """Hold the trainer weakly so a hook never keeps a finished trainer alive."""
        self._trainer_ref = weakref.ref(trainer)

    @property
    def trainer(self) -> TrainerView:
        trainer = self._trainer_ref() if self._trainer_ref is not None else None
        if trainer is None:
            raise RuntimeError(f"{type(self).__name__} is not bound to a live trainer")
        return trainer

    def before_train(self) -> None:
        """Called once, after any resume, before the first step."""

    def before_step(self, batch: Dict[str, Any]) -> None:
        """Called with the batch (already on the device) before the forward pass."""

    def prefetch(self, batch: Dict[str, Any]) -> None:
        """Called with the next batch of the epoch (as the loader gave it, not yet on the
        device) after ``before_step`` of the current one: work that reads that batch alone (a
        frozen teacher's forward pass) can start here and run during this step. An epoch's
        first step gets no prefetch, and a loop may never call it: a hook's results must be
        the same either way."""

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        """Extra named loss terms from the batch after the forward pass (e.g. ``loss_mimic``)."""
        return {}

    def add_trainable(self, module: nn.Module) -> None:
        """Train ``module``, which this hook built (on first use, once the batch tells its size,
        or in ``load_state_dict``), with the model; call it before the module's first use. The
        bound trainer moves it to the device, gives its parameters a param group of its
        optimiser (with the schedule's lr) and, under DDP, sets rank 0's weights and averages
        their gradients. The weights belong in the hook's ``state_dict``; their optimiser state
        is in the trainer's. Unbound (outside a trainer) it does nothing: put the parameters in
        your own optimiser."""
        if self._trainer_ref is not None:
            self.trainer.add_trainable(module)

    def after_step(self) -> None:
        """Called after the optimiser step; ``trainer.iteration`` already counts this step."""

    def after_epoch(self) -> None:
        """Called after the last step of an epoch, before its checkpoint is written."""

    def after_train(self) -> None:
        """Called once when the last epoch is done."""

    def state_dict(self) -> Dict[str, Any]:
        """What resume needs to continue exactly (tensors, numbers, strings, lists, dicts)."""
        return {}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        """Restore what ``state_dict`` returned."""
