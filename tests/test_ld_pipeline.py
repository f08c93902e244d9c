"""The progressive LiDAR Distillation pipeline (Algorithm 1) on a tiny synthetic KITTI layout:
the plan drives the stages, a killed run resumes, a student is a plain detector."""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest
import torch

from data_layout import make_layout
from ld_toys import tiny_overrides, write_config
from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.data.collate import collate_batch
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.distill import progressive
from st3d_plugin.distill.mimic import MimicHook
from st3d_plugin.distill.progressive import plan_from_config, resolve_ld_config, stage_epochs
from st3d_plugin.distill.stage_chain import picked_checkpoint
from st3d_plugin.engine import factory
from st3d_plugin.engine.checkpoint import list_checkpoints, load_model_state
from st3d_plugin.errors import InputError
from st3d_plugin.models.build import build_detector

RUN = Path("output") / "ld_tiny" / "tiny"


def ld_block(**keys):
    return {"SOURCE_PROFILE": "kitti_hdl64e", **keys}


def test_stage_plan_from_profiles_modes_and_lists():
    _, stages = plan_from_config(resolve_ld_config(ld_block(
        SOURCE_PROFILE="waymo_top", TARGET_PROFILE="nuscenes_hdl32e")))
    assert [(s.name, s.beam_stride, s.point_stride) for s in stages] == [("32", 2, 1),
                                                                         ("16*", 4, 2)]
    beams, stages = plan_from_config(resolve_ld_config(ld_block(TARGET_MODE="16*")))
    assert beams == 64 and [s.name for s in stages] == ["32", "16*"]
    _, stages = plan_from_config(resolve_ld_config(ld_block(TARGET_MODE="8")))
    assert [s.name for s in stages] == ["32", "16", "8"]
    _, stages = plan_from_config(resolve_ld_config(ld_block(STAGES=["16*"])))
    assert [s.name for s in stages] == ["16*"]
    with pytest.raises(InputError, match="stage 32 has more beams than the stage 16"):
        plan_from_config(resolve_ld_config(ld_block(STAGES=["16", "32"])))
    with pytest.raises(InputError, match="exactly one of TARGET_PROFILE, TARGET_MODE and STAGES"):
        resolve_ld_config(ld_block(TARGET_MODE="16*", TARGET_PROFILE="vlp16"))
    with pytest.raises(InputError, match=r"unknown keys \['STAGE_EPOCH'\]; known: \["):
        resolve_ld_config(ld_block(TARGET_MODE="16*", STAGE_EPOCH=3))
    with pytest.raises(InputError, match="DISTILL.MIMIC_REGION='box' should be one of"):
        resolve_ld_config(ld_block(TARGET_MODE="16*", DISTILL={"MIMIC_REGION": "box"}))
    with pytest.raises(InputError, match="TARGET_SHIFT_COOR shifts TARGET_DATA_PATH's frames"):
        resolve_ld_config(ld_block(TARGET_MODE="16*", TARGET_SHIFT_COOR=[0, 0, 1]))
    with pytest.raises(InputError, match=r"TARGET_SHIFT_COOR=\[0, 1\] should be \[dx, dy"):
        resolve_ld_config(ld_block(TARGET_MODE="16*", TARGET_SHIFT_COOR=[0, 1]))
    ld = resolve_ld_config(ld_block(TARGET_MODE="16*", STAGE_EPOCHS=[4, 2]))
    with pytest.raises(InputError, match="should list 3 epoch counts"):
        stage_epochs(ld, 2, 10)
    assert stage_epochs(resolve_ld_config(ld_block(TARGET_MODE="16*")), 2, 7) == [7, 7, 7]


def test_picked_checkpoint_is_the_last_epoch_or_the_chosen_one(tmp_path):
    assert picked_checkpoint(tmp_path, 3, None).name == "checkpoint_epoch_3.pth"
    assert picked_checkpoint(tmp_path, 3, 2).name == "checkpoint_epoch_2.pth"
    with pytest.raises(InputError, match=r"--stage_ckpt=4 should lie in \[1, 3\]"):
        picked_checkpoint(tmp_path, 3, 4)


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    """Waymo -> nuScenes-like plan (64 -> 32 -> 16*), killed in stage 2's second epoch, rerun."""
    root = tmp_path_factory.mktemp("ld_run")
    source = make_layout(root / "source", num_frames=4, seed=0)
    target = make_layout(root / "target", num_frames=4, seed=1)
    cfg_file = write_config(root / "ld_tiny.yaml", tiny_overrides(
        source, SOURCE_PROFILE="waymo_top", TARGET_MODE=None, TARGET_PROFILE="nuscenes_hdl32e",
        STAGE_EPOCHS=[1, 1, 2], TARGET_DATA_PATH=str(target)))
    argv = ["train", "--cfg_file", str(cfg_file), "--pretrain", "lidar_distill", "--workers",
            "0", "--extra_tag", "tiny"]
    info = {"root": root, "cfg_file": cfg_file, "argv": argv}
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        original = MimicHook.after_step

        def killed_in_stage_2_epoch_2(self):
            original(self)
            if self.trainer.ckpt_dir.parent.name == "stage_2_16s" and self.trainer.epoch == 1:
                raise KeyboardInterrupt

        patch.setattr(MimicHook, "after_step", killed_in_stage_2_epoch_2)
        info["first_rc"] = main(argv)
        patch.setattr(MimicHook, "after_step", original)
        run = root / RUN
        info["after_kill"] = {p.relative_to(run).as_posix(): p.stat().st_mtime_ns
                              for p in run.rglob("*") if p.suffix in (".pth", ".json")}

        def no_teacher_training(*args, **kwargs):
            raise AssertionError("stage 0 is finished and must not be trained again")

        students, resumed = [], []

        class SpyTrainer(factory.Trainer):
            def train(self):
                super().train()
                resumed.append(self.resumed_from_epoch)

        real_student = progressive.train_student

        def spy_student(cfg, ld, stage_dir, stage, teacher_stage, teacher_ckpt, init_ckpt,
                        epochs, options):
            students.append((stage.name, teacher_stage.name, teacher_ckpt, init_ckpt))
            return real_student(cfg, ld, stage_dir, stage, teacher_stage, teacher_ckpt,
                                init_ckpt, epochs, options)

        patch.setattr(progressive, "train_detector", no_teacher_training)
        patch.setattr(factory, "Trainer", SpyTrainer)  # every loop is built there
        patch.setattr(progressive, "train_student", spy_student)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            info["second_rc"] = main(argv)
        info["second_out"] = out.getvalue()
        info["students"], info["resumed"] = students, resumed
        info["run"] = run
    return info


def test_killed_run_resumes_the_interrupted_stage_only(resumed_run):
    run = resumed_run["run"]
    assert resumed_run["first_rc"] == 130
    after_kill = resumed_run["after_kill"]
    assert "stage_0_source/ckpt/checkpoint_epoch_1.pth" in after_kill
    assert "stage_1_32/stage_eval.json" in after_kill
    assert "stage_2_16s/ckpt/checkpoint_epoch_1.pth" in after_kill
    assert "stage_2_16s/ckpt/checkpoint_epoch_2.pth" not in after_kill
    assert "summary.json" not in after_kill

    assert resumed_run["second_rc"] == 0
    for name, mtime in after_kill.items():  # finished stages and their evaluations untouched
        if not name.startswith("stage_2") and name != "plan.json":
            assert (run / name).stat().st_mtime_ns == mtime, name
    stage_1 = RUN / "stage_1_32" / "ckpt" / "checkpoint_epoch_1.pth"  # relative to the cwd
    # only stage 2 ran: D_2 from D_1, D_1 its teacher on the 32-beam scans, from epoch 1 on
    assert resumed_run["students"] == [("16*", "32", stage_1, stage_1)]
    assert resumed_run["resumed"] == [1]
    assert [p.name for p in list_checkpoints(run / "stage_2_16s" / "ckpt")] == [
        "checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]

    summary = json.loads((run / "summary.json").read_text())
    assert summary["plan"]["stages"] == ["32", "16*"]
    assert [r["stage"] for r in summary["stages"]] == ["source", "32", "16*"]
    assert [Path(r["checkpoint"]).name for r in summary["stages"]] == [
        "checkpoint_epoch_1.pth", "checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]
    target = str(resumed_run["root"] / "target")
    assert all(r["eval_on"] == target for r in summary["stages"])
    for rec in summary["stages"]:
        stage_dir = resumed_run["root"] / Path(rec["checkpoint"]).parents[1]
        stage_eval = json.loads((stage_dir / "stage_eval.json").read_text())
        assert stage_eval == rec and set(rec["results"]["Car"]["3d"]) == {"R11", "R40"}
    table = (run / "summary.txt").read_text()
    assert table.splitlines()[0].split()[:3] == ["stage", "scan", "checkpoint"]
    assert [line.split()[1] for line in table.splitlines()[2:]] == ["source", "32", "16*"]
    assert "LiDAR Distillation done" in resumed_run["second_out"]
    assert table in resumed_run["second_out"]  # the summary is printed too


def test_saved_student_is_a_plain_detector(resumed_run):
    cfg = load_config(resumed_run["cfg_file"])
    ckpt = resumed_run["run"] / "stage_2_16s" / "ckpt" / "checkpoint_epoch_2.pth"
    dataset = KittiDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False)
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    model.load_state_dict(load_model_state(ckpt), strict=True)
    model.eval()
    with torch.no_grad():
        preds = model.post_process(model(collate_batch([dataset[0], dataset[1]])))
    assert len(preds) == 2 and all(p["pred_boxes"].shape[1] == 7 for p in preds)


def test_rerun_with_another_plan_or_config_is_refused_naming_the_keys(resumed_run, monkeypatch,
                                                                     capsys):
    """plan.json holds the resolved config's digest: neither another stage choice nor another
    distillation setting continues these checkpoints, and the record stays the first run's."""
    monkeypatch.chdir(resumed_run["root"])
    run = resumed_run["run"]
    records = {name: (run / name).read_bytes() for name in ("plan.json", "config.yaml")}
    assert main(resumed_run["argv"] + ["--stage_ckpt", "1"]) == 2
    err = capsys.readouterr().err
    assert "made with another configuration" in err and "options.stage_ckpt: null -> 1" in err
    assert main(resumed_run["argv"] + ["--set", "LIDAR_DISTILL.DISTILL.ROI_PER_IMAGE", "8"]) == 2
    err = capsys.readouterr().err
    assert "config.LIDAR_DISTILL.DISTILL.ROI_PER_IMAGE: 16 -> 8" in err
    assert {name: (run / name).read_bytes() for name in records} == records
    assert json.loads(records["plan.json"])["options"]["stages"] == ["32", "16*"]


def test_given_teacher_with_its_mode_and_pseudo_target(resumed_run, monkeypatch):
    """STAGES ['16*'] from a given 32-beam teacher, evaluated on the pseudo 16* source val."""
    root = resumed_run["root"]
    monkeypatch.chdir(root)
    teacher = root / RUN / "stage_1_32" / "ckpt" / "checkpoint_epoch_1.pth"
    cfg_file = write_config(root / "ld_given.yaml", tiny_overrides(
        root / "source", TARGET_MODE=None, STAGES=["16*"], STAGE_EPOCHS=1,
        TEACHER_CKPT=str(teacher), TEACHER_MODE="32"))
    # no --pretrain: configs/ld/*.yaml name lidar_distill as their PRETRAIN_METHOD
    assert main(["train", "--cfg_file", str(cfg_file), "--workers", "0", "--extra_tag",
                 "given"]) == 0
    run = root / "output" / "ld_given" / "given"
    summary = json.loads((run / "summary.json").read_text())
    assert [r["stage"] for r in summary["stages"]] == ["source", "16*"]
    assert summary["stages"][0]["checkpoint"] == str(teacher)
    assert not (run / "stage_0_source" / "ckpt").exists()
    assert all(r["eval_on"] == "pseudo 16* of the source test split" for r in summary["stages"])


def test_ld_and_self_training_must_shift_one_target_alike(tmp_path, monkeypatch, capsys):
    """The shipped cross-sensor LD + ST3D config shifts its target once for LD's stage
    evaluation and once for self-training, alike; a config whose two shifts of the same data
    differ is refused naming both keys, before any training, and one on other data is not
    compared."""
    config = Path(__file__).resolve().parents[1] / "configs" / "st3d" / "cross_ld_st3d.yaml"
    cfg = load_config(config)
    ld = resolve_ld_config(cfg.LIDAR_DISTILL)
    progressive.check_target_frame(cfg, ld)  # the shipped config agrees with itself
    cfg.DATA_CONFIG_TAR.SHIFT_COOR = None
    with pytest.raises(InputError, match=r"TARGET_SHIFT_COOR=\[0.0, 0.0, -0.26\] and "
                                         r"DATA_CONFIG_TAR.SHIFT_COOR=\[0.0, 0.0, 0.0\]"):
        progressive.check_target_frame(cfg, ld)
    cfg.DATA_CONFIG_TAR.DATA_PATH = "data/another_target"
    progressive.check_target_frame(cfg, ld)
    monkeypatch.chdir(tmp_path)
    argv = ["train", "--cfg_file", str(config), "--set", "DATA_CONFIG_TAR.SHIFT_COOR",
            "[0.0, 0.0, 0.1]"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "LIDAR_DISTILL.TARGET_SHIFT_COOR=[0.0, 0.0, -0.26]" in err
    assert "DATA_CONFIG_TAR.SHIFT_COOR=[0.0, 0.0, 0.1]" in err
    assert not (tmp_path / "output").exists() or not any((tmp_path / "output").rglob("*.pth"))
