"""Writing an experiment's outputs together: its CSV files, plots and report section.

`Staged(out, interrupted)` is a context manager whose value is a staging folder inside `out`.
Everything the experiment writes goes there first; when the block ends, every file in it
replaces `out`'s file of the same name, one `os.replace` each. So a Ctrl-C or a crash while
plotting (matplotlib's first import takes a second) never leaves a new CSV beside an old plot
or report: `out` keeps the last complete outputs, and the caller's journal still holds the
finished runs. A KeyboardInterrupt within the block becomes `interrupted()` (an
`ExperimentInterrupted`, which says how many runs are kept).

A SIGINT or SIGTERM that comes while the files are moved is deferred, not blocked: the kernel
may hand a signal to any thread (numpy's among them), and Python then runs its handler in the
main one, so a signal mask would not hold it. The caller acts on it with `deliver_deferred()`
once it has done its own bookkeeping (removed the journal of a written experiment): SIGINT
raises `interrupted(written=True)`, SIGTERM terminates as it would have.

Staging folders a killed process left (`.staging-*`, untouched for `STALE_STAGING_S`) are
removed when the next one is made.

`updated_report(path, marker, section)` is report.md's text with one experiment's section
(between `<!-- marker -->` and `<!-- /marker -->`) replaced, or added at the end.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from .journal import ExperimentInterrupted

REPORT = "report.md"
STAGING_PREFIX = ".staging-"
#: A staging folder untouched this long was left by a killed process (writing takes seconds).
STALE_STAGING_S = 600.0


class Staged:
    """The staging folder of one experiment's outputs in `out` (module docstring)."""

    def __init__(self, out: Path, interrupted: Callable[..., ExperimentInterrupted]) -> None:
        self.out = Path(out)
        self.interrupted = interrupted
        self.deferred: int | None = None  # the signal that came while the files were moved
        self.path: Path | None = None

    def __enter__(self) -> Path:
        _remove_stale_staging(self.out)
        self.path = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.out))
        return self.path

    def __exit__(self, kind, exc, tb) -> bool:
        try:
            if exc is None:
                self.deferred = _replace_all(self.path, self.out)
            elif isinstance(exc, KeyboardInterrupt) and not isinstance(exc, ExperimentInterrupted):
                raise self.interrupted() from exc
        finally:
            shutil.rmtree(self.path, ignore_errors=True)
        return False

    def deliver_deferred(self) -> None:
        """Act on a signal deferred while the outputs were moved into place (or do nothing)."""
        if self.deferred == signal.SIGINT:
            raise self.interrupted(written=True)
        if self.deferred is not None:
            signal.raise_signal(self.deferred)


def updated_report(path: Path, marker: str, section: str) -> str:
    text = path.read_text() if path.exists() else "# microbench experiments\n\n"
    pattern = re.compile(rf"<!-- {re.escape(marker)} -->.*?<!-- /{re.escape(marker)} -->\n", re.S)
    block = f"<!-- {marker} -->\n{section}<!-- /{marker} -->\n"
    return pattern.sub(lambda _m: block, text) if pattern.search(text) else text + block + "\n"


def _replace_all(staging: Path, out: Path) -> int | None:
    """Move every file of `staging` into `out`, SIGINT and SIGTERM deferred; the first signal
    that came meanwhile, if one did."""
    noted: list[int] = []
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda n, _frame: noted.append(n))
    try:
        for file in sorted(staging.iterdir()):
            os.replace(file, out / file.name)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return noted[0] if noted else None


def _remove_stale_staging(out: Path) -> None:
    now = time.time()
    for folder in out.glob(f"{STAGING_PREFIX}*"):
        try:
            if folder.is_dir() and now - folder.stat().st_mtime > STALE_STAGING_S:
                shutil.rmtree(folder, ignore_errors=True)
        except OSError:
            pass
