"""SELF_TRAIN keys, the configs/st3d files, and a short end-to-end run on the tiny preset."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import link_sim_data

from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.distill.progressive import plan_from_config, resolve_ld_config
from st3d_plugin.errors import InputError
from st3d_plugin.pretrain import available_methods
from st3d_plugin.data.paired import MiddleDomainDataset
from st3d_plugin.selftrain import loop
from st3d_plugin.selftrain.loop import resolve_self_train_config
from st3d_plugin.selftrain.pseudo_labels import PseudoLabelBank
from st3d_plugin.selftrain.target_dataset import split_target_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "st3d"
MINIMAL = {"SCORE_THRESH": [0.6], "UPDATE_PSEUDO_LABEL": [0], "UPDATE_PSEUDO_LABEL_INTERVAL": 2}


def test_missing_keys_behave_as_in_st3d_and_bad_ones_are_named():
    st = resolve_self_train_config(MINIMAL)
    assert st.NEG_THRESH == [0.0] and st.INIT_PS is None
    assert not st.PROG_AUG.ENABLED and not st.MEMORY_ENSEMBLE.ENABLED
    assert (st.SRC.USE_DATA, st.TAR.USE_DATA, st.TAR.LOSS_WEIGHT) == (False, True, 1.0)
    assert resolve_self_train_config({**MINIMAL, "INIT_PS": "None"}).INIT_PS is None
    with pytest.raises(InputError, match=r"SELF_TRAIN: unknown keys \['DSNORM'\]"):
        resolve_self_train_config({**MINIMAL, "DSNORM": True})
    with pytest.raises(InputError, match="SELF_TRAIN.UPDATE_PSEUDO_LABEL_INTERVAL is missing"):
        resolve_self_train_config({"SCORE_THRESH": [0.6], "UPDATE_PSEUDO_LABEL": [0]})
    with pytest.raises(InputError, match=r"NEG_THRESH=\[0.7\] should be <= SCORE_THRESH"):
        resolve_self_train_config({**MINIMAL, "NEG_THRESH": [0.7]})
    with pytest.raises(InputError, match="MEMORY_ENSEMBLE.NAME='vote' should be one of"):
        resolve_self_train_config({**MINIMAL, "MEMORY_ENSEMBLE": {"NAME": "vote"}})
    thin = {"SOURCE_PROFILE": "kitti_hdl64e", "MODE": "16*"}
    with pytest.raises(InputError, match="SRC.PSEUDO_BEAMS thins the source batches of "
                                         "SRC.USE_DATA, which is False"):
        resolve_self_train_config({**MINIMAL, "SRC": {"PSEUDO_BEAMS": thin}})
    with pytest.raises(InputError, match="SELF_TRAIN.SRC.PSEUDO_BEAMS=.* should be a mapping "
                                         "with SOURCE_PROFILE and MODE"):
        resolve_self_train_config({**MINIMAL, "SRC": {"USE_DATA": True,
                                                      "PSEUDO_BEAMS": {"MODE": "16*"}}})
    with pytest.raises(InputError, match="SELF_TRAIN.SRC.PSEUDO_BEAMS.BEAM_LABELS"):
        resolve_self_train_config({**MINIMAL, "SRC": {"USE_DATA": True, "PSEUDO_BEAMS": {
            **thin, "BEAM_LABELS": "astrology"}}})


@pytest.mark.parametrize("path", sorted(p for p in CONFIGS.glob("*.yaml") if p.name not in
                                        ("base.yaml", "cross_base.yaml", "self_train.yaml")),
                         ids=lambda p: p.name)
def test_every_st3d_config_names_its_pretraining_and_a_valid_target(path):
    cfg = load_config(path)
    assert cfg.PRETRAIN_METHOD in available_methods()
    _, stage, _ = split_target_config(cfg.DATA_CONFIG_TAR)
    assert (stage is not None and stage.name == "16*") == (not path.name.startswith("cross_"))
    if path.stem.endswith("st3d"):
        st = resolve_self_train_config(cfg.SELF_TRAIN)
        assert st.SCORE_THRESH == [0.6] and st.MEMORY_ENSEMBLE.MEMORY_VOTING.RM_THRESH == 3
        assert st.SRC.USE_DATA and st.SRC.USE_GRAD  # labelled source batches in every step
        if cfg.PRETRAIN_METHOD == "lidar_distill":  # after LD: the scans of its last stage
            ld = resolve_ld_config(cfg.LIDAR_DISTILL)
            assert (st.SRC.PSEUDO_BEAMS.SOURCE_PROFILE, st.SRC.PSEUDO_BEAMS.MODE) == \
                (ld.SOURCE_PROFILE, plan_from_config(ld)[1][-1].name)
        else:
            assert st.SRC.PSEUDO_BEAMS is None
    else:
        assert "SELF_TRAIN" not in cfg


def test_cross_sensor_configs_put_the_target_on_the_sources_ground():
    """The cross-sensor target is shifted by the difference of the sensors' mounting heights
    (their profiles), the same for LD's stage evaluation and for every ST3D / SN row."""
    from st3d_plugin.sim.lidar import sensor_from_profile

    ld = resolve_ld_config(load_config(CONFIGS / "cross_ld.yaml").LIDAR_DISTILL)
    drop = sensor_from_profile(ld.TARGET_PROFILE).mount_height - \
        sensor_from_profile(ld.SOURCE_PROFILE).mount_height
    assert ld.TARGET_SHIFT_COOR == pytest.approx([0.0, 0.0, drop])
    for path in sorted(CONFIGS.glob("cross_*.yaml")):
        assert load_config(path).DATA_CONFIG_TAR.SHIFT_COOR == ld.TARGET_SHIFT_COOR, path.name


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, tiny_sim_data) -> Path:
    return link_sim_data(tmp_path_factory.mktemp("st3d"), tiny_sim_data)


TINY_DATA = "data/sim/kitti_like/tiny/source"  # relative to `workdir`


def tiny_st3d_command(tag: str, *overrides: str) -> list:
    """`st3d-ld train` of configs/st3d/st3d.yaml on the tiny preset (run from `workdir`): one
    source epoch on a small range, then self-training with the given `--set` overrides."""
    data, small = TINY_DATA, "[0, -20.48, -3, 40.96, 20.48, 1]"
    return ["train", "--cfg_file", str(CONFIGS / "st3d.yaml"), "--batch_size", "2",
            "--workers", "0", "--epochs", "1", "--extra_tag", tag, "--set",
            "DATA_CONFIG.DATA_PATH", data, "DATA_CONFIG_TAR.DATA_PATH", data,
            "DATA_CONFIG.POINT_CLOUD_RANGE", small, "DATA_CONFIG_TAR.POINT_CLOUD_RANGE", small,
            "MODEL.POST_PROCESSING.SCORE_THRESH", "0.0",  # an untrained model scores low
            "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_PRE_MAXSIZE", "64",
            "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE", "8", *overrides]


def test_st3d_end_to_end_on_the_tiny_preset_and_resume(workdir, monkeypatch, capsys):
    monkeypatch.chdir(workdir)
    command = tiny_st3d_command(
        "tiny", "SELF_TRAIN.SCORE_THRESH", "[0.05]", "SELF_TRAIN.NEG_THRESH", "[0.01]",
        "SELF_TRAIN.UPDATE_PSEUDO_LABEL_INTERVAL", "1", "SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS", "2")
    assert main(command) == 0
    out = workdir / "output" / "st3d" / "tiny"
    assert (out / "ckpt" / "checkpoint_epoch_1.pth").is_file()  # the source pretraining
    st = out / "self_train"
    assert sorted(p.name for p in (st / "ckpt").iterdir()) == \
        ["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]
    banks = sorted(p.name for p in (st / "ps_label").iterdir())
    assert banks == ["ps_label_e0.npz", "ps_label_e1.npz"]  # updates at 0 and 1
    bank = PseudoLabelBank.load(st / "ps_label" / "ps_label_e1.npz")
    train_ids = (workdir / TINY_DATA / "ImageSets" / "train.txt").read_text().split()
    assert sorted(bank.frames) == train_ids
    results = json.loads((st / "eval" / "checkpoint_epoch_2" / "result.json").read_text())
    assert set(results) == {"Car"}
    assert "self-training done" in capsys.readouterr().out
    stamps = {p.name: p.stat().st_mtime_ns for p in (st / "ps_label").iterdir()}
    assert main(command) == 0  # a rerun resumes: nothing is trained or labelled again
    assert {p.name: p.stat().st_mtime_ns for p in (st / "ps_label").iterdir()} == stamps
    # the banks were made with these bands: a resume with others is refused, the key named
    other = tiny_st3d_command(
        "tiny", "SELF_TRAIN.SCORE_THRESH", "[0.3]", "SELF_TRAIN.NEG_THRESH", "[0.01]",
        "SELF_TRAIN.UPDATE_PSEUDO_LABEL_INTERVAL", "1", "SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS", "2")
    capsys.readouterr()
    assert main(other) == 2
    assert "config.SELF_TRAIN.SCORE_THRESH: [0.05] -> [0.3]" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (st / "ps_label").iterdir()} == stamps


def test_source_batches_can_be_the_last_ld_stages_scans(workdir, monkeypatch):
    """SRC.PSEUDO_BEAMS: each step's labelled source batch is the source frame thinned to the
    given stage (for LD + ST3D, the scans the student last trained on)."""
    seen = []

    class Spy(loop.SourceMixHook):
        def __init__(self, loader, *args) -> None:
            super().__init__(loader, *args)
            seen.append(loader.dataset)

    monkeypatch.setattr(loop, "SourceMixHook", Spy)
    monkeypatch.chdir(workdir)
    thin = '{"SOURCE_PROFILE": "kitti_hdl64e", "MODE": "16*", "BEAM_LABELS": "ring"}'
    assert main(tiny_st3d_command("thinned_source", "SELF_TRAIN.SRC.PSEUDO_BEAMS", thin,
                                  "SELF_TRAIN.SCORE_THRESH", "[0.05]", "SELF_TRAIN.NEG_THRESH",
                                  "[0.01]", "SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS", "1")) == 0
    (dataset,) = seen
    assert isinstance(dataset, MiddleDomainDataset) and dataset.stage.name == "16*"
    thinned, full = dataset[0]["points"], dataset.base[0]["points"]
    assert 0 < len(thinned) < len(full) / 4  # a quarter of the beams, every second point
