"""Prioritized sweeping (Moore and Atkeson 1993) with a sparse model.

The model is the maximum-likelihood estimate of the transitions seen: per pair (x, u) the
number of observations n(x, u) and the sum of their rewards, and per distinct observed triple
(x, u, x') its count n(x, u, x'). It is stored sparsely: one row per distinct triple (linked
to the other triples of its pair and to the other triples into the same x'), one row per pair
seen, plus dense indices the size of Q and V. Its memory thus grows with the transitions
observed, never with |X| x |U| x |X| (the paper's objection to prioritized sweeping).

The full backup of a pair is::

    B(x, u) = R_sum / n  +  gamma * (sum_{x'} n(x, u, x') V(x')) / n,   V(x') = max_w Q(x', w)

with V = 0 for terminal states. ``observe`` updates the model and queues (x, u) with priority
``|B(x, u) - Q(x, u)|`` if that exceeds ``theta``; ``plan`` pops up to ``planning_steps`` pairs
of highest priority, sets ``Q = B`` (stored as 0.0 below the value floor) and queues every
predecessor pair of x whose own priority exceeds ``theta`` (as it does when x becomes
terminal, its V then 0). Ties in the queue go first in, first out; the queue is part of the
checkpoint.
"""

from __future__ import annotations

import heapq
import sys
from typing import Any, Mapping

import numpy as np

from .base import COMMON_PARAMS, Learner, float_param, int_param, model_array, model_int
from .defaults import DEFAULT_PLANNING_STEPS


def _walk_lists(heads: np.ndarray, links: np.ndarray, owner_of: np.ndarray, n_items: int,
                what: str) -> np.ndarray:
    """Follow each linked list `heads[o]` -> `links[t]` ... -> -1 (a head of -1: none) and
    check that every item on owner o's list has `owner_of[item] == o` and is on no other list
    (which also rules out a cycle); returns which items were seen. Raises ValueError naming
    `what` and the owner otherwise."""
    seen = np.zeros(n_items, dtype=np.bool_)
    for owner in np.flatnonzero(heads >= 0).tolist():
        t = int(heads[owner])
        while t >= 0:
            if seen[t] or int(owner_of[t]) != owner:
                raise ValueError(f"{what} {owner} are not a list of their own")
            seen[t] = True
            t = int(links[t])
    return seen

__all__ = ["PrioritizedSweeping"]

_INT = np.int32


class _Grow:
    """A growable 1-D numpy array (capacity doubling)."""

    __slots__ = ("data", "size")

    def __init__(self, dtype: Any, capacity: int = 64) -> None:
        self.data = np.zeros(capacity, dtype=dtype)
        self.size = 0

    def append(self, value: Any) -> int:
        if self.size == self.data.size:
            new = np.zeros(2 * self.data.size, dtype=self.data.dtype)
            new[: self.size] = self.data[: self.size]
            self.data = new
        i = self.size
        self.data[i] = value
        self.size += 1
        return i

    def used(self) -> np.ndarray:
        return self.data[: self.size]

    def load(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=self.data.dtype)
        self.data = np.zeros(max(64, 2 * values.size), dtype=self.data.dtype)
        self.data[: values.size] = values
        self.size = int(values.size)


class PrioritizedSweeping(Learner):
    """Prioritized sweeping (parameters gamma, epsilon, q0, value_floor, planning_steps,
    theta)."""

    name = "prioritized"
    PARAMS = COMMON_PARAMS + (
        int_param(
            "planning_steps", DEFAULT_PLANNING_STEPS, 1, 10_000_000,
            doc="backups (queue pops) per plan() call",
        ),
        float_param(
            "theta", 1e-5, 0.0, 1.0, doc="smallest priority that enters the queue"
        ),
    )

    _TRANSITION_FIELDS = ("tr_pair", "tr_next", "tr_count", "tr_next_of_pair", "tr_next_into")
    _PAIR_FIELDS = ("pr_state", "pr_action", "pr_count", "pr_reward_sum", "pr_first")

    def _apply_params(self) -> None:
        super()._apply_params()
        self.planning_steps = int(self.params["planning_steps"])
        self.theta = float(self.params["theta"])

    def _init_model(self) -> None:
        n_pairs = self.n_states * self.n_actions
        self.pair_slot = np.full(n_pairs, -1, dtype=_INT)  # pair id -> row of the pair tables
        self.into_first = np.full(self.n_states, -1, dtype=_INT)  # x' -> first triple into x'
        # one row per distinct triple (x, u, x')
        self.tr_pair = _Grow(_INT)          # row of its pair
        self.tr_next = _Grow(_INT)          # x'
        self.tr_count = _Grow(np.int64)     # n(x, u, x')
        self.tr_next_of_pair = _Grow(_INT)  # next triple of the same pair, -1 at the end
        self.tr_next_into = _Grow(_INT)     # next triple into the same x', -1 at the end
        # one row per pair seen
        self.pr_state = _Grow(_INT)
        self.pr_action = _Grow(_INT)
        self.pr_count = _Grow(np.int64)          # n(x, u)
        self.pr_reward_sum = _Grow(np.float64)   # sum of rewards
        self.pr_first = _Grow(_INT)              # first triple of the pair
        self.queued = _Grow(np.float64)          # priority the pair is queued with, 0 if not
        self.heap: list[tuple[float, int, int]] = []  # (-priority, sequence, pair row)
        self.sequence = 0
        self.n_queued = 0  # pairs with a live queue entry
        self.observations = 0
        self._refresh_v()  # v[y] = max_w Q(y, w), 0 for terminal states

    # -- model ---------------------------------------------------------------------------

    def _on_new_terminal(self, s: int) -> None:
        self.v[s] = 0.0
        self._enqueue_predecessors(s)

    def _enqueue_predecessors(self, s: int) -> None:
        """Queue every pair with an observed transition into ``s`` (V(s) has changed)."""
        t = int(self.into_first[s])
        while t >= 0:
            kp = int(self.tr_pair.data[t])
            self._enqueue(kp, self._priority(kp))
            t = int(self.tr_next_into.data[t])

    def _refresh_v(self) -> None:
        self.v = self.q.max(axis=1)
        self.v[self.terminal] = 0.0

    def _backup(self, k: int) -> float:
        n = float(self.pr_count.data[k])
        total = 0.0
        t = int(self.pr_first.data[k])
        nxt, cnt, link, v = self.tr_next.data, self.tr_count.data, self.tr_next_of_pair.data, self.v
        while t >= 0:
            total += float(cnt[t]) * float(v[nxt[t]])
            t = int(link[t])
        return float(self.pr_reward_sum.data[k]) / n + self.gamma * total / n

    def _priority(self, k: int) -> float:
        s, a = int(self.pr_state.data[k]), int(self.pr_action.data[k])
        return abs(self._backup(k) - float(self.q[s, a]))

    def _enqueue(self, k: int, priority: float) -> None:
        if priority > self.theta and priority > self.queued.data[k]:
            if self.queued.data[k] == 0.0:
                self.n_queued += 1
            self.queued.data[k] = priority
            heapq.heappush(self.heap, (-priority, self.sequence, k))
            self.sequence += 1
            if len(self.heap) > 2 * self.n_queued + 64:
                self._prune_heap()

    def _prune_heap(self) -> None:
        """Drop stale queue entries (superseded by a higher priority or already popped)."""
        live = [e for e in self.heap if self.queued.data[e[2]] == -e[0]]
        heapq.heapify(live)
        self.heap = live

    def _observe(self, s: int, a: int, r: float, s2: int) -> None:
        self.observations += 1
        pid = s * self.n_actions + a
        k = int(self.pair_slot[pid])
        if k < 0:
            k = self.pr_state.append(s)
            self.pr_action.append(a)
            self.pr_count.append(0)
            self.pr_reward_sum.append(0.0)
            self.pr_first.append(-1)
            self.queued.append(0.0)
            self.pair_slot[pid] = k
        self.pr_count.data[k] += 1
        self.pr_reward_sum.data[k] += r
        t = int(self.pr_first.data[k])
        last = -1
        while t >= 0 and int(self.tr_next.data[t]) != s2:
            last = t
            t = int(self.tr_next_of_pair.data[t])
        if t >= 0:
            self.tr_count.data[t] += 1
        else:
            t = self.tr_pair.append(k)
            self.tr_next.append(s2)
            self.tr_count.append(1)
            self.tr_next_of_pair.append(-1)
            self.tr_next_into.append(int(self.into_first[s2]))
            self.into_first[s2] = t
            if last >= 0:
                self.tr_next_of_pair.data[last] = t
            else:
                self.pr_first.data[k] = t
        self._enqueue(k, self._priority(k))

    def plan(self) -> None:
        """Up to ``planning_steps`` backups, highest priority first (see module doc)."""
        done = 0
        # self.heap, not a local name: _enqueue's pruning replaces the list during planning
        while self.heap and done < self.planning_steps:
            neg, _, k = heapq.heappop(self.heap)
            if self.queued.data[k] != -neg:
                continue  # stale entry
            self.queued.data[k] = 0.0
            self.n_queued -= 1
            s, a = int(self.pr_state.data[k]), int(self.pr_action.data[k])
            done += 1
            if self.terminal[s]:
                continue
            self.q[s, a] = self._floor(self._backup(k))
            self.v[s] = self.q[s].max()
            self._enqueue_predecessors(s)

    # -- introspection ------------------------------------------------------------------

    def stored_observations(self) -> int:
        """Distinct triples (x, u, x') in the model (each with its count)."""
        return self.tr_pair.size

    def model_nbytes(self) -> int:
        """Bytes allocated for the triples, the pairs seen and the queue (the parts that grow
        with the observations; ``index_nbytes`` has the dense indices)."""
        arrays = sum(getattr(self, f).data.nbytes for f in self._TRANSITION_FIELDS)
        arrays += sum(getattr(self, f).data.nbytes for f in self._PAIR_FIELDS)
        arrays += self.queued.data.nbytes
        heap = sys.getsizeof(self.heap)
        if self.heap:
            e = self.heap[0]
            heap += len(self.heap) * (
                sys.getsizeof(e) + sys.getsizeof(e[0]) + sys.getsizeof(e[1]) + sys.getsizeof(e[2])
            )
        return int(arrays + heap)

    def index_nbytes(self) -> int:
        """Bytes of the dense indices (sized like Q and V, not by the observations)."""
        return int(self.pair_slot.nbytes + self.into_first.nbytes + self.v.nbytes)

    # -- checkpoints -------------------------------------------------------------------

    def _check_model(self) -> None:
        """Refuse a loaded model whose row numbers, links or counts do not hold together (a
        damaged checkpoint): numpy would otherwise fail later with an IndexError, wrap a
        negative row round to the last one, or a cycle of links would never end."""
        n_tr, n_pr = self.tr_pair.size, self.pr_state.size

        def within(name: str, values: np.ndarray, lo: int, hi: int) -> None:
            if values.size and (int(values.min()) < lo or int(values.max()) >= hi):
                raise ValueError(f"{name} holds entries out of range [{lo}, {hi})")

        within("tr_pair", self.tr_pair.used(), 0, n_pr)
        within("tr_next", self.tr_next.used(), 0, self.n_states)
        within("tr_next_of_pair", self.tr_next_of_pair.used(), -1, n_tr)
        within("tr_next_into", self.tr_next_into.used(), -1, n_tr)
        within("pr_state", self.pr_state.used(), 0, self.n_states)
        within("pr_action", self.pr_action.used(), 0, self.n_actions)
        within("pr_first", self.pr_first.used(), 0, n_tr)
        within("pair_slot", self.pair_slot, -1, n_pr)
        within("into_first", self.into_first, -1, n_tr)
        within("heap_pair", np.array([e[2] for e in self.heap], dtype=np.int64), 0, n_pr)
        if n_tr and int(self.tr_count.used().min()) < 1:
            raise ValueError("tr_count holds counts below 1")
        queued = self.queued.used()
        if n_pr and not (np.all(np.isfinite(queued)) and float(queued.min()) >= 0.0):
            raise ValueError("queued holds negative or non-finite priorities")
        if any(not e[0] <= 0.0 for e in self.heap):
            raise ValueError("heap_priority holds positive entries (they are stored negated)")
        heap = self.heap
        if any(heap[(i - 1) // 2] > heap[i] for i in range(1, len(heap))):
            raise ValueError("heap_priority, heap_sequence, heap_pair are not in heap order")
        if heap and max(e[1] for e in heap) >= self.sequence:
            raise ValueError("sequence is not past every heap_sequence (ties would lose their "
                             "first-in, first-out order)")
        # (a pair can hold two live entries: re-queued, after a pop, with the very priority
        # of an entry left stale before it)
        live = {e[2] for e in heap if queued[e[2]] == -e[0]}
        if live != set(np.flatnonzero(queued > 0.0).tolist()):
            raise ValueError("heap_pair does not hold a live entry for every pair queued marks "
                             "as queued, and for no other")
        pids = self.pr_state.used().astype(np.int64) * self.n_actions + self.pr_action.used()
        slots = np.flatnonzero(self.pair_slot >= 0)
        if (slots.size != n_pr or not np.array_equal(np.sort(pids), slots)
                or not np.array_equal(self.pair_slot[pids], np.arange(n_pr))):
            raise ValueError("pair_slot does not index the pairs of pr_state, pr_action")
        # every triple on the list of its own pair, and on the list into its own x', once
        tr_pair, tr_next = self.tr_pair.used(), self.tr_next.used()
        link_pair, link_into = self.tr_next_of_pair.used(), self.tr_next_into.used()
        seen_pair = _walk_lists(self.pr_first.used(), link_pair, tr_pair, n_tr,
                                "pr_first, tr_next_of_pair: the triples of pair row")
        seen_into = _walk_lists(self.into_first, link_into, tr_next, n_tr,
                                "into_first, tr_next_into: the triples into state")
        if not (seen_pair.all() and seen_into.all()):
            raise ValueError("tr_next_of_pair, tr_next_into: some triples are on no list")
        per_pair = np.bincount(tr_pair, weights=self.tr_count.used(), minlength=n_pr)
        if not np.array_equal(per_pair, self.pr_count.used().astype(np.float64)):
            raise ValueError("pr_count is not the sum of its triples' tr_count")

    def _extra_state(self) -> dict[str, np.ndarray | int | float | str]:
        d: dict[str, np.ndarray | int | float | str] = {
            f: getattr(self, f).used().copy()
            for f in self._TRANSITION_FIELDS + self._PAIR_FIELDS + ("queued",)
        }
        d["pair_slot"] = self.pair_slot.copy()
        d["into_first"] = self.into_first.copy()
        d["heap_priority"] = np.array([e[0] for e in self.heap], dtype=np.float64)
        d["heap_sequence"] = np.array([e[1] for e in self.heap], dtype=np.int64)
        d["heap_pair"] = np.array([e[2] for e in self.heap], dtype=np.int64)
        d["sequence"] = self.sequence
        d["observations"] = self.observations
        return d

    def _load_extra_state(self, d: Mapping[str, Any]) -> None:
        self._init_model()
        for f in self._TRANSITION_FIELDS + self._PAIR_FIELDS + ("queued",):
            grow = getattr(self, f)
            grow.load(model_array(d, f, "float" if grow.data.dtype.kind == "f" else "int"))
        for fields in (self._TRANSITION_FIELDS, self._PAIR_FIELDS + ("queued",)):
            if len({getattr(self, f).size for f in fields}) != 1:
                sizes = ", ".join(f"'model.{f}' {getattr(self, f).size}" for f in fields)
                raise ValueError(f"entries of one row each differ in length: {sizes}")
        pair_slot = model_array(d, "pair_slot", "int")
        into_first = model_array(d, "into_first", "int")
        for f, arr, own in (("pair_slot", pair_slot, self.pair_slot),
                            ("into_first", into_first, self.into_first)):
            if arr.shape != own.shape:
                raise ValueError(f"entry 'model.{f}' has shape {arr.shape}; expected {own.shape}")
            if arr.size and (int(arr.min()) < -1 or int(arr.max()) > np.iinfo(_INT).max):
                raise ValueError(f"{f} holds entries out of range")
        self.pair_slot, self.into_first = pair_slot.astype(_INT), into_first.astype(_INT)
        pri = model_array(d, "heap_priority", "float").tolist()
        seq = model_array(d, "heap_sequence", "int").tolist()
        pair = model_array(d, "heap_pair", "int").tolist()
        if not len(pri) == len(seq) == len(pair):
            raise ValueError(f"entries 'model.heap_priority', 'model.heap_sequence', "
                             f"'model.heap_pair' differ in length ({len(pri)}, {len(seq)}, "
                             f"{len(pair)})")
        self.heap = list(zip(pri, seq, pair))  # stored in heap order: the invariant holds
        self.sequence = model_int(d, "sequence")
        self._check_model()
        self.n_queued = int(np.count_nonzero(self.queued.used()))
        self._refresh_v()
        self.observations = model_int(d, "observations")
