"""Learning on the dense empirical model of the simulator: the fast world for sweeps.

`efficiency.build_model` tries every action `samples` times from every state of the simulator;
`next_states[s, a, k]` is where the k-th try went. Here a learner learns on that table instead
of the simulator: a push from state s with action a lands on `next_states[s, a, k]` for a k
drawn uniformly. The learner, its parameters, the task (states, goal, reward, uniform starts)
and the episode cap are those of the configuration, exactly as in `runs.run_learning`; only the
pushes are drawn from the table, at a few microseconds each instead of about 0.5 ms of physics
and rendering. The dynamics are the simulator's as far as a pixel-state Markov model captures
them (the part's sub-pixel position and the friction drawn per push are averaged over the
samples). No frames, no recording: this world is for experiments that only count steps.

The table lives in a file (the efficiency cache, `model-<hash>.npz`); each worker process
loads it once. With `--dask`, the path must be readable by the workers: OUT on a filesystem
they share, at the same path (else `ModelTableMissing`, told as `shared_filesystem_text`).
"""

from __future__ import annotations

import functools
import hashlib
import time
from pathlib import Path

import numpy as np

from drivers.errors import PicklesByState

from .runs import RunResult, RunSpec


class ModelTableMissing(PicklesByState, RuntimeError):
    """A learning's model table is not at `path` where the learning runs: removed meanwhile,
    or (`shared_filesystem_text`) a Dask worker that does not see the client's OUT folder."""

    def __init__(self, path: str) -> None:
        super().__init__(f"model table {path} is gone (removed while the experiment ran?); "
                         "run the experiment again: it samples the table anew")
        self.path = path


def shared_filesystem_text(path: str) -> str:
    """What a table missing on a worker but present here means: `--world model` on a Dask
    cluster needs OUT on a filesystem the workers share."""
    return (f"a Dask worker cannot read model table {path}, which is here: --world model "
            "reads the table from OUT on every worker, so OUT must be on a filesystem each "
            "worker mounts at the same path; give such an --out, or drop --dask")


@functools.lru_cache(maxsize=2)
def _load_table(path: str) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as npz:
            return np.ascontiguousarray(npz["next_states"])
    except FileNotFoundError:
        raise ModelTableMissing(path) from None


def run_learning_on_model(spec: RunSpec, model_path: str) -> RunResult:
    """`run_learning`, with pushes drawn from the model table at `model_path` (worker)."""
    from drivers.geometry import BenchGeometry

    from ..config import Config
    from ..learn import build_learner
    from ..task import PushTask
    config = Config().replace(seed=spec.seed, session_episodes=spec.episodes,
                              learner_name=spec.learner, **spec.overrides)
    table = _load_table(str(model_path))
    task = PushTask(BenchGeometry.from_design(config.geometry), config.task)
    if table.shape[:2] != (task.n_states, task.n_actions):
        raise ValueError(f"model {model_path}: table of {table.shape[0]} states x "
                         f"{table.shape[1]} actions, but the configuration has {task.n_states} x "
                         f"{task.n_actions}; rebuild it for this geometry")
    learner = build_learner(config, task)
    rng = np.random.default_rng([spec.seed, 2])
    samples = table.shape[2]
    goal = task.goal_state
    cap = config.session.max_steps_per_episode
    steps_per_episode: list[int] = []
    reached: list[bool] = []
    wall = time.perf_counter()
    for _ in range(spec.episodes):
        state = task.random_start_state(rng)
        steps = 0
        terminal = False
        draws = rng.integers(samples, size=4096)
        while not terminal and steps < cap:
            action = learner.act(state)
            k = draws[steps % 4096]
            if steps % 4096 == 4095:
                draws = rng.integers(samples, size=4096)
            next_state = int(table[state, action, k])
            terminal = next_state == goal
            learner.observe(state, action, 1.0 if terminal else 0.0, next_state, terminal)
            learner.plan()
            state = next_state
            steps += 1
        steps_per_episode.append(steps)
        reached.append(terminal)
    q = np.array(learner.values(), dtype=np.float64, copy=True)
    return RunResult(spec=spec, steps_per_episode=steps_per_episode, reached_goal=reached,
                     q_sha256=hashlib.sha256(q.tobytes()).hexdigest(),
                     wall_s=time.perf_counter() - wall, q=q if spec.keep_q else None)


class ModelRunner:
    """A picklable `fn(spec)` for executors: `run_learning_on_model` bound to one table file."""

    def __init__(self, model_path: str | Path) -> None:
        self.model_path = str(model_path)

    def __call__(self, spec: RunSpec) -> RunResult:
        return run_learning_on_model(spec, self.model_path)


class ModelsRunner:
    """A picklable `fn(spec)` for experiments that vary the world (e.g. the push length): the
    table is chosen by the spec's world overrides, `key_of(spec.overrides)`."""

    def __init__(self, paths: dict[tuple, str], key_of) -> None:
        self.paths = dict(paths)
        self.key_of = key_of

    def __call__(self, spec: RunSpec) -> RunResult:
        key = tuple(sorted(self.key_of(spec.overrides).items()))
        return run_learning_on_model(spec, self.paths[key])
