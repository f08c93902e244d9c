"""torch DataLoader over a KITTI-layout dataset: worker processes, seeded, optionally distributed.

Augmentation randomness is per sample (see ``KittiDataset``), so the batches do not depend on the
number of workers; the worker seed only fixes the global generators third-party code may use.
"""
from __future__ import annotations

import functools
import random
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from torch.utils.data import (DataLoader, DistributedSampler, RandomSampler, Sampler,
                              SequentialSampler)

from st3d_plugin.data.collate import collate_batch
from st3d_plugin.data.kitti_dataset import KittiDataset, PathLike


def init_worker(worker_id: int, seed: int) -> None:
    """Seed the global numpy / random / torch generators of one loader worker, and give its BLAS
    one thread: workers run side by side, and numpy's small (N, 4) @ (4, 3) calibration products
    ran 30x slower with every worker spawning a thread per core (measured on 2 loaded cores)."""
    threadpool_limits(1)
    worker_seed = (seed + worker_id) % 2 ** 32
    np.random.seed(worker_seed)
    random.seed(worker_seed)
    torch.manual_seed(worker_seed)


def build_dataloader(dataset_cfg: Mapping[str, Any], class_names: Sequence[str], batch_size: int,
                     training: bool, workers: int, dist: bool = False, seed: int = 0,
                     root_path: Optional[PathLike] = None, split: Optional[str] = None,
                     persistent_workers: bool = True, where: str = "DATA_CONFIG"
                     ) -> Tuple[KittiDataset, DataLoader, Sampler]:
    """Returns (dataset, loader, sampler). Training shuffles with a generator seeded by ``seed``;
    under ``dist`` a DistributedSampler splits the frames (call its ``set_epoch`` and the
    dataset's ``set_epoch`` every epoch, before iterating). The dataset checks every config
    value before a worker starts; ``where`` names the config in its InputErrors."""
    dataset = KittiDataset(dataset_cfg, class_names, training, root_path=root_path, split=split,
                           seed=seed, where=where)
    if dist:
        sampler: Sampler = DistributedSampler(dataset, shuffle=training, seed=seed)
        rank = torch.distributed.get_rank()
    elif training:
        sampler = RandomSampler(dataset, generator=torch.Generator().manual_seed(seed))
        rank = 0
    else:
        sampler = SequentialSampler(dataset)
        rank = 0
    loader = DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                        collate_fn=collate_batch, pin_memory=torch.cuda.is_available(),
                        drop_last=False, persistent_workers=persistent_workers and workers > 0,
                        worker_init_fn=functools.partial(init_worker, seed=seed + 1000 * rank))
    return dataset, loader, sampler
