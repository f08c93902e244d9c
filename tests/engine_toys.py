"""A tiny model and dataset on the batch-dict contract, so the engine tests need no detector."""
from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional

import numpy as np
import torch

from st3d_plugin.engine.hooks import HookBase


class ToyDataset(torch.utils.data.Dataset):
    """y = x . w + noise; the noise comes from NumPy's global generator, like augmentation."""

    def __init__(self, frames: int = 16, features: int = 4) -> None:
        gen = np.random.default_rng(0)
        self.x = gen.normal(size=(frames, features)).astype(np.float32)
        self.y = self.x @ np.arange(1, features + 1, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        noise = np.random.normal(scale=0.1, size=self.x.shape[1]).astype(np.float32)
        return {"x": self.x[index] + noise, "y": self.y[index], "frame_id": f"{index:06d}"}

    @staticmethod
    def collate_batch(items: List[Dict[str, Any]]) -> Dict[str, Any]:
        return {"x": torch.from_numpy(np.stack([i["x"] for i in items])),
                "y": torch.tensor([i["y"] for i in items]),
                "frame_id": [i["frame_id"] for i in items], "batch_size": len(items)}


class ToyModel(torch.nn.Module):
    """Linear -> ReLU -> dropout -> linear; dropout draws from torch's global generator."""

    def __init__(self, features: int = 4) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(features, 8), torch.nn.ReLU(),
                                       torch.nn.Dropout(0.2), torch.nn.Linear(8, 1))

    def forward(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        batch["pred"] = self.net(batch["x"]).squeeze(-1)
        return batch

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        return {"loss_reg": torch.nn.functional.mse_loss(batch["pred"], batch["y"])}


class CountingHook(HookBase):
    """Counts steps (state that must survive resume) and can stop the run like a kill."""

    def __init__(self, kill_at: int = -1) -> None:
        self.kill_at = kill_at
        self.steps_ = 0

    def after_step(self) -> None:
        self.steps_ += 1
        if self.trainer.iteration == self.kill_at:
            raise KeyboardInterrupt

    def state_dict(self) -> Dict[str, Any]:
        return {"steps": self.steps_}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.steps_ = state["steps"]


class HeadHook(HookBase):
    """Trains a module of its own, built on first use as the distillation ROI head is:
    ``loss_head`` = ``scale`` * mse(head(pred), y)."""

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale
        self.head_: Optional[torch.nn.Linear] = None

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        if self.head_ is None:
            self.head_ = torch.nn.Linear(1, 1)
            self.add_trainable(self.head_)
        out = self.head_(batch["pred"][:, None]).squeeze(-1)
        return {"loss_head": self.scale * torch.nn.functional.mse_loss(out, batch["y"])}

    def state_dict(self) -> Dict[str, Any]:
        return {} if self.head_ is None else {"head": self.head_.state_dict()}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.head_ = torch.nn.Linear(1, 1)
        self.head_.load_state_dict(state["head"])
        self.add_trainable(self.head_)


class FaultHook(HookBase):
    """Adds ``loss_fault``, 0 except at iteration ``at`` (counted from 1): NaN there (``kind``
    "nan"), or a term of value 0 whose gradient is infinite, sqrt at 0 (``kind`` "grad")."""

    def __init__(self, at: int, kind: str) -> None:
        self.at, self.kind = at, kind

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        pred = batch["pred"]
        if self.trainer.iteration + 1 != self.at:
            return {"loss_fault": 0.0 * pred.sum()}
        if self.kind == "nan":
            return {"loss_fault": float("nan") * pred.sum()}
        return {"loss_fault": torch.sqrt(pred - pred.detach()).sum()}


class LrHook(HookBase):
    """Records every param group's lr at each step."""

    def __init__(self) -> None:
        self.lrs: List[List[float]] = []

    def after_step(self) -> None:
        self.lrs.append([group["lr"] for group in self.trainer.optimizer.param_groups])


def with_step_clock(make: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``make(*args, clock=..., **kwargs)`` (a Trainer) with a clock that reads one minute per
    optimiser step, so ``ckpt_save_interval_minutes`` puts ``latest_model.pth`` at chosen
    iterations."""
    made: List[Any] = []
    made.append(make(*args, clock=lambda: 60.0 * made[0].iteration, **kwargs))
    return made[0]


def toy_loader(dataset: ToyDataset, batch_size: int = 4, sampler: Any = None
               ) -> torch.utils.data.DataLoader:
    """Shuffles with its own seeded generator, as st3d_plugin.data.build_dataloader does."""
    if sampler is None:
        sampler = torch.utils.data.RandomSampler(dataset,
                                                 generator=torch.Generator().manual_seed(0))
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, sampler=sampler,
                                       collate_fn=ToyDataset.collate_batch)


SGD_CFG = {"OPTIMIZER": "sgd", "LR": 0.05, "WEIGHT_DECAY": 0.0, "MOMENTUM": 0.9,
           "DECAY_STEP_LIST": [1], "LR_DECAY": 0.5, "LR_CLIP": 1e-7}
