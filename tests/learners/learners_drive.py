"""A stateless driver for restore tests: step t's randomness depends only on (t, s, a)."""

from __future__ import annotations

import numpy as np

from learners import Learner, distance_initial_values, make_learner
from learners_mdps import stochastic_grid

NAMES = ["qlearning", "dynaq", "stmq", "stmq-reference", "prioritized", "stmq-mbie", "stmq-goal",
         "stmq-local"]


def grid():
    return stochastic_grid(4, 4, 0.7)


def build(name: str, seed: int = 9) -> Learner:
    mdp = grid()
    params: dict = {}
    if name == "stmq-goal":
        xs, ys = np.arange(16) % 4, np.arange(16) // 4
        params["q0"] = distance_initial_values((3 - xs) + (3.0 - ys), 4, 0.9, 1.0)
    if name == "stmq-local":
        s = np.arange(16)
        params.update(goal_state=15, state_pixels=np.stack([s % 4, s // 4], axis=1),
                      radius_px=1.5, borrow=3)
    if name.startswith("stmq"):
        params["memory"] = 3
    if name == "dynaq":
        params["planning_steps"] = 7
    if name == "prioritized":
        params["planning_steps"] = 3
    params.setdefault("epsilon", 0.3)
    return make_learner(name, n_states=mdp.n_states, n_actions=mdp.n_actions, seed=seed, **params)


def drive(learner: Learner, mdp, s: int, t0: int, t1: int) -> tuple[list[int], int]:
    """Steps t0 .. t1-1 from state s; returns the actions taken and the last state."""
    actions = []
    starts = mdp.starts()
    for t in range(t0, t1):
        rng = np.random.default_rng([1234, t])
        a = learner.act(s)
        actions.append(a)
        s2 = int(rng.choice(mdp.n_states, p=mdp.P[s, a]))
        done = bool(mdp.terminal[s2])
        learner.observe(s, a, mdp.reward(s2), s2, done)
        learner.plan()
        s = int(rng.choice(starts)) if done else s2
    return actions, s


def episode_lengths(learner: Learner, grid, episodes: int) -> list[int]:
    """Learn `episodes` episodes on a `learners.synthetic.PushGrid`; the steps each took."""
    lengths = []
    for _ in range(episodes):
        s, n, done = grid.reset(), 0, False
        while not done:
            a = learner.act(s)
            s2, r, done = grid.step(s, a)
            learner.observe(s, a, r, s2, done)
            learner.plan()
            s, n = s2, n + 1
        lengths.append(n)
    return lengths
