"""``st3d-ld patch ST3D_DIR --kitti-configs``: the Car-only KITTI source and KITTI -> thinned-KITTI
self-training configs written into a checkout, from its own kitti_models files (stand-ins here;
tests/test_st3d_real.py builds and runs the ones written from ST3D's) and our blocks; only our
marked files are rewritten or removed."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.errors import InputError
from st3d_plugin.integrations.st3d_kitti_configs import (KITTI_MODELS, KITTI_MODES, MARKER,
                                                        config_name, remove_kitti_configs,
                                                        source_config_name, write_kitti_configs)
from test_integrations_patch import SYNTHETIC_TRAIN

ANCHORS = [{"class_name": name, "anchor_sizes": [[size]]}
           for name, size in (("Car", 3.9), ("Pedestrian", 0.8), ("Cyclist", 1.8))]
STAND_IN = {"CLASS_NAMES": ["Car", "Pedestrian", "Cyclist"],
            "DATA_CONFIG": {"_BASE_CONFIG_": "cfgs/dataset_configs/kitti_dataset.yaml",
                            "POINT_CLOUD_RANGE": [0, -39.68, -3, 69.12, 39.68, 1],
                            "DATA_PROCESSOR": [{"NAME": "transform_points_to_voxels",
                                                "VOXEL_SIZE": [0.16, 0.16, 4]}]},
            "MODEL": {"NAME": "StandIn", "DENSE_HEAD": {"ANCHOR_GENERATOR_CONFIG": ANCHORS}},
            "OPTIMIZATION": {"NUM_EPOCHS": 80, "BATCH_SIZE_PER_GPU": 4, "LR": 0.003}}


@pytest.fixture()
def checkout(tmp_path: Path) -> Path:
    tools = tmp_path / "ST3D" / "tools"
    (tools / "cfgs" / "kitti_models").mkdir(parents=True)
    (tools / "train.py").write_text(SYNTHETIC_TRAIN)  # a stand-in with the patch's anchors
    for detector, model in KITTI_MODELS.items():
        cfg = {**STAND_IN, "MODEL": {**STAND_IN["MODEL"], "NAME": detector}}
        (tools / "cfgs" / "kitti_models" / f"{model}.yaml").write_text(yaml.safe_dump(cfg))
    return tmp_path / "ST3D"


def test_car_only_configs_from_the_checkouts_own_models(checkout):
    results = write_kitti_configs(checkout)
    assert [r.status for r in results] == ["written"] * 15
    for detector in KITTI_MODELS:
        source = yaml.safe_load((checkout / "tools" / source_config_name(detector)).read_text())
        assert source["CLASS_NAMES"] == ["Car"]
        assert [a["class_name"] for a in source["MODEL"]["DENSE_HEAD"][
            "ANCHOR_GENERATOR_CONFIG"]] == ["Car"]
        assert source["MODEL"]["NAME"] == detector  # the checkout's own model otherwise
        assert source["DATA_CONFIG"]["DATA_AUGMENTOR"]["DISABLE_AUG_LIST"] == ["gt_sampling"]
        assert source["OPTIMIZATION"] == STAND_IN["OPTIMIZATION"]
        for suffix, mode in KITTI_MODES.items():
            path = checkout / "tools" / config_name(detector, suffix)
            text = path.read_text()
            assert text.startswith(MARKER) and f"thinned to {mode} " in text
            cfg = yaml.safe_load(text)
            assert cfg["MODEL"] == source["MODEL"] and cfg["DATA_CONFIG"] == source["DATA_CONFIG"]
            target = cfg["DATA_CONFIG_TAR"]
            assert target["DATA_PATH"] == f"../data/kitti_{suffix}"
            assert target["_BASE_CONFIG_"] == "cfgs/dataset_configs/kitti_dataset.yaml"
            # the model's own grid: range and voxels of its DATA_CONFIG, not the dataset file's
            assert target["POINT_CLOUD_RANGE"] == STAND_IN["DATA_CONFIG"]["POINT_CLOUD_RANGE"]
            assert target["DATA_PROCESSOR"] == STAND_IN["DATA_CONFIG"]["DATA_PROCESSOR"]
            assert target["TARGET"] and target["USE_PSEUDO_LABEL"]
            assert target["CLASS_NAMES"] == ["Car"]
            assert "gt_sampling" not in yaml.safe_dump(target["DATA_AUGMENTOR"])
            # the self-training schedule over the source one; the batch size stays the user's
            assert cfg["OPTIMIZATION"]["NUM_EPOCHS"] == 30
            assert cfg["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"] == 4
            st = cfg["SELF_TRAIN"]
            assert st["SCORE_THRESH"] == [0.6] and st["NEG_THRESH"] == [0.2]
            assert st["MEMORY_ENSEMBLE"]["ENABLED"] and st["MEMORY_ENSEMBLE"]["MEMORY_VOTING"]


def test_rewriting_is_idempotent_and_revert_removes_only_ours(checkout, capsys):
    write_kitti_configs(checkout)
    assert {r.status for r in write_kitti_configs(checkout)} == {"unchanged"}
    own = checkout / "tools" / "cfgs" / "kitti-ld_models" / "mine.yaml"
    own.write_text("CLASS_NAMES: [Car]\n")
    assert {r.status for r in remove_kitti_configs(checkout)} == {"removed"}
    assert sorted(p.name for p in own.parent.iterdir()) == ["mine.yaml"]
    own.unlink()
    assert {r.status for r in remove_kitti_configs(checkout)} == {"absent"}
    assert not own.parent.exists()  # the emptied folder goes too


def test_a_users_file_of_that_name_is_never_replaced(checkout):
    path = checkout / "tools" / config_name("pvrcnn", "16s")
    path.parent.mkdir(parents=True)
    path.write_text("MODEL: {NAME: mine}\n")
    with pytest.raises(InputError, match="pvrcnn_st3d_16s.yaml: exists and was not written"):
        write_kitti_configs(checkout)
    assert path.read_text() == "MODEL: {NAME: mine}\n"
    assert len(list(path.parent.iterdir())) == 1  # nothing else was written either


def test_missing_models_and_models_without_car_are_refused(checkout):
    models = checkout / "tools" / "cfgs" / "kitti_models"
    (models / "pv_rcnn.yaml").unlink()
    with pytest.raises(InputError, match="pv_rcnn.yaml: missing.*nothing written"):
        write_kitti_configs(checkout)
    assert not (checkout / "tools" / "cfgs" / "kitti-ld_models").exists()
    (models / "pv_rcnn.yaml").write_text(yaml.safe_dump({**STAND_IN, "CLASS_NAMES": ["Van"]}))
    with pytest.raises(InputError, match="CLASS_NAMES=\\['Van'\\] has no 'Car'"):
        write_kitti_configs(checkout)


def test_patch_command_with_kitti_configs(checkout, capsys):
    folder = checkout / "tools" / "cfgs" / "kitti-ld_models"
    assert main(["patch", str(checkout), "--kitti-configs"]) == 0
    out = capsys.readouterr().out
    assert "train.py: applied" in out and "kitti-ld_models: 15 written" in out
    assert len(list(folder.glob("*_st3d_*.yaml"))) == 12
    assert len(list(folder.glob("*_car.yaml"))) == 3
    assert main(["patch", str(checkout), "--kitti-configs"]) == 0
    assert "15 unchanged" in capsys.readouterr().out
    assert main(["patch", str(checkout), "--revert", "--kitti-configs"]) == 0
    out = capsys.readouterr().out
    assert "train.py: reverted" in out and "15 removed" in out and not folder.exists()
    (checkout / "tools" / "cfgs" / "kitti_models" / "second_iou.yaml").unlink()
    assert main(["patch", str(checkout), "--kitti-configs"]) == 2
    assert "second_iou.yaml: missing" in capsys.readouterr().err


def test_our_leaves_name_the_written_files(checkout):
    write_kitti_configs(checkout)
    leaves = sorted((Path(__file__).resolve().parents[1] / "configs" / "pcdet" / "kitti")
                    .glob("*_ld_*.yaml"))
    assert len(leaves) == 24
    for leaf in leaves:
        cfg = load_config(leaf)
        assert (checkout / "tools" / cfg.ST3D_BASE).is_file(), leaf.name
        assert cfg.PRETRAIN_ST3D_CFG.endswith("_car.yaml"), leaf.name  # Car-only, as PAPER_RESULT
        assert (checkout / "tools" / cfg.PRETRAIN_ST3D_CFG).is_file(), leaf.name
