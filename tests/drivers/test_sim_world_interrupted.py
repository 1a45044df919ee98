"""A simulated push cut short by an exception at any point (a Ctrl-C in a notebook driving the
Gymnasium environment, a stop signal in `learn`) leaves a world that pushes on as before."""

from __future__ import annotations

import math
import sys

import pytest

from drivers.backends import BenchSettings, open_bench
from drivers.bench import PushConfig
from drivers.sim import world as world_module
from drivers.sim.config import SimConfig
from drivers.types import Action

_WORLD_FILE = world_module.__file__


@pytest.fixture(autouse=True)
def _c_callbacks_state_put_back():
    """A cut at the `try:` line just inside `with raising_what_c_drops()` (world.py's
    `guarded`) is raised by the trace function after `__enter__` and outside the `with`'s
    protected range (CPython 3.11 runs no `__exit__` for it): the keeper's thread-local list
    then stays set, and every stop dropped later in this thread, outside any `with`, is kept
    in it instead of reaching `sys.unraisablehook`. No signal handler can raise there (they
    run at eval-breaker checks, which that NOP is not), so this is the test's doing: put the
    state back, or the tests run after this file see it (tests/drivers/test_sim_c_callbacks.py
    ::test_what_is_dropped_outside_still_reaches_the_hook, since renamed, failed when run after
    it)."""
    from drivers.sim import c_callbacks
    before = getattr(c_callbacks._kept, "dropped", None)
    yield
    c_callbacks._kept.dropped = before


class _Cut(KeyboardInterrupt):
    """What the test raises inside the world, as a Ctrl-C handler would."""


def _tracing_world_lines(on_line) -> None:
    """Trace every line the simulator's world runs, calling `on_line(code, line_number)` at
    each."""
    def local(frame, event, _arg):
        if event == "line":
            on_line(frame.f_code, frame.f_lineno)
        return local

    def start(frame, _event, _arg):
        return local if frame.f_code.co_filename == _WORLD_FILE else None

    sys.settrace(start)


def _first_runs_of_each_line(run) -> list[int]:
    """For each line of the world that `run()` runs, the count of world lines run up to its
    first run (1 for the first line run)."""
    count = [0]
    seen: dict[tuple, int] = {}

    def note(code, line_number):
        count[0] += 1
        seen.setdefault((code, line_number), count[0])

    _tracing_world_lines(note)
    try:
        run()
    finally:
        sys.settrace(None)
    return sorted(seen.values())


def _cut_at_line(run, n: int) -> bool:
    """Run `run()`, raising `_Cut` at the `n`-th line the world runs; whether it came."""
    count = [0]

    def maybe_cut(_code, _line_number):
        count[0] += 1
        if count[0] == n:
            raise _Cut(f"line {n}")  # raised in the traced frame; tracing stops

    _tracing_world_lines(maybe_cut)
    try:
        run()
    except _Cut:
        return True
    finally:
        sys.settrace(None)
    return False


def _bench(adhesion_probability: float):
    sim = SimConfig(adhesion_probability=adhesion_probability, adhesion_mean_mm=0.05)
    return open_bench("sim", BenchSettings(push=PushConfig(), sim=sim), seed=3)


def _on_axis(bench, pusher: int, fraction: float) -> tuple[float, float]:
    g = bench.geometry
    hx, hy = g.px_to_mm(*g.pushers[pusher].home_px)
    ux, uy = g.pushers[pusher].direction
    s = math.hypot(hx, hy) - (1 - 2 * fraction) * g.centroid_radius_mm
    return hx + s * ux, hy + s * uy


def _assert_whole(world) -> None:
    """The world holds the part's shape and friction joints, and glue only where it says."""
    space = world.space
    assert world.part_shape.space is space, "the part's shape left the space"
    held = {h[0] for h in world._adhesion if h is not None}
    assert set(space.constraints) == {world._slide, world._spin} | held
    for i, tip in enumerate(world.tips):
        assert tuple(tip.velocity) == (0.0, 0.0), f"the tip of pusher {i} is left moving"


@pytest.mark.parametrize("adhesion_probability", [0.0, 1.0])
def test_a_push_cut_at_any_line_leaves_a_world_that_pushes_on(adhesion_probability):
    """Cut at the first run of every line of the world that a long push runs (with adhesion,
    the glue's lines too), the world is whole, and its next push moves the part as a fresh
    world's does."""
    start = _on_axis(_bench(0.0), 0, 0.2)
    action = Action(0, True)
    fresh = _bench(adhesion_probability)
    fresh.reset_part(*start)
    cuts = _first_runs_of_each_line(lambda: fresh.push(action))
    assert len(cuts) > 100
    for n in cuts:
        bench = _bench(adhesion_probability)
        bench.reset_part(*start)
        assert _cut_at_line(lambda: bench.push(action), n), f"line {n} was never run"
        _assert_whole(bench.world)
        bench.reset_part(*start)
        bench.push(action)
        moved_mm = math.dist(start, bench.world.part_position_mm)
        assert moved_mm == pytest.approx(1.0, abs=0.3), f"after a cut at line {n}"
        _assert_whole(bench.world)
