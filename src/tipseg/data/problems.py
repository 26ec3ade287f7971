"""One code path for reading and validating: a reader reports each problem to a :class:`ProblemLog`.

A strict log (the default, used when loading data for training) raises the first problem as a
:class:`~tipseg.errors.DataFormatError`; a collecting log (used by ``tipseg validate``) records every
problem and lets the reader skip the bad row / shape / file and go on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tipseg.errors import DataFormatError, TipsegError


@dataclass(frozen=True)
class Problem:
    """One problem: ``where`` is a file, optionally with ``:line``; ``message`` names the field."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass
class ProblemLog:
    collect: bool = False
    problems: list[Problem] = field(default_factory=list)

    def report(self, message: str, where: str | Path, cls: type[TipsegError] = DataFormatError) -> None:
        """Record a problem (collecting) or raise it as ``cls`` (strict)."""
        if not self.collect:
            raise cls(message, where)
        self.problems.append(Problem(str(where), message))

    def add(self, err: TipsegError) -> None:
        """Record (collecting) or re-raise (strict) an error raised by other code."""
        if not self.collect:
            raise err
        self.problems.append(Problem(err.where or "", err.problem))

    def __len__(self) -> int:
        return len(self.problems)


def strict() -> ProblemLog:
    return ProblemLog(collect=False)


def at_line(path: str | Path, line: int) -> str:
    """``path:line`` (1-based line in the file; the CSV header is line 1)."""
    return f"{path}:{line}"


def read_mapping(path: str | Path, parse: Callable[[str], object], parse_errors: tuple[type[Exception], ...],
                 kind: str, log: ProblemLog) -> dict | None:
    """Read a text file holding one mapping (YAML / JSON); problems are reported, None returned."""
    try:
        data = parse(Path(path).read_text())
    except FileNotFoundError:
        log.report("file not found", path)
        return None
    except OSError as err:
        log.report(f"cannot read ({err.strerror or err})", path)
        return None
    except (*parse_errors, UnicodeDecodeError) as err:
        log.report(f"not valid {kind} ({' '.join(str(err).split())})", path)
        return None
    if not isinstance(data, dict):
        log.report(f"expected a {kind} mapping at the top level", path)
        return None
    return data
