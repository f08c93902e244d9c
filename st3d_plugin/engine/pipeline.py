"""Train or test the detector of a full OpenPCDet-style config (CLASS_NAMES, DATA_CONFIG, MODEL,
OPTIMIZATION) with output under ``output/<config stem>/<tag>/`` like OpenPCDet.

The CLI commands ``train`` and ``test`` are thin fronts over these; higher layers (pretraining,
distillation, self-training) call them with their own hooks.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import torch
import yaml

from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.engine.checkpoint import load_model_state
from st3d_plugin.engine.distributed import DistContext, seed_everything
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.engine.trainer import DEFAULT_CKPT_SAVE_INTERVAL_MINUTES, Trainer, loop_options
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike, atomic_write_text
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


def save_config(cfg: Mapping[str, Any], path: Path) -> None:
    """The resolved config (bases merged, --set applied) beside the outputs, for provenance."""
    atomic_write_text(path, yaml.safe_dump(json.loads(json.dumps(cfg)), sort_keys=False))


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


def train_detector(cfg: Mapping[str, Any], output_dir: Path, context: DistContext, *,
                   batch_size: Optional[int] = None, epochs: Optional[int] = None,
                   workers: int = 2, seed: int = 666, init_ckpt: Optional[PathLike] = None,
                   max_ckpt_save_num: int = 30, hooks: Sequence[HookBase] = (),
                   progress: bool = True,
                   ckpt_save_interval_minutes: float = DEFAULT_CKPT_SAVE_INTERVAL_MINUTES
                   ) -> Trainer:
    """Train, resuming from ``output_dir/ckpt`` when it holds checkpoints. ``batch_size`` is the
    total over all processes (OpenPCDet's --batch_size); ``init_ckpt`` gives starting weights;
    ``ckpt_save_interval_minutes`` spaces the mid-epoch ``latest_model.pth`` (0: none)."""
    _check_config(cfg, training=True)
    optim_cfg = cfg["OPTIMIZATION"]
    per_process, epochs = resolve_batch_and_epochs(optim_cfg, context, batch_size, epochs)
    if context.is_main:
        claim_run_dir(output_dir, cfg, {"batch_size": per_process * context.world_size,
                                        "epochs": epochs, "seed": seed,
                                        "init_ckpt": None if init_ckpt is None else str(init_ckpt)},
                      TRAINING_SECTIONS)
    seed_everything(seed + context.rank)
    dataset, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"],
                                          per_process, training=True,
                                          workers=workers, dist=context.distributed, seed=seed)
    model = build_detector(cfg["MODEL"], len(cfg["CLASS_NAMES"]), dataset).to(context.device)
    if init_ckpt is not None:
        load_weights(model, init_ckpt)
    optimizer = build_optimizer(model, optim_cfg)
    scheduler = build_scheduler(optimizer, len(loader), epochs, optim_cfg)
    LOGGER.info("training %d frames, %d iterations per epoch, %d epochs, %d process(es), "
                "output %s", len(dataset), len(loader), epochs, context.world_size, output_dir)
    trainer = Trainer(model, optimizer, scheduler, loader, epochs, ckpt_dir=output_dir / "ckpt",
                      tensorboard_dir=output_dir / "tensorboard", hooks=hooks,
                      **loop_options(optim_cfg),
                      max_ckpt_save_num=max_ckpt_save_num,
                      ckpt_save_interval_minutes=ckpt_save_interval_minutes, context=context,
                      progress=progress)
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
