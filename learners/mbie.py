"""STM-Q with exploration by optimism in the face of uncertainty (MBIE-EB).

MBIE-EB (Strehl and Littman 2008) adds to the model's Bellman backup an exploration bonus
``beta / sqrt(n(x, u))``, where ``n(x, u)`` counts the observations of the pair; pairs never
tried keep their initial value ``q0``, which should be optimistic (default 1.0, the largest
value of the reward-1 task). Here the model is STM-Q's: the backup is the mean over the FIFO
of the last M_max outcomes, exactly as in ``learners.stmq``, so the learner keeps STM-Q's
tolerance to a changing bench::

    Q(y, v) <- min(v_max, mean_{(y', r) in M(y, v)} [r + gamma max_w Q(y', w)]
                           + beta / sqrt(n(y, v)))

with ``v_max = (1 + beta) / (1 - gamma)`` (MBIE-EB's bound for rewards in [0, 1]). ``n``
counts every observation of the pair, not only those still in the FIFO, so the bonus vanishes
as the pair is tried: the policy ends up greedy on the model. Exploration comes from the
bonus, so epsilon defaults to 0. ``values()`` returns these optimistic values.

Where the optimism for untried pairs comes from matters more than the bonus. With the default
``q0 = 1`` every untried pair looks best, so the learner tries nearly every pair of the 3000
states before it settles: on the synthetic 55 x 55 push grid (``learners.synthetic``, 4
learnings) the first episode took 3050 pushes (STM-Q's random walk: 5190) but the first 30
episodes 23384 pushes (STM-Q: 9337). Given the goal-directed prior of
``learners.goal_directed.distance_initial_values`` as ``q0`` (optimism shaped by the distance
to the goal) and ``beta = 0.01``, it took 881 and 3758: the fewest pushes of all the learners.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import numpy as np

from . import _kernels
from .base import COMMON_PARAMS, float_param, model_array
from .stmq import STMQ
from .stmq_reference import MEMORY_PARAM

__all__ = ["STMQMBIE"]


def _with_defaults(params: tuple, **defaults: Any) -> tuple:
    return tuple(replace(p, default=defaults[p.name]) if p.name in defaults else p for p in params)


class STMQMBIE(STMQ):
    """STM-Q with MBIE-EB exploration (parameters gamma, epsilon (default 0), memory,
    q0 (default 1.0, optimistic), value_floor, beta)."""

    name = "stmq-mbie"
    PARAMS = _with_defaults(COMMON_PARAMS, epsilon=0.0, q0=1.0) + (
        MEMORY_PARAM,
        float_param("beta", 0.05, 0.0, 100.0, doc="exploration bonus scale"),
    )

    def _apply_params(self) -> None:
        super()._apply_params()
        self.beta = float(self.params["beta"])
        self.v_max = (1.0 + self.beta) / (1.0 - self.gamma)

    def _init_model(self) -> None:
        super()._init_model()
        self.count = np.zeros(self.pairs.shape[0], dtype=np.int64)

    def _observed(self, k: int) -> None:
        if k >= self.count.size:
            grown = np.zeros(self.pairs.shape[0], dtype=np.int64)
            grown[: self.count.size] = self.count
            self.count = grown
        self.count[k] += 1

    def plan(self) -> None:
        """One in-place sweep of H with the bonus (see the module docstring)."""
        if self.n_h == 0:
            return
        _kernels.sweep_bonus(
            self.q, self.v, self.terminal, self.pairs, self.n_h, self.pool_next,
            self.pool_reward, self.count, self.gamma, self.value_floor, self.beta, self.v_max,
        )

    def model_nbytes(self) -> int:
        return super().model_nbytes() + int(self.count.nbytes)

    def _extra_state(self) -> dict[str, np.ndarray | int | float | str]:
        d = super()._extra_state()
        d["count"] = self.count[: self.n_h].copy()
        return d

    def _load_model_extras(self, d: Mapping[str, Any]) -> None:
        count = model_array(d, "count", "int")
        if count.shape != (self.n_h,) or (self.n_h and count.min() < 1):
            raise ValueError(f"entry 'model.count' ({count.size} counts) does not give each of "
                             f"the {self.n_h} pairs of the history a count of at least 1")
        self.count = np.zeros(self.pairs.shape[0], dtype=np.int64)
        self.count[: self.n_h] = count
