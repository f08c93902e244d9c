"""BatchNorm statistics re-estimated after the last epoch (PreciseBN)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import numpy as np
import pytest
import torch

from engine_toys import CountingHook, ToyDataset, toy_loader
from st3d_plugin.engine.checkpoint import load_checkpoint
from st3d_plugin.engine.factory import loop_options
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.precise_bn import PreciseBNHook, batchnorm_layers, recompute_batchnorm
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError

CFG = {"OPTIMIZER": "sgd", "LR": 0.05, "MOMENTUM": 0.9, "WEIGHT_DECAY": 0.0,
       "DECAY_STEP_LIST": [100], "LR_DECAY": 0.1, "LR_CLIP": 1e-7}


class BNModel(torch.nn.Module):
    """Linear -> BatchNorm (OpenPCDet's momentum 0.01) -> linear, on the toy batch dicts."""

    def __init__(self, features: int = 4) -> None:
        super().__init__()
        self.inp = torch.nn.Linear(features, 8)
        self.bn = torch.nn.BatchNorm1d(8, momentum=0.01)
        self.out = torch.nn.Linear(8, 1)

    def forward(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        batch["hidden"] = self.inp(batch["x"])
        batch["pred"] = self.out(torch.relu(self.bn(batch["hidden"]))).squeeze(-1)
        return batch

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        return {"loss_reg": torch.nn.functional.mse_loss(batch["pred"], batch["y"])}


def trainer(model: torch.nn.Module, epochs: int, ckpt_dir: Path = None, **kwargs) -> Trainer:
    loader = toy_loader(ToyDataset(16))
    optimizer = build_optimizer(model, CFG)
    return Trainer(model, optimizer, build_scheduler(optimizer, len(loader), epochs, CFG), loader,
                   epochs, ckpt_dir=ckpt_dir, progress=False, **kwargs)


def test_statistics_become_the_average_over_the_batches():
    torch.manual_seed(0)
    model = BNModel()
    batches = [{"x": torch.randn(6, 4) * 3 + 1, "y": torch.zeros(6)} for _ in range(5)]
    model.eval()
    assert recompute_batchnorm(model, iter(batches), model, num_batches=4) == 4
    assert not model.training and model.bn.momentum == 0.01  # both restored
    with torch.no_grad():
        hidden = [model.inp(b["x"]) for b in batches[:4]]
    mean = torch.stack([h.mean(0) for h in hidden]).mean(0)
    var = torch.stack([h.var(0, unbiased=True) for h in hidden]).mean(0)  # BN's running var
    assert torch.allclose(model.bn.running_mean, mean, atol=1e-5)
    assert torch.allclose(model.bn.running_var, var, atol=1e-4)


def test_nothing_to_do_leaves_the_model_alone():
    model = BNModel()
    before = model.bn.running_mean.clone()
    assert recompute_batchnorm(model, iter([]), model, num_batches=4) == 0
    assert torch.equal(model.bn.running_mean, before)
    linear = torch.nn.Linear(2, 2)
    assert batchnorm_layers(linear) == []
    assert recompute_batchnorm(linear, iter([{"x": torch.ones(1, 2)}]), linear, 3) == 0


def test_a_short_run_ends_consistent_in_eval_mode(tmp_path):
    """The point of it: after a few steps with momentum 0.01 the stored statistics still describe
    the initial weights; re-estimated, eval-mode outputs match train-mode ones on those data."""
    def gap(model: BNModel) -> float:
        batch = next(iter(toy_loader(ToyDataset(16), batch_size=16)))
        with torch.no_grad():
            model.train()
            train_out = model(dict(batch))["pred"]
            model.eval()
            eval_out = model(dict(batch))["pred"]
        return float((train_out - eval_out).abs().mean())

    torch.manual_seed(0)
    stale = BNModel()
    trainer(stale, 2, precise_bn_batches=0).train()
    torch.manual_seed(0)
    precise = BNModel()
    run = trainer(precise, 2, tmp_path / "ckpt")
    run.train()
    assert isinstance(run.hooks[-1], PreciseBNHook) and run.hooks[-1].batches_used == 4
    saved = load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_2.pth")["model_state"]
    assert torch.equal(saved["bn.running_mean"], precise.bn.running_mean)  # in the checkpoint
    first = load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_1.pth")["model_state"]
    assert not torch.equal(first["bn.running_mean"], saved["bn.running_mean"])  # last only
    assert gap(precise) < 0.5 * gap(stale)


def test_runs_with_and_without_the_hook_resume_each_others_checkpoints(tmp_path):
    """The hook is stateless: switching it on or off does not break a resume."""
    torch.manual_seed(0)
    trainer(BNModel(), 1, tmp_path / "a", hooks=[CountingHook()], precise_bn_batches=0).train()
    resumed = trainer(BNModel(), 2, tmp_path / "a", hooks=[CountingHook()])
    resumed.train()
    assert resumed.resumed_from_epoch == 1 and resumed.hooks[0].steps_ == 8
    trainer(BNModel(), 1, tmp_path / "b", hooks=[CountingHook()]).train()
    back = trainer(BNModel(), 2, tmp_path / "b", hooks=[CountingHook()], precise_bn_batches=0)
    back.train()
    assert back.resumed_from_epoch == 1 and back.hooks[0].steps_ == 8


def test_stateful_hooks_must_still_match(tmp_path):
    trainer(BNModel(), 1, tmp_path / "c", hooks=[CountingHook()]).train()
    with pytest.raises(InputError, match="hooks .* differ"):
        trainer(BNModel(), 2, tmp_path / "c").train()


def test_distributed_ranks_end_with_the_statistics_of_all_their_batches(tmp_path):
    """Two gloo ranks average different halves; both end with the statistics of the whole."""
    import torch.multiprocessing as mp

    batches = [torch.from_numpy(np.random.default_rng(k).normal(k, 1 + k, (8, 4)))
               .float() for k in range(4)]
    torch.save(batches, tmp_path / "batches.pt")
    mp.spawn(_rank, args=(str(tmp_path),), nprocs=2, join=True)
    torch.manual_seed(0)
    whole = BNModel()
    recompute_batchnorm(whole, iter([{"x": b, "y": torch.zeros(8)} for b in batches]), whole, 4)
    for rank in range(2):
        mean, var = torch.load(tmp_path / f"rank{rank}.pt")
        assert torch.allclose(mean, whole.bn.running_mean, atol=1e-5)
        assert torch.allclose(var, whole.bn.running_var, atol=1e-5)


def _rank(rank: int, folder: str) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT="29533")
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        batches = torch.load(Path(folder) / "batches.pt")
        torch.manual_seed(0)
        model = BNModel()
        mine = [{"x": b, "y": torch.zeros(8)} for b in batches[rank * 2:rank * 2 + 2]]
        recompute_batchnorm(model, iter(mine), model, 2)
        torch.save((model.bn.running_mean, model.bn.running_var), Path(folder) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_the_config_key_sets_the_batches_or_turns_it_off():
    assert loop_options({"GRAD_NORM_CLIP": 10}) == {"grad_norm_clip": 10,
                                                     "precise_bn_batches": 32}
    assert loop_options({"PRECISE_BN_BATCHES": 0})["precise_bn_batches"] == 0
    for bad in (-1, 2.5, True, "8"):
        with pytest.raises(InputError, match="PRECISE_BN_BATCHES"):
            loop_options({"PRECISE_BN_BATCHES": bad})
