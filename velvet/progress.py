"""Progress bars for long work (tqdm on stderr).

Library code wraps long loops in :func:`track`; bars are shown only when stderr is a terminal or
VELVET_PROGRESS=1, and never when VELVET_PROGRESS=0, so logs and CI output stay clean.
"""

from __future__ import annotations

import os
import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

__all__ = ["track", "progress_enabled"]


def progress_enabled() -> bool:
    setting = os.environ.get("VELVET_PROGRESS")
    if setting is not None:
        return setting not in ("0", "", "false", "no")
    return sys.stderr.isatty()


def track(iterable: Iterable[T], *, description: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Iterate over ``iterable`` with a progress bar labelled ``description``."""
    if not progress_enabled():
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(iterable, desc=description, total=total, unit=unit, file=sys.stderr, leave=False,
                    dynamic_ncols=True)
