"""Config loading: _BASE_CONFIG_ chains and checked --set overrides."""
import pytest

from st3d_plugin.config import apply_overrides, load_config
from st3d_plugin.errors import InputError


def write(path, text):
    path.write_text(text)
    return path


def test_base_config_chain_merges_nested(tmp_path):
    write(tmp_path / "base.yaml", "A: 1\nOPT: {LR: 0.01, EPOCHS: 10}\nLIST: [1, 2]\n")
    write(tmp_path / "mid.yaml", "_BASE_CONFIG_: base.yaml\nOPT: {LR: 0.003}\n")
    cfg = load_config(write(tmp_path / "top.yaml",
                            "_BASE_CONFIG_: mid.yaml\nDATA:\n  _BASE_CONFIG_: base.yaml\n  A: 5\n"))
    assert cfg.A == 1 and cfg.OPT.LR == 0.003 and cfg.OPT.EPOCHS == 10
    assert cfg.DATA.A == 5 and cfg.DATA.OPT.LR == 0.01
    assert "_BASE_CONFIG_" not in cfg and "_BASE_CONFIG_" not in cfg.DATA


def test_base_config_errors_name_the_file(tmp_path):
    bad = write(tmp_path / "bad.yaml", "_BASE_CONFIG_: missing.yaml\n")
    with pytest.raises(InputError, match="bad.yaml.*missing.yaml"):
        load_config(bad)
    write(tmp_path / "a.yaml", "_BASE_CONFIG_: b.yaml\n")
    write(tmp_path / "b.yaml", "_BASE_CONFIG_: a.yaml\n")
    with pytest.raises(InputError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(InputError, match="not valid YAML"):
        load_config(write(tmp_path / "broken.yaml", "A: [1, 2\n"))
    with pytest.raises(InputError, match="mapping"):
        load_config(write(tmp_path / "list.yaml", "- 1\n"))


def test_set_overrides_are_typed(tmp_path):
    cfg = load_config(write(tmp_path / "c.yaml",
                            "OPT: {LR: 0.01, EPOCHS: 10, NAME: adam, FLAG: true, R: [0, 1]}\n"))
    apply_overrides(cfg, ["OPT.LR", "3", "OPT.EPOCHS", "20.0", "OPT.NAME", "sgd",
                          "OPT.FLAG", "false", "OPT.R", "[2, 3]"])
    assert cfg.OPT.LR == 3.0 and isinstance(cfg.OPT.LR, float)
    assert cfg.OPT.EPOCHS == 20 and isinstance(cfg.OPT.EPOCHS, int)
    assert cfg.OPT.NAME == "sgd" and cfg.OPT.FLAG is False and cfg.OPT.R == [2, 3]
    apply_overrides(cfg, ["OPT", "{LR: 0.5, NAME: sgd}"])  # a whole section, as an EasyDict
    assert cfg.OPT == {"LR": 0.5, "NAME": "sgd"} and cfg.OPT.LR == 0.5


@pytest.mark.parametrize("pairs, message", [
    (["OPT.LRR", "1"], "unknown key 'LRR'"),
    (["NOPE", "1"], "unknown key 'NOPE'"),
    (["OPT.EPOCHS", "abc"], "expected int"),
    (["OPT.EPOCHS", "2.5"], "expected int"),
    (["OPT.FLAG", "1"], "expected a bool"),
    (["OPT.LR"], "odd count"),
])
def test_set_overrides_reject_bad_keys_and_types(tmp_path, pairs, message):
    cfg = load_config(write(tmp_path / "c.yaml", "OPT: {LR: 0.01, EPOCHS: 10, FLAG: true}\n"))
    with pytest.raises(InputError, match=message):
        apply_overrides(cfg, pairs)


def test_resolve_keys_fills_defaults_and_rejects_bad_keys():
    from st3d_plugin.config import REQUIRED, resolve_keys
    table = {"LR": (0.01, lambda v: v > 0, "a number > 0"),
             "NAME": (REQUIRED, lambda v: isinstance(v, str), "a string"),
             "SUB": {"ON": (False, lambda v: isinstance(v, bool), "a bool")}}
    out = resolve_keys({"NAME": "x"}, table, "OPT")
    assert out == {"LR": 0.01, "NAME": "x", "SUB": {"ON": False}}
    with pytest.raises(InputError, match=r"OPT: unknown keys \['LRR'\]"):
        resolve_keys({"NAME": "x", "LRR": 1}, table, "OPT")
    with pytest.raises(InputError, match="OPT.NAME is missing"):
        resolve_keys({}, table, "OPT")
    with pytest.raises(InputError, match=r"OPT.SUB.ON=1 should be a bool"):
        resolve_keys({"NAME": "x", "SUB": {"ON": 1}}, table, "OPT")
    with pytest.raises(InputError, match="OPT.LR=-1 should be a number > 0"):
        resolve_keys({"NAME": "x", "LR": -1}, table, "OPT")


def test_an_error_about_a_config_key_names_the_file_it_was_read_from():
    from st3d_plugin.config import naming_the_config

    cfg = {"DATA_CONFIG": {"VOXEL_SIZE": [0.16]}}
    with pytest.raises(InputError, match=r"^a\.yaml \(with its bases and --set\): "
                                         r"DATA_CONFIG\.VOXEL_SIZE=\[0\.16\] should be"):
        with naming_the_config("a.yaml", cfg):
            raise InputError("DATA_CONFIG.VOXEL_SIZE=[0.16] should be three numbers")
    with pytest.raises(InputError, match=r"^frame 7: truncated$"):  # not about the config
        with naming_the_config("a.yaml", cfg):
            raise InputError("frame 7: truncated")
