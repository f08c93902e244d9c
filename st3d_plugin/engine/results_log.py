"""Results for the user (an evaluation's AP table, an LD run's summary) as log records.

Library code never prints: it logs a result on :data:`RESULTS_LOGGER`, a child of the package's
logger, so it reaches the log file with everything else. The command line shows the records of
this logger on stdout as they are (``cli.train.setup_logging``) and keeps them off its stderr
console; a program that uses the library decides for itself where they go.
"""
from __future__ import annotations

import logging

RESULTS_LOGGER = "st3d_plugin.results"


def log_result(text: str) -> None:
    """One result, shown as ``print(text)`` shows it (the handler adds the line's end)."""
    logging.getLogger(RESULTS_LOGGER).info("%s", text)


def is_result(record: logging.LogRecord) -> bool:
    return record.name == RESULTS_LOGGER or record.name.startswith(RESULTS_LOGGER + ".")
