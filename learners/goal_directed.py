"""STM-Q with goal-directed initial values (after Matignon, Laurent and Le Fort-Piat,
"Reward function and initial values: better choices for accelerated goal-directed
reinforcement learning", ICANN 2006).

With Q0 = 0 the first episode is a random walk until the goal is first met; with Q0 = 1
everywhere every pair is tried. The task knows where the goal pixel is, so it can start each
state from the value it would have if every push made ``step_px`` pixels of progress towards
the goal: ``Q0(x, u) = gamma ** (d_x / step_px - 1)`` (at most 1). The values then rank the
states by their distance: a push whose observed outcome is nearer the goal than its state's
estimate promises keeps a higher value than the untried ones, and one that leads away falls
below them, so the first episode becomes a best-first search towards the goal instead of a
random walk. Once the model knows real paths, the sweeps replace the prior by the model's
values; the prior lives on only in untried pairs.

Choosing ``step_px``: the *typical* progress of the best of the six pushes, not the largest
displacement. With the largest (which makes Q0 an upper bound of the true values, as in A*
with an admissible heuristic) the prior is so flat that almost every tried push looks worse
than an untried one, and the learner tries nearly every pair, like naive optimism. On the
synthetic 55 x 55 push grid (``learners.synthetic``; long push 4 px +- 30 %, pushers 120
degrees apart; 4 learnings) half the long push, 2 px, made the first episode 5.8 times shorter
than STM-Q's random walk (900 against 5190 pushes) and the first 30 episodes took 2.2 times
fewer pushes (4318 against 9337); the largest displacement, 5.2 px, gave only 2.0 times
shorter first episodes and 1.7 times *more* pushes over 30 episodes.

The learner itself is STM-Q (``learners.stmq``, bit for bit the same sweep); only ``q0``
differs, and it is required: the application computes it with
:func:`distance_initial_values` from each state's distance to the goal in pixels.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from .base import COMMON_PARAMS
from .stmq import STMQ
from .stmq_reference import MEMORY_PARAM

__all__ = ["STMQGoal", "distance_initial_values"]


def distance_initial_values(
    distances_px: np.ndarray,
    n_actions: int,
    gamma: float,
    step_px: float,
    *,
    reward: float = 1.0,
) -> np.ndarray:
    """Goal-directed initial values: ``Q0[x, u] = reward * gamma ** max(0, d_x / step_px - 1)``.

    ``distances_px``: shape ``(n_states,)``, each state's Euclidean distance to the goal pixel
    in pixels (finite, >= 0; the goal state itself has 0 and gets Q0 = 0, being absorbing).
    ``step_px``: the progress towards the goal a good push typically makes, in pixels (> 0);
    about half the long push's length (see the module docstring: larger values flatten Q0 and
    the learner tries every pair; smaller ones make it greedier and more pessimistic far from
    the goal). Returns a new float64 array ``(n_states, n_actions)``,
    every action of a state starting from the same value.

    The same bits on every machine with the same C library: the powers are the C library's
    (``math.pow``), not ``np.power``, whose SIMD loop on CPUs with AVX-512 rounds otherwise in
    the last bit (a recording made there, replayed strictly elsewhere, then ended on another Q).
    """
    d = np.asarray(distances_px, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"distances_px must be a non-empty 1-D array, got shape {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError("distances_px must be finite and non-negative")
    if isinstance(n_actions, bool) or int(n_actions) != n_actions or n_actions < 1:
        raise ValueError(f"n_actions must be a positive integer, got {n_actions!r}")
    if not 0.0 <= float(gamma) < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
    if not (np.isfinite(step_px) and step_px > 0):
        raise ValueError(f"step_px must be a positive number of pixels, got {step_px!r}")
    if not np.isfinite(reward):
        raise ValueError(f"reward must be finite, got {reward!r}")
    exponent = np.maximum(0.0, d / float(step_px) - 1.0)
    distinct, where = np.unique(exponent, return_inverse=True)  # states share distances
    powers = np.array([math.pow(float(gamma), float(e)) for e in distinct], dtype=np.float64)
    v = float(reward) * powers[where.reshape(-1)]
    v[d == 0.0] = 0.0
    return np.repeat(v[:, None], int(n_actions), axis=1)


def _q0_required(value: Any) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError("an array")
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("finite values")
    return arr


_Q0_ALLOWED = (
    "an array of shape (n_states, n_actions) or (n_states,), e.g. "
    "learners.goal_directed.distance_initial_values(distances_px, n_actions, gamma, step_px)"
)


class STMQGoal(STMQ):
    """STM-Q started from goal-directed values (parameters gamma, epsilon, memory,
    q0 (required array), value_floor)."""

    name = "stmq-goal"
    PARAMS = tuple(
        replace(p, default=None, check=_q0_required, allowed=_Q0_ALLOWED) if p.name == "q0" else p
        for p in COMMON_PARAMS
    ) + (MEMORY_PARAM,)  # q0 is required: its default, None, fails _q0_required
