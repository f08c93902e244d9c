"""The loop's assembly from a config (engine/factory.py), the one options type, what hooks may read
of a trainer (TrainerView), and results shown by the command line, not printed by the library."""
from __future__ import annotations

import logging
import re
from pathlib import Path

import torch

from engine_toys import SGD_CFG, ToyDataset, ToyModel, toy_loader
from st3d_plugin.cli.train import setup_logging
from st3d_plugin.distill.progressive import RunOptions
from st3d_plugin.engine.distributed import DistContext
from st3d_plugin.engine.factory import build_trainer
from st3d_plugin.engine.hooks import TrainerView
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.results_log import log_result
from st3d_plugin.engine.trainer import Trainer

PACKAGE = Path(__file__).resolve().parents[1] / "st3d_plugin"
CPU = DistContext(0, 1, torch.device("cpu"))


def test_build_trainer_is_the_hand_assembled_loop(tmp_path):
    """Same optimiser groups, schedule, keywords and layout as writing the Trainer out."""
    options = TrainOptions(CPU, max_ckpt_save_num=3, ckpt_save_interval_minutes=0.5,
                           progress=False)
    cfg = {**SGD_CFG, "GRAD_NORM_CLIP": 10, "PRECISE_BN_BATCHES": 0}
    loader = toy_loader(ToyDataset())
    torch.manual_seed(0)
    built = build_trainer(ToyModel(), loader, cfg, 2, tmp_path, options, model_loss_weight=0.5)
    torch.manual_seed(0)
    model = ToyModel()
    optimizer = build_optimizer(model, cfg)
    by_hand = Trainer(model, optimizer, build_scheduler(optimizer, len(loader), 2, cfg), loader, 2,
                      ckpt_dir=tmp_path / "ckpt", tensorboard_dir=tmp_path / "tensorboard",
                      grad_norm_clip=10, precise_bn_batches=0, max_ckpt_save_num=3,
                      ckpt_save_interval_minutes=0.5, context=CPU, progress=False,
                      model_loss_weight=0.5)
    for name in ("total_epochs", "ckpt_dir", "tensorboard_dir", "grad_norm_clip",
                 "max_ckpt_save_num", "ckpt_save_interval_minutes", "context", "progress",
                 "model_loss_weight"):
        assert getattr(built, name) == getattr(by_hand, name), name
    assert built.optimizer.state_dict()["param_groups"] == \
        by_hand.optimizer.state_dict()["param_groups"]
    assert [type(h) for h in built.hooks] == [type(h) for h in by_hand.hooks] == []
    for a, b in zip(built.model.parameters(), by_hand.model.parameters()):
        assert torch.equal(a, b)


def test_the_ld_runs_options_are_train_options_and_their_own():
    options = TrainOptions(CPU, batch_size=4, seed=3)
    run = RunOptions.of(options, stage_ckpt=2)
    assert isinstance(run, TrainOptions) and (run.seed, run.stage_ckpt) == (3, 2)
    assert (run.batch_size, run.context) == (4, CPU)


def test_trainer_view_lists_what_the_package_hooks_read():
    """Every ``self.trainer.<name>`` (and ``trainer.<name>`` in a hook module) of the package is a
    member of TrainerView, and every member exists on the engine's Trainer."""
    members = {name for name in dir(TrainerView) if not name.startswith("_")}
    used = set()
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        used |= set(re.findall(r"self\.trainer\.([A-Za-z_]+)", text))
        if "HookBase" in text and path.name != "trainer.py":
            used |= set(re.findall(r"\btrainer\.([A-Za-z_]+)", text)) - {"train"}
    assert used and used <= members, sorted(used - members)
    trainer = build_trainer(ToyModel(), toy_loader(ToyDataset()), SGD_CFG, 1, Path("unused"),
                            TrainOptions(CPU, progress=False))
    assert all(hasattr(trainer, name) for name in members)


def test_results_go_to_stdout_as_they_are_and_stay_off_the_console(tmp_path, capsys):
    logger = setup_logging(tmp_path / "log.txt", True)
    try:
        logger.getChild("engine").info("a progress line")
        log_result("stage  scan\n-----  ----\n0      source\n")
        out, err = capsys.readouterr()
        assert out == "stage  scan\n-----  ----\n0      source\n\n"  # as print() shows it
        assert "a progress line" in err and "stage  scan" not in err
        assert "stage  scan" in (tmp_path / "log.txt").read_text()
    finally:
        for name in ("st3d_plugin", "st3d_plugin.results"):
            for handler in list(logging.getLogger(name).handlers):
                logging.getLogger(name).removeHandler(handler)
                handler.close()
