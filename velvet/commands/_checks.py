"""Checks shared by the subcommands: numbers from the command line, output paths, the busy-timeout option.

Everything here runs before a command starts its work, so a bad value costs the user a second,
not the minutes of a scan or a plan.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..fileio import check_distinct, check_output_path, config_path_for, database_files

#: Writers wait this long by default for another process's write to end, seconds. A scan or a plan
#: that has worked for minutes should not be thrown away because `velvet db remove` runs meanwhile;
#: the wait is logged, and --busy-timeout changes it.
CLI_BUSY_TIMEOUT_S = 60.0
#: Largest seed accepted: numpy's SeedSequence takes non-negative integers; 2**63 keeps it a C long.
MAX_SEED = 2**63 - 1


def add_busy_timeout(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--busy-timeout", type=float, default=CLI_BUSY_TIMEOUT_S, metavar="SECONDS",
                        help="wait this long for another process writing the database, seconds "
                             f"(default {CLI_BUSY_TIMEOUT_S:g}; 0 = do not wait)")


def busy_timeout(args: argparse.Namespace) -> float:
    value = args.busy_timeout
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"--busy-timeout must be a finite number of seconds >= 0, got {value}")
    return float(value)


def positive_finite(value: float, option: str, *, unit: str = "") -> float:
    """``value`` if it is a finite number > 0, else ConfigError naming ``option``."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} must be a finite number > 0{' ' + unit if unit else ''}, got {value}")
    return float(value)


def at_least(value: int | None, option: str, minimum: int, why: str = "") -> None:
    if value is not None and value < minimum:
        raise ConfigError(f"{option} must be >= {minimum}, got {value}{'; ' + why if why else ''}")


def check_seed(seed: int) -> int:
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"--seed must be an integer from 0 to {MAX_SEED}, got {seed}")
    return seed


def check_outputs(outputs: dict[str, Path | None], *, db: Path | None = None, with_config: bool = False) -> None:
    """Validate output files before the work (see :func:`velvet.fileio.check_output_path`).

    ``outputs`` maps the option that named a file to the file; with ``with_config`` each also gets
    the ``<file>.config.json`` written beside it. None of them may be the database ``db`` or its side files.
    """
    protected = database_files(db) if db is not None else []
    every: dict[str, Path | None] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        every[what] = path
        if with_config:
            every[f"the config beside {what}"] = config_path_for(path)
    for what, path in every.items():
        check_output_path(path, what=what, protected=protected)
    check_distinct(every)


def print_json(value: Any) -> None:
    """One machine-readable summary line on stdout."""
    print(json.dumps(value, sort_keys=True), file=sys.stdout)
