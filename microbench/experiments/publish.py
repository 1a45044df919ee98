"""Writing an experiment's outputs together: its CSV files, plots and report section.

`staged(out, interrupted)` yields a staging folder inside `out`. Everything the experiment
writes goes there first; when the block ends, every file in it replaces `out`'s file of the
same name, one `os.replace` each, with SIGINT and SIGTERM held meanwhile. So a Ctrl-C or a
crash while plotting (matplotlib's first import takes a second) never leaves a new CSV beside an
old plot or report: `out` keeps the last complete outputs, and the caller's journal still holds
the finished runs. A KeyboardInterrupt within the block becomes `interrupted()` (an
`ExperimentInterrupted`, which says how many runs are kept).

`updated_report(path, marker, section)` is report.md's text with one experiment's section
(between `<!-- marker -->` and `<!-- /marker -->`) replaced, or added at the end.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .journal import ExperimentInterrupted

REPORT = "report.md"


@contextmanager
def staged(out: Path, interrupted: Callable[[], ExperimentInterrupted]) -> Iterator[Path]:
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    try:
        try:
            yield staging
        except ExperimentInterrupted:
            raise
        except KeyboardInterrupt as exc:
            raise interrupted() from exc
        _replace_all(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def updated_report(path: Path, marker: str, section: str) -> str:
    text = path.read_text() if path.exists() else "# microbench experiments\n\n"
    pattern = re.compile(rf"<!-- {re.escape(marker)} -->.*?<!-- /{re.escape(marker)} -->\n", re.S)
    block = f"<!-- {marker} -->\n{section}<!-- /{marker} -->\n"
    return pattern.sub(lambda _m: block, text) if pattern.search(text) else text + block + "\n"


def _replace_all(staging: Path, out: Path) -> None:
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        for file in sorted(staging.iterdir()):
            os.replace(file, out / file.name)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
