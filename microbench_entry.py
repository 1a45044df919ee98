"""The `microbench` command's entry point: the command line, started so that a Ctrl-C while
its modules load (numpy, numba, gymnasium, Rerun: about a second) exits 130 with one line,
as a Ctrl-C anywhere else does (README, exit statuses), not with Python's traceback.

It sits outside the `microbench` package on purpose: importing anything inside it runs the
package's `__init__` (the Gymnasium registration, the plugin loader), which is part of what
takes the time. Nothing has opened while the modules load, so nothing needs closing.
"""

from __future__ import annotations

import sys

#: The exit status of a Ctrl-C (128 + SIGINT), as everywhere else in microbench.
INTERRUPTED_STATUS = 130


def main() -> None:
    """Import the command line and run it; a Ctrl-C during the import exits 130."""
    try:
        from microbench.cli import main as command_line
    except KeyboardInterrupt:
        sys.stderr.write("interrupted while starting: nothing was opened\n")
        raise SystemExit(INTERRUPTED_STATUS) from None
    command_line()


if __name__ == "__main__":
    main()
