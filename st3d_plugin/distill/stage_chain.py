"""Algorithm 1's chain of stages, once for every runner: teacher D0 on the source, then one
student per stage, each taught by the checkpoint the stage before it handed on.

The chain owns what both runners (:func:`st3d_plugin.distill.progressive.run_progressive` on our
data, :func:`st3d_plugin.integrations.pcdet_stages.run_pcdet_stages` inside ST3D) share: the
plan record (``plan.json`` and ``config.yaml`` in the run's folder, written once by rank 0; a
rerun with another plan or config is refused, the differing keys named), the folders
(``stage_<j>_<name>/``, ``*`` written as ``s``), which checkpoint a stage hands on (its last
epoch, or epoch ``stage_ckpt`` of every stage), which stage is finished (its checkpoint exists:
not trained again), and the teacher / initialisation wiring. Training a stage is the runner's
callback, which gets a :class:`StageJob`; so is what happens after each stage (evaluation,
a summary).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, List, Mapping, NamedTuple, Optional, Sequence

from st3d_plugin.beams.plan import Stage
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.errors import InputError

LOGGER = logging.getLogger(__name__)
PLAN_NAME = "plan.json"  # the stages, options and config digest a run was started with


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


class PlanRecord(NamedTuple):
    """What ``plan.json`` records: the config (its ``reads`` sections are digested) and the
    options outside it (stages, epochs, teacher, batch size, seed, ...)."""

    cfg: Mapping[str, Any]
    options: Mapping[str, Any]
    reads: Sequence[str]


@dataclass(frozen=True)
class StageJob:
    """One link of the chain, as the callbacks get it."""

    index: int  # 0: the teacher D0 on the full source scan
    stage: Optional[Stage]  # the scans it trains on; None for D0
    stage_dir: Path
    epochs: int
    checkpoint: Path  # the checkpoint it hands on (for D0 a given TEACHER_CKPT, if any)
    teacher_stage: Optional[Stage] = None  # the scans its teacher was trained on (None: full)
    teacher_ckpt: Optional[Path] = None  # its frozen teacher; None for D0
    init_ckpt: Optional[Path] = None  # its starting weights; None: the model's own
    given: bool = False  # D0 given (TEACHER_CKPT / --pretrained_model): nothing to train

    @property
    def name(self) -> str:
        return "source" if self.stage is None else self.stage.name


StageFn = Callable[[StageJob], Any]


def run_stage_chain(run_dir: Path, stages: Sequence[Stage], epochs: Sequence[int], *,
                    record: PlanRecord, is_main: bool, train_teacher: StageFn,
                    train_student: StageFn, after_stage: Callable[[StageJob, bool], Any],
                    teacher_ckpt: Optional[Path] = None, teacher_stage: Optional[Stage] = None,
                    stage_ckpt: Optional[int] = None, init_from_teacher: bool = True
                    ) -> List[StageJob]:
    """Claim the plan record, then run D0 (unless ``teacher_ckpt`` gives it, trained on the
    scans of ``teacher_stage``) and every stage in order: a stage whose checkpoint exists is
    kept, any other is trained by ``train_teacher`` / ``train_student`` (which resume an
    interrupted one) and must then hold its checkpoint. ``after_stage(job, trained)`` follows
    every stage, D0 included, given or not. Returns the jobs, D0 first; the last one's
    ``checkpoint`` is the final student."""
    if len(epochs) != len(stages) + 1:
        raise InputError(f"epochs={list(epochs)} should list {len(stages) + 1} counts: the "
                         "teacher's, then one per stage")
    if stage_ckpt is not None and stage_ckpt > min(epochs):
        raise InputError(f"--stage_ckpt={stage_ckpt} should be <= every stage's epochs "
                         f"{list(epochs)}")
    if teacher_stage is not None and teacher_ckpt is None:
        raise InputError(f"teacher stage {teacher_stage.name} describes a given teacher's scans; "
                         "give its checkpoint too (D0 trained here sees the full scan)")
    if is_main:  # a rerun must continue the same plan and config
        claim_run_dir(run_dir, record.cfg, record.options, record.reads, record_name=PLAN_NAME)
    teacher_dir = run_dir / stage_dir_name(0, None)
    if teacher_ckpt is not None:
        job = StageJob(0, None, teacher_dir, epochs[0], Path(teacher_ckpt), given=True)
    else:
        job = StageJob(0, None, teacher_dir, epochs[0],
                       picked_checkpoint(teacher_dir, epochs[0], stage_ckpt))
    jobs = [job]
    after_stage(job, not job.given and _run(job, train_teacher))
    for index, stage in enumerate(stages, start=1):
        previous = jobs[-1]
        stage_dir = run_dir / stage_dir_name(index, stage)
        job = StageJob(index, stage, stage_dir, epochs[index],
                       picked_checkpoint(stage_dir, epochs[index], stage_ckpt),
                       teacher_stage=teacher_stage if index == 1 else previous.stage,
                       teacher_ckpt=previous.checkpoint,
                       init_ckpt=previous.checkpoint if init_from_teacher else None)
        jobs.append(job)
        after_stage(job, _run(job, train_student))
    return jobs


def _run(job: StageJob, train: StageFn) -> bool:
    """Train ``job`` unless its checkpoint exists; whether it trained."""
    if job.checkpoint.is_file():
        LOGGER.info("stage %d (%s) done: %s", job.index, job.name, job.checkpoint)
        return False
    train(job)
    if not job.checkpoint.is_file():
        raise InputError(f"{job.checkpoint}: the stage finished without this checkpoint "
                         "(pruned by --max_ckpt_save_num?); keep more checkpoints or pick "
                         "another epoch")
    return True
