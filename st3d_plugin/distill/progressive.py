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
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from easydict import EasyDict

from st3d_plugin.beams.label_source import BEAM_LABELS_KEY
from st3d_plugin.beams.plan import Stage, parse_mode, plan_stages
from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.checks import is_bool, is_int, is_list, is_name, is_number, is_optional_name
from st3d_plugin.config import KeyTable, resolve_keys
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.data.paired import MiddleDomainDataset, paired_loader
from st3d_plugin.distill.mimic import MimicHook, resolve_distill_config
from st3d_plugin.distill.stage_chain import PlanRecord, StageJob, run_stage_chain
from st3d_plugin.engine.distributed import seed_everything
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.factory import build_trainer
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.pipeline import (TRAINING_SECTIONS, load_weights,
                                         resolve_batch_and_epochs, train_detector)
from st3d_plugin.engine.results_log import log_result
from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.models.build import build_detector

LOGGER = logging.getLogger(__name__)
LD_SECTIONS = TRAINING_SECTIONS + ("LIDAR_DISTILL",)  # what the stages read
SUMMARY_METRICS = (("bev", "R40", "moderate"), ("3d", "R40", "moderate"))


# key: (default, check, what the check wants); the one place the LIDAR_DISTILL keys are declared
LD_KEYS: KeyTable = {
    "SOURCE_PROFILE": (None, is_name, "a sensor profile name"),
    "TARGET_PROFILE": (None, is_optional_name, "a sensor profile name or null"),
    "TARGET_MODE": (None, is_optional_name, "a mode such as 16* or null"),
    "STAGES": (None, lambda v: v is None or (is_list(v) and len(v) > 0
                                             and all(isinstance(m, str) for m in v)),
               "a non-empty list of modes (e.g. ['32', '16*']) or null"),
    "STAGE_EPOCHS": (None, lambda v: v is None or is_int(v, 1) or (
        is_list(v) and len(v) > 0 and all(is_int(e, 1) for e in v)),
                     "an int >= 1, a list of them (teacher first, then each stage) or null "
                     "(OPTIMIZATION.NUM_EPOCHS)"),
    "TEACHER_CKPT": (None, is_optional_name, "a checkpoint path or null"),
    "TEACHER_MODE": (None, is_optional_name, "the mode of the scans TEACHER_CKPT was trained "
                                             "on, or null (the full source scan)"),
    "INIT_STUDENT_FROM_TEACHER": (True, is_bool, "a bool"),
    "USE_MIMIC": (True, is_bool, "a bool"),
    "BEAM_LABELS": BEAM_LABELS_KEY,  # st3d_plugin.beams.label_source: one grammar
    "OFFLINE_DIRS": (None, lambda v: v is None or (isinstance(v, Mapping) and all(
        isinstance(p, str) for p in v.values())), "a mapping of mode -> folder, or null"),
    "TARGET_DATA_PATH": (None, is_optional_name, "a KITTI-layout root or null"),
    "TARGET_SHIFT_COOR": (None, lambda v: v is None or (is_list(v) and len(v) == 3 and all(
        is_number(c) for c in v)), "[dx, dy, dz] in metres, TARGET_DATA_PATH's SHIFT_COOR "
                                   "(as DATA_CONFIG_TAR's), or null"),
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
    if out.TARGET_SHIFT_COOR is not None and out.TARGET_DATA_PATH is None:
        raise InputError("LIDAR_DISTILL.TARGET_SHIFT_COOR shifts TARGET_DATA_PATH's frames, but "
                         "TARGET_DATA_PATH is null")
    out.DISTILL = resolve_distill_config(out.DISTILL)
    return out


def check_target_frame(cfg: Mapping, ld: Mapping) -> None:
    """LD's stage evaluation (TARGET_DATA_PATH, TARGET_SHIFT_COOR) and the self-training that
    follows it in the same config (DATA_CONFIG_TAR: DATA_PATH, SHIFT_COOR) must see one target
    in one frame: the same data shifted two ways would score the student in one frame and
    self-train it in another. An InputError naming both keys when they differ."""
    target = cfg.get("DATA_CONFIG_TAR")
    if not isinstance(target, Mapping) or ld["TARGET_DATA_PATH"] is None \
            or target.get("DATA_PATH") is None:
        return
    if Path(str(target["DATA_PATH"])).resolve() != Path(str(ld["TARGET_DATA_PATH"])).resolve():
        return  # another data set: its frame is its own

    def shift(value: Any) -> List[float]:
        return [0.0, 0.0, 0.0] if value is None else [float(v) for v in value]

    ours, theirs = shift(ld["TARGET_SHIFT_COOR"]), shift(target.get("SHIFT_COOR"))
    if ours != theirs:
        raise InputError(f"LIDAR_DISTILL.TARGET_SHIFT_COOR={ours} and DATA_CONFIG_TAR.SHIFT_COOR="
                         f"{theirs} shift the same target ({target['DATA_PATH']}) differently: "
                         "set both to the same [dx, dy, dz]")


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


@dataclass(frozen=True)
class RunOptions(TrainOptions):
    """The options every stage's training and evaluation share (a :class:`TrainOptions`), and
    the one of the LD run: ``stage_ckpt``, the epoch each stage hands on (None: its last)."""

    stage_ckpt: Optional[int] = None

    @classmethod
    def of(cls, options: TrainOptions, stage_ckpt: Optional[int] = None) -> "RunOptions":
        """``options`` with the LD run's ``stage_ckpt``."""
        return cls(**{f.name: getattr(options, f.name) for f in fields(TrainOptions)},
                   stage_ckpt=stage_ckpt)


def _model(cfg: Mapping, dataset: Any, ckpt: Optional[Path], device: torch.device
           ) -> torch.nn.Module:
    model = build_detector(cfg["MODEL"], len(cfg["CLASS_NAMES"]), dataset).to(device)
    if ckpt is not None:
        load_weights(model, ckpt)
    return model


def train_student(cfg: Mapping, ld: Mapping, stage_dir: Path, stage: Stage,
                  teacher_stage: Optional[Stage], teacher_ckpt: Optional[Path],
                  init_ckpt: Optional[Path], epochs: int, options: TrainOptions) -> Trainer:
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
    per_process, _ = resolve_batch_and_epochs(cfg["OPTIMIZATION"], context, options.batch_size,
                                              epochs)
    base, loader, _ = build_dataloader(cfg["DATA_CONFIG"], cfg["CLASS_NAMES"], per_process,
                                       training=True, workers=options.workers,
                                       dist=context.distributed, seed=options.seed)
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
    trainer = build_trainer(model, loader, cfg["OPTIMIZATION"], epochs, stage_dir, options,
                            hooks=hooks)
    LOGGER.info("stage %s: %d frames, %d iterations per epoch, %d epochs, teacher %s, init %s",
                stage.name, len(paired), len(loader), epochs, teacher_ckpt, init_ckpt)
    trainer.train()
    return trainer


def evaluate_stage(cfg: Mapping, ld: Mapping, ckpt: Path, final_stage: Stage, out_dir: Path,
                   options: TrainOptions) -> Dict[str, Any]:
    """KITTI AP of ``ckpt`` on the target: TARGET_DATA_PATH's test split (shifted by
    TARGET_SHIFT_COOR), else the source's test split downsampled to ``final_stage``."""
    batch = cfg["OPTIMIZATION"].get("BATCH_SIZE_PER_GPU", 1)
    data_cfg = dict(cfg["DATA_CONFIG"])
    if ld["TARGET_SHIFT_COOR"] is not None:
        data_cfg["SHIFT_COOR"] = list(ld["TARGET_SHIFT_COOR"])
    dataset, loader, _ = build_dataloader(data_cfg, cfg["CLASS_NAMES"], batch,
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


def _stage_eval(cfg: Mapping, ld: Mapping, job: StageJob, final_stage: Stage,
                options: TrainOptions) -> Dict[str, Any]:
    """The stage's eval JSON, computed unless already there for the same checkpoint."""
    index, stage, ckpt, stage_dir = job.index, job.stage, job.checkpoint, job.stage_dir
    path = stage_dir / "stage_eval.json"
    target = ld["TARGET_DATA_PATH"] or f"pseudo {final_stage.name} of the source test split"
    if ld["TARGET_SHIFT_COOR"] is not None:  # another frame: not the same evaluation
        target += f" shifted by {list(ld['TARGET_SHIFT_COOR'])}"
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
    """Algorithm 1 end to end (:func:`~st3d_plugin.distill.stage_chain.run_stage_chain`), each
    stage evaluated; the per-stage records also go to summary.json, the table to summary.txt and
    to the results log."""
    ld = resolve_ld_config(cfg.get("LIDAR_DISTILL"))
    check_target_frame(cfg, ld)
    source_beams, stages = plan_from_config(ld)
    epochs = stage_epochs(ld, len(stages), cfg["OPTIMIZATION"]["NUM_EPOCHS"])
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
    LOGGER.info("LiDAR Distillation: %d-beam source -> %s", source_beams,
                " -> ".join(st.name for st in stages))
    is_main = options.context.is_main
    records: List[Dict[str, Any]] = []

    def evaluated(job: StageJob, trained: bool) -> None:
        if is_main:
            records.append(_stage_eval(cfg, ld, job, stages[-1], options))

    jobs = run_stage_chain(
        run_dir, stages, epochs, record=PlanRecord(cfg, plan, LD_SECTIONS), is_main=is_main,
        train_teacher=lambda job: train_detector(cfg, job.stage_dir, options, epochs=job.epochs),
        train_student=lambda job: train_student(cfg, ld, job.stage_dir, job.stage,
                                                job.teacher_stage, job.teacher_ckpt,
                                                job.init_ckpt, job.epochs, options),
        after_stage=evaluated, teacher_ckpt=ld["TEACHER_CKPT"], teacher_stage=teacher_stage,
        stage_ckpt=options.stage_ckpt, init_from_teacher=ld["INIT_STUDENT_FROM_TEACHER"])
    if is_main:
        table = summary_table(records, cfg["CLASS_NAMES"])
        atomic_write_text(run_dir / "summary.json", json.dumps(
            {"plan": plan, "stages": records}, indent=2, sort_keys=True) + "\n")
        atomic_write_text(run_dir / "summary.txt", table)
        log_result(table.rstrip("\n"))
    return ProgressiveResult(jobs[-1].checkpoint, records)
