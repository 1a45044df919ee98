"""`microbench bench`: what its figures are of, and what it prints."""

from __future__ import annotations

from microbench.benchmarks import bench_sim
from microbench.config import Config


def test_bench_sim_reports_the_timed_run_after_an_untimed_warm_up(monkeypatch):
    """The simulated rate was of the first pushes of the process, imports and first calls
    included; the warm-up run comes first, and the figures are the timed run's alone."""
    import microbench.random_pushes as random_pushes
    real_run = random_pushes.run_random_pushes
    runs = []

    def run_and_keep(config, pushes, progress=None):
        result = real_run(config, pushes, progress)
        runs.append((pushes, result))
        return result
    monkeypatch.setattr(random_pushes, "run_random_pushes", run_and_keep)
    figures = bench_sim(pushes=30, seed=4, warm_up_pushes=10)
    assert [pushes for pushes, _ in runs] == [10, 30]
    timed = runs[1][1]
    assert figures == {"sim_pushes": 30, "sim_pushes_per_s": round(timed.steps_per_s, 1),
                       "sim_physics_steps_per_push": round(timed.physics_steps / 30, 2)}
    # the warm-up leaves the timed run as it is without one: the same pushes, the same world
    alone = real_run(Config().replace(seed=4), 30)
    assert (timed.trajectory_sha256, timed.physics_steps) == (alone.trajectory_sha256,
                                                              alone.physics_steps)
