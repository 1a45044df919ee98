"""Ctrl-C, SIGTERM and SIGHUP while a command moves stages outside a session's own handling.

A `Session` handles SIGINT, SIGTERM and SIGHUP (`stop_signals`) itself (it stops every axis,
checkpoints and returns). Before it runs, opening a real bench references every stage (seconds
of motion), and `microbench calibrate` moves stages for minutes; there Python's defaults would
not do: SIGINT raises a bare KeyboardInterrupt (which click reports as "Aborted!", exit 1), and
SIGTERM and SIGHUP (the terminal closed) kill the process at once, leaving an axis moving.
Inside `signals_interrupt()` each raises `Interrupted` instead, so the code that moves stages
unwinds through its `except`/`finally` (which stop every axis and close the ports), and the
command exits 128 + the signal's number.

A signal that arrives while pymunk runs a Python callback from its C code (the simulator's
contact forces, many times a push) raises there like anywhere else: the simulator raises it
again once pymunk has returned (`drivers.sim.c_callbacks`), where cffi would have dropped it;
one that comes in a finalizer of a world being freed is signalled again, to be raised after.
"""

from __future__ import annotations

import contextlib
import signal
import threading

from drivers.errors import PicklesByState


def stop_signals() -> tuple[int, ...]:
    """The signals that stop a command that moves stages: SIGINT (Ctrl-C), SIGTERM and, where
    there is one, SIGHUP (the terminal closed: an ssh window, a logout), unless SIGHUP is
    ignored (`nohup`), which must go on ignoring it."""
    signals = [signal.SIGINT, signal.SIGTERM]
    hangup = getattr(signal, "SIGHUP", None)
    if hangup is not None and signal.getsignal(hangup) is not signal.SIG_IGN:
        signals.append(hangup)
    return tuple(signals)


class Interrupted(PicklesByState, KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP (`signum`) arrived inside `signals_interrupt()`."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


@contextlib.contextmanager
def signals_interrupt(enabled: bool = True):
    """SIGINT, SIGTERM and SIGHUP (`stop_signals`) raise `Interrupted` in the main thread while
    inside (a no-op when not `enabled` or off the main thread, where Python cannot install
    handlers); the previous handlers are restored on the way out."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_interrupted(signum, _frame):
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, raise_interrupted) for sig in stop_signals()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def signals_deferred(enabled: bool = True):
    """SIGINT, SIGTERM and SIGHUP are noted, not acted on, while inside: for closing what a
    finished session opened (sinks, ports, camera), which a stop request must not cut short.
    Yields the list of the signal numbers noted (a no-op, yielding [], when not `enabled` or
    off the main thread); the previous handlers are restored on the way out."""
    noted: list[int] = []
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield noted
        return
    previous = {sig: signal.signal(sig, lambda signum, _frame: noted.append(signum))
                for sig in stop_signals()}
    try:
        yield noted
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
