"""Checkpoints: round trip, plain model states, clear errors for foreign and truncated files."""
from __future__ import annotations

import pickle
import random

import numpy as np
import pytest
import torch

from engine_toys import ToyModel
from st3d_plugin.engine.checkpoint import (LATEST_NAME, load_checkpoint, load_model_state,
                                           numpy_scalar_globals, prune_checkpoints,
                                           resume_checkpoint, rng_state, save_checkpoint,
                                           set_rng_state)
from st3d_plugin.errors import InputError


def test_round_trip_with_rng_states(tmp_path):
    model = ToyModel()
    path = tmp_path / "ckpt" / "checkpoint_epoch_1.pth"
    save_checkpoint(path, {"model_state": model.state_dict(), "epoch": 1, "rng": [rng_state()]})
    expected = (random.random(), np.random.rand(), torch.rand(1))
    assert list(path.parent.iterdir()) == [path]  # no temporary file left behind
    state = load_checkpoint(path)
    set_rng_state(state["rng"][0])
    assert (random.random(), np.random.rand()) == expected[:2]
    assert torch.equal(torch.rand(1), expected[2])
    for name, value in model.state_dict().items():
        assert torch.equal(state["model_state"][name], value)


def test_plain_state_dict_and_training_checkpoint_give_the_model(tmp_path):
    model = ToyModel()
    save_checkpoint(tmp_path / "plain.pth", model.state_dict())
    save_checkpoint(tmp_path / "full.pth", {"model_state": model.state_dict(), "epoch": 3})
    for name in ("plain.pth", "full.pth"):
        ToyModel().load_state_dict(load_model_state(tmp_path / name))
    save_checkpoint(tmp_path / "other.pth", {"epoch": 3})
    with pytest.raises(InputError, match="other.pth: holds neither"):
        load_model_state(tmp_path / "other.pth")


def test_foreign_truncated_and_missing_files_name_the_file(tmp_path):
    (tmp_path / "notes.pth").write_text("not a checkpoint\n")
    with pytest.raises(InputError, match="notes.pth: not a readable PyTorch checkpoint"):
        load_checkpoint(tmp_path / "notes.pth")
    save_checkpoint(tmp_path / "whole.pth", {"model_state": ToyModel().state_dict()})
    data = (tmp_path / "whole.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.pth: not a readable PyTorch checkpoint"):
        load_checkpoint(tmp_path / "cut.pth")
    with pytest.raises(InputError, match="absent.pth: no such checkpoint file"):
        load_model_state(tmp_path / "absent.pth")


def test_newest_readable_checkpoint_and_pruning(tmp_path):
    for epoch in (1, 2, 10):
        save_checkpoint(tmp_path / f"checkpoint_epoch_{epoch}.pth", {"epoch": epoch})
    (tmp_path / "checkpoint_epoch_11.pth").write_bytes(b"PK\x03\x04 cut")
    path, state = resume_checkpoint(tmp_path)  # 11 is unreadable, 10 beats 2 numerically
    assert path.name == "checkpoint_epoch_10.pth" and state["epoch"] == 10
    prune_checkpoints(tmp_path, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint_epoch_10.pth", "checkpoint_epoch_11.pth"]
    assert resume_checkpoint(tmp_path / "absent") is None


def test_resume_takes_latest_model_only_when_it_is_further_on(tmp_path):
    """latest_model.pth (mid-epoch) against the newest epoch checkpoint, by iterations done."""
    assert resume_checkpoint(tmp_path) is None
    save_checkpoint(tmp_path / "checkpoint_epoch_1.pth", {"epoch": 1, "it": 4})
    save_checkpoint(tmp_path / LATEST_NAME, {"epoch": 1, "it": 6, "epoch_batches": 2})
    path, state = resume_checkpoint(tmp_path)
    assert path.name == LATEST_NAME and state["it"] == 6
    save_checkpoint(tmp_path / "checkpoint_epoch_2.pth", {"epoch": 2, "it": 8})
    assert resume_checkpoint(tmp_path)[0].name == "checkpoint_epoch_2.pth"
    save_checkpoint(tmp_path / LATEST_NAME, {"epoch": 1, "it": 8, "epoch_batches": 4})
    assert resume_checkpoint(tmp_path)[0].name == "checkpoint_epoch_2.pth"  # a tie: the epoch's
    (tmp_path / LATEST_NAME).write_bytes(b"PK\x03\x04 cut")  # an unreadable one is skipped
    (tmp_path / "checkpoint_epoch_2.pth").unlink()
    assert resume_checkpoint(tmp_path)[0].name == "checkpoint_epoch_1.pth"


def test_weights_of_another_model_are_an_input_error(tmp_path):
    from st3d_plugin.engine.pipeline import load_weights
    save_checkpoint(tmp_path / "linear.pth", torch.nn.Linear(2, 1).state_dict())
    with pytest.raises(InputError, match="linear.pth: weights do not fit this model"):
        load_weights(ToyModel(), tmp_path / "linear.pth")


def test_numpy_scalars_of_an_optimiser_state_are_read_and_nothing_else(tmp_path):
    """OpenPCDet's adam_onecycle keeps its learning rate and momenta as numpy float64s."""
    path = tmp_path / "pcdet.pth"
    torch.save({"model_state": ToyModel().state_dict(),
                "optimizer_state": {"lr": np.float64(0.003), "moms": (np.float64(0.95), 0.85),
                                    "step": np.int64(4), "flag": np.bool_(True)}}, path)
    with pytest.raises(pickle.UnpicklingError, match="numpy"):
        torch.load(path, weights_only=True)  # what the plain weights-only read says
    state = load_checkpoint(path)
    assert state["optimizer_state"]["lr"] == 0.003 and state["optimizer_state"]["step"] == 4
    torch.save({"array": np.arange(3)}, tmp_path / "array.pth")  # arrays stay refused
    with pytest.raises(InputError, match="array.pth: not a readable PyTorch checkpoint"):
        load_checkpoint(tmp_path / "array.pth")


def test_reading_keeps_what_the_process_allowed(tmp_path):
    """torch's safe_globals context removes on exit what it added, even globals the process
    allowed before (the pcdet CPU runtime allows numpy scalars for ST3D's own loads)."""
    save_checkpoint(tmp_path / "a.pth", {"lr": np.float64(0.1)})
    allowed = numpy_scalar_globals()
    torch.serialization.add_safe_globals(allowed)
    try:
        load_checkpoint(tmp_path / "a.pth")
        assert all(g in torch.serialization.get_safe_globals() for g in allowed)
        torch.load(tmp_path / "a.pth", weights_only=True)
    finally:
        torch.serialization.clear_safe_globals()
