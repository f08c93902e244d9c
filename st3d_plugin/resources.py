"""Where the built-in data lives: the repository's ``configs/`` and ``patches/`` folders.

Both stay at the repository root, outside the package, so a path computed from ``__file__`` finds
them only in a source checkout or an editable install (``pip install -e .``, the Makefile's); a
plain ``pip install .`` copies just the package. setup.py therefore also ships them inside it, as
``st3d_plugin/_data/configs`` and ``st3d_plugin/_data/patches``, found here through
``importlib.resources``. The shipped copy wins when present (it is there only in an installed
package); otherwise the repository's folder is used, so editing a config in a checkout takes
effect at once. Every caller gets its paths from this module.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

PACKAGE = "st3d_plugin"
DATA = "_data"  # st3d_plugin/_data/<name> in an installed package (setup.py's package_dir)
NAMES = ("configs", "patches")
REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout, when this file is in one


class ResourceError(RuntimeError):
    """The built-in data cannot be found, or not as files on disk; the message says which."""


def _data_dir(name: str) -> Path:
    if name not in NAMES:
        raise ValueError(f"unknown built-in data folder {name!r}; known: {list(NAMES)}")
    shipped = files(PACKAGE) / DATA / name
    if shipped.is_dir():
        if not isinstance(shipped, Path):  # e.g. a package imported from a zip file
            raise ResourceError(
                f"st3d_plugin's built-in {name}/ are in {shipped}, which is not a folder on "
                "disk; install the package as files (pip install) rather than zipped")
        return shipped
    checkout = REPO_ROOT / name
    if checkout.is_dir():
        return checkout
    raise ResourceError(
        f"st3d_plugin's built-in {name}/ not found: neither {DATA}/{name} in the installed "
        f"package nor {checkout} of a source checkout; reinstall the package (pip install .)")


def config_dir(*parts: str) -> Path:
    """The built-in ``configs/`` folder, or ``configs/<parts...>`` (a real path on disk)."""
    return _data_dir("configs").joinpath(*parts)


def patch_dir(*parts: str) -> Path:
    """The built-in ``patches/`` folder, or ``patches/<parts...>`` (a real path on disk)."""
    return _data_dir("patches").joinpath(*parts)
