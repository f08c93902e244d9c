"""The project's own exception types: bad user input, which the CLI prints cleanly and exits
non-zero on, and a training run that diverged."""
from __future__ import annotations

from typing import Mapping


class InputError(ValueError):
    """A user-supplied file, argument or config value is unusable; the message names it and why."""


class NonFiniteLossError(FloatingPointError):
    """A training step produced a NaN or infinite loss term or gradient norm. The trainer raises
    it before the optimiser step, so no weights, checkpoint or result of that step exist; the
    attributes say where (``run``: the checkpoint folder or a description, ``epoch`` and
    ``iteration`` counted from 1) and ``terms`` holds every loss term and the gradient norm."""

    def __init__(self, run: str, epoch: int, iteration: int, terms: Mapping[str, float]) -> None:
        self.run, self.epoch, self.iteration = run, epoch, iteration
        self.terms = dict(terms)
        listed = ", ".join(f"{name}={value:.6g}" for name, value in self.terms.items())
        super().__init__(f"{run}: non-finite loss at epoch {epoch}, iteration {iteration} "
                         f"({listed}); the step was not applied and nothing of it was saved, "
                         "the newest checkpoint is from before it")
