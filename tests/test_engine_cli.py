"""st3d-ld train / test on the simulator's tiny KITTI-like set with the real PointPillars."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import link_sim_data

from st3d_plugin.cli.main import main
from st3d_plugin.engine.checkpoint import LATEST_NAME, list_checkpoints, load_checkpoint
from st3d_plugin.engine.trainer import Trainer

CFG = str(Path(__file__).resolve().parents[1] / "configs" / "models" / "pointpillar.yaml")
DATA = "data/sim/kitti_like/tiny/source"
FAST_POST = ["MODEL.POST_PROCESSING.SCORE_THRESH", "0.0",  # an untrained model scores low
             "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_PRE_MAXSIZE", "64"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, tiny_sim_data) -> Path:
    return link_sim_data(tmp_path_factory.mktemp("cli"), tiny_sim_data)


def train(*extra: str) -> int:
    return main(["train", "--cfg_file", CFG, "--set", "DATA_CONFIG.DATA_PATH", DATA,
                 "--batch_size", "2", "--workers", "0", "--extra_tag", "tiny", *extra])


def test_train_resume_and_test_round_trip(workdir, monkeypatch, capsys):
    monkeypatch.chdir(workdir)
    out = workdir / "output" / "pointpillar" / "tiny"
    assert train("--epochs", "1") == 0
    assert [p.name for p in list_checkpoints(out / "ckpt")] == ["checkpoint_epoch_1.pth"]
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert list(out.glob("log_train_*.txt"))
    assert "DATA_PATH: " + DATA in (out / "config.yaml").read_text()

    record = (out / "config.yaml").read_bytes(), (out / "run.json").read_bytes()
    capsys.readouterr()
    # more epochs would continue epoch 1's weights under another LR schedule: refused, named
    assert train("--epochs", "2") == 2
    assert "another configuration (options.epochs: 1 -> 2)" in capsys.readouterr().err
    assert train("--epochs", "1") == 0  # the same command: nothing left to train
    state = load_checkpoint(out / "ckpt" / "checkpoint_epoch_1.pth")
    assert state["epoch"] == 1 and state["it"] == 2  # 4 train frames, batch 2
    assert ((out / "config.yaml").read_bytes(), (out / "run.json").read_bytes()) == record

    ckpt = str(out / "ckpt" / "checkpoint_epoch_1.pth")
    assert main(["test", "--cfg_file", CFG, "--ckpt", ckpt, "--workers", "0", "--extra_tag",
                 "tiny", "--set", "DATA_CONFIG.DATA_PATH", DATA, *FAST_POST]) == 0
    eval_dir = out / "eval" / "checkpoint_epoch_1" / "val"
    results = json.loads((eval_dir / "result.json").read_text())
    assert set(results) == {"Car"} and set(results["Car"]["3d"]) == {"R11", "R40"}
    assert "Car AP@0.70" in (eval_dir / "result.txt").read_text()
    val_ids = (workdir / DATA / "ImageSets" / "val.txt").read_text().split()
    assert sorted(p.stem for p in (eval_dir / "final_result" / "data").iterdir()) == val_ids


def test_a_kill_inside_an_epoch_resumes_from_latest_model(workdir, monkeypatch, capsys):
    """--ckpt_save_interval_minutes 1e-9 (fractions allowed): latest_model.pth after every step
    but an epoch's last. Killed before epoch 1's checkpoint, the rerun continues after its
    first batch, writes the epoch's checkpoint and removes latest_model.pth."""
    monkeypatch.chdir(workdir)
    ckpt = workdir / "output" / "pointpillar" / "latest" / "ckpt"
    args = ("--epochs", "1", "--extra_tag", "latest", "--ckpt_save_interval_minutes", "1e-9")

    def killed(self):
        raise KeyboardInterrupt
    with monkeypatch.context() as patch:
        patch.setattr(Trainer, "_save_epoch", killed)
        assert train(*args) == 130
    assert list_checkpoints(ckpt) == []
    latest = load_checkpoint(ckpt / LATEST_NAME)
    assert (latest["epoch"], latest["it"], latest["epoch_batches"]) == (0, 1, 1)

    capsys.readouterr()
    assert train(*args) == 0
    assert "trained 1 epochs (2 iterations)" in capsys.readouterr().out
    assert load_checkpoint(ckpt / "checkpoint_epoch_1.pth")["it"] == 2
    assert not (ckpt / LATEST_NAME).exists()
    with pytest.raises(SystemExit):
        train("--ckpt_save_interval_minutes", "-1")
    assert "'-1' should be a number of minutes >= 0" in capsys.readouterr().err


def test_bad_set_key_and_bad_checkpoint_are_clean_errors(workdir, monkeypatch, capsys):
    monkeypatch.chdir(workdir)
    assert train("--set", "OPTIMIZATION.LRR", "0.1") == 2
    err = capsys.readouterr().err
    assert "--set OPTIMIZATION.LRR: unknown key 'LRR'" in err
    (workdir / "junk.pth").write_text("hello")
    assert main(["test", "--cfg_file", CFG, "--ckpt", "junk.pth", "--workers", "0",
                 "--set", "DATA_CONFIG.DATA_PATH", DATA]) == 2
    assert "junk.pth: not a readable PyTorch checkpoint" in capsys.readouterr().err


def test_a_diverged_run_is_one_clear_line_and_its_own_exit_code(workdir, monkeypatch, capsys):
    from st3d_plugin.errors import NonFiniteLossError

    def diverged(self):
        raise NonFiniteLossError(str(self.ckpt_dir), 1, 2, {"loss_cls": float("nan")})

    monkeypatch.chdir(workdir)
    monkeypatch.setattr(Trainer, "train", diverged)
    assert train("--epochs", "1", "--extra_tag", "nan") == 4
    err = capsys.readouterr().err
    assert "non-finite loss at epoch 1, iteration 2 (loss_cls=nan)" in err
    assert "Traceback" not in err


def test_a_bad_data_value_names_the_config_file_and_the_key(workdir, monkeypatch, capsys):
    """Checked where the config is read (the dataset), named with the file the user gave."""
    monkeypatch.chdir(workdir)
    bad = workdir / "bad_rot.yaml"
    bad.write_text(f"_BASE_CONFIG_: {CFG}\nDATA_CONFIG:\n    DATA_AUGMENTOR:\n"
                   "        AUG_CONFIG_LIST:\n            - NAME: random_world_rotation\n"
                   "              WORLD_ROT_ANGLE: '0.5'\n")
    assert main(["train", "--cfg_file", str(bad), "--set", "DATA_CONFIG.DATA_PATH", DATA,
                 "--workers", "0", "--extra_tag", "bad"]) == 2
    err = capsys.readouterr().err
    assert f"{bad} (with its bases and --set): DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST[0]." \
        "WORLD_ROT_ANGLE='0.5' should be" in err
