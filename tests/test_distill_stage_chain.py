"""Algorithm 1's stage chain (distill/stage_chain.py) with stand-in trainings: which stage
trains, who teaches and initialises whom, what a finished stage skips, the plan record."""
from __future__ import annotations

from pathlib import Path
from typing import List

import pytest

from st3d_plugin.beams.plan import parse_mode
from st3d_plugin.distill.stage_chain import (PLAN_NAME, PlanRecord, StageJob, picked_checkpoint,
                                             run_stage_chain)
from st3d_plugin.errors import InputError

STAGES = (parse_mode("32", 64), parse_mode("16*", 64))
CFG = {"MODEL": {"NAME": "toy"}, "LIDAR_DISTILL": {"STAGES": ["32", "16*"]}, "OTHER": 1}


def chain(run_dir: Path, trained: List[StageJob], after: list, **keys):
    def train(job: StageJob) -> None:
        trained.append(job)
        job.checkpoint.parent.mkdir(parents=True)
        job.checkpoint.write_text(job.name)

    keys.setdefault("record", PlanRecord(CFG, {"stages": ["32", "16*"]}, ("MODEL",
                                                                          "LIDAR_DISTILL")))
    return run_stage_chain(run_dir, STAGES, [2, 1, 1], is_main=True, train_teacher=train,
                           train_student=train,
                           after_stage=lambda job, fresh: after.append((job.index, fresh)),
                           **keys)


def test_teacher_then_students_each_taught_and_started_by_the_one_before(tmp_path):
    trained, after = [], []
    jobs = chain(tmp_path, trained, after)
    assert [j.stage_dir.name for j in jobs] == ["stage_0_source", "stage_1_32", "stage_2_16s"]
    assert trained == jobs and after == [(0, True), (1, True), (2, True)]
    d0, d1, d2 = jobs
    assert d0.checkpoint == tmp_path / "stage_0_source" / "ckpt" / "checkpoint_epoch_2.pth"
    assert (d1.teacher_ckpt, d1.init_ckpt, d1.teacher_stage) == (d0.checkpoint, d0.checkpoint,
                                                                 None)
    assert (d2.teacher_ckpt, d2.init_ckpt, d2.teacher_stage.name) == (d1.checkpoint,
                                                                      d1.checkpoint, "32")
    assert (tmp_path / PLAN_NAME).is_file() and (tmp_path / "config.yaml").is_file()

    # a rerun trains nothing; one with another plan, or another read section, is refused
    trained, after = [], []
    assert chain(tmp_path, trained, after) == jobs and trained == []
    assert after == [(0, False), (1, False), (2, False)]
    with pytest.raises(InputError, match=r"options.stages"):
        chain(tmp_path, [], [], record=PlanRecord(CFG, {"stages": ["16*"]},
                                                  ("MODEL", "LIDAR_DISTILL")))
    with pytest.raises(InputError, match=r"config.MODEL.NAME: \"toy\" -> \"other\""):
        chain(tmp_path, [], [], record=PlanRecord({**CFG, "MODEL": {"NAME": "other"}},
                                                  {"stages": ["32", "16*"]},
                                                  ("MODEL", "LIDAR_DISTILL")))
    chain(tmp_path, [], [], record=PlanRecord({**CFG, "OTHER": 2}, {"stages": ["32", "16*"]},
                                              ("MODEL", "LIDAR_DISTILL")))  # not read: same


def test_given_teacher_its_scans_no_init_and_the_picked_epoch(tmp_path):
    teacher = tmp_path / "given.pth"
    trained, after = [], []
    with pytest.raises(InputError, match="give its checkpoint too"):
        chain(tmp_path / "a", trained, after, teacher_stage=STAGES[0])
    jobs = chain(tmp_path / "b", trained, after, teacher_ckpt=teacher,
                 teacher_stage=parse_mode("32", 64), init_from_teacher=False, stage_ckpt=1)
    assert jobs[0].given and jobs[0].checkpoint == teacher and after[0] == (0, False)
    assert [j.index for j in trained] == [1, 2]
    assert jobs[1].teacher_ckpt == teacher and jobs[1].teacher_stage.name == "32"
    assert all(j.init_ckpt is None for j in jobs)
    assert jobs[2].checkpoint.name == "checkpoint_epoch_1.pth"
    with pytest.raises(InputError, match=r"--stage_ckpt=2 should be <= every stage's epochs"):
        chain(tmp_path / "c", [], [], stage_ckpt=2)


def test_a_stage_that_ends_without_its_checkpoint_is_an_error(tmp_path):
    with pytest.raises(InputError, match="finished without this checkpoint"):
        run_stage_chain(tmp_path, STAGES, [1, 1, 1], record=PlanRecord(CFG, {}, ("MODEL",)),
                        is_main=True, train_teacher=lambda job: None,
                        train_student=lambda job: None, after_stage=lambda job, fresh: None)
    with pytest.raises(InputError, match="should list 3 counts"):
        run_stage_chain(tmp_path, STAGES, [1, 1], record=PlanRecord(CFG, {}, ()), is_main=True,
                        train_teacher=print, train_student=print,
                        after_stage=lambda job, fresh: None)
    assert picked_checkpoint(tmp_path, 3, None).name == "checkpoint_epoch_3.pth"
