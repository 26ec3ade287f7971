"""Progress bars that stay quiet when stdout/stderr is not a terminal (CI, pipes, `--json`)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

T = TypeVar("T")


def _interactive() -> bool:
    return sys.stderr.isatty()


def track(items: Iterable[T], description: str, total: int | None = None, enabled: bool | None = None) -> Iterator[T]:
    """Iterate over ``items`` with a progress bar on stderr (only on a terminal, unless ``enabled``)."""
    enabled = _interactive() if enabled is None else enabled
    if not enabled:
        yield from items
        return
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    # on stderr: rich's default console is stdout, where the bar would corrupt `--json` or a redirected result
    with Progress(*columns, console=Console(stderr=True), transient=False, redirect_stdout=False) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)
