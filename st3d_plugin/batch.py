"""Run a batch of independent items (frames, scans), finish every good one, list every bad one.

One bad sweep among 7,481 should not stop the other 7,480: ``run_items`` catches each item's
exception, records its reason and goes on, in this process or in a worker pool; the caller then
decides what a partial result means (no completion marker) and ``report`` lists the failures and
gives the exit code. ``fail_fast=True`` keeps the old behaviour: the first item's exception
propagates unchanged (its traceback too), and the pool is stopped.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Callable, List, Optional, Sequence, TextIO, Tuple

from st3d_plugin.errors import InputError

EXIT_SOME_FAILED = 3  # distinct from 1 (a crash's traceback) and 2 (InputError: nothing done)


@dataclass(frozen=True)
class Failure:
    """One bad item: its name and a one-line reason that names it."""

    item: str
    reason: str


@dataclass
class BatchResult:
    """What ``run_items`` did: one value per job (None where it failed), failures in job order."""

    names: List[str]
    values: List[Any]
    failures: List[Failure] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def done(self) -> int:
        return len(self.names) - len(self.failures)

    def summary(self, what: str = "items") -> str:
        """The failures, one per line, under a count of them."""
        lines = [f"{len(self.failures)} of {len(self.names)} {what} failed:"]
        lines += [f"  {f.reason}" for f in self.failures]
        return "\n".join(lines)


class ItemsFailed(InputError):
    """Raised by library callers (``sim.dataset.generate``) after every good item is done; an
    InputError, so that a caller which does not handle it still prints one clear message."""

    def __init__(self, result: BatchResult, what: str = "items") -> None:
        super().__init__(result.summary(what))
        self.result = result
        self.what = what


def reason(name: str, exc: BaseException) -> str:
    """``name: message`` on one line; InputErrors already name their file, others get their type
    (a bug's ``ZeroDivisionError`` should not read like a bad file)."""
    text = " ".join(str(exc).splitlines()) or repr(exc)
    if not isinstance(exc, InputError):
        text = f"{type(exc).__name__}: {text}"
    return text if text.startswith(name) else f"{name}: {text}"


def _guarded(task: Tuple[Callable[[Any], Any], int, str, Any, bool]) -> Tuple[int, bool, Any]:
    """(position, ok, value or reason) of one job; module level so that a Pool can pickle it."""
    work, position, name, job, fail_fast = task
    if fail_fast:
        return position, True, work(job)
    try:
        return position, True, work(job)
    except Exception as exc:  # noqa: BLE001 - every item error is listed; Ctrl-C still stops
        return position, False, reason(name, exc)


def run_items(work: Callable[[Any], Any], jobs: Sequence[Any], names: Sequence[str], *,
              fail_fast: bool = False, workers: int = 1, context: str = "spawn",
              initializer: Optional[Callable[..., None]] = None, initargs: tuple = (),
              on_done: Optional[Callable[[], Any]] = None) -> BatchResult:
    """``work(job)`` for every job, here or in a pool of ``workers`` processes (``work`` and
    ``initializer`` must then be module-level functions); ``on_done`` is called after each item,
    good or bad (a progress bar's update)."""
    if len(names) != len(jobs):
        raise ValueError(f"{len(jobs)} jobs but {len(names)} names")
    tasks = [(work, i, name, job, fail_fast) for i, (name, job) in enumerate(zip(names, jobs))]
    values: List[Any] = [None] * len(tasks)
    reasons: dict = {}

    def collect(outcome: Tuple[int, bool, Any]) -> None:
        position, ok, value = outcome
        if ok:
            values[position] = value
        else:
            reasons[position] = value
        if on_done is not None:
            on_done()

    if workers > 1 and len(tasks) > 1:
        from multiprocessing import get_context

        with get_context(context).Pool(min(workers, len(tasks)), initializer=initializer,
                                       initargs=initargs) as pool:
            for outcome in pool.imap_unordered(_guarded, tasks):
                collect(outcome)
    else:
        if initializer is not None:
            initializer(*initargs)
        for task in tasks:
            collect(_guarded(task))
    failures = [Failure(names[i], reasons[i]) for i in sorted(reasons)]
    return BatchResult(list(names), values, failures)


def report(result: BatchResult, what: str = "items", hint: str = "",
           stream: Optional[TextIO] = None) -> int:
    """Print the failures (if any) to stderr; the command's exit code: 0, or EXIT_SOME_FAILED."""
    if result.ok:
        return 0
    stream = sys.stderr if stream is None else stream
    print(f"st3d-ld: {result.summary(what)}", file=stream)
    if hint:
        print(f"st3d-ld: {hint}", file=stream)
    return EXIT_SOME_FAILED
