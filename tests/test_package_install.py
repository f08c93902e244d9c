"""The built-in configs and patches survive a non-editable install (st3d_plugin/resources.py).

``pip install .`` copies only the package, so a path computed from ``__file__`` to the
repository's ``configs/`` finds nothing there; setup.py ships the folders inside the package.
The install test builds a wheel from a copy of the repository (so no build/ or *.egg-info lands
in the checkout), installs it into a temporary folder with ``pip --target`` and runs the CLI from
another folder with only that folder on PYTHONPATH. It takes about 7 s on 2 cores: the build, a
few interpreter starts, and the tiny kitti_like preset (6 frames, about 2 s).
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import st3d_plugin
from st3d_plugin import resources

REPO = Path(__file__).resolve().parents[1]
IN_CHECKOUT = Path(st3d_plugin.__file__).resolve().parent == REPO / "st3d_plugin"
COPY_IGNORE = shutil.ignore_patterns(".git", ".venv", "output", "data", "build", "dist",
                                     "*.egg-info", "__pycache__", ".pytest_cache", ".cache")


def _can_build_offline() -> str:
    """Why a wheel cannot be built here without the network, or '' when it can."""
    if importlib.util.find_spec("pip") is None:
        return "pip is not installed in this interpreter"
    if importlib.util.find_spec("setuptools") is None:
        return "setuptools is not installed (needed by --no-build-isolation)"
    # setuptools >= 70.1 builds wheels itself, older ones need the wheel package; asked in a
    # child process, as importing setuptools here would replace distutils for the whole session
    probe = ("import importlib.util, setuptools\n"
             "ok = importlib.util.find_spec('setuptools.command.bdist_wheel') is not None\n"
             "raise SystemExit(0 if ok or importlib.util.find_spec('wheel') else 1)\n")
    if subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode != 0:
        return "neither setuptools' bdist_wheel nor the wheel package is installed"
    return ""


def copy_repository(source: Path, dest: Path) -> Path:
    """The repository's files (tracked and untracked-but-not-ignored ones) copied to ``dest``."""
    try:
        listed = subprocess.run(
            ["git", "-C", str(source), "ls-files", "-z", "--cached", "--others",
             "--exclude-standard"], capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        shutil.copytree(source, dest, ignore=COPY_IGNORE)
        return dest
    for name in filter(None, listed.decode().split("\0")):
        path = source / name
        if path.is_file():  # a tracked file deleted in the work tree is skipped
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, dest / name)
    return dest


def install(source: Path, target: Path) -> None:
    """``pip install --target``, non-editable, without the network."""
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
         "--quiet", "--target", str(target), str(source)],
        cwd=source, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"pip install failed:\n{result.stdout}\n{result.stderr}"


def run_installed(target: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``python ARGS`` that can import st3d_plugin only from ``target``: cwd is elsewhere and
    PYTHONPATH is ``target`` alone (the interpreter's site-packages still give torch, numpy)."""
    env = {key: value for key, value in os.environ.items()
           if key not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "ST3D_LD_DATA_DIR")}
    env["PYTHONPATH"] = str(target)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    reason = _can_build_offline()
    if reason:
        pytest.skip(f"cannot build the package offline: {reason}")
    tmp = tmp_path_factory.mktemp("install")
    source = copy_repository(REPO, tmp / "src")
    target = tmp / "target"
    install(source, target)
    return target


def test_installed_package_holds_the_data(installed, tmp_path):
    """The import and every data path come from the install, none from the repository."""
    code = (
        "import st3d_plugin\n"
        "from st3d_plugin import resources\n"
        "from st3d_plugin.beams.profiles import SENSOR_DIR\n"
        "from st3d_plugin.config import CONFIG_ROOT\n"
        "from st3d_plugin.integrations.st3d_kitti_configs import BLOCKS\n"
        "from st3d_plugin.run import RUN_PRESET_DIR, ST3D_CONFIGS\n"
        "from st3d_plugin.sim.presets import PRESET_DIR\n"
        "for path in (st3d_plugin.__file__, resources.config_dir(), resources.patch_dir(),\n"
        "             SENSOR_DIR, CONFIG_ROOT, BLOCKS, RUN_PRESET_DIR, ST3D_CONFIGS, PRESET_DIR):\n"
        "    print(path)\n")
    result = run_installed(installed, tmp_path, "-c", code)
    assert result.returncode == 0, result.stderr
    paths = [Path(line) for line in result.stdout.splitlines()]
    assert len(paths) == 9
    for path in paths:
        assert path.exists() and installed in path.parents, path
    for name in ("configs", "patches"):
        built_in = sorted(p.relative_to(REPO / name) for p in (REPO / name).rglob("*")
                          if p.is_file() and p.suffix in (".yaml", ".md"))
        shipped = installed / "st3d_plugin" / "_data" / name
        assert built_in and sorted(p.relative_to(shipped) for p in shipped.rglob("*")
                                   if p.is_file()) == built_in


def test_installed_cli_lists_profiles_and_simulates_a_preset(installed, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    listed = run_installed(installed, elsewhere, "-m", "st3d_plugin.cli.main", "beams",
                           "profiles")
    assert listed.returncode == 0, listed.stderr
    for profile in sorted(p.stem for p in (REPO / "configs" / "sensors").glob("*.yaml")):
        assert profile in listed.stdout, listed.stdout
    assert "kitti_hdl64e" in listed.stdout

    sim = tmp_path / "sim"
    made = run_installed(installed, elsewhere, "-m", "st3d_plugin.cli.main", "simulate",
                         "--preset", "kitti_like", "--size", "tiny", "--data-dir", str(sim),
                         "--workers", "1", "--quiet")
    assert made.returncode == 0, made.stderr
    sizes = yaml.safe_load((REPO / "configs" / "sim" / "kitti_like.yaml").read_text())["SIZES"]
    root = sim / "kitti_like" / "tiny"
    assert (root / "manifest.json").is_file()
    frames = sorted((root / "source" / "training" / "velodyne").glob("*.bin"))
    assert len(frames) == sizes["tiny"]["train"] + sizes["tiny"]["val"]
    assert not list(elsewhere.iterdir())  # nothing written to the current folder


@pytest.mark.skipif(not IN_CHECKOUT, reason="st3d_plugin is not imported from this checkout")
def test_checkout_uses_the_repository_folders():
    """A checkout or editable install reads configs/ and patches/ in place: edits apply at once."""
    assert resources.config_dir() == REPO / "configs"
    assert resources.config_dir("sensors", "vlp16.yaml").is_file()
    assert resources.patch_dir("kitti_st3d_self_train.yaml") == \
        REPO / "patches" / "kitti_st3d_self_train.yaml"


def test_missing_data_is_a_clear_error(monkeypatch, tmp_path):
    if (Path(st3d_plugin.__file__).parent / resources.DATA).is_dir():
        pytest.skip("st3d_plugin is an installed package: its shipped data is present")
    monkeypatch.setattr(resources, "REPO_ROOT", tmp_path)
    with pytest.raises(resources.ResourceError, match=r"built-in configs/ not found"):
        resources.config_dir("sensors")
    with pytest.raises(ValueError, match="unknown built-in data folder"):
        resources._data_dir("docs")
