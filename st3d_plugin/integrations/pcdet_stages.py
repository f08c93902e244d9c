"""Algorithm 1 inside ST3D: the stage chain of :mod:`st3d_plugin.distill.stage_chain` trained
with the pcdet pieces of :mod:`st3d_plugin.integrations.pcdet_adapter` (the paired dataset, the
detector adapter), the engine's Trainer and the MimicHook. Imports no pcdet.

Layout under ``output_dir/lidar_distill/``: ``plan.json`` and ``config.yaml`` (the plan and the
config the stages read, written once; a rerun with others is refused, the keys named),
``stage_<j>_<mode>/ckpt/`` (every checkpoint in pcdet's format, ``model_state``) and
``stage_<j>_<mode>/summary.json`` (the stage, its teacher, its last epoch's mean losses).
"""
from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler

from st3d_plugin.beams.label_source import DEFAULT_BEAM_LABELS
from st3d_plugin.beams.plan import Stage
from st3d_plugin.distill.mimic import MimicHook
from st3d_plugin.distill.progressive import LD_SECTIONS
from st3d_plugin.distill.stage_chain import PlanRecord, StageJob, run_stage_chain
from st3d_plugin.engine.factory import build_trainer
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.pipeline import load_weights, resolve_batch_and_epochs
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.integrations.pcdet_adapter import (PairedPcdetDataset, PcdetDetectorAdapter,
                                                    copy_detector)

LOGGER = logging.getLogger(__name__)
SUMMARY_NAME = "summary.json"  # a finished stage's record, beside its ckpt/


@dataclass(frozen=True)
class PcdetStageSettings:
    """What every stage of :func:`run_pcdet_stages` shares: the config they read, the parts of
    it resolved, and how they run (``options.batch_size``: the total over processes)."""

    config: Mapping[str, Any]  # in plan.json: ST3D's CLASS_NAMES, DATA_CONFIG, MODEL,
    #                            OPTIMIZATION (OPTIMIZER, LR, ..., GRAD_NORM_CLIP), LIDAR_DISTILL
    distill_cfg: Mapping[str, Any]  # the DISTILL section, resolved (st3d_plugin.distill)
    beam_label_source: str = DEFAULT_BEAM_LABELS
    init_student_from_teacher: bool = True
    options: TrainOptions = field(default_factory=TrainOptions)

    @property
    def optim_cfg(self) -> Mapping[str, Any]:
        return self.config["OPTIMIZATION"]


def _loader(dataset: Dataset, collate: Callable, epochs: int, settings: PcdetStageSettings
            ) -> DataLoader:
    """Shuffled, seeded; every worker reseeds ``np.random`` (pcdet's augmentor draws from it)."""
    options = settings.options
    context = options.context
    if context.distributed:
        sampler = DistributedSampler(dataset, num_replicas=context.world_size,
                                     rank=context.rank, shuffle=True, seed=options.seed)
    else:
        sampler = RandomSampler(dataset, generator=torch.Generator().manual_seed(options.seed))
    per_process, _ = resolve_batch_and_epochs(settings.optim_cfg, context, options.batch_size,
                                              epochs)
    return DataLoader(dataset, batch_size=per_process, sampler=sampler,
                      num_workers=options.workers, collate_fn=collate,
                      worker_init_fn=_seed_worker, drop_last=False)


def _seed_worker(worker_id: int) -> None:
    np.random.seed(torch.initial_seed() % 2 ** 32)


@dataclass(frozen=True)
class StageSummary:
    """What one finished stage of :func:`run_pcdet_stages` did (its ``summary.json``)."""

    index: int  # 0: the teacher trained on the full scan
    stage: str  # the stage's mode (32, 16*, ...), "source" for stage 0
    epochs: int
    frames: int
    teacher: Optional[str]  # the checkpoint that taught it
    checkpoint: str
    losses: Dict[str, float] = field(default_factory=dict)  # mean terms of its last epoch

    def write(self, stage_dir: Path) -> None:
        atomic_write_text(stage_dir / SUMMARY_NAME, json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def of(cls, job: StageJob, frames: int, losses: Optional[Mapping[str, float]] = None
           ) -> "StageSummary":
        teacher = None if job.teacher_ckpt is None else str(job.teacher_ckpt)
        return cls(job.index, job.name, job.epochs, frames, teacher, str(job.checkpoint),
                   dict(losses or {}))

    @classmethod
    def read(cls, stage_dir: Path) -> Optional["StageSummary"]:
        """The stage's record, or None for a stage finished before records were kept."""
        path = stage_dir / SUMMARY_NAME
        try:
            return cls(**json.loads(path.read_text()))
        except (OSError, ValueError, TypeError):
            return None


def _train(detector: nn.Module, dataset: Dataset, collate: Callable, job: StageJob,
           hooks: Sequence[MimicHook], settings: PcdetStageSettings) -> StageSummary:
    """Train one stage; its summary with the last epoch's mean losses, written by rank 0."""
    loader = _loader(dataset, collate, job.epochs, settings)
    trainer = build_trainer(PcdetDetectorAdapter(detector), loader, settings.optim_cfg,
                            job.epochs, job.stage_dir, settings.options, hooks=hooks)
    trainer.train()
    done = StageSummary.of(job, len(dataset), trainer.epoch_means)
    if settings.options.context.is_main:
        done.write(job.stage_dir)
    return done


def run_pcdet_stages(detector: nn.Module, dataset: Any, stages: Sequence[Stage],
                     epochs: Sequence[int], run_dir: Path, settings: PcdetStageSettings, *,
                     teacher_ckpt: Optional[Path] = None,
                     log: Callable[[str], None] = LOGGER.info) -> List[StageSummary]:
    """Algorithm 1 on a pcdet detector and dataset (the chain of
    :func:`~st3d_plugin.distill.stage_chain.run_stage_chain`, so ``run_dir/plan.json`` records
    the plan and ``settings.config``); returns one summary per stage run or found finished (the
    last one's ``checkpoint`` is the final student).

    ``detector`` is the model ST3D built (copied, never trained in place); ``epochs`` lists the
    teacher's epochs, then each stage's. With ``teacher_ckpt`` (a pcdet checkpoint of the full
    scan) stage 0 is skipped. A rerun resumes: finished stages are kept, an interrupted one
    continues from its newest checkpoint (the Trainer's resume); one with another plan or config
    is refused. ``log`` gets one line per finished stage with its mean losses (ST3D's logger, so
    its log file records ``loss_mimic``).
    """
    options = settings.options
    device = options.context.device
    summaries: List[StageSummary] = []

    def train_teacher(job: StageJob) -> None:
        _train(copy_detector(detector).to(device), dataset, dataset.collate_batch, job, (),
               settings)

    def train_student(job: StageJob) -> None:
        teacher = PcdetDetectorAdapter(copy_detector(detector).to(device))
        load_weights(teacher, job.teacher_ckpt)
        student = copy_detector(detector).to(device)
        if job.init_ckpt is not None:
            load_weights(student, job.init_ckpt)
        paired = PairedPcdetDataset(dataset, job.stage, settings.beam_label_source,
                                    teacher_stage=job.teacher_stage, seed=options.seed)
        hook = MimicHook(teacher, settings.distill_cfg,
                         point_cloud_range=[float(v) for v in dataset.point_cloud_range],
                         voxel_size=[float(v) for v in dataset.voxel_size])
        log(f"st3d_plugin lidar_distill stage {job.index} ({job.name}): {len(paired)} frames, "
            f"{job.epochs} epochs, teacher {job.teacher_ckpt}")
        _train(student, paired, paired.collate_batch, job, (hook,), settings)

    def summarised(job: StageJob, trained: bool) -> None:
        if job.given:
            return
        summary = StageSummary.read(job.stage_dir) or StageSummary.of(job, len(dataset))
        if job.index > 0:
            losses = ", ".join(f"{name}={value:.4f}" for name, value in summary.losses.items())
            log(f"st3d_plugin lidar_distill stage {job.index} ({job.name}) done: "
                f"{job.checkpoint}; last epoch's mean {losses or 'losses not recorded'}")
        summaries.append(summary)

    plan = {"stages": [stage.name for stage in stages], "epochs": list(epochs),
            "teacher_ckpt": None if teacher_ckpt is None else str(teacher_ckpt),
            "batch_size": options.batch_size, "seed": options.seed}
    run_stage_chain(run_dir, stages, epochs, record=PlanRecord(settings.config, plan, LD_SECTIONS),
                    is_main=options.context.is_main, train_teacher=train_teacher,
                    train_student=train_student, after_stage=summarised,
                    teacher_ckpt=teacher_ckpt,
                    init_from_teacher=settings.init_student_from_teacher)
    return summaries
