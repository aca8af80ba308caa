"""Progress bars for long work (tqdm on stderr).

Library code wraps long loops in :func:`track`; bars are shown only when stderr is a terminal or
VELVET_PROGRESS=1, and never when VELVET_PROGRESS=0, so logs and CI output stay clean.
"""

from __future__ import annotations

import os
import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

__all__ = ["track", "stages", "Stages", "progress_enabled"]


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


class Stages:
    """A progress bar over the named stages of one long step (see :func:`stages`)."""

    def __init__(self, bar) -> None:
        self._bar = bar

    def start(self, name: str) -> None:
        """Show that stage ``name`` is running (the bar advances when the next one starts)."""
        if self._bar is not None:
            if self._bar.n or self._bar.postfix:
                self._bar.update(1)
            self._bar.set_postfix_str(name, refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.update(self._bar.total - self._bar.n)
            self._bar.close()

    def __enter__(self) -> "Stages":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def stages(*, description: str, total: int) -> Stages:
    """A live bar for a step made of ``total`` stages that each run without a loop to track (e.g. meshing).

    Usage::

        with stages(description="meshing", total=3) as bar:
            bar.start("marching tetrahedra"); ...
            bar.start("clean-up"); ...
    """
    if not progress_enabled():
        return Stages(None)
    from tqdm import tqdm

    return Stages(tqdm(total=total, desc=description, unit="stage", file=sys.stderr, leave=False,
                       dynamic_ncols=True))
