"""The training loop: hook order, named losses, clipping, the non-finite guard, hook-owned
modules, resume after a kill (at an epoch's end and inside one), DDP on 2 CPUs."""
from __future__ import annotations

import gc
import math
import re
from pathlib import Path
from typing import Dict, List

import pytest
import torch
import torch.multiprocessing as mp

from engine_toys import (SGD_CFG, CountingHook, FaultHook, HeadHook, LrHook, ToyDataset,
                         ToyModel, toy_loader, with_step_clock)
from st3d_plugin.engine.checkpoint import LATEST_NAME, list_checkpoints, load_checkpoint
from st3d_plugin.engine.distributed import DistContext, seed_everything
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError, NonFiniteLossError


def make_trainer(epochs: int, ckpt_dir: Path = None, hooks=(), cfg=SGD_CFG, frames: int = 16,
                 **kwargs) -> Trainer:
    model = ToyModel()
    loader = toy_loader(ToyDataset(frames))
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, len(loader), epochs, cfg)
    return Trainer(model, optimizer, scheduler, loader, epochs, ckpt_dir=ckpt_dir, hooks=hooks,
                   progress=False, **kwargs)


class StartHook(HookBase):
    """Records the iteration a run starts (or resumes) at."""

    def before_train(self) -> None:
        self.start_ = self.trainer.iteration


class RecordingHook(HookBase):
    def __init__(self, events: List[str], name: str) -> None:
        self.events, self.name = events, name

    def before_train(self) -> None:
        self.events.append(f"{self.name}.before_train")

    def before_step(self, batch) -> None:
        assert "pred" not in batch  # before the forward pass
        self.events.append(f"{self.name}.before_step")

    def losses(self, batch) -> Dict[str, torch.Tensor]:
        self.events.append(f"{self.name}.losses")
        return {f"loss_{self.name}": 0.5 * (batch["pred"] ** 2).mean()}

    def after_step(self) -> None:
        self.events.append(f"{self.name}.after_step:{self.trainer.iteration}")

    def after_epoch(self) -> None:
        self.events.append(f"{self.name}.after_epoch:{self.trainer.epoch}")

    def after_train(self) -> None:
        self.events.append(f"{self.name}.after_train")


def test_hook_order_and_named_losses(tmp_path):
    events: List[str] = []
    seed_everything(0)
    trainer = make_trainer(2, frames=8, hooks=[RecordingHook(events, "a"),
                                               RecordingHook(events, "b")],
                           tensorboard_dir=tmp_path / "tb")
    trainer.train()
    step = ["a.before_step", "b.before_step", "a.losses", "b.losses"]
    expected = ["a.before_train", "b.before_train"]
    for epoch in range(2):
        for it in (2 * epoch + 1, 2 * epoch + 2):
            expected += step + [f"a.after_step:{it}", f"b.after_step:{it}"]
        expected += [f"a.after_epoch:{epoch}", f"b.after_epoch:{epoch}"]
    expected += ["a.after_train", "b.after_train"]
    assert events == expected
    losses = trainer.last_losses
    assert set(losses) == {"loss_reg", "loss_a", "loss_b", "loss"}
    assert losses["loss_a"] == losses["loss_b"]
    assert losses["loss"] == pytest.approx(losses["loss_reg"] + 2 * losses["loss_a"], rel=1e-6)

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss_reg", "train/loss_a", "train/loss_b", "train/loss",
            "meta_data/learning_rate"} <= tags
    assert [e.step for e in acc.Scalars("train/loss_a")] == [1, 2, 3, 4]
    lrs = [e.value for e in acc.Scalars("meta_data/learning_rate")]
    assert lrs == pytest.approx([0.05, 0.05, 0.025, 0.025])  # DECAY_STEP_LIST [1], LR_DECAY 0.5


def test_model_loss_weight_scales_the_model_terms():
    seed_everything(0)
    trainer = make_trainer(1, frames=4, model_loss_weight=0.0)
    before = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.train()
    assert trainer.last_losses["loss_reg"] == 0.0 == trainer.last_losses["loss"]
    for old, new in zip(before, trainer.model.parameters()):
        assert torch.equal(old, new)


def test_hook_loss_name_clash_is_an_error():
    class Clash(HookBase):
        def losses(self, batch):
            return {"loss_reg": batch["pred"].sum()}
    with pytest.raises(ValueError, match="loss_reg"):
        make_trainer(1, hooks=[Clash()]).train()


def test_hooks_hold_the_trainer_weakly():
    hook = RecordingHook([], "a")
    trainer = make_trainer(1, frames=4, hooks=[hook])
    trainer.train()
    assert hook.trainer is trainer
    del trainer
    gc.collect()
    with pytest.raises(RuntimeError, match="not bound"):
        hook.trainer


def test_gradient_clipping_bounds_the_step():
    cfg = dict(SGD_CFG, MOMENTUM=0.0, LR=1.0, DECAY_STEP_LIST=[])
    seed_everything(0)
    trainer = make_trainer(1, frames=4, cfg=cfg, grad_norm_clip=0.1)
    trainer.model.net[-1].bias.data.fill_(100.0)  # a huge loss, gradient norm >> 0.1
    before = torch.cat([p.detach().flatten().clone() for p in trainer.model.parameters()])
    trainer.train()
    after = torch.cat([p.detach().flatten() for p in trainer.model.parameters()])
    assert trainer.last_losses["grad_norm"] > 10.0  # the norm before clipping is logged
    assert float((after - before).norm()) == pytest.approx(0.1, rel=1e-4)  # lr 1 x clipped 0.1


def test_resume_after_kill_equals_uninterrupted_run(tmp_path):
    seed_everything(1)
    full = make_trainer(3, tmp_path / "full", hooks=[CountingHook()])
    full.train()
    assert [p.name for p in list_checkpoints(tmp_path / "full")] == [
        f"checkpoint_epoch_{n}.pth" for n in (1, 2, 3)]

    seed_everything(1)
    killed = make_trainer(3, tmp_path / "killed", hooks=[CountingHook(kill_at=6)])
    with pytest.raises(KeyboardInterrupt):  # dies in epoch 2 (4 iterations per epoch)
        killed.train()
    assert [p.name for p in list_checkpoints(tmp_path / "killed")] == ["checkpoint_epoch_1.pth"]

    seed_everything(123)  # a new process: other seeds, other initial weights
    resumed = make_trainer(3, tmp_path / "killed", hooks=[CountingHook()])
    resumed.train()
    assert resumed.resumed_from_epoch == 1
    assert resumed.hooks[0].steps_ == full.hooks[0].steps_ == 12
    assert resumed.iteration == full.iteration == 12
    for (name, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
    state = load_checkpoint(tmp_path / "killed" / "checkpoint_epoch_3.pth")
    assert state["epoch"] == 3 and state["it"] == 12 and state["hooks"] == {
        "0:CountingHook": {"steps": 12}, "1:PreciseBNHook": {}}


def test_resume_after_kill_inside_an_epoch_equals_uninterrupted_run(tmp_path):
    """latest_model.pth every 1.5 steps' minutes: after iterations 2 and 6 (none at an epoch's
    last step; the epoch checkpoint resets the clock and replaces it). Killed at iteration 7,
    the run resumes 2 batches into epoch 2 and ends with bit-identical weights: the same
    operations on the same numbers on one machine give the same bits."""
    seed_everything(1)
    full = make_trainer(3, tmp_path / "full", hooks=[CountingHook()],
                        ckpt_save_interval_minutes=0)
    full.train()

    seed_everything(1)
    killed = with_step_clock(make_trainer, 3, tmp_path / "killed",
                             hooks=[CountingHook(kill_at=7)], ckpt_save_interval_minutes=1.5)
    with pytest.raises(KeyboardInterrupt):
        killed.train()
    assert [p.name for p in list_checkpoints(tmp_path / "killed")] == ["checkpoint_epoch_1.pth"]
    latest = load_checkpoint(tmp_path / "killed" / LATEST_NAME)
    assert (latest["epoch"], latest["it"], latest["epoch_batches"]) == (1, 6, 2)
    assert latest["hooks"]["0:CountingHook"] == {"steps": 6}

    seed_everything(123)  # a new process: other seeds, other initial weights
    resumed = with_step_clock(make_trainer, 3, tmp_path / "killed",
                              hooks=[CountingHook(), StartHook()], ckpt_save_interval_minutes=1.5)
    resumed.train()
    assert resumed.hooks[1].start_ == 6 and resumed.resumed_from_epoch == 1
    assert resumed.hooks[0].steps_ == full.hooks[0].steps_ == 12
    for (name, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
    assert resumed.epoch_means == full.epoch_means  # the epoch's first batches counted too
    assert not (tmp_path / "killed" / LATEST_NAME).exists()  # superseded by the epoch's


class PrefetchingHook(HookBase):
    """Records what the loop hands to before_step and prefetch (frame ids)."""

    def __init__(self) -> None:
        self.events: List[str] = []

    def before_step(self, batch) -> None:
        self.events.append("before_step " + ",".join(batch["frame_id"]))

    def prefetch(self, batch) -> None:
        assert isinstance(batch["x"], torch.Tensor) and "pred" not in batch
        self.events.append("prefetch " + ",".join(batch["frame_id"]))


def test_a_prefetching_hook_gets_each_next_batch_after_the_steps_before_step():
    """Each step: before_step with its batch, then prefetch with the batch the next step gets;
    an epoch's last step prefetches nothing (the next epoch's shuffle is not drawn yet). The
    batches are those of a loop without a prefetching hook, in the same order."""
    seed_everything(1)
    hook = PrefetchingHook()
    make_trainer(2, hooks=[hook], ckpt_save_interval_minutes=0).train()
    steps = [e.split()[1] for e in hook.events if e.startswith("before_step")]
    assert len(steps) == 8
    expected = []
    for epoch in range(2):
        batches = steps[4 * epoch: 4 * epoch + 4]
        for i, batch in enumerate(batches):
            expected.append(f"before_step {batch}")
            if i + 1 < len(batches):
                expected.append(f"prefetch {batches[i + 1]}")
    assert hook.events == expected

    class Recording(HookBase):
        def __init__(self) -> None:
            self.batches: List[str] = []

        def before_step(self, batch) -> None:
            self.batches.append(",".join(batch["frame_id"]))

    seed_everything(1)
    without = Recording()
    make_trainer(2, hooks=[without], ckpt_save_interval_minutes=0).train()
    assert without.batches == steps


def test_resume_inside_an_epoch_with_read_ahead_equals_uninterrupted_run(tmp_path):
    """With a prefetching hook the loop reads one batch ahead, so a batch is read before the
    step before it, whose dropout draws from torch's generator, and ToyDataset's noise draws
    from NumPy's. Killed at iteration 7 after the latest_model of iteration 6, the resumed run
    reads batch 7 again from the random states it was first read from and ends with the
    uninterrupted run's weights bit for bit."""
    def run(ckpt_dir: Path, kill_at: int = -1) -> Trainer:
        return with_step_clock(make_trainer, 3, ckpt_dir,
                               hooks=[CountingHook(kill_at), PrefetchingHook()],
                               ckpt_save_interval_minutes=1.5)

    seed_everything(1)
    full = run(tmp_path / "full")
    full.train()
    seed_everything(1)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "killed", kill_at=7).train()
    latest = load_checkpoint(tmp_path / "killed" / LATEST_NAME)
    assert (latest["it"], latest["epoch_batches"]) == (6, 2) and "upcoming_rng" in latest
    seed_everything(123)
    resumed = run(tmp_path / "killed")
    resumed.train()
    assert resumed.iteration == full.iteration == 12
    for (name, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
    assert resumed.epoch_means == full.epoch_means
    events = [e for e in resumed.hooks[1].events if e.startswith("before_step")]
    assert events == [e for e in full.hooks[1].events if e.startswith("before_step")][6:]


@pytest.mark.parametrize("kind, clip", [("nan", None), ("grad", None), ("grad", 10.0)])
def test_non_finite_step_stops_the_run_and_saves_nothing_of_it(tmp_path, kind, clip):
    """A NaN loss term, or an infinite gradient (checked on the clip's norm when clipping), at
    iteration 6 (epoch 2): an error naming both, no checkpoint of epoch 2, the latest_model of
    iteration 5 intact, and the weights as after iteration 5."""
    seed_everything(0)
    trainer = with_step_clock(make_trainer, 3, tmp_path, hooks=[FaultHook(6, kind)],
                              grad_norm_clip=clip, ckpt_save_interval_minutes=1)
    with pytest.raises(NonFiniteLossError) as caught:
        trainer.train()
    error = caught.value
    assert (error.epoch, error.iteration, error.run) == (2, 6, str(tmp_path))
    message = str(error)
    assert f"{tmp_path}: non-finite loss at epoch 2, iteration 6" in message
    if kind == "nan":
        assert "loss_fault=nan" in message and math.isnan(error.terms["loss_fault"])
    else:
        assert error.terms["loss_fault"] == 0.0 and not math.isfinite(error.terms["grad_norm"])
        assert re.search(r"grad_norm=(nan|inf)", message)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint_epoch_1.pth"]
    latest = load_checkpoint(tmp_path / LATEST_NAME)
    assert latest["it"] == 5
    for name, value in trainer.model.state_dict().items():
        assert torch.isfinite(value).all() and torch.equal(value, latest["model_state"][name])


def test_a_hooks_module_trains_in_the_one_optimiser():
    """HeadHook builds its module in the first step: it joins the optimiser as a param group
    on the schedule (lr halved after epoch 1) and under the clip of the joint gradient norm."""
    seed_everything(0)
    head, lrs = HeadHook(scale=1e6), LrHook()  # a huge loss_head: its gradients dominate
    trainer = make_trainer(2, frames=8, hooks=[head, lrs], grad_norm_clip=0.1)
    trainer.train()
    groups = trainer.optimizer.param_groups
    assert [p for p in groups[1]["params"]] == list(head.head_.parameters())
    assert lrs.lrs == [[0.05, 0.05], [0.05, 0.05], [0.025, 0.025], [0.025, 0.025]]
    grads = [p.grad for group in groups for p in group["params"]]
    head_norm = torch.linalg.vector_norm(torch.stack([g.norm() for g in grads[-2:]]))
    joint = torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))
    assert trainer.last_losses["grad_norm"] > 10.0
    assert float(joint) == pytest.approx(0.1, rel=1e-4) and 0 < float(head_norm) <= 0.1 + 1e-6


def test_resume_with_other_hooks_is_an_input_error(tmp_path):
    make_trainer(1, tmp_path, frames=4, hooks=[CountingHook()]).train()
    with pytest.raises(InputError, match="hooks \\['0:CountingHook'\\] differ from this run's"):
        make_trainer(2, tmp_path, frames=4).train()


def test_keeps_the_newest_checkpoints(tmp_path):
    make_trainer(4, tmp_path, frames=4, max_ckpt_save_num=2).train()
    assert [p.name for p in list_checkpoints(tmp_path)] == [
        "checkpoint_epoch_3.pth", "checkpoint_epoch_4.pth"]


def _ddp_worker(rank: int, world: int, init_file: str, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}",
                                         rank=rank, world_size=world)
    seed_everything(rank)  # different initial weights: DDP must broadcast rank 0's
    dataset = ToyDataset(8)
    sampler = torch.utils.data.DistributedSampler(dataset, world, rank, shuffle=True, seed=0)
    loader = toy_loader(dataset, batch_size=2, sampler=sampler)
    model = ToyModel()
    optimizer = build_optimizer(model, SGD_CFG)
    scheduler = build_scheduler(optimizer, len(loader), 1, SGD_CFG)
    head = HeadHook()  # built on each rank from its own seed: rank 0's must be broadcast
    trainer = Trainer(model, optimizer, scheduler, loader, 1, ckpt_dir=Path(out) / "ckpt",
                      context=DistContext(rank, world, torch.device("cpu")), progress=False,
                      grad_norm_clip=10.0, hooks=[head])
    trainer.train()
    torch.save({"state": model.state_dict(), "iteration": trainer.iteration,
                "head": head.head_.state_dict(), "head_grad": head.head_.weight.grad,
                "loss": trainer.last_losses["loss_reg"]}, Path(out) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_ddp_two_cpu_processes_agree(tmp_path):
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert ranks[0]["iteration"] == ranks[1]["iteration"] == 2  # 8 frames / 2 ranks / batch 2
    assert ranks[0]["loss"] != ranks[1]["loss"]  # each rank saw its own shard
    for name, value in ranks[0]["state"].items():
        assert torch.equal(value, ranks[1]["state"][name]), name
    # the hook's module: the same weights and (averaged) gradients on both ranks
    assert torch.equal(ranks[0]["head_grad"], ranks[1]["head_grad"])
    for name, value in ranks[0]["head"].items():
        assert torch.equal(value, ranks[1]["head"][name]), name
    saved = load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_1.pth")
    assert len(saved["rng"]) == 2
    for name, value in saved["model_state"].items():
        assert torch.equal(value, ranks[0]["state"][name]), name


def test_total_batch_size_is_split_over_processes():
    from st3d_plugin.engine.pipeline import resolve_batch_and_epochs
    two = DistContext(0, 2, torch.device("cpu"))
    cfg = {"BATCH_SIZE_PER_GPU": 4, "NUM_EPOCHS": 20}
    assert resolve_batch_and_epochs(cfg, two, None, None) == (4, 20)
    assert resolve_batch_and_epochs(cfg, two, 6, 3) == (3, 3)
    with pytest.raises(InputError, match="batch_size=3 should be a positive multiple of the 2"):
        resolve_batch_and_epochs(cfg, two, 3, None)
    with pytest.raises(InputError, match="epochs=0 should be >= 1"):
        resolve_batch_and_epochs(cfg, two, None, 0)
