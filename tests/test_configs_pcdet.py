"""Every YAML under configs/ loads and resolves its _BASE_CONFIG_; configs/pcdet/ holds the
paper's LiDAR Distillation settings for ST3D checkouts, with the paper's hyperparameters."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import pytest
import yaml

from st3d_plugin.beams.plan import parse_mode, plan_stages
from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.config import BASE_KEY, CONFIG_ROOT, _resolve_base, load_config
from st3d_plugin.integrations.st3d_kitti_configs import (KITTI_MODELS, KITTI_MODES, config_name,
                                                        source_config_name)

ALL_CONFIGS = sorted(CONFIG_ROOT.rglob("*.yaml"))
PCDET = CONFIG_ROOT / "pcdet"
LEAVES = sorted(p for p in PCDET.rglob("*.yaml") if "ST3D_BASE" in load_config(p))

DETECTORS = KITTI_MODELS  # our detector names -> ST3D's cfgs/kitti_models/ files
KITTI_STAGES = {"32": ["32"], "32s": ["32*"], "16": ["32", "16"], "16s": ["32", "16*"]}
PAPER_DISTILL = {"LOSS_WEIGHT": 1.0, "MIMIC_REGION": "roi", "ROI_PER_IMAGE": 128, "FG_RATIO": 0.5,
                 "REG_FG_THRESH": 0.55, "NMS_PRE_MAXSIZE": 9000, "NMS_POST_MAXSIZE": 512,
                 "NMS_THRESH": 0.8}


def _name(path: Path) -> str:
    return path.relative_to(CONFIG_ROOT).as_posix()


def _keys_anywhere(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            yield key
            yield from _keys_anywhere(value)
    elif isinstance(node, list):
        for value in node:
            yield from _keys_anywhere(value)


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=_name)
def test_every_config_loads_and_resolves_its_base(path: Path) -> None:
    cfg = load_config(path)
    assert BASE_KEY not in set(_keys_anywhere(cfg))
    raw = yaml.safe_load(path.read_text()) or {}
    if BASE_KEY in raw:
        base = load_config(_resolve_base(raw[BASE_KEY], path))
        assert set(base) <= set(cfg)
        for key, value in raw.items():
            if key != BASE_KEY and not isinstance(value, dict):
                assert cfg[key] == value  # the file's own scalars win over its base's


def test_the_paper_settings_are_all_there() -> None:
    names = {_name(p) for p in LEAVES}
    expected = {f"pcdet/waymo_nuscenes/{d}_{v}.yaml" for d in DETECTORS for v in ("ld", "ld_st3d")}
    expected |= {f"pcdet/kitti/{d}_ld{v}_{m}.yaml" for d in DETECTORS for m in KITTI_STAGES
                 for v in ("", "_st3d")}
    assert names == expected


@pytest.mark.parametrize("path", LEAVES, ids=_name)
def test_leaf_has_the_papers_hyperparameters(path: Path) -> None:
    cfg = load_config(path)
    ld = cfg.LIDAR_DISTILL
    assert cfg.PRETRAIN_METHOD == "lidar_distill"
    for key in ("ST3D_BASE", "PRETRAIN_ST3D_CFG"):
        assert cfg[key].startswith("cfgs/") and cfg[key].endswith(".yaml")
    assert {k: ld.DISTILL[k] for k in PAPER_DISTILL} == PAPER_DISTILL
    assert ld.INIT_STUDENT_FROM_TEACHER is True
    assert ld.TEACHER_CHECKPOINT in ("best", "last")
    assert len(ld.PCDET_SET) % 2 == 0
    source = load_profile(ld.SOURCE_PROFILE)
    assert ("TARGET_PROFILE" in ld) != ("STAGES" in ld)
    if "STAGES" in ld:
        stages = [parse_mode(mode, source.beams) for mode in ld.STAGES]
    else:
        stages = list(plan_stages(source, ld.TARGET_PROFILE).stages)
    beams = [source.beams] + [stage.beams for stage in stages]
    assert all(a == 2 * b for a, b in zip(beams, beams[1:]))  # progressive: halve each stage
    if cfg.PAPER_RESULT is not None:
        assert 0 < cfg.PAPER_RESULT.AP_3D < cfg.PAPER_RESULT.AP_BEV < 100


def test_distill_block_is_accepted_by_the_distillation_code() -> None:
    from st3d_plugin.distill.mimic import resolve_distill_config
    for path in LEAVES:
        resolved = resolve_distill_config(load_config(path).LIDAR_DISTILL.DISTILL)
        assert resolved.ROI_PER_IMAGE == 128 and resolved.LOSS_WEIGHT == 1.0


@pytest.mark.parametrize("detector", DETECTORS)
def test_waymo_nuscenes(detector: str) -> None:
    alone = load_config(PCDET / "waymo_nuscenes" / f"{detector}_ld.yaml")
    with_st3d = load_config(PCDET / "waymo_nuscenes" / f"{detector}_ld_st3d.yaml")
    assert alone.ST3D_BASE == f"cfgs/da-waymo-nus_models/{detector}/{detector}.yaml"
    assert alone.PRETRAIN_ST3D_CFG == alone.ST3D_BASE
    # with ST3D: distil with the source-only config, then self-train under ST3D's own config
    assert with_st3d.PRETRAIN_ST3D_CFG == alone.ST3D_BASE
    assert with_st3d.ST3D_BASE == f"cfgs/da-waymo-nus_models/{detector}_st3d/{detector}_st3d.yaml"
    for cfg in (alone, with_st3d):
        ld = cfg.LIDAR_DISTILL
        assert (ld.SOURCE_PROFILE, ld.TARGET_PROFILE, ld.STAGE_EPOCHS) == (
            "waymo_top", "nuscenes_hdl32e", 30)
        # Eq. 2 and Algorithm 1 give the official recipe's 64 -> 32 -> 16^
        assert [s.name for s in plan_stages(ld.SOURCE_PROFILE, ld.TARGET_PROFILE).stages] == \
            ["32", "16*"]
    assert with_st3d.PAPER_RESULT.AP_3D > alone.PAPER_RESULT.AP_3D


@pytest.mark.parametrize("detector", DETECTORS)
@pytest.mark.parametrize("mode", KITTI_STAGES)
def test_kitti(detector: str, mode: str) -> None:
    cfg = load_config(PCDET / "kitti" / f"{detector}_ld_{mode}.yaml")
    # the Car-only source config --kitti-configs writes (gt_sampling off there), as PAPER_RESULT
    assert cfg.ST3D_BASE == cfg.PRETRAIN_ST3D_CFG == source_config_name(detector)
    ld = cfg.LIDAR_DISTILL
    assert (ld.SOURCE_PROFILE, ld.STAGE_EPOCHS, list(ld.STAGES)) == (
        "kitti_hdl64e", 80, KITTI_STAGES[mode])
    assert list(ld.PCDET_SET) == []
    final = parse_mode(ld.STAGES[-1], 64)
    assert final.point_stride == (2 if mode.endswith("s") else 1)
    assert (cfg.PAPER_RESULT is not None) == (detector == "pointpillar")
    assert KITTI_MODES[mode] == ld.STAGES[-1]  # the thinned copy's mode is the last stage's
    # with ST3D: the same stages, then self-training under the config --kitti-configs writes
    with_st3d = load_config(PCDET / "kitti" / f"{detector}_ld_st3d_{mode}.yaml")
    assert with_st3d.ST3D_BASE == config_name(detector, mode)
    assert with_st3d.PRETRAIN_ST3D_CFG == cfg.ST3D_BASE
    assert with_st3d.LIDAR_DISTILL == ld and with_st3d.PAPER_RESULT is None


def test_st3d_base_finds_the_waymo_nuscenes_config_unambiguously() -> None:
    """What the adapter does without --pretrain_cfg: match (PRETRAIN_METHOD, ST3D_BASE)."""
    keys = [(load_config(p).PRETRAIN_METHOD, load_config(p).ST3D_BASE)
            for p in LEAVES if p.parent.name == "waymo_nuscenes" or "_st3d_" in p.name]
    assert len(keys) == len(set(keys)) == 6 + 12
