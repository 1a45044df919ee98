"""Writing an experiment's outputs together: its CSV files, plots and report section.

`Staged(out, interrupted)` is a context manager whose value is a staging folder inside `out`.
Everything the experiment writes goes there first; when the block ends, every file in it
replaces `out`'s file of the same name, one `os.replace` each. So a Ctrl-C or a crash while
plotting (matplotlib's first import takes a second) never leaves a new CSV beside an old plot
or report: `out` keeps the last complete outputs, and the caller's journal still holds the
finished runs. A KeyboardInterrupt within the block becomes `interrupted()` (an
`ExperimentInterrupted`, which says how many runs are kept).

A SIGINT, SIGTERM or SIGHUP that comes while the files are moved is deferred, not blocked: the
kernel may hand a signal to any thread (numpy's among them), and Python then runs its handler in
the main one, so a signal mask would not hold it. The caller acts on it with `deliver_deferred()`
once it has done its own bookkeeping (removed the journal of a written experiment): SIGINT
raises `interrupted(written=True)` (so does any signal whose handler raises KeyboardInterrupt,
as `microbench.interrupts.signals_interrupt` installs), SIGTERM without a handler terminates as
it would have.

Staging folders a killed process left (`.staging-*`, untouched for `STALE_STAGING_S`) are
removed when the next one is made.

`Staged.report_section(marker, section)` puts one experiment's section into `out`'s report.md
(between `<!-- marker -->` and `<!-- /marker -->`, replaced, or added at the end) as the files
are moved in. The report is read and replaced under an exclusive lock of `out/.report.lock`, so
experiments finishing at the same moment into one folder (two terminals, `all` beside a rerun)
each keep their section.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: reports are then not locked against a concurrent writer
    fcntl = None  # type: ignore[assignment]

from ..interrupts import stop_signals
from ..outputs import remove_stale
from .journal import ExperimentInterrupted

REPORT = "report.md"
REPORT_LOCK = ".report.lock"
STAGING_PREFIX = ".staging-"
#: A staging folder untouched this long was left by a killed process (writing takes seconds).
STALE_STAGING_S = 600.0


class Staged:
    """The staging folder of one experiment's outputs in `out` (module docstring)."""

    def __init__(self, out: Path, interrupted: Callable[..., ExperimentInterrupted]) -> None:
        self.out = Path(out)
        self.interrupted = interrupted
        #: (signal, the handler it would have met) that came while the files were moved
        self.deferred: tuple[int, object] | None = None
        self.path: Path | None = None
        self._section: tuple[str, str] | None = None

    def report_section(self, marker: str, section: str) -> None:
        """Put `section` into report.md under `marker` when the outputs are moved in."""
        self._section = (marker, section)

    def __enter__(self) -> Path:
        remove_stale(self.out, f"{STAGING_PREFIX}*", STALE_STAGING_S)
        self.path = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.out))
        return self.path

    def __exit__(self, kind, exc, tb) -> bool:
        try:
            if exc is None:
                noted: list[tuple[int, object]] = []
                moved = None
                try:
                    with _report_locked(self.out) if self._section else contextlib.nullcontext():
                        if self._section:  # read now, under the lock: another's section stays
                            marker, section = self._section
                            (self.path / REPORT).write_text(
                                updated_report(self.out / REPORT, marker, section))
                        moved = _replace_all(self.path, self.out, noted)
                except KeyboardInterrupt as cut:  # a Ctrl-C waiting for the lock, or reading
                    if moved is None:  # nothing moved yet: the outputs are as they were
                        raise self.interrupted() from cut
                    moved = {"interrupted": True}  # as the lock was let go: all moved in
                self.deferred = noted[0] if noted else None
                if moved.get("interrupted"):  # a Ctrl-C just after the handlers were put back
                    self.deferred = self.deferred or (signal.SIGINT, signal.default_int_handler)
            elif isinstance(exc, KeyboardInterrupt) and not isinstance(exc, ExperimentInterrupted):
                raise self.interrupted() from exc
        finally:
            shutil.rmtree(self.path, ignore_errors=True)
        return False

    def deliver_deferred(self) -> None:
        """Act on a signal deferred while the outputs were moved into place, as its handler
        then would have (nothing for a signal the process ignores, or none)."""
        if self.deferred is None:
            return
        signum, handler = self.deferred
        self.deferred = None
        if handler == signal.SIG_IGN:
            return
        if signum == signal.SIGINT and handler is signal.default_int_handler:
            raise self.interrupted(written=True)
        if callable(handler):
            try:
                handler(signum, None)
            except KeyboardInterrupt as exc:  # a handler that stops the command (`Interrupted`)
                raise self.interrupted(written=True) from exc
        else:  # SIG_DFL: terminate as the signal would have
            signal.raise_signal(signum)


def updated_report(path: Path, marker: str, section: str) -> str:
    text = path.read_text() if path.exists() else "# microbench experiments\n\n"
    pattern = re.compile(rf"<!-- {re.escape(marker)} -->.*?<!-- /{re.escape(marker)} -->\n", re.S)
    block = f"<!-- {marker} -->\n{section}<!-- /{marker} -->\n"
    return pattern.sub(lambda _m: block, text) if pattern.search(text) else text + block + "\n"


@contextlib.contextmanager
def _report_locked(out: Path) -> Iterator[None]:
    """Hold the exclusive lock of `out`'s report (released when the process dies, too)."""
    if fcntl is None:
        yield
        return
    with open(out / REPORT_LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _replace_all(staging: Path, out: Path, noted: list) -> dict:
    """Move every file of `staging` into `out`, SIGINT, SIGTERM and SIGHUP (`stop_signals`)
    deferred: each that came meanwhile is appended to `noted` with the handler it would have
    met. A move that fails
    raises (OSError: the outputs may be mixed, and the error says which file; a deferred
    signal is dropped, the command failing anyway). Returns {"interrupted": True} when a
    KeyboardInterrupt came as the handlers were put back, after the last move."""
    previous: dict = {}
    if threading.current_thread() is threading.main_thread():
        for signum in stop_signals():
            previous[signum] = signal.signal(
                signum, lambda n, _frame: noted.append((n, previous.get(n))))
    try:
        for file in sorted(staging.iterdir()):
            os.replace(file, out / file.name)
    finally:
        restored = _restore_handlers(previous)  # SIGTERM first, SIGINT last
    return restored


def _restore_handlers(previous: dict) -> dict:
    state: dict = {}
    for signum in sorted(previous, key=lambda n: n == signal.SIGINT):
        try:
            signal.signal(signum, previous[signum])
        except KeyboardInterrupt:  # only SIGINT's own handler, back already, can raise here
            state["interrupted"] = True
    return state
