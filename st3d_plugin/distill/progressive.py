"""The progressive pipeline of LiDAR Distillation (Algorithm 1): teacher D0 on the source, then
one student per stage of the beam plan, each initialised from and distilled by the previous one.

Layout under the run's output folder (``output/<config>/<tag>/``)::

    plan.json, config.yaml          the stages, options and resolved config this run was started
                                    with (written once; a rerun with others is refused, the
                                    differing keys named)
    stage_0_source/                 D0: trained here, or TEACHER_CKPT
    stage_<j>_<name>/ckpt/          checkpoint_epoch_N.pth of student D_j ('*' written as 's')
    stage_<j>_<name>/stage_eval.json  the picked checkpoint and its KITTI AP
    summary.json, summary.txt       one row per stage

A rerun resumes: a stage whose picked checkpoint exists is not trained again, an interrupted
stage resumes from its newest checkpoint (the Trainer's exact resume), an evaluation already
written for the same checkpoint is kept. The checkpoint a stage hands on (and is evaluated
with) is an explicit, reproducible choice: its last epoch, or epoch ``stage_ckpt`` for every
stage, never the best on a validation set.

Stages are evaluated on TARGET_DATA_PATH's test split when given (a real target domain), else
on the source's test split downsampled to the final stage (the paper's pseudo 16* target).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from easydict import EasyDict

from st3d_plugin.beams.plan import Stage, parse_mode, plan_stages
from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.config import KeyTable, resolve_keys
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.data.paired import MiddleDomainDataset, paired_loader
from st3d_plugin.distill.mimic import MimicHook, resolve_distill_config
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.distributed import DistContext, seed_everything
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.pipeline import TRAINING_SECTIONS, load_weights, train_detector
from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.engine.trainer import DEFAULT_CKPT_SAVE_INTERVAL_MINUTES, Trainer, loop_options
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.models.build import build_detector

LOGGER = logging.getLogger(__name__)
LD_SECTIONS = TRAINING_SECTIONS + ("LIDAR_DISTILL",)  # what the stages read
PLAN_NAME = "plan.json"  # the stages, options and config digest this run was started with
SUMMARY_METRICS = (("bev", "R40", "moderate"), ("3d", "R40", "moderate"))


def _is_int(value: Any, low: int = 1) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _optional_str(value: Any) -> bool:
    return value is None or (isinstance(value, str) and bool(value))


# key: (default, check, what the check wants); the one place the LIDAR_DISTILL keys are declared
LD_KEYS: KeyTable = {
    "SOURCE_PROFILE": (None, lambda v: isinstance(v, str) and bool(v), "a sensor profile name"),
    "TARGET_PROFILE": (None, _optional_str, "a sensor profile name or null"),
    "TARGET_MODE": (None, _optional_str, "a mode such as 16* or null"),
    "STAGES": (None, lambda v: v is None or (isinstance(v, (list, tuple)) and len(v) > 0
                                             and all(isinstance(m, str) for m in v)),
               "a non-empty list of modes (e.g. ['32', '16*']) or null"),
    "STAGE_EPOCHS": (None, lambda v: v is None or _is_int(v) or (
        isinstance(v, (list, tuple)) and len(v) > 0 and all(_is_int(e) for e in v)),
                     "an int >= 1, a list of them (teacher first, then each stage) or null "
                     "(OPTIMIZATION.NUM_EPOCHS)"),
    "TEACHER_CKPT": (None, _optional_str, "a checkpoint path or null"),
    "TEACHER_MODE": (None, _optional_str, "the mode of the scans TEACHER_CKPT was trained on, "
                                          "or null (the full source scan)"),
    "INIT_STUDENT_FROM_TEACHER": (True, lambda v: isinstance(v, bool), "a bool"),
    "USE_MIMIC": (True, lambda v: isinstance(v, bool), "a bool"),
    "BEAM_LABELS": ("ring", lambda v: isinstance(v, str), "a beam labelling method name"),
    "OFFLINE_DIRS": (None, lambda v: v is None or (isinstance(v, Mapping) and all(
        isinstance(p, str) for p in v.values())), "a mapping of mode -> folder, or null"),
    "TARGET_DATA_PATH": (None, _optional_str, "a KITTI-layout root or null"),
    "DISTILL": (None, lambda v: v is None or isinstance(v, Mapping), "a mapping"),
}


def resolve_ld_config(block: Optional[Mapping]) -> EasyDict:
    """The LIDAR_DISTILL section with defaults; unknown keys and bad values are InputErrors."""
    if not isinstance(block, Mapping):
        raise InputError("config lacks the LIDAR_DISTILL section (SOURCE_PROFILE, TARGET_PROFILE "
                         "or TARGET_MODE or STAGES, STAGE_EPOCHS, DISTILL)")
    out = resolve_keys(block, LD_KEYS, "LIDAR_DISTILL")
    targets = [key for key in ("TARGET_PROFILE", "TARGET_MODE", "STAGES") if out[key] is not None]
    if len(targets) != 1:
        raise InputError(f"LIDAR_DISTILL should set exactly one of TARGET_PROFILE, TARGET_MODE "
                         f"and STAGES, got {targets or 'none'}")
    out.DISTILL = resolve_distill_config(out.DISTILL)
    return out


def stages_for_mode(mode: str, source_beams: int) -> Tuple[Stage, ...]:
    """Algorithm 1 toward a mode: halve the beams until the mode's, its point stride last
    (64 -> ``16*``: 32, then 16*)."""
    final = parse_mode(mode, source_beams)
    chain: List[Stage] = []
    stride = 2
    while stride < final.beam_stride:
        chain.append(Stage(source_beams // stride, stride, 1))
        stride *= 2
    return tuple(chain) + (final,)


def plan_from_config(ld: Mapping) -> Tuple[int, Tuple[Stage, ...]]:
    """(source beams, stages) from TARGET_PROFILE (Eq. 2 + Algorithm 1), TARGET_MODE or STAGES."""
    source_beams = load_profile(ld["SOURCE_PROFILE"]).beams
    if ld["TARGET_PROFILE"] is not None:
        return source_beams, plan_stages(ld["SOURCE_PROFILE"], ld["TARGET_PROFILE"]).stages
    if ld["TARGET_MODE"] is not None:
        return source_beams, stages_for_mode(ld["TARGET_MODE"], source_beams)
    stages = tuple(parse_mode(mode, source_beams) for mode in ld["STAGES"])
    for before, after in zip(stages, stages[1:]):
        if after.beams > before.beams:
            raise InputError(f"LIDAR_DISTILL.STAGES={list(ld['STAGES'])}: stage {after.name} "
                             f"has more beams than the stage {before.name} before it")
    return source_beams, stages


def stage_epochs(ld: Mapping, num_stages: int, default: int) -> List[int]:
    """Epochs of the teacher and of each stage (STAGE_EPOCHS, else OPTIMIZATION.NUM_EPOCHS)."""
    value = ld["STAGE_EPOCHS"] if ld["STAGE_EPOCHS"] is not None else default
    if isinstance(value, int):
        return [value] * (num_stages + 1)
    if len(value) != num_stages + 1:
        raise InputError(f"LIDAR_DISTILL.STAGE_EPOCHS={list(value)} should list {num_stages + 1} "
                         f"epoch counts: the teacher's, then one per stage")
    return list(value)


def stage_dir_name(index: int, stage: Optional[Stage]) -> str:
    name = "source" if stage is None else stage.name.replace("*", "s")
    return f"stage_{index}_{name}"


def picked_checkpoint(stage_dir: Path, epochs: int, stage_ckpt: Optional[int]) -> Path:
    """The checkpoint a stage hands on: its last epoch, or epoch ``stage_ckpt``."""
    epoch = epochs if stage_ckpt is None else stage_ckpt
    if not 1 <= epoch <= epochs:
        raise InputError(f"--stage_ckpt={stage_ckpt} should lie in [1, {epochs}] (the stage's "
                         "epochs)")
    return stage_dir / "ckpt" / checkpoint_name(epoch)


@dataclass(frozen=True)
class RunOptions:
    """What every stage's training and evaluation share."""

    context: DistContext
    batch_size: Optional[int] = None  # total over processes; None: BATCH_SIZE_PER_GPU each
    workers: int = 2
    seed: int = 666
    stage_ckpt: Optional[int] = None
    max_ckpt_save_num: int = 30
    progress: bool = True
    ckpt_save_interval_minutes: float = DEFAULT_CKPT_SAVE_INTERVAL_MINUTES


def _per_process_batch(cfg: Mapping, options: RunOptions) -> int:
    world = options.context.world_size
    total = options.batch_size if options.batch_size is not None else \
        cfg["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"] * world
    if total < world or total % world:
        raise InputError(f"batch_size={total} should be a positive multiple of the {world} "
                         "processes")
    return total // world


def _model(cfg: Mapping, dataset: Any, ckpt: Optional[Path], device: torch.device
           ) -> torch.nn.Module:
    model = build_detector(cfg["MODEL"], len(cfg["CLASS_NAMES"]), dataset).to(device)
    if ckpt is not None:
        load_weights(model, ckpt)
    return model


def train_student(cfg: Mapping, ld: Mapping, stage_dir: Path, stage: Stage,
                  teacher_stage: Optional[Stage], teacher_ckpt: Optional[Path],
                  init_ckpt: Optional[Path], epochs: int, options: RunOptions) -> Trainer:
    """One stage: the paired middle-domain loader, the student (from ``init_ckpt``), and the
    MimicHook with the frozen teacher (USE_MIMIC); resumes from ``stage_dir/ckpt``."""
    context = options.context
    if context.is_main:
        claim_run_dir(stage_dir, cfg, {
            "batch_size": options.batch_size, "epochs": epochs, "seed": options.seed,
            "stage": stage.name, "teacher_stage": None if teacher_stage is None else
            teacher_stage.name, "teacher_ckpt": None if teacher_ckpt is None else str(teacher_ckpt),
            "init_ckpt": None if init_ckpt is None else str(init_ckpt)}, LD_SECTIONS)
    seed_everything(options.seed + context.rank)
    base, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"],
                                       _per_process_batch(cfg, options), training=True,
                                       workers=options.workers, dist=context.distributed,
                                       seed=options.seed)
    paired = MiddleDomainDataset(base, stage, teacher_stage=teacher_stage,
                                 beam_labels=ld["BEAM_LABELS"], offline_dirs=ld["OFFLINE_DIRS"],
                                 with_teacher=ld["USE_MIMIC"], seed=options.seed)
    loader = paired_loader(loader, paired)
    model = _model(cfg, base, init_ckpt, context.device)
    hooks = []
    if ld["USE_MIMIC"]:
        hooks.append(MimicHook(_model(cfg, base, teacher_ckpt, context.device), ld["DISTILL"],
                               point_cloud_range=list(base.point_cloud_range),
                               voxel_size=list(base.voxel_size)))
    optim_cfg = cfg["OPTIMIZATION"]
    optimizer = build_optimizer(model, optim_cfg)
    scheduler = build_scheduler(optimizer, len(loader), epochs, optim_cfg)
    LOGGER.info("stage %s: %d frames, %d iterations per epoch, %d epochs, teacher %s, init %s",
                stage.name, len(paired), len(loader), epochs, teacher_ckpt, init_ckpt)
    trainer = Trainer(model, optimizer, scheduler, loader, epochs, ckpt_dir=stage_dir / "ckpt",
                      tensorboard_dir=stage_dir / "tensorboard", hooks=hooks,
                      **loop_options(optim_cfg),
                      max_ckpt_save_num=options.max_ckpt_save_num, context=context,
                      progress=options.progress,
                      ckpt_save_interval_minutes=options.ckpt_save_interval_minutes)
    trainer.train()
    return trainer


def evaluate_stage(cfg: Mapping, ld: Mapping, ckpt: Path, final_stage: Stage, out_dir: Path,
                   options: RunOptions) -> Dict[str, Any]:
    """KITTI AP of ``ckpt`` on the target: TARGET_DATA_PATH's test split, else the source's test
    split downsampled to ``final_stage``."""
    batch = cfg["OPTIMIZATION"].get("BATCH_SIZE_PER_GPU", 1)
    dataset, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"], batch,
                                          training=False, workers=options.workers,
                                          root_path=ld["TARGET_DATA_PATH"])
    if ld["TARGET_DATA_PATH"] is None:
        dataset = MiddleDomainDataset(dataset, final_stage, beam_labels=ld["BEAM_LABELS"],
                                      offline_dirs=ld["OFFLINE_DIRS"], with_teacher=False,
                                      seed=options.seed)
        loader = paired_loader(loader, dataset)
    model = _model(cfg, dataset, ckpt, options.context.device)
    return evaluate(model, loader, dataset, cfg["CLASS_NAMES"], out_dir, options.context.device,
                    options.progress)


def _stage_eval(cfg: Mapping, ld: Mapping, index: int, stage: Optional[Stage], ckpt: Path,
                stage_dir: Path, final_stage: Stage, options: RunOptions) -> Dict[str, Any]:
    """The stage's eval JSON, computed unless already there for the same checkpoint."""
    path = stage_dir / "stage_eval.json"
    target = ld["TARGET_DATA_PATH"] or f"pseudo {final_stage.name} of the source test split"
    if path.is_file():
        previous = json.loads(path.read_text())
        if previous.get("checkpoint") == str(ckpt) and previous.get("eval_on") == target:
            return previous
    results = evaluate_stage(cfg, ld, ckpt, final_stage, stage_dir / "eval" / ckpt.stem, options)
    record = {"index": index, "stage": "source" if stage is None else stage.name,
              "beams": None if stage is None else stage.beams,
              "point_stride": None if stage is None else stage.point_stride,
              "checkpoint": str(ckpt), "eval_on": target, "results": results}
    atomic_write_text(path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record


def summary_table(records: Sequence[Mapping[str, Any]], class_names: Sequence[str]) -> str:
    """One row per stage: its scan and the moderate R40 BEV / 3-D AP of each class."""
    heads = [f"{name} {metric.upper()} {kind} {level[:3]}" for name in class_names
             for metric, kind, level in SUMMARY_METRICS]
    rows = [["stage", "scan", "checkpoint"] + heads]
    for rec in records:
        row = [str(rec["index"]), rec["stage"], Path(rec["checkpoint"]).name]
        for name in class_names:
            for metric, kind, level in SUMMARY_METRICS:
                row.append(f"{rec['results'][name][metric][kind][level]:.2f}")
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class ProgressiveResult:
    final_checkpoint: Path  # the last student's picked checkpoint
    records: List[Dict[str, Any]]  # per-stage eval records (rank 0; empty on other ranks)


def run_progressive(cfg: Mapping, run_dir: Path, options: RunOptions) -> ProgressiveResult:
    """Algorithm 1 end to end; the per-stage records also go to summary.json."""
    ld = resolve_ld_config(cfg.get("LIDAR_DISTILL"))
    source_beams, stages = plan_from_config(ld)
    epochs = stage_epochs(ld, len(stages), cfg["OPTIMIZATION"]["NUM_EPOCHS"])
    if options.stage_ckpt is not None and options.stage_ckpt > min(epochs):
        raise InputError(f"--stage_ckpt={options.stage_ckpt} should be <= every stage's epochs "
                         f"{epochs}")
    teacher_stage = None if ld["TEACHER_MODE"] is None else \
        parse_mode(ld["TEACHER_MODE"], source_beams)
    if teacher_stage is not None and ld["TEACHER_CKPT"] is None:
        raise InputError("LIDAR_DISTILL.TEACHER_MODE describes TEACHER_CKPT's scans; give "
                         "TEACHER_CKPT too (the pipeline trains its own teacher on the full scan)")
    plan = {"source_profile": ld["SOURCE_PROFILE"], "source_beams": source_beams,
            "stages": [st.name for st in stages], "epochs": epochs,
            "teacher_ckpt": ld["TEACHER_CKPT"], "teacher_mode": ld["TEACHER_MODE"],
            "stage_ckpt": options.stage_ckpt, "batch_size": options.batch_size,
            "seed": options.seed}
    if options.context.is_main:  # a rerun must continue the same plan and config
        claim_run_dir(run_dir, cfg, plan, LD_SECTIONS, record_name=PLAN_NAME)
    LOGGER.info("LiDAR Distillation: %d-beam source -> %s", source_beams,
                " -> ".join(st.name for st in stages))
    final = stages[-1]
    teacher_dir = run_dir / stage_dir_name(0, None)
    if ld["TEACHER_CKPT"] is not None:
        ckpt = Path(ld["TEACHER_CKPT"])
    else:
        ckpt = picked_checkpoint(teacher_dir, epochs[0], options.stage_ckpt)
        if ckpt.is_file():
            LOGGER.info("stage 0 (teacher on the source) done: %s", ckpt)
        else:
            train_detector(cfg, teacher_dir, options.context, batch_size=options.batch_size,
                           epochs=epochs[0], workers=options.workers, seed=options.seed,
                           max_ckpt_save_num=options.max_ckpt_save_num,
                           progress=options.progress,
                           ckpt_save_interval_minutes=options.ckpt_save_interval_minutes)
            _require(ckpt)
    records = []
    if options.context.is_main:
        records.append(_stage_eval(cfg, ld, 0, None, ckpt, teacher_dir, final, options))
    previous, previous_stage = ckpt, teacher_stage
    for index, stage in enumerate(stages, start=1):
        stage_dir = run_dir / stage_dir_name(index, stage)
        ckpt = picked_checkpoint(stage_dir, epochs[index], options.stage_ckpt)
        if ckpt.is_file():
            LOGGER.info("stage %d (%s) done: %s", index, stage.name, ckpt)
        else:
            train_student(cfg, ld, stage_dir, stage, previous_stage, previous,
                          previous if ld["INIT_STUDENT_FROM_TEACHER"] else None, epochs[index], options)
            _require(ckpt)
        if options.context.is_main:
            records.append(_stage_eval(cfg, ld, index, stage, ckpt, stage_dir, final, options))
        previous, previous_stage = ckpt, stage
    if options.context.is_main:
        table = summary_table(records, cfg["CLASS_NAMES"])
        atomic_write_text(run_dir / "summary.json", json.dumps(
            {"plan": plan, "stages": records}, indent=2, sort_keys=True) + "\n")
        atomic_write_text(run_dir / "summary.txt", table)
        print(table, end="")
    return ProgressiveResult(previous, records)


def _require(ckpt: Path) -> None:
    if not ckpt.is_file():
        raise InputError(f"{ckpt}: the stage finished without this checkpoint (pruned by "
                         "--max_ckpt_save_num?); keep more checkpoints or pick another epoch")
