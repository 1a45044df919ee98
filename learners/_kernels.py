"""Compiled (numba) inner loops of the fast STM-Q family.

The STM model is laid out as one int32 table ``pairs[k, :]``, row ``k`` being the pair of
rank ``k`` in H (first-visit order), and two pools:

* ``pairs[k, STATE]``, ``pairs[k, ACTION]``: the pair (y, v);
* its FIFO is a ring of ``pairs[k, CAP]`` slots starting at ``pairs[k, START]`` in the pools
  ``pool_next`` (int32) and ``pool_reward`` (float64); it holds ``pairs[k, LEN]`` entries,
  the oldest at ring offset ``pairs[k, HEAD]``.

(One row per pair, rather than one array per field, makes the sweep about 25 % faster.)

``v[y]`` caches ``max_w Q(y, w)`` (``0.0`` for terminal states) and is kept exact during the
in-place sweep: max is exact in floating point, so reading ``v[y']`` gives the same number as
the reference's scan of the row at that moment. Every arithmetic operation is written in the
reference's order (``total += r + gamma * v``, oldest first, then ``total / n``), and numba's
default (no fastmath) forbids reassociation and fused multiply-adds, so the results are
bitwise identical to the reference.
"""

from __future__ import annotations

import numpy as np

try:
    from numba import njit

    COMPILED = True
except ImportError:  # pragma: no cover - numba is a declared dependency
    # Without numba the same functions run interpreted: identical results, ~500x slower.
    COMPILED = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda fn: fn

__all__ = ["COMPILED", "sweep", "sweep_bonus", "state_values", "STATE", "ACTION", "START", "CAP", "HEAD",
           "LEN", "N_FIELDS", "sweep_local", "refill_model", "refill_around", "refill_all"]

#: Columns of the ``pairs`` table.
STATE, ACTION, START, CAP, HEAD, LEN = 0, 1, 2, 3, 4, 5
N_FIELDS = 6


@njit(cache=True, nogil=True)
def sweep(q, v, terminal, pairs, n_h, pool_next, pool_reward, gamma, floor):
    """One in-place STM-Q sweep of H (see ``learners.stmq_reference`` for the definition).

    ``q`` must be C-contiguous (it is read and written through a flat view). The body is
    written out in full (not through helper functions): numba then compiles it to a loop about
    three times faster. That holds for an ``inline="always"`` helper too: the shared block
    "store, keeping v[y] exact" as one took this sweep from 0.16 to 0.53 ms
    (`microbench bench --what learners`), so the three sweeps each spell it out.
    """
    n_actions = q.shape[1]
    qf = q.reshape(-1)
    for k in range(n_h):
        y = pairs[k, STATE]
        if terminal[y]:
            continue
        u = pairs[k, ACTION]
        start = pairs[k, START]
        cap = pairs[k, CAP]
        head = pairs[k, HEAD]
        n = pairs[k, LEN]
        # sum over the FIFO, oldest first, of r + gamma * v[y'], from 0.0; the ring is read
        # as (at most) two contiguous segments, without a branch per entry
        total = 0.0
        end1 = head + n
        if end1 > cap:
            end1 = cap
        for idx in range(start + head, start + end1):
            total += pool_reward[idx] + gamma * v[pool_next[idx]]
        for idx in range(start, start + (head + n - end1)):
            total += pool_reward[idx] + gamma * v[pool_next[idx]]
        qn = total / n
        if abs(qn) < floor:
            qn = 0.0
        # store, keeping v[y] = max_w q[y, w] exact
        p = y * n_actions + u
        old = qf[p]
        qf[p] = qn
        vy = v[y]
        if qn > vy:
            v[y] = qn
        elif qn < old and old == vy:
            row = y * n_actions
            best = qf[row]
            for w in range(1, n_actions):
                x = qf[row + w]
                if x > best:
                    best = x
            v[y] = best


@njit(cache=True, nogil=True)
def sweep_bonus(q, v, terminal, pairs, n_h, pool_next, pool_reward, count, gamma, floor, beta,
                v_max):
    """The STM-Q sweep with MBIE-EB's exploration bonus: the FIFO mean, plus
    ``beta / sqrt(count[k])``, clipped at ``v_max``, then the floor."""
    n_actions = q.shape[1]
    qf = q.reshape(-1)
    for k in range(n_h):
        y = pairs[k, STATE]
        if terminal[y]:
            continue
        u = pairs[k, ACTION]
        start = pairs[k, START]
        cap = pairs[k, CAP]
        head = pairs[k, HEAD]
        n = pairs[k, LEN]
        # sum over the FIFO, oldest first, of r + gamma * v[y'], from 0.0; the ring is read
        # as (at most) two contiguous segments, without a branch per entry
        total = 0.0
        end1 = head + n
        if end1 > cap:
            end1 = cap
        for idx in range(start + head, start + end1):
            total += pool_reward[idx] + gamma * v[pool_next[idx]]
        for idx in range(start, start + (head + n - end1)):
            total += pool_reward[idx] + gamma * v[pool_next[idx]]
        qn = total / n
        qn += beta / np.sqrt(np.float64(count[k]))
        if qn > v_max:
            qn = v_max
        if abs(qn) < floor:
            qn = 0.0
        # store, keeping v[y] = max_w q[y, w] exact
        p = y * n_actions + u
        old = qf[p]
        qf[p] = qn
        vy = v[y]
        if qn > vy:
            v[y] = qn
        elif qn < old and old == vy:
            row = y * n_actions
            best = qf[row]
            for w in range(1, n_actions):
                x = qf[row + w]
                if x > best:
                    best = x
            v[y] = best


@njit(cache=True, nogil=True)
def state_values(q, terminal):
    """v[y] = max_w q[y, w], 0.0 for terminal states (the same max as the sweep's)."""
    n_states, n_actions = q.shape
    v = np.empty(n_states, dtype=np.float64)
    for y in range(n_states):
        if terminal[y]:
            v[y] = 0.0
            continue
        best = q[y, 0]
        for w in range(1, n_actions):
            x = q[y, w]
            if x > best:
                best = x
        v[y] = best
    return v


# --------------------------------------------------------------- STM-Q with a local model
# (learners.local_model). The own FIFOs are STM-Q's (``pairs`` and the pools, indexed by
# ``pair_slot[y * n_actions + v]``, -1 for a pair never tried). The planning model is derived
# from them: row ``r`` of ``model_next`` holds the outcomes of pair ``order[r]`` (the sweep's
# r-th pair), its own FIFO's first, then the outcomes it borrows; ``model_n[r]`` counts them
# and ``model_reward[r]`` is the sum of their rewards. The sweep reads the rows in order, so
# the model streams through the cache.


@njit(cache=True, nogil=True)
def sweep_local(q, v, terminal, order, model_next, model_n, model_reward, gamma, floor):
    """One in-place sweep, in the order of ``order``, of every pair that has a model:
    Q(y, v) <- (sum of its outcomes' rewards + gamma * sum of v[y']) / count, that is the
    mean of r + gamma * max_w Q(y', w) over its own and borrowed outcomes. Pairs without a
    model keep their value; terminal states are skipped (``v`` is 0 on them). ``v`` is kept
    equal to max_w q[y, w] as in ``sweep``; values below ``floor`` are stored as 0.0.

    The sum of v uses four accumulators in a fixed order (independent additions pipeline,
    where one running sum waits for each addition in turn): deterministic, bit for bit."""
    n_actions = q.shape[1]
    qf = q.reshape(-1)
    for r in range(order.shape[0]):
        c = model_n[r]
        if c == 0:
            continue
        p = order[r]
        y = p // n_actions
        if terminal[y]:
            continue
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        a3 = 0.0
        j = 0
        while j + 4 <= c:
            a0 += v[model_next[r, j]]
            a1 += v[model_next[r, j + 1]]
            a2 += v[model_next[r, j + 2]]
            a3 += v[model_next[r, j + 3]]
            j += 4
        while j < c:
            a0 += v[model_next[r, j]]
            j += 1
        qn = (model_reward[r] + gamma * ((a0 + a1) + (a2 + a3))) / c
        if abs(qn) < floor:
            qn = 0.0
        old = qf[p]
        qf[p] = qn
        vy = v[y]
        if qn > vy:
            v[y] = qn
        elif qn < old and old == vy:
            row = y * n_actions
            best = qf[row]
            for w in range(1, n_actions):
                x = qf[row + w]
                if x > best:
                    best = x
            v[y] = best


@njit(cache=True, nogil=True)
def refill_model(y, u, quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs, pool_next,
                 pool_reward, pixels, pixel_state, x0, y0, goal, rank, model_next, model_n,
                 model_reward, n_borrowed):
    """Rebuild the model row of pair (y, u): its own FIFO's outcomes and rewards (oldest first:
    the row, hence the sweep's sums, do not depend on where the ring starts, so a restored
    checkpoint, whose rings start at their oldest entry, computes the same bits), then, while
    it holds n < ``quota`` own outcomes, ``quota - n`` displacements of action u observed at
    y's neighbours (``nb_idx[nb_ptr[y]:nb_ptr[y + 1]]``, nearest first; each
    neighbour's FIFO newest first), translated to y's pixel and mapped to a state by
    ``pixel_state`` (the nearest state of every pixel of a box whose corner is (x0, y0));
    a borrowed outcome has reward 1 on the goal, else 0."""
    p = y * n_actions + u
    r = rank[p]
    k = pair_slot[p]
    c = 0
    total = 0.0
    if k >= 0:
        start = pairs[k, START]
        cap = pairs[k, CAP]
        head = pairs[k, HEAD]
        own = pairs[k, LEN]
        for t in range(own):
            idx = head + t
            if idx >= cap:
                idx -= cap
            model_next[r, c] = pool_next[start + idx]
            total += pool_reward[start + idx]
            c += 1
    n_own = c
    need = quota - n_own
    if need > 0:
        yx = pixels[y, 0]
        yy = pixels[y, 1]
        got = 0
        for j in range(nb_ptr[y], nb_ptr[y + 1]):
            z = nb_idx[j]
            kz = pair_slot[z * n_actions + u]
            if kz < 0:
                continue
            start = pairs[kz, START]
            cap = pairs[kz, CAP]
            head = pairs[kz, HEAD]
            n = pairs[kz, LEN]
            dx = yx - pixels[z, 0]
            dy = yy - pixels[z, 1]
            for t in range(n - 1, -1, -1):
                idx = head + t
                if idx >= cap:
                    idx -= cap
                z2 = pool_next[start + idx]
                y2 = pixel_state[pixels[z2, 1] + dy - y0, pixels[z2, 0] + dx - x0]
                model_next[r, c] = y2
                if y2 == goal:
                    total += 1.0
                c += 1
                got += 1
                if got == need:
                    break
            if got == need:
                break
    model_n[r] = c
    model_reward[r] = total
    n_borrowed[p] = c - n_own


@njit(cache=True, nogil=True)
def refill_around(x, u, quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs, pool_next,
                  pool_reward, pixels, pixel_state, x0, y0, goal, rank, model_next, model_n,
                  model_reward, n_borrowed):
    """The FIFO of (x, u) changed: rebuild the model rows of (x, u) and of (y, u) for every
    neighbour y of x (the neighbour relation is symmetric)."""
    refill_model(x, u, quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs, pool_next,
                 pool_reward, pixels, pixel_state, x0, y0, goal, rank, model_next, model_n,
                 model_reward, n_borrowed)
    for j in range(nb_ptr[x], nb_ptr[x + 1]):
        refill_model(nb_idx[j], u, quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs,
                     pool_next, pool_reward, pixels, pixel_state, x0, y0, goal, rank,
                     model_next, model_n, model_reward, n_borrowed)


@njit(cache=True, nogil=True)
def refill_all(quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs, pool_next, pool_reward,
               pixels, pixel_state, x0, y0, goal, rank, model_next, model_n, model_reward,
               n_borrowed):
    """Rebuild every model row (after a checkpoint is loaded)."""
    for y in range(nb_ptr.shape[0] - 1):
        for u in range(n_actions):
            refill_model(y, u, quota, n_actions, nb_ptr, nb_idx, pair_slot, pairs, pool_next,
                         pool_reward, pixels, pixel_state, x0, y0, goal, rank, model_next,
                         model_n, model_reward, n_borrowed)
