"""Python run from pymunk's C side must not swallow exceptions: above all a Ctrl-C that comes
during a simulated push (cffi drops what a callback or finalizer raises;
`drivers.sim.c_callbacks` raises it after)."""

from __future__ import annotations

import math
import signal
import sys
import threading

import pymunk
import pytest

from drivers.backends import BenchSettings, open_bench
from drivers.bench import PushConfig
from drivers.sim.c_callbacks import raising_what_c_drops
from drivers.types import Action
from microbench.interrupts import Interrupted, signals_interrupt


def _touching_bodies() -> tuple[pymunk.Space, pymunk.Body]:
    """A disc resting on another in a pymunk space (which must be kept: its arbiters go with
    it), so that the disc has an arbiter to visit."""
    space = pymunk.Space()
    body = pymunk.Body(1.0, 1.0)
    body.position = (1.5, 0.0)
    space.add(body, pymunk.Circle(body, 1.0), pymunk.Circle(space.static_body, 1.0))
    space.step(0.001)
    visited = []
    body.each_arbiter(visited.append)
    assert visited, "the discs do not touch: no callback would run"
    return space, body


def _unraisable_reported(monkeypatch) -> list:
    """What reaches `sys.unraisablehook` (where cffi reports an exception it dropped)."""
    reported: list = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    return reported


def _signal_when_a_contact_force_is_read(monkeypatch, signum: int) -> list:
    """Make the simulator's contact-force callback (inside pymunk's C code) raise `signum` the
    first time it runs, as a Ctrl-C typed during a push would; returns the list the callback
    notes each run in."""
    real = pymunk.Arbiter.total_impulse
    runs: list = []

    def total_impulse(arbiter):
        runs.append(True)
        if len(runs) == 1:
            signal.raise_signal(signum)  # the handler runs here, inside the callback
        return real.fget(arbiter)

    monkeypatch.setattr(pymunk.Arbiter, "total_impulse", property(total_impulse))
    return runs


def _head_on_push(bench) -> Action:
    """Put the part on pusher 0's axis, so that its long push presses it."""
    g = bench.geometry
    hx, hy = g.px_to_mm(*g.pushers[0].home_px)
    ux, uy = g.pushers[0].direction
    s = math.hypot(hx, hy) - 0.8 * g.centroid_radius_mm
    bench.reset_part(hx + s * ux, hy + s * uy)
    return Action(0, True)


def test_ctrl_c_during_a_simulated_push_is_python_s_keyboard_interrupt(monkeypatch):
    """A script driving the simulator (the Gymnasium environment, `microbench sim`) keeps
    Python's own Ctrl-C: it must stop the push, not be printed and dropped by cffi."""
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    reported = _unraisable_reported(monkeypatch)
    bench = open_bench("sim", BenchSettings(push=PushConfig()), seed=1)
    action = _head_on_push(bench)
    runs = _signal_when_a_contact_force_is_read(monkeypatch, signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        bench.push(action)
    assert runs, "the push read no contact force: the signal never came inside pymunk"
    assert reported == []


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_during_a_simulated_push_stops_it_as_interrupted(how, monkeypatch):
    """`learn`, `calibrate` and in-process `experiment` runs raise `Interrupted` on a stop
    signal (`signals_interrupt`); one that comes inside pymunk's C code must stop the push
    too (before this module, about one Ctrl-C in ten during simulated pushes was lost)."""
    reported = _unraisable_reported(monkeypatch)
    bench = open_bench("sim", BenchSettings(push=PushConfig()), seed=1)
    action = _head_on_push(bench)
    signum = getattr(signal, how)
    runs = _signal_when_a_contact_force_is_read(monkeypatch, signum)
    with pytest.raises(Interrupted) as caught:
        with signals_interrupt():
            bench.push(action)
    assert caught.value.signum == signum
    assert runs
    assert reported == []


def test_an_exception_a_callback_raises_comes_out_after_the_iteration(monkeypatch):
    reported = _unraisable_reported(monkeypatch)
    _space, body = _touching_bodies()
    visited = []

    def callback(arbiter):
        visited.append(arbiter)
        raise ValueError("from the callback")

    with pytest.raises(ValueError, match="from the callback"):
        with raising_what_c_drops():
            body.each_arbiter(callback)
            assert visited, "raised inside the callback, not after it"
    assert len(visited) == 1
    assert reported == []


class _Doomed:
    """An object whose finalizer runs `then` (as pymunk's `ffi.gc` finalizers run when the
    simulator replaces a joint): what it raises, Python reports as unraisable."""

    def __init__(self, then):
        self.then = then

    def __del__(self):
        self.then()


def _fail(message: str):
    def then():
        raise RuntimeError(message)
    return then


def test_ctrl_c_in_a_finalizer_comes_out_on_the_way_out(monkeypatch):
    """Freeing a pymunk object runs Python from C too (its `ffi.gc` finalizer)."""
    reported = _unraisable_reported(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        with raising_what_c_drops():
            _Doomed(lambda: signal.raise_signal(signal.SIGINT))
            after = True  # reached: the finalizer's KeyboardInterrupt did not come here
    assert after
    assert reported == []


def test_a_dropped_ctrl_c_wins_over_an_error_on_its_way_out(monkeypatch):
    """An error that a caller handles and goes on after (a part not found: a lost push) must
    not carry a Ctrl-C away with it."""
    _unraisable_reported(monkeypatch)
    with pytest.raises(KeyboardInterrupt) as caught:
        with raising_what_c_drops():
            _Doomed(lambda: signal.raise_signal(signal.SIGINT))
            raise ValueError("an error after the Ctrl-C")
    assert isinstance(caught.value.__context__, ValueError)


def test_an_error_in_some_other_finalizer_is_only_reported(monkeypatch):
    """Not a stop, and not from a pymunk callback: printed as Python prints it, not raised."""
    reported = _unraisable_reported(monkeypatch)
    with raising_what_c_drops():
        _Doomed(_fail("in a finalizer"))
    assert [str(u.exc_value) for u in reported] == ["in a finalizer"]


def test_nothing_dropped_raises_nothing():
    _space, body = _touching_bodies()
    impulses = []
    with raising_what_c_drops():
        body.each_arbiter(lambda arbiter: impulses.append(arbiter.total_impulse))
    assert len(impulses) == 1


def _install_the_keeper() -> None:
    """Enter and leave `raising_what_c_drops` once: its keeper goes in front of
    `sys.unraisablehook`, and stays there."""
    with raising_what_c_drops():
        return


def _spin() -> None:
    """Run bytecode (where Python handles a pending signal) for up to 5 s: the signal comes
    from another thread once it has the GIL, within a switch interval (5 ms) when idle."""
    import time
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        pass


def _spin_until_interrupted() -> bool:
    """`_spin`; True if a KeyboardInterrupt cut it short."""
    try:
        _spin()
    except KeyboardInterrupt:
        return True
    return False


def test_a_ctrl_c_a_finalizer_drops_outside_is_signalled_again(monkeypatch):
    """A simulated world dropped with its bench frees its pymunk space wherever that happens,
    outside every guard: a Ctrl-C that came inside that finalizer was printed ("Exception
    ignored from callback for ffi.gc") and lost, and a benchmark or script went on."""
    reported = _unraisable_reported(monkeypatch)
    _install_the_keeper()
    caught = False
    try:
        _Doomed(lambda: signal.raise_signal(signal.SIGINT))
        after = True  # the finalizer's own KeyboardInterrupt does not come here
        caught = _spin_until_interrupted()
    except KeyboardInterrupt:
        caught = True
    assert after and caught
    assert reported == []


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_a_finalizer_drops_outside_comes_back_as_interrupted(how, monkeypatch):
    """Inside `signals_interrupt()` the signal comes again as itself: `Interrupted` with its
    number, so that `learn` exits 130 or 143 as it would have."""
    reported = _unraisable_reported(monkeypatch)
    _install_the_keeper()
    signum = getattr(signal, how)
    with pytest.raises(Interrupted) as caught:
        with signals_interrupt():
            _Doomed(lambda: signal.raise_signal(signum))
            _spin()
    assert caught.value.signum == signum
    assert reported == []


def test_an_error_a_finalizer_drops_outside_still_reaches_the_hook(monkeypatch):
    reported = _unraisable_reported(monkeypatch)
    _install_the_keeper()
    _Doomed(_fail("outside"))
    assert [str(u.exc_value) for u in reported] == ["outside"]


def test_what_another_thread_drops_is_not_raised_in_this_one(monkeypatch):
    reported = _unraisable_reported(monkeypatch)

    def exit_():
        sys.exit("in another thread")

    def drop_a_stop():
        _Doomed(exit_)

    with raising_what_c_drops():
        other = threading.Thread(target=drop_a_stop)
        other.start()
        other.join()
    assert [str(u.exc_value) for u in reported] == ["in another thread"]


def test_a_hook_that_passes_back_to_the_keeper_does_not_loop(monkeypatch, capsys):
    """A hook installed after the keeper, and handing what it gets to the hook it found (the
    keeper), must not send the keeper round in circles."""
    _install_the_keeper()
    found = sys.unraisablehook
    seen = []

    def wrapping(unraisable):
        seen.append(str(unraisable.exc_value))
        found(unraisable)

    monkeypatch.setattr(sys, "unraisablehook", wrapping)
    _install_the_keeper()  # in front of `wrapping` now
    _Doomed(_fail("passed round"))
    assert seen == ["passed round"]
    assert "passed round" in capsys.readouterr().err  # printed once, Python's way


@pytest.mark.parametrize("backend", ["sim", "hil"])
def test_closing_a_bench_frees_its_world_now_and_whole(backend):
    """`bench.close()` frees the simulated world's pymunk space at once, and leaves its
    bodies to the next collection without a cycle through the world; the world refuses any
    more physics, by name; closing again is nothing."""
    import gc
    import weakref
    bench = open_bench(backend, BenchSettings(push=PushConfig()), seed=1)
    bench.push(Action(0, True))
    world = bench.world
    world.part.position_func = world._integrate_part  # a cycle through the world
    space, part = weakref.ref(world.space), weakref.ref(world.part)
    gc.disable()
    try:
        bench.close()
        assert space() is None  # freed by close, with the stop signals held
        gc.collect()
        assert part() is None and world.space is None  # the world itself is still here
    finally:
        gc.enable()
    with pytest.raises(RuntimeError, match="SimWorld.advance_to: the simulated world is closed"):
        world.advance_to(world.time_ns + 1_000_000)
    world.close()
    bench.close()


def test_a_world_dropped_unclosed_is_freed_only_by_a_collection():
    """A world let go without `close` (its construction cut short, a traceback cleared) keeps
    its pymunk space until a garbage collection, where the stop signals are held: the space's
    finalizer runs Python from C, and a Ctrl-C there freed the space with shapes still pointing
    at it (a later collection aborted in Chipmunk)."""
    import gc
    import weakref
    bench = open_bench("sim", BenchSettings(push=PushConfig()), seed=1)
    bench.push(Action(1, False))
    space = weakref.ref(bench.world.space)
    gc.disable()
    try:
        del bench
        assert space() is not None  # not freed where the last reference went
        gc.collect()
        assert space() is None
    finally:
        gc.enable()


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_while_a_world_is_freed_waits_until_it_is_freed(how, monkeypatch):
    """A Ctrl-C (or, in `learn`, SIGTERM) that comes while `close` frees the space is held
    until every finalizer has run whole, then raised as its handler raises it: a finalizer
    cut short left pymunk's C state half freed, and a later collection could crash in
    `freebody` (a segmentation fault)."""
    reported = _unraisable_reported(monkeypatch)
    bench = open_bench("sim", BenchSettings(push=PushConfig()), seed=1)
    world = bench.world
    signum = getattr(signal, how)
    freed_after_the_signal = []
    world.space.doomed = _Doomed(lambda: signal.raise_signal(signum))  # freed with the space
    world.space.last = _Doomed(lambda: freed_after_the_signal.append(True))
    with pytest.raises(Interrupted if how == "SIGTERM" else KeyboardInterrupt) as caught:
        with signals_interrupt(enabled=how == "SIGTERM"):
            bench.close()
    assert freed_after_the_signal == [True]  # the rest of the freeing was not cut short
    assert world.space is None
    if how == "SIGTERM":
        assert caught.value.signum == signum
    assert reported == []


class _DoomedInACycle(_Doomed):
    """A `_Doomed` that only the garbage collector frees, as pymunk's objects (each holds its
    own cffi handle)."""

    def __init__(self, then):
        super().__init__(then)
        self.me = self


def test_a_ctrl_c_during_a_collection_waits_until_the_finalizers_have_run(monkeypatch):
    """The collector runs pymunk's finalizers wherever a collection comes; a Ctrl-C that came
    inside one cut it short (pymunk's C state then half freed: a later collection crashed in
    `freebody`). While a collection runs the stop signals are held, and the first is
    signalled again after it."""
    import gc
    reported = _unraisable_reported(monkeypatch)
    finished = []

    def signal_then_finish():
        signal.raise_signal(signal.SIGINT)
        finished.append(True)  # not reached if the handler raised inside the finalizer

    _DoomedInACycle(signal_then_finish)
    interrupted = False
    try:
        gc.collect()
        interrupted = _spin_until_interrupted()
    except KeyboardInterrupt:
        interrupted = True
    assert finished == [True]
    assert interrupted
    assert reported == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back

