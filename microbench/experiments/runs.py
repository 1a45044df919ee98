"""One learning run of an experiment, as a top-level function an executor can ship anywhere.

A `RunSpec` names the learner, the seed, the episodes and the configuration keys it changes
(`Config.replace` keys such as `push_long_push_mm` or `learner_epsilon`); `run_learning` builds the
session from them alone, so its result depends only on the spec.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class RunSpec:
    experiment: str
    group: str  # the value compared (a learner name, an epsilon, a push length)
    learner: str
    seed: int
    episodes: int
    overrides: dict = field(default_factory=dict)
    keep_q: bool = False


@dataclass(frozen=True)
class RunResult:
    spec: RunSpec
    steps_per_episode: list[int]
    reached_goal: list[bool]
    q_sha256: str
    wall_s: float
    q: np.ndarray | None = None

    @property
    def total_pushes(self) -> int:
        return int(sum(self.steps_per_episode))


def run_learning(spec: RunSpec) -> RunResult:
    from ..config import Config
    from ..learn import learn
    config = Config().replace(seed=spec.seed, session_episodes=spec.episodes,
                              learner_name=spec.learner, **spec.overrides)
    outcome = learn(config, progress=False, handle_signals=False)
    result = outcome.result
    return RunResult(spec=spec, steps_per_episode=list(result.steps_per_episode),
                     reached_goal=list(result.reached_goal), q_sha256=result.q_sha256,
                     wall_s=result.wall_s, q=result.q if spec.keep_q else None)
