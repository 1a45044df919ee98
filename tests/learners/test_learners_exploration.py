"""Beyond the paper: goal-directed initial values and MBIE-EB on the synthetic push grid.

With Q0 = 0 the first episode is a random walk until the goal is met; goal-directed initial
values make it several times shorter and cut the pushes needed overall."""

from __future__ import annotations

import numpy as np

from learners import distance_initial_values, make_learner
from learners.synthetic import PushGrid
from learners_drive import episode_lengths

EPISODES, SEEDS, WIDTH = 30, 6, 40


def _episodes(name, seed, **params):
    grid = PushGrid(width_px=WIDTH, height_px=WIDTH, seed=seed)
    if params.pop("goal_prior", False):
        params["q0"] = distance_initial_values(
            grid.distances_px(), grid.n_actions, 0.9, grid.long_px / 2
        )
    learner = make_learner(
        name, n_states=grid.n_states, n_actions=grid.n_actions, seed=seed, **params
    )
    return episode_lengths(learner, grid, EPISODES)


def _runs(name, **params):
    return np.array([_episodes(name, seed, **dict(params)) for seed in range(SEEDS)])


def test_goal_directed_values_shorten_the_first_episode_and_the_learning():
    stmq = _runs("stmq")
    goal = _runs("stmq-goal", goal_prior=True)
    mbie_goal = _runs("stmq-mbie", goal_prior=True, beta=0.01)
    first = {k: v[:, 0].mean() for k, v in dict(stmq=stmq, goal=goal, mbie=mbie_goal).items()}
    total = {k: v.sum(1).mean() for k, v in dict(stmq=stmq, goal=goal, mbie=mbie_goal).items()}
    assert first["goal"] * 3 < first["stmq"], first
    assert first["mbie"] * 3 < first["stmq"], first
    assert total["goal"] < 0.8 * total["stmq"], total
    assert total["mbie"] < 0.8 * total["stmq"], total
    # all of them end with a good policy (the grid's greedy episodes take ~40-60 pushes)
    for runs in (stmq, goal, mbie_goal):
        assert runs[:, -5:].mean() < 120
