"""`microbench bench`: measured throughput figures (ratios from the same run), a dict that the
command prints as `name: value` lines or, with --json, as one JSON object."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

from .config import Config
from .events import StatelessSink


def bench_sim(pushes: int = 5000, seed: int = 0, warm_up_pushes: int = 200) -> dict:
    """Random pushes per second of wall time on the simulated bench (physics, render, locate).

    A run of `warm_up_pushes` random pushes on a bench of its own comes first, untimed, so
    that the timed `pushes` do not pay for imports, caches and first calls (pymunk's, OpenCV's,
    the locator's); the timed run is the same as without it (same seed, a new bench)."""
    from .random_pushes import run_random_pushes
    config = Config().replace(seed=seed)
    if warm_up_pushes > 0:
        run_random_pushes(config, warm_up_pushes)
    result = run_random_pushes(config, pushes)
    return {"sim_pushes": pushes, "sim_pushes_per_s": round(result.steps_per_s, 1),
            "sim_physics_steps_per_push": round(result.physics_steps / pushes, 2)}


class _CpuClock(StatelessSink):
    """A sink that reads the loop thread's CPU time at the session's start and end (after
    the sinks before it, the recorder's last writes included, have handled the end)."""

    name = "cpu-clock"

    def __init__(self) -> None:
        self.start = self.end = 0.0

    def handle(self, event) -> None:
        from .events import SessionEnded, SessionStarted
        if isinstance(event, SessionStarted):
            self.start = time.thread_time()
        elif isinstance(event, SessionEnded):
            self.end = time.thread_time()


def bench_recording(episodes: int = 10, rounds: int = 6, seed: int = 1) -> dict:
    """Learning throughput with and without `--record`, interleaved, and their ratio.

    The session is the default one (STM-Q on the simulated bench) for `episodes` episodes: the
    same pushes with and without recording, since the seed fixes everything. One untimed
    episode with and without recording first, so that neither side of the first round pays
    for imports and compilation; each round runs both sides, alternating which goes first;
    the ratio is the median of the rounds' ratios. Each recording is deleted once measured,
    so that the page cache of earlier rounds' files does not weigh on later rounds.

    `recording_throughput_ratio` is of wall time, the figure that counts. On a machine that
    other jobs keep busy its rounds scatter widely (a run that loses the CPU for a while looks
    slow whichever side it is), so `recording_cpu_ratio` gives the same ratio of the loop
    thread's CPU time, which time spent waiting for the CPU does not enter."""
    from .learn import learn
    config = Config().replace(seed=seed, session_episodes=episodes)
    plain, recorded, sizes = [], [], []
    plain_cpu, recorded_cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        warm_up = config.replace(session_episodes=1)
        learn(warm_up, record=None, progress=False, handle_signals=False)
        learn(warm_up, record=str(Path(tmp) / "warm-up.mcap"), progress=False,
              handle_signals=False)
        (Path(tmp) / "warm-up.mcap").unlink()
        for k in range(rounds):
            for with_record in ((False, True) if k % 2 == 0 else (True, False)):
                path = Path(tmp) / f"run{k}.mcap" if with_record else None
                clock = _CpuClock()
                outcome = learn(config, record=str(path) if path else None, progress=False,
                                extra_sinks=[clock], handle_signals=False)
                steps = outcome.result.global_step
                (recorded if with_record else plain).append(steps / outcome.result.wall_s)
                (recorded_cpu if with_record else plain_cpu).append(steps / (clock.end - clock.start))
                if path:
                    sizes.append(path.stat().st_size / steps)
                    path.unlink()
    ratios = [r / p for r, p in zip(recorded, plain)]
    ratio = statistics.median(ratios)
    cpu_ratio = statistics.median(r / p for r, p in zip(recorded_cpu, plain_cpu))
    return {"learn_steps_per_s": round(statistics.median(plain), 1),
            "learn_recorded_steps_per_s": round(statistics.median(recorded), 1),
            "recording_throughput_ratio": round(ratio, 3),
            "recording_throughput_ratios": [round(x, 3) for x in ratios],
            "recording_cpu_ratio": round(cpu_ratio, 3),
            "recording_cost_fraction": round(1 - ratio, 3),
            "recording_bytes_per_step": round(statistics.median(sizes), 1)}


def _sim_figures() -> dict:
    return bench_sim()


def _learner_figures() -> dict:
    from learners.benchmark import run_learner_benchmark
    return run_learner_benchmark()


def _recording_figures() -> dict:
    from replay.benchmark import run_recording_benchmark
    results = bench_recording()
    write = run_recording_benchmark()
    width_px, height_px = write.pop("frame_px")
    write["frame_px"] = f"{width_px}x{height_px}"  # one field, as every other is
    results.update({f"recorder_{k}": v for k, v in write.items()})
    return results


def _replay_figures() -> dict:
    from .replay_cmd import run_replay_benchmark
    return run_replay_benchmark()


#: The benchmarks in the order run: `--what` name, the progress line said before it, and the
#: function returning its figures.
BENCHMARKS: tuple[tuple[str, str, Callable[[], dict]], ...] = (
    ("sim", "simulated bench: 5000 random pushes, after 200 untimed ...", _sim_figures),
    ("learners", "learners: sweeps and steps ...", _learner_figures),
    ("recording", "recording: learning with and without --record ...", _recording_figures),
    ("replay", "replay: strict and open-loop replay of recordings/sim-stmq-learning.mcap ...",
     _replay_figures),
)


def selected_benchmarks(what: str) -> list[tuple[str, str, Callable[[], dict]]]:
    """The rows of BENCHMARKS that `--what` (a benchmark's name, or "all") selects."""
    return [row for row in BENCHMARKS if what in (row[0], "all")]


def run_benchmarks(what: str, echo: Callable[[str], None] | None = None,
                   done: Callable[[], None] | None = None) -> dict:
    """The figures of the benchmarks `what` selects, in one dict (keys: README, Benchmarks).
    `echo`, if given, is called with each benchmark's progress line before it runs; `done`,
    if given, after it has run."""
    results: dict = {}
    for _name, progress_line, measure in selected_benchmarks(what):
        if echo is not None:
            echo(progress_line)
        results.update(measure())
        if done is not None:
            done()
    return results
