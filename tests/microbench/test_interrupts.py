"""Stop signals inside `signals_interrupt`: raised as `Interrupted`, and never lost inside the
physics engine's callbacks."""

import signal
import sys
import time

import pymunk
import pytest

from microbench.interrupts import Interrupted, ctrl_c_outside_pymunk, signals_interrupt


def _touching_bodies() -> tuple[pymunk.Space, pymunk.Body]:
    """A disc resting on another in a pymunk space (which must be kept: its arbiters go with
    it), so that the disc has an arbiter to visit."""
    space = pymunk.Space()
    ground = pymunk.Circle(space.static_body, 1.0)
    body = pymunk.Body(1.0, 1.0)
    body.position = (1.5, 0.0)
    space.add(body, pymunk.Circle(body, 1.0), ground)
    space.step(0.001)
    visited = []
    body.each_arbiter(visited.append)
    assert visited, "the discs do not touch: no callback would run"
    return space, body


def _dropped_by_cffi(monkeypatch) -> list:
    """The exceptions cffi will report as "ignored" from a callback (`sys.unraisablehook`)."""
    dropped: list = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: dropped.append(unraisable))
    return dropped


def _wait_for_interrupt(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(0.001)


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_in_a_pymunk_callback_is_raised_after_it(how, monkeypatch):
    """The simulator reads contact forces through `Body.each_arbiter`, a Python callback run
    from C, where cffi prints and drops an exception: a Ctrl-C raised there would be lost and
    the command would run on. It must come out as `Interrupted` once the callback is over."""
    dropped = _dropped_by_cffi(monkeypatch)
    _space, body = _touching_bodies()
    signum = getattr(signal, how)
    in_callback = []

    def callback(_arbiter):
        signal.raise_signal(signum)  # the handler runs here, inside the callback
        in_callback.append(True)  # reached: the handler raised nothing inside pymunk

    with pytest.raises(Interrupted) as caught:
        with signals_interrupt():
            body.each_arbiter(callback)
            _wait_for_interrupt(2.0)
    assert caught.value.signum == signum
    assert in_callback == [True]
    assert dropped == []


def test_ctrl_c_in_a_pymunk_callback_is_python_s_own_keyboard_interrupt_after_it(monkeypatch):
    """`microbench sim` and `bench` keep Python's Ctrl-C (a bare KeyboardInterrupt), but not
    lost inside the physics engine either."""
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    dropped = _dropped_by_cffi(monkeypatch)
    _space, body = _touching_bodies()
    with pytest.raises(KeyboardInterrupt) as caught:
        with ctrl_c_outside_pymunk():
            body.each_arbiter(lambda _arbiter: signal.raise_signal(signal.SIGINT))
            _wait_for_interrupt(2.0)
    assert type(caught.value) is KeyboardInterrupt
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert dropped == []


def test_a_stop_signal_outside_pymunk_is_raised_at_once():
    with pytest.raises(Interrupted) as caught:
        with signals_interrupt():
            signal.raise_signal(signal.SIGINT)
            pytest.fail("the signal was not raised where it came")
    assert caught.value.signum == signal.SIGINT


def test_the_handlers_are_put_back_on_the_way_out():
    before = signal.getsignal(signal.SIGTERM)
    with signals_interrupt():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before
