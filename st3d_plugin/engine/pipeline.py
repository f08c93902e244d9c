"""Train or test the detector of a full OpenPCDet-style config (CLASS_NAMES, DATA_CONFIG, MODEL,
OPTIMIZATION) with output under ``output/<config stem>/<tag>/`` like OpenPCDet.

The CLI commands ``train`` and ``test`` are thin fronts over these; higher layers (pretraining,
distillation, self-training) call them with their own hooks.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import torch

from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.engine.checkpoint import load_model_state
from st3d_plugin.engine.distributed import DistContext, seed_everything
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.factory import build_trainer
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.run_record import claim_run_dir, save_config
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike
from st3d_plugin.models.build import build_detector

LOGGER = logging.getLogger(__name__)
OUTPUT_ROOT = Path("output")
REQUIRED_KEYS = ("CLASS_NAMES", "DATA_CONFIG", "MODEL")
TRAINING_SECTIONS = REQUIRED_KEYS + ("OPTIMIZATION",)  # what training a detector reads


def output_dir_for(cfg_file: PathLike, extra_tag: str, root: Path = OUTPUT_ROOT) -> Path:
    """``output/<config stem>/<tag>``."""
    return root / Path(cfg_file).stem / extra_tag


def _check_config(cfg: Mapping[str, Any], training: bool) -> None:
    required = REQUIRED_KEYS + (("OPTIMIZATION",) if training else ())
    missing = [key for key in required if key not in cfg]
    if missing:
        raise InputError(f"config lacks top-level keys {missing}")


def load_weights(model: torch.nn.Module, path: PathLike) -> None:
    """Model weights from a training checkpoint or a plain state dict; mismatch = InputError."""
    try:
        model.load_state_dict(load_model_state(path))
    except RuntimeError as exc:
        raise InputError(f"{path}: weights do not fit this model: "
                         f"{str(exc).splitlines()[0]}") from exc


def resolve_batch_and_epochs(optim_cfg: Mapping[str, Any], context: DistContext,
                             batch_size: Optional[int], epochs: Optional[int]) -> Tuple[int, int]:
    """(batch size per process, epochs) from the command line or OPTIMIZATION. ``batch_size``
    is the total over all processes (OpenPCDet's --batch_size)."""
    total = batch_size if batch_size is not None else \
        optim_cfg["BATCH_SIZE_PER_GPU"] * context.world_size
    if total < context.world_size or total % context.world_size:
        raise InputError(f"batch_size={total} should be a positive multiple of the "
                         f"{context.world_size} processes")
    epochs = epochs if epochs is not None else optim_cfg["NUM_EPOCHS"]
    if epochs < 1:
        raise InputError(f"epochs={epochs} should be >= 1")
    return total // context.world_size, epochs


def train_detector(cfg: Mapping[str, Any], output_dir: Path,
                   options: TrainOptions, *, epochs: Optional[int] = None,
                   init_ckpt: Optional[PathLike] = None, hooks: Sequence[HookBase] = (),
                   ) -> Trainer:
    """Train, resuming from ``output_dir/ckpt`` when it holds checkpoints. ``epochs`` None:
    OPTIMIZATION.NUM_EPOCHS; ``init_ckpt`` gives starting weights."""
    context = options.context
    _check_config(cfg, training=True)
    optim_cfg = cfg["OPTIMIZATION"]
    per_process, epochs = resolve_batch_and_epochs(optim_cfg, context, options.batch_size,
                                                   epochs)
    if context.is_main:
        claim_run_dir(output_dir, cfg, {"batch_size": per_process * context.world_size,
                                        "epochs": epochs, "seed": options.seed,
                                        "init_ckpt": None if init_ckpt is None else str(init_ckpt)},
                      TRAINING_SECTIONS)
    seed_everything(options.seed + context.rank)
    dataset, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"],
                                          per_process, training=True, workers=options.workers,
                                          dist=context.distributed, seed=options.seed)
    model = build_detector(cfg["MODEL"], len(cfg["CLASS_NAMES"]), dataset).to(context.device)
    if init_ckpt is not None:
        load_weights(model, init_ckpt)
    trainer = build_trainer(model, loader, optim_cfg, epochs, output_dir, options, hooks=hooks)
    LOGGER.info("training %d frames, %d iterations per epoch, %d epochs, %d process(es), "
                "output %s", len(dataset), len(loader), epochs, context.world_size, output_dir)
    trainer.train()
    return trainer


def evaluate_detector(cfg: Mapping[str, Any], ckpt: PathLike, output_dir: Path,
                  device: torch.device, *, batch_size: Optional[int] = None, workers: int = 2,
                  progress: bool = True) -> Dict[str, Any]:
    """Evaluate the weights in ``ckpt`` on the config's test split; results under output_dir."""
    _check_config(cfg, training=False)
    if batch_size is None:
        batch_size = cfg.get("OPTIMIZATION", {}).get("BATCH_SIZE_PER_GPU", 1)
    dataset, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"], batch_size,
                                          training=False, workers=workers)
    model = build_detector(cfg["MODEL"], len(cfg["CLASS_NAMES"]), dataset).to(device)
    load_weights(model, ckpt)
    save_config(cfg, output_dir / "config.yaml")
    LOGGER.info("testing %s on %d frames of split %r, output %s", ckpt, len(dataset),
                dataset.split, output_dir)
    return evaluate(model, loader, dataset, cfg["CLASS_NAMES"], output_dir, device, progress)
