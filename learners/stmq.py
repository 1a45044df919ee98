"""Fast STM-Q: the algorithm of ``learners.stmq_reference``, bit for bit, compiled.

After every step its Q array is bitwise identical to the reference's on the same transition
sequence (a property test checks it). What differs is only the data layout (see
``learners._kernels``): H and the FIFOs are flat arrays, the sweep is a numba loop, and the
state values ``max_w Q(y, w)`` are cached in ``v`` and kept exact during the sweep, so a FIFO
entry costs one multiply-add instead of a scan of a row.

Memory grows with what was observed: a pair's FIFO starts with one slot and doubles (1, 2,
4, ... up to M_max) when it fills, so a pair holding n observations owns fewer than 2n slots,
and the blocks it left behind add fewer than that again. The model (H, FIFO bookkeeping and
pools, without the dense pair index and the cached state values, which are sized like Q) is
therefore bounded by a small constant times the number of stored observations;
``model_nbytes()`` and ``stored_observations()`` report both.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from . import _kernels
from .base import COMMON_PARAMS, Learner
from .stmq_reference import MEMORY_PARAM, read_fifos

__all__ = ["STMQ"]

_INT = np.int32


class STMQ(Learner):
    """STM-Q, fast (parameters gamma, epsilon, memory, q0, value_floor)."""

    name = "stmq"
    PARAMS = COMMON_PARAMS + (MEMORY_PARAM,)

    def _apply_params(self) -> None:
        super()._apply_params()
        self.memory = int(self.params["memory"])

    # -- model storage --------------------------------------------------------------

    def _init_model(self) -> None:
        self.pair_slot = np.full(self.n_states * self.n_actions, -1, dtype=np.int64)
        self.pairs = np.zeros((64, _kernels.N_FIELDS), dtype=_INT)
        self._alloc_pool(256)
        self.n_h = 0
        self.pool_used = 0
        self.v = _kernels.state_values(self.q, self.terminal)

    def _alloc_pool(self, capacity: int) -> None:
        self.pool_next = np.zeros(capacity, dtype=_INT)
        self.pool_reward = np.zeros(capacity, dtype=np.float64)

    def _grow_pairs(self) -> None:
        new = np.zeros((2 * self.pairs.shape[0], _kernels.N_FIELDS), dtype=_INT)
        new[: self.n_h] = self.pairs[: self.n_h]
        self.pairs = new

    def _take_pool(self, size: int) -> int:
        """Reserve ``size`` consecutive pool slots; return the first."""
        start = self.pool_used
        if start + size > self.pool_next.size:
            capacity = max(2 * self.pool_next.size, start + size)
            if capacity > np.iinfo(_INT).max:
                raise MemoryError("STM-Q pool exceeds 2**31 entries")
            nxt = np.zeros(capacity, dtype=_INT)
            rew = np.zeros(capacity, dtype=np.float64)
            nxt[:start] = self.pool_next[:start]
            rew[:start] = self.pool_reward[:start]
            self.pool_next, self.pool_reward = nxt, rew
        self.pool_used = start + size
        return start

    def _new_pair(self, s: int, a: int) -> int:
        if self.n_h == self.pairs.shape[0]:
            self._grow_pairs()
        k = self.n_h
        self.n_h += 1
        self.pair_slot[s * self.n_actions + a] = k
        self.pairs[k] = (s, a, self._take_pool(1), 1, 0, 0)
        return k

    def _ring(self, k: int) -> np.ndarray:
        """Pool indices of FIFO k, oldest first."""
        _, _, start, cap, head, n = (int(x) for x in self.pairs[k])
        return (head + np.arange(n)) % cap + start

    def _push(self, k: int, s2: int, r: float) -> None:
        """Append (s2, r) to FIFO k, dropping its oldest entry when it holds M_max."""
        _, _, start, cap, head, n = (int(x) for x in self.pairs[k])
        row = self.pairs[k]
        if n < cap:
            j = head + n
            if j >= cap:
                j -= cap
            self.pool_next[start + j] = s2
            self.pool_reward[start + j] = r
            row[_kernels.LEN] = n + 1
        elif cap < self.memory:
            new_cap = min(2 * cap, self.memory)
            new_start = self._take_pool(new_cap)
            order = (head + np.arange(n)) % cap + start  # oldest first
            self.pool_next[new_start : new_start + n] = self.pool_next[order]
            self.pool_reward[new_start : new_start + n] = self.pool_reward[order]
            self.pool_next[new_start + n] = s2
            self.pool_reward[new_start + n] = r
            row[_kernels.START] = new_start
            row[_kernels.CAP] = new_cap
            row[_kernels.HEAD] = 0
            row[_kernels.LEN] = n + 1
        else:  # full: overwrite the oldest
            self.pool_next[start + head] = s2
            self.pool_reward[start + head] = r
            row[_kernels.HEAD] = (head + 1) % cap

    # -- protocol -----------------------------------------------------------------------

    def _observe(self, s: int, a: int, r: float, s2: int) -> None:
        k = int(self.pair_slot[s * self.n_actions + a])
        if k < 0:
            k = self._new_pair(s, a)
        self._observed(k)
        self._push(k, s2, r)

    def _observed(self, k: int) -> None:
        """Hook: pair k is being observed once more."""

    def _on_new_terminal(self, s: int) -> None:
        self.v[s] = 0.0

    def plan(self) -> None:
        """One in-place sweep of H in first-visit order, exactly as the reference."""
        if self.n_h == 0:
            return
        _kernels.sweep(
            self.q, self.v, self.terminal, self.pairs, self.n_h,
            self.pool_next, self.pool_reward, self.gamma, self.value_floor,
        )

    # -- introspection --------------------------------------------------------------------

    def history(self) -> np.ndarray:
        """H as an ``(|H|, 2)`` int64 array of (state, action), in first-visit order."""
        return self.pairs[: self.n_h, : _kernels.ACTION + 1].astype(np.int64)

    def fifo(self, state: int, action: int) -> list[tuple[int, float]]:
        """The FIFO M(state, action), oldest first (empty if the pair was never seen).
        Raises ``ValueError`` for a state or action out of range."""
        s = self._check_state(state, "state")
        k = int(self.pair_slot[s * self.n_actions + self._check_action(action)])
        if k < 0:
            return []
        idx = self._ring(k)
        return list(zip(self.pool_next[idx].tolist(), self.pool_reward[idx].tolist()))

    def stored_observations(self) -> int:
        return int(self.pairs[: self.n_h, _kernels.LEN].sum())

    def model_nbytes(self) -> int:
        """Bytes allocated for H, the FIFO bookkeeping and the pools (the parts that grow
        with the observations); the dense pair index and cached V are ``index_nbytes``."""
        return int(self.pairs.nbytes + self.pool_next.nbytes + self.pool_reward.nbytes)

    def index_nbytes(self) -> int:
        """Bytes of the arrays sized by the state space (pair index and cached V)."""
        return int(self.pair_slot.nbytes + self.v.nbytes)

    # -- checkpoints: the same canonical layout as the reference's -------------------------

    def _rings(self) -> np.ndarray:
        """Pool indices of every FIFO of H, each oldest first, in H's order: the `_ring` of
        each pair, concatenated, computed in one pass (a checkpoint is written at every
        episode end, and H holds up to n_states * n_actions pairs)."""
        rows = self.pairs[: self.n_h].astype(np.int64)
        lengths = rows[:, _kernels.LEN]
        firsts = np.cumsum(lengths) - lengths  # where each FIFO's entries begin in the result
        within = np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(firsts, lengths)
        return ((np.repeat(rows[:, _kernels.HEAD], lengths) + within)
                % np.repeat(rows[:, _kernels.CAP], lengths) + np.repeat(rows[:, _kernels.START], lengths))

    def _extra_state(self) -> dict[str, np.ndarray | int | float | str]:
        n = self.n_h
        lengths = self.pairs[:n, _kernels.LEN].astype(np.int64)
        idx = self._rings()
        return {
            "history": self.history(),
            "fifo_length": lengths,
            "fifo_next": self.pool_next[idx].astype(np.int64),
            "fifo_reward": self.pool_reward[idx].copy(),
        }

    def _load_extra_state(self, d: Mapping[str, Any]) -> None:
        h, lengths, nxt, rew = read_fifos(d)
        n = h.shape[0]
        if n and (lengths.min() < 1 or lengths.max() > self.memory):
            raise ValueError(f"FIFO lengths must be in [1, {self.memory}]")
        if n and (h.min() < 0 or h[:, 0].max() >= self.n_states or h[:, 1].max() >= self.n_actions):
            raise ValueError("history holds pairs out of range")
        if nxt.size and (nxt.min() < 0 or nxt.max() >= self.n_states):
            raise ValueError("FIFO holds next states out of range")
        keys = h[:, 0] * self.n_actions + h[:, 1]
        if np.unique(keys).size != n:
            raise ValueError("history lists a pair twice")
        self.pair_slot = np.full(self.n_states * self.n_actions, -1, dtype=np.int64)
        self.pairs = np.zeros((max(64, n), _kernels.N_FIELDS), dtype=_INT)
        self._alloc_pool(max(256, int(nxt.size)))
        self.n_h = n
        self.pool_used = int(nxt.size)
        if n:
            self.pair_slot[keys] = np.arange(n)
            self.pairs[:n, _kernels.STATE] = h[:, 0]
            self.pairs[:n, _kernels.ACTION] = h[:, 1]
            self.pairs[:n, _kernels.START] = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            self.pairs[:n, _kernels.CAP] = lengths
            self.pairs[:n, _kernels.HEAD] = 0
            self.pairs[:n, _kernels.LEN] = lengths
            self.pool_next[: nxt.size] = nxt
            self.pool_reward[: rew.size] = rew
        self.v = _kernels.state_values(self.q, self.terminal)
        self._load_model_extras(d)

    def _load_model_extras(self, d: Mapping[str, Any]) -> None:
        """Hook for subclasses that keep more per-pair state."""
