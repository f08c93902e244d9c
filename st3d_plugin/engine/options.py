"""How to run a training, as opposed to what it computes (the config): one options type that
every entry point takes and hands down, instead of parallel bags of the same fields."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch

from st3d_plugin.engine.distributed import DistContext

# OpenPCDet's --ckpt_save_time_interval is 300 s: a kill loses at most that much of an epoch
DEFAULT_CKPT_SAVE_INTERVAL_MINUTES = 5.0


@dataclass(frozen=True)
class TrainOptions:
    """The run's process context and the knobs that do not change what is computed, except
    ``batch_size`` and ``seed``, which a run's record keeps with its config."""

    context: DistContext = field(default_factory=lambda: DistContext(0, 1, torch.device("cpu")))
    batch_size: Optional[int] = None  # total over processes; None: OPTIMIZATION.BATCH_SIZE_PER_GPU
    workers: int = 2  # data-loader workers per process
    seed: int = 666
    max_ckpt_save_num: int = 30  # epoch checkpoints kept
    ckpt_save_interval_minutes: float = DEFAULT_CKPT_SAVE_INTERVAL_MINUTES  # 0: no latest_model
    progress: bool = True  # progress bars (rank 0)

