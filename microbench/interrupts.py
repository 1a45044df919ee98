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
`Body.each_arbiter`, many times a push) must not raise there: cffi prints what such a callback
raises ("Exception ignored from cffi callback") and drops it, and the stop would be lost. The
handler then asks for the signal again a few milliseconds later (`_thread.interrupt_main`),
until it comes outside pymunk.
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import threading

#: How long a stop signal that came inside a pymunk callback waits before it is raised again.
RETRY_IN_CALLBACK_S = 0.005


def stop_signals() -> tuple[int, ...]:
    """The signals that stop a command that moves stages: SIGINT (Ctrl-C), SIGTERM and, where
    there is one, SIGHUP (the terminal closed: an ssh window, a logout), unless SIGHUP is
    ignored (`nohup`), which must go on ignoring it."""
    signals = [signal.SIGINT, signal.SIGTERM]
    hangup = getattr(signal, "SIGHUP", None)
    if hangup is not None and signal.getsignal(hangup) is not signal.SIG_IGN:
        signals.append(hangup)
    return tuple(signals)


class Interrupted(KeyboardInterrupt):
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

    previous = {sig: signal.signal(sig, _raising_outside_pymunk(Interrupted))
                for sig in stop_signals()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def ctrl_c_outside_pymunk():
    """Ctrl-C (SIGINT) raises a bare KeyboardInterrupt, as Python's own handler does, but not
    inside pymunk (see the module's docstring): for commands that leave the other signals to
    their defaults (`microbench sim`, `microbench bench`). A no-op off the main thread or
    where SIGINT is not Python's own handler (ignored, or another's)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    previous = signal.signal(signal.SIGINT,
                             _raising_outside_pymunk(lambda _signum: KeyboardInterrupt()))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _raising_outside_pymunk(exception):
    """A signal handler raising `exception(signum)`, or, inside pymunk, asking for the signal
    again a little later."""
    def handler(signum, frame):
        if _inside_pymunk(frame):
            _signal_again_soon(signum)
            return
        raise exception(signum)
    return handler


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


def _inside_pymunk(frame) -> bool:
    """Whether `frame` or one of its callers is pymunk's code: the C code it calls may be
    running a Python callback of ours, where a raised exception is lost."""
    while frame is not None:
        if frame.f_globals.get("__name__", "").partition(".")[0] == "pymunk":
            return True
        frame = frame.f_back
    return False


def _signal_again_soon(signum: int) -> None:
    """Deliver `signum` to the main thread's handler again in `RETRY_IN_CALLBACK_S`, as if it
    had arrived then (nothing if that handler is then SIG_DFL or SIG_IGN)."""
    timer = threading.Timer(RETRY_IN_CALLBACK_S, _thread.interrupt_main, args=(signum,))
    timer.daemon = True
    timer.start()
