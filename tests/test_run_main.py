"""The main job: run presets, the steps' configs, the table and report, and a tiny end-to-end run
of ``st3d-ld run --preset tiny`` that a second call reuses without training."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import pytest

from st3d_plugin import run as run_module
from st3d_plugin.cli.main import main
from st3d_plugin.errors import InputError
from st3d_plugin.run import steps as steps_module
from st3d_plugin.run import (SETTINGS, Data, check_claims, format_table, get_step, ld_config,
                             load_run_preset, run_preset, step_config, subset_split,
                             with_options, write_report)

FOUR = ["direct", "st3d", "ld", "ld_st3d"]
# the steps a kitti_* setting can run (sn needs a <prefix>sn.yaml: the cross-sensor setting's)
STEPS = ["source", "source_val", "direct", "st3d", "ld", "ld_st3d", "oracle"]
ALL = ["source_val"] + FOUR + ["oracle"]


def test_shipped_presets_load_and_cover_the_issue():
    default = load_run_preset("default")
    assert default.settings == ("kitti_16s",) and list(default.methods) == FOUR
    assert default.sim_size == "small"
    bench = load_run_preset("benchmark")
    assert set(bench.settings) == set(SETTINGS) and "oracle" in bench.methods
    assert len(bench.seeds) >= 2
    # the longer schedule has the same ladder
    long = load_run_preset("benchmark_long")
    assert (long.settings, long.methods, long.seeds) == (bench.settings, bench.methods, bench.seeds)
    with pytest.raises(InputError, match=r"unknown run preset; known: \[.*'tiny'"):
        load_run_preset("huge")


def test_the_ladder_presets_share_the_main_jobs_recipe():
    """The benchmark's kitti_16s rows are the main job's steps (same SET and STEP_SET), and
    LD + ST3D self-trains at half the LR that fine-tuned its LD student, as ST3D self-trains at
    half the source model's LR (configs/run/default.yaml)."""
    default = load_run_preset("default")
    for name in ("benchmark", "benchmark_long"):
        ladder = load_run_preset(name)
        assert (ladder.overrides, ladder.step_overrides) == \
            (default.overrides, default.step_overrides), name
    steps = default.step_overrides
    assert steps["ld_st3d"]["SELF_TRAIN.OPTIMIZATION.LR"] == steps["ld"]["OPTIMIZATION.LR"] / 2


def test_seed_and_setting_options():
    tiny = load_run_preset("tiny")
    assert with_options(tiny, seeds=3).seeds == (0, 1, 2)
    assert with_options(tiny, seeds=1).seeds == (0,)
    assert with_options(tiny, settings=["cross"]).settings == ("cross",)
    assert with_options(tiny, methods=["oracle"]).methods == ("oracle",)
    with pytest.raises(InputError, match=r"--methods \['ssn'\]: unknown"):
        with_options(tiny, methods=["ssn"])
    assert with_options(tiny, methods=["sn"]).methods == ("sn",)  # a pretraining method's row
    with pytest.raises(InputError, match=r"--setting \['kitti_8'\]: unknown"):
        with_options(tiny, settings=["kitti_8"])
    with pytest.raises(InputError, match="--seeds=0 should be >= 1"):
        with_options(tiny, seeds=0)


def test_set_option_adds_to_the_presets_overrides():
    tiny = load_run_preset("tiny")
    out = with_options(tiny, overrides=["OPTIMIZATION.PRECISE_BN_BATCHES", "0",
                                        "SELF_TRAIN.SCORE_THRESH", "[0.5]"])
    assert out.overrides == {**tiny.overrides, "OPTIMIZATION.PRECISE_BN_BATCHES": 0,
                             "SELF_TRAIN.SCORE_THRESH": [0.5]}
    with pytest.raises(InputError, match="KEY VALUE pairs"):
        with_options(tiny, overrides=["OPTIMIZATION.LR"])
    with pytest.raises(InputError, match="not a YAML value"):
        with_options(tiny, overrides=["OPTIMIZATION.LR", "[0.1"])


def test_subset_split_lists_the_first_frames_once(tmp_path):
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n000001\n000002\n")
    assert subset_split(tmp_path, "train", None) == "train"
    assert subset_split(tmp_path, "train", 3) == "train"
    assert subset_split(tmp_path, "train", 2) == "train_first2"
    assert (tmp_path / "ImageSets" / "train_first2.txt").read_text() == "000000\n000001\n"


def _data(tmp_path: Path, cross: bool = False) -> Data:
    target = tmp_path / ("target" if cross else "source")
    return Data(tmp_path / "source", target, "train_first8", "train_first4", "val_first2",
                {"SOURCE_TRAIN": 8, "TARGET_TRAIN": 4, "VAL": 2}, "train_first8", "sim-digest")


def test_step_configs_point_every_row_at_the_same_target(tmp_path):
    preset = load_run_preset("tiny")
    data = _data(tmp_path)
    st3d = step_config(SETTINGS["kitti_32s"], "st3d", data, preset)
    assert st3d.DATA_CONFIG_TAR.PSEUDO_BEAMS.MODE == "32*"
    assert st3d.LIDAR_DISTILL.TARGET_MODE == "32*"
    assert st3d.DATA_CONFIG_TAR.DATA_SPLIT == {"train": "train_first4", "test": "val_first2"}
    assert st3d.DATA_CONFIG.DATA_SPLIT == {"train": "train_first8", "test": "val_first2"}
    assert st3d.SELF_TRAIN.SCORE_THRESH == [0.05]  # the preset's SET reaches SELF_TRAIN
    assert st3d.SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS == 1
    source = step_config(SETTINGS["kitti_32s"], "source", data, preset)
    assert "SELF_TRAIN" not in source and source.OPTIMIZATION.NUM_EPOCHS == 1
    assert source.DATA_CONFIG.POINT_CLOUD_RANGE == [0, -20.48, -3, 40.96, 20.48, 1]
    tuned = replace(preset, step_overrides={"ld": {"OPTIMIZATION.LR": 0.001}})
    assert step_config(SETTINGS["kitti_32s"], "ld", data, tuned).OPTIMIZATION.LR == 0.001
    assert step_config(SETTINGS["kitti_32s"], "st3d", data, tuned).OPTIMIZATION.LR == 0.003
    cross = step_config(SETTINGS["cross"], "ld", _data(tmp_path, cross=True), preset)
    assert cross.LIDAR_DISTILL.TARGET_DATA_PATH == str(tmp_path / "target")
    # self-training after LD mixes in the scans of LD's last stage, whatever the setting
    assert st3d.SELF_TRAIN.SRC.USE_DATA and st3d.SELF_TRAIN.SRC.get("PSEUDO_BEAMS") is None
    after_ld = step_config(SETTINGS["kitti_32s"], "ld_st3d", data, preset)
    assert after_ld.SELF_TRAIN.SRC.PSEUDO_BEAMS.MODE == "32*"
    cross_after_ld = step_config(SETTINGS["cross"], "ld_st3d", _data(tmp_path, cross=True), preset)
    assert (cross_after_ld.SELF_TRAIN.SRC.PSEUDO_BEAMS.SOURCE_PROFILE,
            cross_after_ld.SELF_TRAIN.SRC.PSEUDO_BEAMS.MODE) == ("waymo_top", "16*")
    assert cross.DATA_CONFIG_TAR.DATA_PATH == str(tmp_path / "target")
    assert cross.DATA_CONFIG.DATA_PATH == str(tmp_path / "source")
    # the cross oracle trains on the target's frames in the frame they are scored in
    cross_data = _data(tmp_path, cross=True)
    context = SimpleNamespace(setting=SETTINGS["cross"], preset=preset, data=cross_data)
    oracle = get_step("oracle").configure(
        context, step_config(SETTINGS["cross"], "oracle", cross_data, preset), {})
    assert oracle.DATA_CONFIG.DATA_PATH == str(tmp_path / "target")
    assert oracle.DATA_CONFIG.SHIFT_COOR == oracle.DATA_CONFIG_TAR.SHIFT_COOR == [0.0, 0.0, -0.26]


def test_ld_gets_the_shared_source_model_and_one_epoch_count_per_stage(tmp_path):
    preset = load_run_preset("tiny")
    for name, stages in (("kitti_16s", 2), ("kitti_32", 1), ("kitti_16", 2)):
        cfg = ld_config(step_config(SETTINGS[name], "ld", _data(tmp_path), preset), "d0.pth",
                         7, 3)
        assert cfg.LIDAR_DISTILL.TEACHER_CKPT == "d0.pth"
        assert cfg.LIDAR_DISTILL.STAGE_EPOCHS == [7] + [3] * stages


def _identities(tmp_path: Path, preset=None, data=None, configs=None, monkeypatch=None):
    if configs is not None:
        monkeypatch.setattr(steps_module, "ST3D_CONFIGS", configs)
    run = run_module.RunContext(preset or load_run_preset("tiny"), tmp_path, None, 0, False,
                                print)
    setting = run_module.SettingRun(run, "kitti_16s", 0, data or _data(tmp_path))
    return {step: setting.identity(step) for step in STEPS}


def _changed(before: dict, after: dict) -> list:
    return [step for step in STEPS if before[step] != after[step]]


def test_a_step_identity_changes_exactly_with_what_it_computes_from(tmp_path):
    """More unlabelled target frames re-run the two self-training rows, a longer oracle only the
    oracle, a distillation setting LD and what starts from it; the source model keeps its
    identity through all of them."""
    preset, data = load_run_preset("tiny"), _data(tmp_path)
    before = _identities(tmp_path, preset, data)
    assert before == _identities(tmp_path, preset, data)  # unchanged: never recomputed
    more = replace(data, target_train="train_first8")
    assert _changed(before, _identities(tmp_path, preset, more)) == ["st3d", "ld_st3d"]
    longer = replace(preset, epochs={**preset.epochs, "ORACLE": 3})
    assert _changed(before, _identities(tmp_path, longer, data)) == ["oracle"]
    tuned = with_options(preset, overrides=["LIDAR_DISTILL.DISTILL.ROI_PER_IMAGE", "8"])
    assert _changed(before, _identities(tmp_path, tuned, data)) == ["ld", "ld_st3d"]
    bands = with_options(preset, overrides=["SELF_TRAIN.SCORE_THRESH", "[0.2]"])
    assert _changed(before, _identities(tmp_path, bands, data)) == ["st3d", "ld_st3d"]
    other_sim = replace(data, identity="another-sim-digest")
    assert _changed(before, _identities(tmp_path, preset, other_sim)) == STEPS
    # where the data lies and where the output goes do not matter, only what they hold
    moved = replace(data, source_root=tmp_path / "elsewhere", target_root=tmp_path / "elsewhere")
    assert _identities(tmp_path / "out2", preset, moved) == before


def test_editing_a_config_file_or_its_base_re_runs_the_steps_that_read_it(tmp_path,
                                                                         monkeypatch):
    configs = tmp_path / "configs"
    shutil.copytree(run_module.ST3D_CONFIGS.parent, configs)
    st3d = configs / "st3d"
    before = _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)
    ld = st3d / "ld.yaml"
    ld.write_text(ld.read_text() + "\nLIDAR_DISTILL:\n    DISTILL: {FG_RATIO: 0.25}\n")
    assert _changed(before, _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)) == [
        "ld", "ld_st3d"]
    ld.write_text(ld.read_text() + "# a comment changes nothing\n")
    edited_ld = _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)
    assert edited_ld == _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)
    # the base of every step config: its target block reaches the steps evaluated on the
    # target and the self-trained ones only (source_val reads the source split), its
    # OPTIMIZATION the source model and so, through it, every step
    base = st3d / "base.yaml"
    text = base.read_text()
    base.write_text(text.replace("              ROT_PROB: 0.8", "              ROT_PROB: 0.7"))
    target = _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)
    assert _changed(edited_ld, target) == ["direct", "st3d", "ld_st3d", "oracle"]
    base.write_text(text + "\nOPTIMIZATION:\n    LR: 0.002\n")
    after = _identities(tmp_path, configs=st3d, monkeypatch=monkeypatch)
    assert _changed(edited_ld, after) == STEPS


def _summary(setting: str, aps: dict, bev_shift: Optional[dict] = None) -> dict:
    bev_shift = bev_shift or {}
    rows = [{"method": m, "label": run_module.get_step(m).label,
             "AP_BEV": [b + 10 + bev_shift.get(m, 0) for b in a],
             "AP_3D": list(a), "wall_s": [61.0] * len(a), "cpu_s": [90.0] * len(a)}
            for m, a in aps.items()]
    return {"setting": setting, "title": SETTINGS[setting].title, "seeds": [0, 1],
            "frames": "frames: few", "epochs": {"SOURCE": 2, "LD_STAGE": 1, "SELF_TRAIN": 1,
                                                "ORACLE": 2},
            "rows": rows, "source_wall_s": [30.0, 30.0], "total_wall_s": [300.0, 320.0]}


def test_claims_table_and_report(tmp_path):
    kitti = _summary("kitti_16s", {"direct": [10.0, 12.0], "st3d": [8.0, 8.0],
                                   "ld": [20.0, 22.0], "ld_st3d": [19.0, 21.0]})
    cross = _summary("cross", {"direct": [5.0, 5.0], "st3d": [9.0, 9.0], "ld": [7.0, 7.0],
                               "ld_st3d": [8.0, 8.0]}, bev_shift={"ld_st3d": -4.0})
    claims = {(c["claim"][:22], c["setting"]): (round(c["gaps"]["AP_BEV"], 6),
                                                round(c["gaps"]["AP_3D"], 6), c["agrees"])
              for c in check_claims([kitti, cross])}
    # each finding where the paper makes it: ST3D below direct transfer on single-dataset
    # targets, above it and LD + ST3D above LD across datasets
    # gaps paired by seed: "every seed" when each says so
    assert claims == {("LD is far above direct", "kitti_16s"): (10.0, 10.0, "yes, every seed"),
                      ("LD is far above direct", "cross"): (2.0, 2.0, "yes, every seed"),
                      ("ST3D alone is below di", "kitti_16s"): (3.0, 3.0, "yes, every seed"),
                      ("ST3D alone is above di", "cross"): (4.0, 4.0, "yes, every seed"),
                      ("LD + ST3D is above LD ", "cross"): (-3.0, 1.0, "AP_BEV: no, every "
                                                                   "seed; AP_3D: yes, every seed")}
    # a gap whose sign changes from seed to seed is not a finding either way
    noisy = _summary("kitti_16s", {"direct": [10.0, 12.0], "ld": [13.0, 11.0]})
    (claim,) = check_claims([noisy])
    assert claim["per_seed"]["AP_3D"] == [3.0, -1.0] and claim["gaps"]["AP_3D"] == 1.0
    assert claim["spread"]["AP_3D"] == pytest.approx(2.828427, abs=1e-6)
    assert claim["agrees"] == "within the seed spread"
    # one metric robust, the other not: each metric's answer
    half = _summary("cross", {"ld": [20.0, 20.0], "ld_st3d": [22.0, 21.0]})
    half["rows"][1]["AP_3D"] = [19.0, 21.0]
    (claim,) = check_claims([half])
    assert claim["agrees"] == "AP_BEV: yes, every seed; AP_3D: within the seed spread"
    (one_seed,) = check_claims([_summary("kitti_16s", {"direct": [10.0], "ld": [13.0]})])
    assert one_seed["agrees"] == "yes" and one_seed["spread"]["AP_3D"] is None
    table = format_table(kitti)
    assert "mean ± std over seeds [0, 1]" in table
    assert "\ndirect transfer  21.00 ± 1.41  11.00 ± 1.41       1:01      1:30\n" in table
    assert "source model (shared by every row): 0:30; all steps: 5:10 per seed" in table
    report = write_report({"preset": "benchmark", "description": "test",
                           "settings": [kitti, cross]}, tmp_path,
                          "st3d-ld run --preset benchmark")
    text = report.read_text()
    assert "| LD + ST3D | 30.00 ± 1.41 | 20.00 ± 1.41 | 1:01 | 1:30 |" in text
    assert report == tmp_path / "benchmark.md"
    assert "across datasets (Waymo -> nuScenes: 20.97 vs 19.12 AP_3D) | cross | -3.00 ± 0.00 | " \
        "+1.00 ± 0.00 | AP_BEV: no, every seed; AP_3D: yes, every seed |" in text
    for name in ("kitti_16s", "cross"):
        assert (tmp_path / "img" / f"benchmark_{name}.png").stat().st_size > 1000


def test_tiny_run_end_to_end_then_resumed_without_training(tmp_path, tiny_sim_data,
                                                           monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    command = ["run", "--preset", "tiny", "--output", "out", "--data-dir",  # relative: below
               str(tiny_sim_data), "--workers", "0", "--quiet"]
    assert main(command) == 0
    first = capsys.readouterr().out
    assert "== kitti_16s seed 0: LD: LiDAR Distillation 64 -> 32 -> 16*" in first
    summary = json.loads((tmp_path / "out" / "tiny" / "summary.json").read_text())
    rows = summary["settings"][0]["rows"]
    assert [row["method"] for row in rows] == ALL
    for row in rows:
        assert all(0.0 <= v <= 100.0 for v in row["AP_BEV"] + row["AP_3D"])
        assert row["wall_s"][0] > 0 and row["cpu_s"][0] > 0
    seed_dir = tmp_path / "out" / "tiny" / "kitti_16s" / "seed_0"
    # the table's steps link to their content-addressed folders under OUTPUT/steps/
    assert sorted(p.name for p in seed_dir.iterdir()) == sorted(["source"] + ALL)
    steps = (tmp_path / "out" / "steps").resolve()
    for step in ["source"] + ALL:
        assert (seed_dir / step).is_symlink() and (seed_dir / step).resolve().parent == steps
        assert (seed_dir / step).resolve().name.startswith(f"{step}-")
        assert json.loads((seed_dir / step / "definition.json").read_text())["step"] == step
    by_method = {row["method"]: row for row in rows}
    ld = json.loads((seed_dir / "ld" / "result.json").read_text())
    # LD's stage-0 row is the source model on the pseudo target: the direct transfer's number
    assert ld["stages"][0]["ap"]["AP_3D"] == pytest.approx(by_method["direct"]["AP_3D"][0])
    assert (seed_dir / "source" / "result.json").is_file()
    table = (tmp_path / "out" / "tiny" / "summary.txt").read_text()
    for label in ("source model on source val", "direct transfer", "ST3D", "LD", "LD + ST3D",
                  "oracle (target labels)"):
        assert f"\n{label} " in table

    def no_training(*args, **kwargs):
        raise AssertionError("a finished step was computed again")

    real = {name: getattr(steps_module, name)
            for name in ("train_student", "evaluate_on_target", "self_train")}
    for name in ("train_detector", "train_student", "self_train", "get_method",
                 "evaluate_on_target"):
        monkeypatch.setattr(steps_module, name, no_training)
    assert main(command) == 0
    second = capsys.readouterr().out
    assert second.count("done earlier") == 7  # the source model and the six rows
    assert (tmp_path / "out" / "tiny" / "summary.txt").read_text() == table

    # a longer oracle re-runs the oracle alone, in a new folder, and says why
    old_oracle = (seed_dir / "oracle").resolve()
    for name, function in real.items():  # the oracle trains and is scored again (ST3D below)
        monkeypatch.setattr(steps_module, name, function)
    changed = replace(load_run_preset("tiny"), epochs={
        "SOURCE": 1, "LD_STAGE": 1, "SELF_TRAIN": 1, "ORACLE": 2})
    lines = []
    run_preset(changed, tmp_path / "out", tiny_sim_data, workers=0, progress=False,
               announce=lines.append)
    log = "\n".join(lines)
    assert log.count("done earlier") == 6
    assert "oracle (target labels): train with the 16* pseudo target's labels" in log
    assert "changed since the earlier result: config.OPTIMIZATION.NUM_EPOCHS: 1 -> 2" in log
    assert (seed_dir / "oracle").resolve() != old_oracle and (old_oracle / "result.json").is_file()

    # checkpoints are recorded relative to the output folder, so a run started elsewhere finds
    # them: a longer ST3D, run from another folder, starts from the recorded source model
    assert json.loads((seed_dir / "source" / "result.json").read_text())["checkpoint"] \
        .startswith("steps/source-")

    def st3d_from(folder: Path, self_train_epochs: int) -> str:
        """A longer ST3D (so it trains), started from ``folder``; its log."""
        folder.mkdir()
        monkeypatch.chdir(folder)
        longer = with_options(replace(load_run_preset("tiny"), epochs={
            "SOURCE": 1, "LD_STAGE": 1, "SELF_TRAIN": self_train_epochs, "ORACLE": 1}),
            methods=["st3d"])
        lines = []
        run_preset(longer, Path("..") / "out", tiny_sim_data, workers=0, progress=False,
                   announce=lines.append)
        return "\n".join(lines)

    assert "ST3D: self-train from the source model" in st3d_from(tmp_path / "elsewhere", 2)
    # a result written before that, relative to the folder its run started in (tmp_path),
    # is found from yet another folder through its step folder
    source_result = seed_dir / "source" / "result.json"
    stored = json.loads(source_result.read_text())
    stored["checkpoint"] = "out/" + stored["checkpoint"]
    source_result.write_text(json.dumps(stored))
    assert "ST3D: self-train from the source model" in st3d_from(tmp_path / "another", 3)


def test_a_pretraining_method_of_the_registry_joins_the_ladder(tmp_path, tiny_sim_data,
                                                              monkeypatch):
    """A third-party method registered with register_pretrain becomes a row through
    pretrain_step: trained as `st3d-ld train --pretrain NAME` trains it, scored on the target;
    SN is such a row, reading its SN block."""
    from st3d_plugin.pretrain import registry as pretrain_registry
    from st3d_plugin.pretrain.methods import source
    from st3d_plugin.run import registry as step_registry

    calls = []

    def toy(job):
        calls.append(job.output_dir)
        return source(job)

    monkeypatch.setitem(pretrain_registry._METHODS, "toy", toy)
    monkeypatch.setitem(step_registry._STEPS, "toy", run_module.pretrain_step(
        "toy", "toy pretraining", leaf="source_only"))
    preset = with_options(load_run_preset("tiny"), methods=["toy"])
    report = run_preset(preset, tmp_path / "out", tiny_sim_data, workers=0, progress=False,
                        announce=lambda line: None)
    row = report["settings"][0]["rows"][0]
    assert row["label"] == "toy pretraining" and 0.0 <= row["AP_3D"][0] <= 100.0
    assert len(calls) == 1 and calls[0].name.startswith("toy-")
    sn = run_module.get_step("sn")
    cfg = step_config(SETTINGS["cross"], "sn", _data(tmp_path, cross=True), load_run_preset("tiny"))
    assert "SN" in sn.reads and len(cfg.SN.SIZE_RES) == 3
