"""The record of what trains a folder's checkpoints: written once, a resume with another config or
other options refused with the differing keys named."""
from __future__ import annotations

import json

import pytest
import yaml
from easydict import EasyDict

from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.errors import InputError
from st3d_plugin.identity import describe, differences, digest

CFG = EasyDict({"OPTIMIZATION": {"LR": 0.003, "NUM_EPOCHS": 4}, "CLASS_NAMES": ["Car"],
                "SELF_TRAIN": {"SCORE_THRESH": [0.6], "MEMORY_ENSEMBLE": {"NAME": "nms"}}})
OPTIONS = {"batch_size": 4, "epochs": 4, "seed": 0, "init_ckpt": None}
READS = ("CLASS_NAMES", "OPTIMIZATION", "SELF_TRAIN")


def _changed(path: str, value):
    cfg = json.loads(json.dumps(CFG))
    node = cfg
    *parents, leaf = path.split(".")
    for key in parents:
        node = node[key]
    node[leaf] = value
    return cfg


def test_digest_is_canonical_and_differences_name_dotted_keys():
    assert digest({"a": 1, "b": (1, 2)}) == digest({"b": [1, 2], "a": 1})
    assert digest(CFG) != digest(_changed("OPTIMIZATION.LR", 0.001))
    assert differences(CFG, _changed("SELF_TRAIN.MEMORY_ENSEMBLE.NAME", "kbm")) == [
        'SELF_TRAIN.MEMORY_ENSEMBLE.NAME: "nms" -> "kbm"']
    added = differences({"A": 1}, {"A": 1, "B": {"C": 2}})
    assert added == ['B: added ({"C": 2})'] and differences({"A": 1}, {}) == ["A: removed (was 1)"]
    assert describe([f"K{i}: 0 -> 1" for i in range(8)], limit=2) == \
        "K0: 0 -> 1; K1: 0 -> 1; and 6 more"


def test_first_run_writes_the_record_and_a_resume_with_the_same_keeps_it(tmp_path):
    sha = claim_run_dir(tmp_path, CFG, OPTIONS, READS)
    assert sha == digest(CFG)  # every section of CFG is read
    assert yaml.safe_load((tmp_path / "config.yaml").read_text()) == json.loads(json.dumps(CFG))
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    assert claim_run_dir(tmp_path, EasyDict(json.loads(json.dumps(CFG))), dict(OPTIONS), READS) == sha
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()} == before


def test_a_resume_with_another_config_or_options_is_refused_and_the_record_kept(tmp_path):
    claim_run_dir(tmp_path, CFG, OPTIONS, READS)
    record = (tmp_path / "run.json").read_bytes(), (tmp_path / "config.yaml").read_bytes()
    with pytest.raises(InputError, match=r"config\.SELF_TRAIN\.SCORE_THRESH: \[0\.6\] -> "
                                         r"\[0\.5\]"):
        claim_run_dir(tmp_path, _changed("SELF_TRAIN.SCORE_THRESH", [0.5]), OPTIONS, READS)
    with pytest.raises(InputError, match=r"another configuration \(options\.seed: 0 -> 1\)"):
        claim_run_dir(tmp_path, CFG, {**OPTIONS, "seed": 1}, READS)
    assert ((tmp_path / "run.json").read_bytes(), (tmp_path / "config.yaml").read_bytes()) == \
        record


def test_a_folder_with_only_an_earlier_config_yaml_is_adopted_when_equal(tmp_path):
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(json.loads(json.dumps(CFG))))
    claim_run_dir(tmp_path, CFG, OPTIONS, READS)
    assert json.loads((tmp_path / "run.json").read_text())["config_sha256"] == digest(CFG)
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.yaml").write_text(yaml.safe_dump(_changed("OPTIMIZATION.LR", 0.01)))
    with pytest.raises(InputError, match=r"config\.OPTIMIZATION\.LR: 0\.01 -> 0\.003"):
        claim_run_dir(other, CFG, OPTIONS, READS)
    assert not (other / "run.json").exists()


def test_a_damaged_record_is_named(tmp_path):
    (tmp_path / "plan.json").write_text('{"config_sha256": ')
    with pytest.raises(InputError, match=r"plan\.json: damaged run record"):
        claim_run_dir(tmp_path, CFG, OPTIONS, READS, record_name="plan.json")


def test_only_the_sections_the_training_reads_count(tmp_path):
    """The source model under output/<cfg>/<tag>/ stays valid when only SELF_TRAIN changes."""
    claim_run_dir(tmp_path, CFG, OPTIONS, ("CLASS_NAMES", "OPTIMIZATION"))
    claim_run_dir(tmp_path, _changed("SELF_TRAIN.SCORE_THRESH", [0.5]), OPTIONS,
                  ("CLASS_NAMES", "OPTIMIZATION"))
    with pytest.raises(InputError, match=r"config\.OPTIMIZATION\.NUM_EPOCHS: 4 -> 5"):
        claim_run_dir(tmp_path, _changed("OPTIMIZATION.NUM_EPOCHS", 5), OPTIONS,
                      ("CLASS_NAMES", "OPTIMIZATION"))
    # config.yaml is the whole config of the first run, for provenance
    assert yaml.safe_load((tmp_path / "config.yaml").read_text()) == json.loads(json.dumps(CFG))
