"""``st3d-ld patch`` on self-written stand-ins for ST3D's tools/train.py and pcdet/__init__.py.

The stand-ins hold only the shape of the lines the patch anchors on (no ST3D code), so the text
work's edge cases (line endings, multi-line calls, broken markers, missing anchors) can be
driven one by one, and small enough to run: the tests execute the patched train.py with a fake
entry-point module to check that the inserted code parses ``--pretrain`` and routes it as
documented. tests/test_st3d_real.py applies the same patch to the real ST3D checkout.
"""
from __future__ import annotations

import importlib.util
import os
import stat
import sys
import types
from pathlib import Path

import pytest

from st3d_plugin.cli.main import main as cli_main
from st3d_plugin.errors import InputError
from st3d_plugin.integrations import st3d_patch
from st3d_plugin.integrations.st3d_patch import (APPLIED, BEGIN, CPU_INSERTIONS, END,
                                                 ENTRY_ARGUMENTS, ENTRY_MODULE, INSERTIONS,
                                                 NOT_APPLIED, OUTDATED, OWN_FILE, PCDET_METHODS,
                                                 VERSION_MARKER, apply_patch, check_patch,
                                                 render_block, revert_patch)

REPO = Path(__file__).resolve().parents[1]

SYNTHETIC_TRAIN = '''\
"""Stand-in for an ST3D tools/train.py: only the shape of the anchored lines."""
import argparse

LOADED = []


def build_network(model_cfg, num_class, dataset):
    return {"model_cfg": model_cfg, "dataset": dataset}


def parse_config(argv=None):
    parser = argparse.ArgumentParser(description='synthetic')
    parser.add_argument('--cfg_file', type=str, default=None, help='config')
    parser.add_argument('--pretrained_model', type=str, default=None, help='pretrained_model')
    parser.add_argument('--epochs', type=int, default=1, help='epochs')
    args = parser.parse_args(argv)
    return args, {"MODEL": "model-cfg"}


def main(argv=None):
    args, cfg = parse_config(argv)
    source_set, logger, output_dir = "source-set", "logger", "output-dir"
    model = build_network(model_cfg=cfg["MODEL"], num_class=1,
                          dataset=source_set)
    start_epoch = 0
    if args.pretrained_model is not None:
        LOADED.append(args.pretrained_model)
    return "trained"
'''


SYNTHETIC_PCDET_INIT = '''\
"""Stand-in for pcdet/__init__.py: the version import the CPU block goes before."""
import subprocess

from .version import __version__

__all__ = ['__version__']
'''


def make_checkout(root: Path, text: str = SYNTHETIC_TRAIN, newline: str = "\n") -> Path:
    tools = root / "tools"
    tools.mkdir(parents=True)
    path = tools / "train.py"
    path.write_bytes(text.replace("\n", newline).encode("utf-8"))
    return path


@pytest.fixture()
def checkout(tmp_path: Path) -> Path:
    make_checkout(tmp_path)
    return tmp_path


def load_module(path: Path) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(f"synthetic_train_{id(path)}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_pcdet(root: Path, text: str = SYNTHETIC_PCDET_INIT) -> Path:
    (root / "pcdet").mkdir(parents=True, exist_ok=True)
    path = root / "pcdet" / "__init__.py"
    path.write_text(text)
    return path


@pytest.fixture()
def plugin_stubs(monkeypatch: pytest.MonkeyPatch) -> dict:
    """A fake entry point; ``calls`` records each entry-point call's keywords."""
    record = {"calls": [], "returns": "pretrained.pth"}
    entry = types.ModuleType(ENTRY_MODULE)

    def pretrain(**kwargs):
        record["calls"].append(kwargs)
        return record["returns"]

    entry.pretrain = pretrain
    monkeypatch.setitem(sys.modules, ENTRY_MODULE, entry)
    return record


def test_apply_inserts_both_blocks_and_is_idempotent(checkout: Path) -> None:
    path = checkout / "tools" / "train.py"
    (result,) = apply_patch(checkout)
    assert (result.before, result.after, result.changed) == (NOT_APPLIED, APPLIED, True)
    patched = path.read_text()
    assert patched.count(BEGIN) == 2 and patched.count(END) == 2
    lines = patched.splitlines()
    first = lines.index("    " + BEGIN)
    assert "--pretrained_model" in lines[first - 1]
    second = lines.index("    " + BEGIN, first + 1)
    assert lines[second - 1] == "    start_epoch = 0"
    assert lines[second + len(INSERTIONS[1].body) + 2] == "    if args.pretrained_model is not None:"
    compile(patched, str(path), "exec")

    (again,) = apply_patch(checkout)
    assert (again.before, again.changed) == (APPLIED, False)
    assert path.read_text() == patched


def test_revert_restores_bytes_and_permissions(checkout: Path) -> None:
    path = checkout / "tools" / "train.py"
    os.chmod(path, 0o640)
    original = path.read_bytes()
    apply_patch(checkout)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    result, version = revert_patch(checkout)
    assert (result.before, result.after) == (APPLIED, NOT_APPLIED)
    assert (version.before, version.changed) == (NOT_APPLIED, False)  # --cpu never ran
    assert path.read_bytes() == original
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert not any(r.changed for r in revert_patch(checkout))
    assert path.read_bytes() == original


def test_crlf_file_keeps_its_line_endings(tmp_path: Path) -> None:
    path = make_checkout(tmp_path, newline="\r\n")
    original = path.read_bytes()
    apply_patch(tmp_path)
    patched = path.read_bytes()
    assert patched.count(b"\r\n") == patched.count(b"\n")
    assert (BEGIN + "\r\n").encode() in patched
    revert_patch(tmp_path)
    assert path.read_bytes() == original


def test_multiline_argument_call_gets_the_block_after_its_last_line(tmp_path: Path) -> None:
    text = SYNTHETIC_TRAIN.replace(
        "'--pretrained_model', type=str, default=None, help='pretrained_model')",
        "'--pretrained_model', type=str, default=None,\n"
        "                        help='pretrained model (a path)')")
    path = make_checkout(tmp_path, text)
    apply_patch(tmp_path)
    lines = path.read_text().splitlines()
    assert lines[lines.index("    " + BEGIN) - 1].endswith("help='pretrained model (a path)')")
    compile(path.read_text(), str(path), "exec")


def test_patched_file_parses_the_entry_points_methods(checkout: Path) -> None:
    """The choices are what the pcdet entry point runs, written in: parsing imports nothing of
    st3d_plugin, so train.py without --pretrain never loads the plugin."""
    apply_patch(checkout)
    module = load_module(checkout / "tools" / "train.py")
    before = {name for name in sys.modules if name.startswith("st3d_plugin.")}
    args, _ = module.parse_config(["--pretrain", "lidar_distill", "--pretrain_cfg", "ld.yaml"])
    assert (args.pretrain, args.pretrain_cfg) == ("lidar_distill", "ld.yaml")
    assert module.parse_config([])[0].pretrain is None
    assert module.main([]) == "trained"
    assert {name for name in sys.modules if name.startswith("st3d_plugin.")} == before
    assert ENTRY_MODULE not in sys.modules or ENTRY_MODULE in before
    for refused in ("source", "sn", "not_registered"):  # pcdet_entry runs lidar_distill only
        with pytest.raises(SystemExit):
            module.parse_config(["--pretrain", refused])
    assert PCDET_METHODS == ("lidar_distill",)


def test_patched_main_routes_to_the_entry_point(checkout: Path, plugin_stubs: dict) -> None:
    apply_patch(checkout)
    module = load_module(checkout / "tools" / "train.py")

    assert module.main([]) == "trained"
    assert plugin_stubs["calls"] == [] and module.LOADED == []

    assert module.main(["--pretrain", "lidar_distill"]) == "trained"
    (call,) = plugin_stubs["calls"]
    assert tuple(call) == ENTRY_ARGUMENTS
    assert call["args"].pretrain == "lidar_distill"
    assert call["cfg"] == {"MODEL": "model-cfg"}
    assert call["model"] == {"model_cfg": "model-cfg", "dataset": "source-set"}
    assert (call["source_set"], call["logger"], call["output_dir"]) == (
        "source-set", "logger", "output-dir")
    assert module.LOADED == ["pretrained.pth"]  # ST3D's own line loads the returned checkpoint

    plugin_stubs["returns"] = None  # pretraining was the whole job: train.py returns
    assert module.main(["--pretrain", "lidar_distill"]) is None
    assert module.LOADED == ["pretrained.pth"]


def test_unpatched_file_reads_pretrain_as_a_prefix_of_pretrained_model(
        checkout: Path, plugin_stubs: dict) -> None:
    """argparse's prefix matching: unpatched, ``--pretrain X`` silently means
    ``--pretrained_model X`` (docs warn); patched, the exact option wins."""
    unpatched = load_module(checkout / "tools" / "train.py")
    assert unpatched.parse_config(["--pretrain", "lidar_distill"])[0].pretrained_model == \
        "lidar_distill"
    apply_patch(checkout)
    args = load_module(checkout / "tools" / "train.py").parse_config(
        ["--pretrain", "lidar_distill"])[0]
    assert (args.pretrain, args.pretrained_model) == ("lidar_distill", None)


@pytest.mark.parametrize("old, new, anchor", [
    ("def parse_config(", "def read_config(", st3d_patch.PARSE_CONFIG.name),
    ("'--pretrained_model', type", "'--weights', type", st3d_patch.PRETRAINED_MODEL_ARGUMENT.name),
    ("def main(", "def run(", st3d_patch.MAIN.name),
    ("model = build_network(", "model = make_network(", st3d_patch.BUILD_NETWORK.name),
    ("if args.pretrained_model is not None:", "if args.pretrained_model:",
     st3d_patch.LOAD_PRETRAINED_MODEL.name),
])
def test_missing_anchor_is_refused_and_nothing_written(tmp_path: Path, old: str, new: str,
                                                       anchor: str) -> None:
    assert old in SYNTHETIC_TRAIN
    path = make_checkout(tmp_path, SYNTHETIC_TRAIN.replace(old, new))
    original = path.read_bytes()
    with pytest.raises(InputError) as info:
        apply_patch(tmp_path)
    message = str(info.value)
    assert str(path) in message and repr(anchor) in message and "not found" in message
    assert "nothing written" in message
    assert path.read_bytes() == original
    assert sorted(p.name for p in path.parent.iterdir()) == ["train.py"]
    with pytest.raises(InputError):
        check_patch(tmp_path)


def test_ambiguous_and_misplaced_anchors_are_refused(tmp_path: Path) -> None:
    twice = SYNTHETIC_TRAIN.replace(
        "    start_epoch = 0\n",
        "    start_epoch = 0\n    if args.pretrained_model is not None:\n        pass\n")
    path = make_checkout(tmp_path / "twice", twice)
    with pytest.raises(InputError, match=r"ambiguous \(lines 2[0-9], 2[0-9]\)"):
        apply_patch(tmp_path / "twice")
    assert path.read_text() == twice

    late = SYNTHETIC_TRAIN.replace("    model = build_network(", "    pass\n    model = build_network(")
    late = late.replace("    start_epoch = 0\n", "")
    late = late.replace("    pass\n", "    if args.pretrained_model is not None:\n        pass\n", 1)
    late = late.replace("    if args.pretrained_model is not None:\n        LOADED", "    LOADED")
    late = late.replace("        LOADED.append", "    LOADED.append")
    make_checkout(tmp_path / "late", late)
    with pytest.raises(InputError, match="'model = build_network\\(' .* should come before"):
        apply_patch(tmp_path / "late")


def test_broken_markers_are_refused(checkout: Path) -> None:
    path = checkout / "tools" / "train.py"
    apply_patch(checkout)
    broken = path.read_text().replace("    " + END + "\n", "", 1)
    path.write_text(broken)
    for action in (apply_patch, revert_patch, check_patch):
        with pytest.raises(InputError, match="never closed|opened again"):
            action(checkout)
    assert path.read_text() == broken


def test_outdated_block_is_reported_and_replaced(checkout: Path) -> None:
    path = checkout / "tools" / "train.py"
    apply_patch(checkout)
    current = path.read_text()
    path.write_text(current.replace("st3d_plugin pretraining run before training", "older help"))
    assert check_patch(checkout)[0].after == OUTDATED
    (result,) = apply_patch(checkout)
    assert (result.before, result.changed) == (OUTDATED, True)
    assert path.read_text() == current


def test_cpu_block_goes_before_the_version_import_and_reverts_exactly(checkout: Path) -> None:
    init = make_pcdet(checkout)
    train = checkout / "tools" / "train.py"
    originals = {path: path.read_bytes() for path in (init, train)}
    results = apply_patch(checkout, cpu=True)
    assert [(r.path.name, r.before, r.after) for r in results] == [
        ("train.py", NOT_APPLIED, APPLIED), ("__init__.py", NOT_APPLIED, APPLIED),
        ("version.py", NOT_APPLIED, APPLIED)]
    lines = init.read_text().splitlines()
    block = render_block(CPU_INSERTIONS[0], indent="").splitlines()
    at = lines.index(block[0])
    assert lines[at:at + len(block)] == block
    assert lines[at + len(block)] == "from .version import __version__"
    compile(init.read_text(), str(init), "exec")
    version = checkout / "pcdet" / "version.py"
    assert version.read_text().startswith(VERSION_MARKER) and "__version__ = " in \
        version.read_text()
    assert [r.after for r in check_patch(checkout)] == [APPLIED, APPLIED, APPLIED]
    assert not any(r.changed for r in apply_patch(checkout, cpu=True))
    revert_patch(checkout)
    assert {path: path.read_bytes() for path in originals} == originals
    assert not version.exists()


def test_a_checkouts_own_version_file_is_kept(checkout: Path) -> None:
    make_pcdet(checkout)
    version = checkout / "pcdet" / "version.py"
    version.write_text('__version__ = "0.4.0+abc1234"\n')  # what pcdet's setup.py writes
    assert apply_patch(checkout, cpu=True)[-1].before == OWN_FILE
    assert revert_patch(checkout)[-1].after == OWN_FILE
    assert version.read_text() == '__version__ = "0.4.0+abc1234"\n'


def test_cpu_anchor_missing_writes_no_file(checkout: Path) -> None:
    init = make_pcdet(checkout, SYNTHETIC_PCDET_INIT.replace("from .version import", "from .v import"))
    train = checkout / "tools" / "train.py"
    before = (init.read_bytes(), train.read_bytes())
    with pytest.raises(InputError, match="from .version import __version__.*not found"):
        apply_patch(checkout, cpu=True)
    assert (init.read_bytes(), train.read_bytes()) == before
    assert not (checkout / "pcdet" / "version.py").exists()


def test_not_a_checkout(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such folder"):
        apply_patch(tmp_path / "missing")
    with pytest.raises(InputError, match="no tools/train.py"):
        apply_patch(tmp_path)


def test_cli_round_trip(checkout: Path, capsys: pytest.CaptureFixture) -> None:
    path = checkout / "tools" / "train.py"
    init = make_pcdet(checkout)
    original = path.read_bytes()
    version = checkout / "pcdet" / "version.py"
    assert cli_main(["patch", str(checkout), "--check"]) == 1
    assert capsys.readouterr().out.splitlines()[0] == f"{path}: {NOT_APPLIED}"
    assert cli_main(["patch", str(checkout)]) == 0
    assert capsys.readouterr().out.strip() == f"{path}: applied"
    assert cli_main(["patch", str(checkout)]) == 0
    assert "already applied, nothing written" in capsys.readouterr().out
    assert cli_main(["patch", str(checkout), "--check"]) == 0  # train.py is all it needs
    assert cli_main(["patch", str(checkout), "--check", "--cpu"]) == 1  # not the CPU files
    capsys.readouterr()
    assert cli_main(["patch", str(checkout), "--cpu"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{path}: already applied, nothing written", f"{init}: applied", f"{version}: applied"]
    assert cli_main(["patch", str(checkout), "--check", "--cpu"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{path}: {APPLIED}", f"{init}: {APPLIED}", f"{version}: {APPLIED}"]
    assert cli_main(["patch", str(checkout), "--revert"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{path}: reverted", f"{init}: reverted", f"{version}: reverted"]
    assert path.read_bytes() == original and init.read_text() == SYNTHETIC_PCDET_INIT
    assert cli_main(["patch", str(checkout), "--revert"]) == 0
    assert "nothing to revert" in capsys.readouterr().out


def test_cli_refusal_names_file_and_anchor(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = make_checkout(tmp_path, SYNTHETIC_TRAIN.replace("def main(", "def run("))
    assert cli_main(["patch", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"st3d-ld: error: {path}: cannot patch: anchor 'def main(' not found")


def test_readme_quotes_the_inserted_blocks() -> None:
    readme = (REPO / "patches" / "README.md").read_text()
    assert st3d_patch.TARGET_COMMIT in readme
    for insertion in INSERTIONS:
        assert render_block(insertion) in readme
        assert insertion.anchor.name in readme
    for insertion in CPU_INSERTIONS:
        assert render_block(insertion, indent="") in readme
        assert insertion.anchor.name in readme
