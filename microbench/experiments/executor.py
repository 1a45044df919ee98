"""One interface to run independent experiment runs: local worker processes or a Dask cluster.

A run is a picklable top-level function applied to a picklable spec; its result depends only on
the spec (seeds included), so the same experiment gives the same numbers on any executor.
`map` yields (index, result) pairs as runs finish, so callers can show progress, and returns
them all; callers sort by index.
"""

from __future__ import annotations

import abc
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterator, Sequence


#: Address schemes of a Dask scheduler (`SCHEME://HOST:PORT`).
DASK_SCHEMES = ("tcp", "tls", "ucx", "ws", "wss")
#: How long `DaskExecutor` waits for the scheduler to answer.
CONNECT_TIMEOUT_S = 20.0


class ExecutorError(RuntimeError):
    """An executor that cannot start (no scheduler answers); the message says what to do."""


class Executor(abc.ABC):
    """Runs `fn(spec)` for every spec; `imap` yields (index, result) as each finishes."""

    name = "executor"

    @abc.abstractmethod
    def imap(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """Apply `fn` to each spec; yield (index of the spec, result) in completion order."""

    def close(self) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """Worker processes on this machine (`workers` 1 runs in this process)."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, int(workers or os.cpu_count() or 1))
        self.name = f"local ({self.workers} worker{'s' if self.workers > 1 else ''})"

    def imap(self, fn, specs):
        if self.workers == 1:
            for i, spec in enumerate(specs):
                yield i, fn(spec)
            return
        pool = ProcessPoolExecutor(max_workers=self.workers)
        try:
            futures = {pool.submit(fn, spec): i for i, spec in enumerate(specs)}
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            # On an error or Ctrl-C the queued runs are dropped, not run to the end first.
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor(Executor):
    """An existing Dask cluster, reached with the `distributed` client at `address`
    (for example `tcp://127.0.0.1:8786`), or a `distributed.Client` given directly.
    `ExecutorError` when no scheduler answers at the address within `timeout_s`
    (`CONNECT_TIMEOUT_S` by default) or the address is malformed."""

    def __init__(self, address_or_client, timeout_s: float | None = None) -> None:
        from distributed import Client
        if isinstance(address_or_client, Client):
            self.client, self._owned = address_or_client, False
        else:
            wait = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
            try:
                self.client = Client(address_or_client, timeout=f"{wait:g}s")
            except (OSError, TimeoutError) as exc:
                raise ExecutorError(
                    f"--dask {address_or_client}: no Dask scheduler answered in {wait:g} s "
                    f"({type(exc).__name__}); start one (`dask scheduler`) or drop --dask") from None
            except ValueError as exc:
                raise ExecutorError(f"--dask {address_or_client}: {exc}; give "
                                    "tcp://HOST:PORT") from None
            self._owned = True
        self.name = f"dask ({self.client.scheduler.address})"

    def imap(self, fn, specs):
        from distributed import as_completed as dask_completed
        futures = self.client.map(fn, list(specs), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for future in dask_completed(futures):
            yield index[future.key], future.result()

    def close(self) -> None:
        if self._owned:
            self.client.close()


def make_executor(workers: int | None = None, dask: str | None = None) -> Executor:
    return DaskExecutor(dask) if dask else LocalExecutor(workers)
