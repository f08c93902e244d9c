"""The edits that give an unmodified ST3D checkout ``tools/train.py --pretrain METHOD`` and,
with ``--cpu``, a run without CUDA.

Nothing of ST3D's code is stored here, only the few lines of it the edits are anchored on (a
function name, an argument-parser call, the line that loads ``--pretrained_model``, pcdet's
version import). Marked blocks of our own code go in beside those lines:

1. ``tools/train.py``, in ``parse_config()`` after ``parser.add_argument('--pretrained_model',
   ...)``: the options ``--pretrain`` (choices: the methods the pcdet entry point runs, written
   in as a literal so that train.py imports nothing of ours unless ``--pretrain`` is given) and
   ``--pretrain_cfg``;
2. ``tools/train.py``, in ``main()`` just before ``if args.pretrained_model is not None:`` (the
   model is built, not yet loaded, wrapped or trained): a call of
   ``st3d_plugin.integrations.pcdet_entry.pretrain``. It returns the checkpoint that ST3D's own
   next line then loads, or None when pretraining was the whole job;
3. with ``--cpu``, ``pcdet/__init__.py``, before ``from .version import __version__``: a call of
   :func:`st3d_plugin.integrations.pcdet_cpu.install` when CUDA is not available; and
   ``pcdet/version.py`` (which pcdet's setup.py generates) written when the checkout has none.

Applying twice changes nothing; revert removes exactly the inserted lines and the written file,
so the checkout is byte-identical to the original. A file whose anchors are missing or ambiguous
is refused, and nothing is written to any file.
"""
from __future__ import annotations

import io
import os
import re
import stat
import tokenize
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_bytes

TARGET_REPO = "CVMI-Lab/ST3D"
TARGET_COMMIT = "8100ff44a7a7c4e7087363eec101831b343a99b7"
TARGET_FILE = Path("tools") / "train.py"
CPU_FILE = Path("pcdet") / "__init__.py"
VERSION_FILE = Path("pcdet") / "version.py"

# The one entry point the hook calls, with ST3D's main() locals of these names as keywords, and
# the methods it runs, which are --pretrain's choices (both documented in patches/README.md).
ENTRY_MODULE = "st3d_plugin.integrations.pcdet_entry"
ENTRY_FUNCTION = "pretrain"
ENTRY_ARGUMENTS = ("args", "cfg", "model", "source_set", "logger", "output_dir")
PCDET_METHODS = ("lidar_distill",)
CPU_MODULE = "st3d_plugin.integrations.pcdet_cpu"

VERSION = 2
BEGIN_TAG = "# >>> st3d-ld patch"
END_TAG = "# <<< st3d-ld patch"
BEGIN = f"{BEGIN_TAG} v{VERSION}: added by `st3d-ld patch`, removed by `st3d-ld patch --revert` >>>"
END = f"{END_TAG} v{VERSION} <<<"
VERSION_MARKER = "# Written by `st3d-ld patch --cpu` (pcdet's setup.py generates this file); " \
    "`st3d-ld patch --revert` removes it"
VERSION_TEXT = f'{VERSION_MARKER}\n__version__ = "0.4.0+st3d-ld-cpu"\n'

NOT_APPLIED, APPLIED, OUTDATED = "not applied", "applied", "outdated"
OWN_FILE = "the checkout's own"  # a pcdet/version.py that setup.py (not the patch) wrote


@dataclass(frozen=True)
class Landmark:
    """A line of the target found by a pattern; ``name`` is how messages and docs quote it."""

    name: str
    pattern: "re.Pattern[str]"


@dataclass(frozen=True)
class Insertion:
    """One block of ``body`` lines, indented like ``anchor``, after its whole statement (``after``)
    or before its line. ``inside`` names the top-level function the anchor must be in (None: at
    module level), where every line of ``requires`` must precede it."""

    anchor: Landmark
    inside: Optional[Landmark]
    after: bool
    requires: Tuple[Landmark, ...]
    body: Tuple[str, ...]


@dataclass(frozen=True)
class PatchedFile:
    """A file of the checkout and the blocks it gets."""

    path: Path  # relative to the checkout
    insertions: Tuple[Insertion, ...]


def _landmark(name: str, pattern: str) -> Landmark:
    return Landmark(name, re.compile(pattern))


PARSE_CONFIG = _landmark("def parse_config(", r"def parse_config\(")
MAIN = _landmark("def main(", r"def main\(")
PRETRAINED_MODEL_ARGUMENT = _landmark(
    "parser.add_argument('--pretrained_model', ...)",
    r"[ \t]*parser\.add_argument\(\s*['\"]--pretrained_model['\"]")
BUILD_NETWORK = _landmark("model = build_network(", r"[ \t]*model = build_network\(")
LOAD_PRETRAINED_MODEL = _landmark("if args.pretrained_model is not None:",
                                  r"[ \t]*if args\.pretrained_model is not None:")
VERSION_IMPORT = _landmark("from .version import __version__",
                           r"from \.version import __version__\s*$")
TOP_LEVEL_DEF = re.compile(r"(async[ \t]+)?def[ \t]|class[ \t]")

_call = ", ".join(f"{name}={name}" for name in ENTRY_ARGUMENTS)
INSERTIONS = (
    Insertion(
        anchor=PRETRAINED_MODEL_ARGUMENT, inside=PARSE_CONFIG, after=True, requires=(),
        body=(
            f"parser.add_argument('--pretrain', type=str, default=None, "
            f"choices={list(PCDET_METHODS)!r},",
            "                    help='st3d_plugin pretraining run before training')",
            "parser.add_argument('--pretrain_cfg', type=str, default=None,",
            "                    help='st3d_plugin config of --pretrain (its configs/pcdet/...)')",
        )),
    Insertion(
        anchor=LOAD_PRETRAINED_MODEL, inside=MAIN, after=False, requires=(BUILD_NETWORK,),
        body=(
            "if args.pretrain is not None:",
            f"    from {ENTRY_MODULE} import {ENTRY_FUNCTION} as st3d_ld_pretrain",
            "    args.pretrained_model = st3d_ld_pretrain(",
            f"        {_call})",
            "    if args.pretrained_model is None:",
            "        return",
        )),
)
CPU_INSERTIONS = (
    Insertion(
        anchor=VERSION_IMPORT, inside=None, after=False, requires=(),
        body=(
            "import torch as _st3d_ld_torch",
            "if not _st3d_ld_torch.cuda.is_available():  # CPU ops, .cuda() kept on the CPU",
            f"    from {CPU_MODULE} import install as _st3d_ld_install_cpu",
            "    _st3d_ld_install_cpu()",
        )),
)
TRAIN_PATCH = PatchedFile(TARGET_FILE, INSERTIONS)
CPU_PATCH = PatchedFile(CPU_FILE, CPU_INSERTIONS)

_LINE = re.compile(r"[^\r\n]*(?:\r\n|\n|\r)|[^\r\n]+\Z")


def _lines(text: str) -> List[str]:
    """Lines with their own endings (\\n, \\r\\n or \\r), so joining them gives ``text`` back."""
    return _LINE.findall(text)


def _ending(line: str) -> str:
    return line[len(line.rstrip("\r\n")):]


def render_block(insertion: Insertion, indent: str = "    ", newline: str = "\n") -> str:
    """The marked block as it is written (docs quote it verbatim)."""
    body = [BEGIN, *insertion.body, END]
    return "".join((indent + line if line else "") + newline for line in body)


def strip_blocks(text: str, source: str) -> str:
    """``text`` without any st3d-ld block (of any version): the original file."""
    kept: List[str] = []
    begin = None
    for number, line in enumerate(_lines(text), start=1):
        stripped = line.strip()
        if stripped.startswith(BEGIN_TAG):
            if begin is not None:
                raise InputError(f"{source}:{number}: st3d-ld block opened again before the one "
                                 f"of line {begin} was closed; fix the file by hand")
            begin = number
        elif stripped.startswith(END_TAG):
            if begin is None:
                raise InputError(f"{source}:{number}: st3d-ld block end without a begin; "
                                 "fix the file by hand")
            begin = None
        elif begin is None:
            kept.append(line)
    if begin is not None:
        raise InputError(f"{source}:{begin}: st3d-ld block is never closed ({END_TAG} ... missing);"
                         " fix the file by hand")
    return "".join(kept)


def _find(lines: List[str], landmark: Landmark, source: str) -> int:
    """Index of the one line that matches ``landmark``."""
    hits = [i for i, line in enumerate(lines) if landmark.pattern.match(line)]
    if not hits:
        raise InputError(
            f"{source}: cannot patch: anchor {landmark.name!r} not found (the patch targets "
            f"{TARGET_REPO} {TARGET_COMMIT[:7]}); nothing written")
    if len(hits) > 1:
        where = ", ".join(str(i + 1) for i in hits)
        raise InputError(f"{source}: cannot patch: anchor {landmark.name!r} is ambiguous (lines "
                         f"{where}); nothing written")
    return hits[0]


def _enclosing_def(lines: List[str], index: int) -> int:
    """Index of the top-level ``def``/``class`` that line ``index`` belongs to, or -1."""
    for i in range(index, -1, -1):
        if TOP_LEVEL_DEF.match(lines[i]):
            return i
    return -1


def _statement_ends(text: str, source: str) -> List[int]:
    """0-based indices of the lines where a logical Python line ends."""
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(text, newline=None).readline))
    except (tokenize.TokenError, SyntaxError) as exc:
        raise InputError(f"{source}: cannot patch: not valid Python ({exc}); nothing written") \
            from exc
    return sorted({tok.start[0] - 1 for tok in tokens if tok.type == tokenize.NEWLINE})


def _position(lines: List[str], ends: List[int], insertion: Insertion,
              source: str) -> Tuple[int, str]:
    """The line index the block goes before, and the anchor line, after checking where the
    anchor sits."""
    anchor = _find(lines, insertion.anchor, source)
    function = -1 if insertion.inside is None else _find(lines, insertion.inside, source)
    if _enclosing_def(lines, anchor) != function:
        where = "at module level" if insertion.inside is None else \
            f"inside {insertion.inside.name!r}"
        raise InputError(f"{source}: cannot patch: anchor {insertion.anchor.name!r} (line "
                         f"{anchor + 1}) is not {where}; nothing written")
    for required in insertion.requires:
        line = _find(lines, required, source)
        if not function < line < anchor:
            raise InputError(f"{source}: cannot patch: {required.name!r} (line {line + 1}) should "
                             f"come before {insertion.anchor.name!r} (line {anchor + 1}) in "
                             f"{insertion.inside.name!r}; nothing written")
    if not insertion.after:
        return anchor, lines[anchor]
    last = next((end for end in ends if end >= anchor), None)
    if last is None or not _ending(lines[last]):
        raise InputError(f"{source}: cannot patch: the statement at line {anchor + 1} does not end "
                         "with a newline; nothing written")
    return last + 1, lines[anchor]


def apply_text(text: str, source: str, insertions: Tuple[Insertion, ...] = INSERTIONS) -> str:
    """``text`` with the current blocks in place (older blocks are replaced)."""
    original = strip_blocks(text, source)
    lines = _lines(original)
    ends = _statement_ends(original, source)
    placed = []
    for insertion in insertions:
        index, anchor_line = _position(lines, ends, insertion, source)
        indent = anchor_line[:len(anchor_line) - len(anchor_line.lstrip(" \t"))]
        placed.append((index, render_block(insertion, indent, _ending(anchor_line) or "\n")))
    for index, block in sorted(placed, reverse=True):
        lines.insert(index, block)
    return "".join(lines)


def text_status(text: str, source: str, insertions: Tuple[Insertion, ...] = INSERTIONS) -> str:
    """:data:`APPLIED`, :data:`OUTDATED` (blocks of another version) or :data:`NOT_APPLIED`."""
    if strip_blocks(text, source) == text:
        apply_text(text, source, insertions)  # refuses now, not at apply time, without anchors
        return NOT_APPLIED
    return APPLIED if apply_text(text, source, insertions) == text else OUTDATED


def checkout_root(st3d_dir: os.PathLike | str) -> Path:
    """``ST3D_DIR``, after checking it is a folder with ``tools/train.py``."""
    root = Path(st3d_dir)
    if not root.is_dir():
        raise InputError(f"ST3D_DIR={str(root)!r}: no such folder")
    if not (root / TARGET_FILE).is_file():
        raise InputError(f"ST3D_DIR={str(root)!r}: no {TARGET_FILE.as_posix()} in it; expected "
                         f"a {TARGET_REPO} checkout")
    return root


def target_path(st3d_dir: os.PathLike | str) -> Path:
    """``ST3D_DIR/tools/train.py``, after checking the checkout has it."""
    return checkout_root(st3d_dir) / TARGET_FILE


def _file(root: Path, relative: Path) -> Path:
    path = root / relative
    if not path.is_file():
        raise InputError(f"ST3D_DIR={str(root)!r}: no {relative.as_posix()} in it; expected a "
                         f"{TARGET_REPO} checkout")
    return path


def _read(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc


def _write(path: Path, text: str) -> None:
    """Atomic replace that keeps the file's permission bits."""
    mode = stat.S_IMODE(path.stat().st_mode)
    atomic_write_bytes(path, text.encode("utf-8"))
    os.chmod(path, mode)


@dataclass(frozen=True)
class PatchResult:
    """What a patch command found (``before``) and left (``after``) in ``path``."""

    path: Path
    before: str
    after: str

    @property
    def changed(self) -> bool:
        return self.before != self.after


def _version_state(path: Path) -> str:
    if not path.exists():
        return NOT_APPLIED
    return APPLIED if _read(path).startswith(VERSION_MARKER) else OWN_FILE


def _patched_files(cpu: bool) -> Tuple[PatchedFile, ...]:
    return (TRAIN_PATCH, CPU_PATCH) if cpu else (TRAIN_PATCH,)


def apply_patch(st3d_dir: os.PathLike | str, cpu: bool = False) -> List[PatchResult]:
    """Add the ``--pretrain`` blocks (and, with ``cpu``, the CPU block and pcdet/version.py);
    a no-op where they are already there. Every file is checked before any is written."""
    root = checkout_root(st3d_dir)
    planned = []
    for patched in _patched_files(cpu):
        path = _file(root, patched.path)
        text = _read(path)
        before = text_status(text, str(path), patched.insertions)
        planned.append((path, before, apply_text(text, str(path), patched.insertions)))
    results = []
    for path, before, text in planned:
        if before != APPLIED:
            _write(path, text)
        results.append(PatchResult(path, before, APPLIED))
    if cpu:
        version = root / VERSION_FILE
        state = _version_state(version)
        if state == NOT_APPLIED:
            atomic_write_bytes(version, VERSION_TEXT.encode("utf-8"))
        results.append(PatchResult(version, state, OWN_FILE if state == OWN_FILE else APPLIED))
    return results


def _present(root: Path) -> List[Tuple[PatchedFile, Path]]:
    """The files of the checkout that the patch edits (a stand-in may lack pcdet/)."""
    candidates = ((patched, root / patched.path) for patched in (TRAIN_PATCH, CPU_PATCH))
    return [(patched, path) for patched, path in candidates if path.is_file()]


def revert_patch(st3d_dir: os.PathLike | str) -> List[PatchResult]:
    """Remove every st3d-ld block and the written pcdet/version.py, giving back the checkout as
    it was before :func:`apply_patch` (works even where the anchors were edited away since)."""
    root = checkout_root(st3d_dir)
    results = []
    for _, path in _present(root):
        text = _read(path)
        original = strip_blocks(text, str(path))
        if original == text:
            results.append(PatchResult(path, NOT_APPLIED, NOT_APPLIED))
            continue
        _write(path, original)
        results.append(PatchResult(path, APPLIED, NOT_APPLIED))
    version = root / VERSION_FILE
    state = _version_state(version)
    if state == APPLIED:
        version.unlink()
    results.append(PatchResult(version, state, OWN_FILE if state == OWN_FILE else NOT_APPLIED))
    return results


def check_patch(st3d_dir: os.PathLike | str) -> List[PatchResult]:
    """The state of every file the patch edits, without writing anything."""
    root = checkout_root(st3d_dir)
    results = []
    for patched, path in _present(root):
        state = text_status(_read(path), str(path), patched.insertions)
        results.append(PatchResult(path, state, state))
    version = root / VERSION_FILE
    state = _version_state(version)
    results.append(PatchResult(version, state, state))
    return results
