"""Extension points of the training loop, after detectron2's hooks plus a loss term.

A hook may add named loss terms (``losses``), which the loop sums with the model's and logs by
name; it never calls backward itself. A hook that trains parameters of its own (a distillation
ROI head) hands their module to ``add_trainable``; the trainer puts it in its one optimiser, so
it is clipped, scheduled, averaged over DDP ranks and checkpointed with the rest.
Heavy work (pseudo labelling, teacher updates) belongs in ``after_step`` so it does not sit
between the data and the forward pass.
"""
from __future__ import annotations

import weakref
from typing import TYPE_CHECKING, Any, Dict, Optional

import torch
from torch import nn

if TYPE_CHECKING:
    from st3d_plugin.engine.trainer import Trainer


class HookBase:
    """Do-nothing hook; subclasses override what they need. State goes in the checkpoint."""

    _trainer_ref: Optional["weakref.ReferenceType[Trainer]"] = None

    def bind(self, trainer: "Trainer") -> None:
        """Hold the trainer weakly so a hook never keeps a finished trainer alive."""
        self._trainer_ref = weakref.ref(trainer)

    @property
    def trainer(self) -> "Trainer":
        trainer = self._trainer_ref() if self._trainer_ref is not None else None
        if trainer is None:
            raise RuntimeError(f"{type(self).__name__} is not bound to a live trainer")
        return trainer

    def before_train(self) -> None:
        """Called once, after any resume, before the first step."""

    def before_step(self, batch: Dict[str, Any]) -> None:
        """Called with the batch (already on the device) before the forward pass."""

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
