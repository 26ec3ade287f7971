"""One code path for reading and validating: a reader reports each problem to a :class:`ProblemLog`.

A strict log (the default, used when loading data for training) raises the first problem as a
:class:`~tipseg.errors.DataFormatError`; a collecting log (used by ``tipseg validate``) records every
problem and lets the reader skip the bad row / shape / file and go on.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterator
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
        message = one_line(message)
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


def one_line(text: str, limit: int = 1000) -> str:
    """A message that stays one line however odd the file content it quotes (newlines escaped, cut at ``limit``)."""
    text = str(text).replace("\r\n", "\\n").replace("\n", "\\n").replace("\r", "\\r")
    return text if len(text) <= limit else text[:limit] + f"... ({len(text) - limit} more characters)"


def strict() -> ProblemLog:
    return ProblemLog(collect=False)


def at_line(path: str | Path, line: int) -> str:
    """``path:line`` (1-based line in the file; the CSV header is line 1)."""
    return f"{path}:{line}"


def decode_text(raw: bytes) -> str:
    """UTF-8 text, without a leading byte order mark; raises UnicodeDecodeError."""
    return raw.decode("utf-8-sig")


def utf16_hint(raw: bytes) -> str:
    return "; UTF-16? save it as UTF-8" if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else ""


def read_mapping(path: str | Path, parse: Callable[[str], object], parse_errors: tuple[type[Exception], ...],
                 kind: str, log: ProblemLog) -> dict | None:
    """Read a text file holding one mapping (YAML / JSON); problems are reported, None returned.

    The text is UTF-8; a UTF-8 byte order mark (as Windows tools write it) is skipped."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        log.report("file not found", path)
        return None
    except OSError as err:
        log.report(f"cannot read ({err.strerror or err})", path)
        return None
    if not raw.strip():
        log.report(f"empty file; expected a {kind} mapping", path)
        return None
    try:
        data = parse(decode_text(raw))
    except UnicodeDecodeError as err:
        log.report(f"not UTF-8 text ({err.reason} at byte {err.start}){utf16_hint(raw)}", path)
        return None
    except (*parse_errors, RecursionError, ValueError) as err:
        msg = "nested too deeply" if isinstance(err, RecursionError) else " ".join(str(err).split())
        log.report(f"not valid {kind} ({msg[:300]})", path)
        return None
    if not isinstance(data, dict):
        log.report(f"expected a {kind} mapping at the top level", path)
        return None
    return data


def read_csv(path: str | Path, what: str, log: ProblemLog) -> Iterator[list[str]] | None:
    """The rows of a UTF-8 CSV file (a byte order mark is skipped), or None after a reported problem.

    Text that is not UTF-8, and CSV the csv module cannot parse (e.g. an over-long field), are reported
    naming the file (and line) instead of raising."""
    try:
        raw = Path(path).read_bytes()
    except OSError as err:
        log.report(f"cannot read {what} ({err.strerror or err})", path)
        return None
    try:
        text = decode_text(raw)
    except UnicodeDecodeError as err:
        log.report(f"not UTF-8 text ({err.reason} at byte {err.start}){utf16_hint(raw)}", path)
        return None
    return _csv_rows(csv.reader(io.StringIO(text, newline="")), path, log)


def _csv_rows(reader, path, log: ProblemLog) -> Iterator[list[str]]:
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as err:
            log.report(f"not valid CSV ({err}); the rest of the file is not read", at_line(path, reader.line_num))
            return
        yield row


def inside(path: str | Path, root: str | Path) -> bool:
    """Whether ``path`` (after ``..`` and symbolic links) lies inside ``root``; False for a path the OS
    cannot even resolve (a NUL byte, a symlink loop)."""
    try:
        return Path(path).resolve().is_relative_to(Path(root).resolve())
    except (OSError, ValueError, RuntimeError):
        return False
