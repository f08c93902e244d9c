"""Specs for the data pipeline's key tables, in ``config.resolve_keys``'s (default, check, what
the check wants) form.

The dataset, the augmentor, the processor and gt_sampling each declare their keys once, as a
table of these specs next to the code that uses them, so every value is checked (type and
range) when the config is read in the main process, and a bad one is an InputError naming its
dotted key, instead of a crash inside a loader worker. Numbers are Python or numpy numbers, never
bools or strings: YAML reads ``'0.5'`` and ``1e-3`` as strings, which would otherwise pass as far
as the first ``float()`` or comparison in a worker.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping, Optional, Sequence, Tuple

from easydict import EasyDict

from st3d_plugin.checks import is_int, is_list, is_number  # the predicates' one home
from st3d_plugin.config import REQUIRED, KeyTable, resolve_keys
from st3d_plugin.errors import InputError

Spec = Tuple[Any, Callable[[Any], bool], str]
_COUNT_WORDS = {2: "two", 3: "three", 6: "six"}


def _bounds(low: Optional[float], high: Optional[float], low_open: bool
            ) -> Tuple[Callable[[Any], bool], str]:
    """A bound test on one number and its words ('in [0, 1]', '> 0', '>= 1', '')."""
    def inside(value: Any) -> bool:
        above = low is None or (value > low if low_open else value >= low)
        return above and (high is None or value <= high)

    if low is not None and high is not None:
        words = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
    elif low is not None:
        words = f"{'>' if low_open else '>='} {low:g}"
    else:
        words = "" if high is None else f"<= {high:g}"
    return inside, words


def _words(*parts: str) -> str:
    return " ".join(part for part in parts if part)


def number(default: Any = REQUIRED, *, low: Optional[float] = None,
           high: Optional[float] = None, low_open: bool = False, note: str = "") -> Spec:
    inside, words = _bounds(low, high, low_open)
    return default, lambda v: is_number(v) and inside(v), _words("a number", words, note)


def integer(default: Any = REQUIRED, *, low: Optional[int] = None, note: str = "") -> Spec:
    inside, words = _bounds(low, None, False)
    return default, lambda v: is_int(v) and inside(v), _words("an integer", words, note)


def flag(default: Any = REQUIRED) -> Spec:
    """A YAML bool: the string 'False' would be truthy."""
    return default, lambda v: isinstance(v, bool), "True or False"


def text(default: Any = REQUIRED, *, choices: Optional[Sequence[str]] = None) -> Spec:
    if choices is not None:
        return default, lambda v: v in choices, f"one of {list(choices)}"
    return default, lambda v: isinstance(v, str) and bool(v), "a non-empty string"


def numbers_list(count: int, default: Any = REQUIRED, *, low: Optional[float] = None,
                 low_open: bool = False, integral: bool = False, note: str = "") -> Spec:
    """Exactly ``count`` numbers (integers with ``integral``), each within the bound."""
    inside, words = _bounds(low, None, low_open)
    kind = is_int if integral else is_number

    def check(value: Any) -> bool:
        return is_list(value) and len(value) == count and all(kind(v) and inside(v)
                                                              for v in value)
    noun = "integers" if integral else "numbers"
    return default, check, _words(_COUNT_WORDS.get(count, str(count)), noun, words, note)


def interval(default: Any = REQUIRED, *, low: Optional[float] = None,
             high: Optional[float] = None, low_open: bool = False, symmetric: bool = False,
             note: str = "") -> Spec:
    """A range [a, b] with a <= b, both within the bound; with ``symmetric`` a number v >= 0 too,
    meaning [-v, v] (OpenPCDet's rotation ranges)."""
    inside, words = _bounds(low, high, low_open)

    def check(value: Any) -> bool:
        if symmetric and is_number(value):
            return value >= 0 and inside(-value) and inside(value)
        return is_list(value) and len(value) == 2 and all(is_number(v) and inside(v)
                                                          for v in value) \
            and value[0] <= value[1]
    wanted = _words("[low, high] of numbers", words, "with low <= high")
    if symmetric:
        wanted += ", or a number v >= 0 meaning [-v, v]"
    return default, check, _words(wanted, note)


def names(default: Any = REQUIRED, *, choices: Optional[Sequence[str]] = None,
          distinct: bool = False, nonempty: bool = False, what: str = "names") -> Spec:
    """A list of non-empty strings, each among ``choices`` when given."""
    def check(value: Any) -> bool:
        return is_list(value) and (len(value) > 0 or not nonempty) \
            and all(isinstance(v, str) and v and (choices is None or v in choices)
                    for v in value) and (not distinct or len(set(value)) == len(value))
    wanted = _words("a", "non-empty" if nonempty else "", "list of",
                    "distinct" if distinct else "", what)
    return default, check, wanted + (f" among {list(choices)}" if choices is not None else "")


def named_entries(what: str) -> Spec:
    """AUG_CONFIG_LIST, DATA_PROCESSOR: a list of mappings, each with its NAME."""
    return (), lambda v: is_list(v) and all(isinstance(e, Mapping) and "NAME" in e for e in v), \
        f"a list of {what}, each a mapping with a NAME"


def check_value(value: Any, spec: Spec, where: str) -> None:
    """One value against its spec, outside a table (a block that is itself a list)."""
    if not spec[1](value):
        raise InputError(f"{where}={value!r} should be {spec[2]}")


def resolve_entry(entry: Mapping[str, Any], table: KeyTable, where: str) -> EasyDict:
    """A NAME-d list entry (an augmentation op, a processor step) against its NAME's table:
    NAME, then every key of the table with its default filled in."""
    keys = resolve_keys({k: v for k, v in entry.items() if k != "NAME"}, table, where)
    return EasyDict(NAME=entry["NAME"], **keys)
