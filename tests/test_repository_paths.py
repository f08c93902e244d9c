"""No tracked file names a folder of one machine (issue 14, item 9): examples write under the
repository (output/...) and code finds its data through st3d_plugin/resources.py."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# a root folder of one machine (tmp, work, home, root, Users, mnt) where its slash starts the path,
# not where it continues one (output/tmp/, ../home/, ~/work/) or sits in a URL (removed first)
ABSOLUTE = re.compile(r"(?<![\w.~$/-])/(tmp|work|home|root|Users|mnt)/")
URL = re.compile(r"\b[a-zA-Z][a-zA-Z0-9+.-]*://\S+")


def tracked_files() -> list[str]:
    try:
        listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z"], capture_output=True,
                                check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"git cannot list the tracked files here: {exc}")
    return [name for name in listed.decode().split("\0") if name]


def absolute_paths(text: str) -> list[tuple[int, str]]:
    return [(number, line.strip()) for number, line in enumerate(text.splitlines(), 1)
            if ABSOLUTE.search(URL.sub("", line))]


def test_the_pattern():
    root = "/"  # the examples are built here, so that this file holds no machine path itself
    assert absolute_paths(f"a\n--output {root}tmp/x\n'{root}home/me/data'\n") == \
        [(2, f"--output {root}tmp/x"), (3, f"'{root}home/me/data'")]
    assert not absolute_paths(f"output/tmp/x ../home/y ~/work/z https:/{root}github.com/home/x "
                              f"{root}data/")


def test_no_tracked_file_names_a_machine_path():
    found = []  # this file included: its examples hold no machine path
    for name in tracked_files():
        path = REPO / name
        if not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:  # binary
            continue
        found += [f"{name}:{number}: {line}" for number, line in absolute_paths(text)]
    assert not found, "absolute machine paths (use a repository-relative folder):\n" + \
        "\n".join(found)
