"""STM-Q, a direct transcription of the paper's pseudo-code: the specification.

Short-Term Model-based Q-learning (Adda, Laurent, Le Fort-Piat, ICRA 2005)::

    for each real step (x, u) -> (x', r):
        add (x', r) at the end of M(x, u); if |M(x, u)| > M_max, drop its oldest element
        if (x, u) is not in H, append (x, u) to H              # H: first-visit order
        for each (y, v) in H, in order:                         # one in-place sweep
            Q(y, v) <- (1 / |M(y, v)|) sum_{(y', r) in M(y, v)} [ r + gamma max_w Q(y', w) ]

No learning rate. Clarity over speed: plain Python lists and deques. The floating-point
operations are fixed, because the fast STM-Q (``learners.stmq``) must match them bit for bit:

* the sum runs over the FIFO oldest first, starting from ``0.0``: ``total += r + gamma * v``;
* ``v`` is ``max_w Q(y', w)`` read *at that moment* (the sweep is in place), or ``0.0`` when
  ``y'`` is terminal;
* the mean is ``total / len(M(y, v))``, stored as ``0.0`` when its magnitude is below
  ``value_floor`` (no subnormal ghosts, see ``learners.base``);
* pairs whose state is terminal are skipped (their value is 0 by definition).

The real step itself does not change Q: ``observe`` only stores, ``plan`` sweeps.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Mapping

import numpy as np

from .base import COMMON_PARAMS, Learner, int_param, model_array
from .defaults import DEFAULT_MEMORY

__all__ = ["STMQReference", "MEMORY_PARAM", "read_fifos"]

MEMORY_PARAM = int_param(
    "memory", DEFAULT_MEMORY, 1, 1_000_000, doc="M_max: observations kept per pair (FIFO)"
)


def read_fifos(d: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The canonical STM-Q model entries of a checkpoint (the reference's and the fast one's):
    H as an ``(|H|, 2)`` int64 array, each FIFO's length, and every FIFO's (x', r) one after
    the other, oldest first. ``KeyError`` for a missing entry, ``ValueError`` naming the
    entries whose dtype, dimensions or lengths do not fit."""
    h = model_array(d, "history", "int", ndim=2)
    lengths = model_array(d, "fifo_length", "int")
    nxt = model_array(d, "fifo_next", "int")
    rew = model_array(d, "fifo_reward", "float")
    if h.shape[1] != 2:
        raise ValueError(f"entry 'model.history' has shape {h.shape}; expected (n, 2) pairs")
    if lengths.shape != (h.shape[0],):
        raise ValueError(f"entry 'model.fifo_length' has {lengths.size} lengths for "
                         f"{h.shape[0]} pairs in 'model.history'")
    if nxt.shape != rew.shape or nxt.size != int(lengths.sum()):
        raise ValueError(f"entries 'model.fifo_next', 'model.fifo_reward' hold {nxt.size} and "
                         f"{rew.size} outcomes; 'model.fifo_length' sums to {int(lengths.sum())}")
    return h, lengths, nxt, rew


class STMQReference(Learner):
    """STM-Q as the paper writes it (parameters gamma, epsilon, memory, q0, value_floor)."""

    name = "stmq-reference"
    PARAMS = COMMON_PARAMS + (MEMORY_PARAM,)

    def _apply_params(self) -> None:
        super()._apply_params()
        self.memory = int(self.params["memory"])

    def _init_model(self) -> None:
        self.fifo: dict[tuple[int, int], deque[tuple[int, float]]] = {}
        self.history: list[tuple[int, int]] = []  # H, in order of first visit

    def _observe(self, s: int, a: int, r: float, s2: int) -> None:
        pair = (s, a)
        if pair not in self.fifo:
            self.fifo[pair] = deque(maxlen=self.memory)
            self.history.append(pair)
        self.fifo[pair].append((s2, r))  # a full deque drops its oldest element

    def _state_value(self, y: int) -> float:
        """max_w Q(y, w), or 0.0 for a terminal state."""
        if self.terminal[y]:
            return 0.0
        best = float(self.q[y, 0])
        for w in range(1, self.n_actions):
            x = float(self.q[y, w])
            if x > best:
                best = x
        return best

    def plan(self) -> None:
        """One in-place sweep of H in first-visit order (see the module docstring)."""
        gamma = self.gamma
        for y, v in self.history:
            if self.terminal[y]:
                continue
            outcomes = self.fifo[(y, v)]
            total = 0.0
            for y2, r in outcomes:  # oldest first
                total += r + gamma * self._state_value(y2)
            self.q[y, v] = self._floor(total / len(outcomes))

    def model_nbytes(self) -> int:
        """Not meaningful for Python containers: reported as 0 (see the fast STM-Q)."""
        return 0

    def stored_observations(self) -> int:
        return sum(len(m) for m in self.fifo.values())

    def _extra_state(self) -> dict[str, np.ndarray | int | float | str]:
        h = np.array(self.history, dtype=np.int64).reshape(-1, 2)
        lengths = np.array([len(self.fifo[p]) for p in self.history], dtype=np.int64)
        nxt = np.array([y2 for p in self.history for y2, _ in self.fifo[p]], dtype=np.int64)
        rew = np.array([r for p in self.history for _, r in self.fifo[p]], dtype=np.float64)
        return {"history": h, "fifo_length": lengths, "fifo_next": nxt, "fifo_reward": rew}

    def _load_extra_state(self, d: Mapping[str, Any]) -> None:
        h, lengths, nxt, rew = read_fifos(d)
        if h.size and (h.min() < 0 or h[:, 0].max() >= self.n_states
                       or h[:, 1].max() >= self.n_actions):
            raise ValueError("history holds pairs out of range")
        if nxt.size and (nxt.min() < 0 or nxt.max() >= self.n_states):
            raise ValueError("FIFO holds next states out of range")
        if len(set(map(tuple, h.tolist()))) != h.shape[0]:
            raise ValueError("history lists a pair twice")
        self._init_model()
        pos = 0
        for (y, v), n in zip(h.tolist(), lengths.tolist()):
            if not 1 <= n <= self.memory:
                raise ValueError(f"FIFO of pair {(y, v)} has {n} entries, memory is {self.memory}")
            m: deque[tuple[int, float]] = deque(maxlen=self.memory)
            for k in range(pos, pos + n):
                m.append((int(nxt[k]), float(rew[k])))
            pos += n
            self.fifo[(y, v)] = m
            self.history.append((y, v))
