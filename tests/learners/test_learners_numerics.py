"""Floating point: no subnormal ghost values, the same handling in every STM-Q."""

from __future__ import annotations

import numpy as np
import pytest

from learners import make_learner
from learners.defaults import DEFAULT_VALUE_FLOOR, SMALLEST_NORMAL

SMALLEST_SUBNORMAL = 5e-324


def test_products_of_gamma_never_reach_zero():
    """The fact the handling is for: a decaying value gets stuck at the smallest subnormal."""
    x = 1.0
    for _ in range(20000):
        x *= 0.9
    assert 0.0 < x < SMALLEST_NORMAL  # a subnormal "ghost" (2.5e-323)
    assert x * 0.9 == x               # that will never decay further
    assert 0.9 * SMALLEST_SUBNORMAL == SMALLEST_SUBNORMAL


def _lose_the_goal(learner):
    """A two-state cycle that first leads to the goal, then forgets it (M_max = 1 FIFOs):
    every value should decay to exactly zero."""
    learner.observe(0, 0, 0.0, 1, False)
    learner.observe(1, 0, 1.0, 2, True)
    learner.plan()
    learner.observe(1, 0, 0.0, 0, False)  # overwrites the only goal outcome


@pytest.mark.parametrize("floor", [DEFAULT_VALUE_FLOOR, SMALLEST_NORMAL])
def test_stmq_ghost_values_become_exact_zeros(floor):
    kw = dict(n_states=3, n_actions=2, seed=0, memory=1, epsilon=0.0, value_floor=floor)
    fast, ref = make_learner("stmq", **kw), make_learner("stmq-reference", **kw)
    for learner in (fast, ref):
        _lose_the_goal(learner)
    bound = int(np.log(floor) / np.log(0.9 ** 2)) + 5  # the cycle decays by gamma^2 a sweep
    for sweep in range(bound):
        for learner in (fast, ref):
            learner.plan()
            q = learner.values()
            assert not np.any((q != 0) & (np.abs(q) < SMALLEST_NORMAL)), sweep  # no subnormal
        assert fast.values().tobytes() == ref.values().tobytes()
    assert np.all(fast.values() == 0.0)
    # no ghost policy: in state 0 the cycle's action and the untried one are exactly tied,
    # and ties are broken at random
    assert {fast.act(0) for _ in range(40)} == {0, 1}


@pytest.mark.parametrize("name", ["qlearning", "dynaq", "stmq-mbie"])
def test_other_learners_store_no_subnormals(name):
    kw = dict(n_states=3, n_actions=2, seed=0, epsilon=0.0)
    if name in ("qlearning", "dynaq"):
        kw["alpha"] = 1.0
    if name == "stmq-mbie":
        kw.update(memory=1, beta=0.0, q0=0.0)
    learner = make_learner(name, **kw)
    _lose_the_goal(learner)
    for _ in range(4000):
        learner.observe(0, 0, 0.0, 1, False)
        learner.observe(1, 0, 0.0, 0, False)
        learner.plan()
        q = learner.values()
        assert not np.any((q != 0) & (np.abs(q) < SMALLEST_NORMAL))
    assert np.all(learner.values() == 0.0)


def test_floor_keeps_true_values_of_long_paths():
    """A reward 1,000 steps away is worth 0.9**999 = 1.7e-46, far above the default floor:
    the floor removes ghosts, not information."""
    n = 1001
    learner = make_learner("stmq", n_states=n + 1, n_actions=1, seed=0, memory=1)
    for s in range(n - 1, -1, -1):
        learner.observe(s, 0, 1.0 if s == n - 1 else 0.0, s + 1, s == n - 1)
    learner.plan()  # H is in order from the goal back: one sweep propagates everything
    assert learner.values()[0, 0] == pytest.approx(0.9 ** (n - 1), rel=1e-9)
    assert learner.values()[0, 0] > DEFAULT_VALUE_FLOOR


def test_prioritized_floors_values_of_a_long_chain():
    """Prioritized sweeping's model keeps every outcome, so its values do not decay; on a
    chain 2,400 steps long the far values (0.9**2399 = 1e-110) fall below the floor and are
    stored as exact zeros, never as subnormals."""
    n = 2400
    learner = make_learner(
        "prioritized", n_states=n + 1, n_actions=1, seed=0, planning_steps=10**6, theta=0.0
    )
    for s in range(n):
        learner.observe(s, 0, 1.0 if s == n - 1 else 0.0, s + 1, s == n - 1)
    learner.plan()
    v = learner.values()[:n, 0]
    k = n - 1 - np.arange(n)  # steps to the goal after the first push
    assert v[-1] == 1.0
    expected_nonzero = 0.9 ** k.astype(float) >= DEFAULT_VALUE_FLOOR
    assert np.array_equal(v != 0.0, expected_nonzero)
    assert not np.any((v != 0) & (np.abs(v) < SMALLEST_NORMAL))
    np.testing.assert_allclose(v[expected_nonzero], 0.9 ** k[expected_nonzero], rtol=1e-9)


def test_a_q_learning_step_is_the_papers_equation_exactly():
    """Q(x,u) <- Q(x,u) + alpha [r + gamma max_v Q(x',v) - Q(x,u)] for one observed step, on
    a pair and values chosen so that swapping alpha and 1 - alpha, or the max for another
    action's value, would give another number."""
    from learners import make_learner
    q = make_learner("qlearning", n_states=4, n_actions=3, seed=0, alpha=0.3, gamma=0.9, q0=0.0)
    q.q[1] = [0.2, 0.7, 0.4]
    q.q[0, 2] = 0.5
    q.observe(0, 2, 0.25, 1, False)
    assert q.q[0, 2] == pytest.approx(0.5 + 0.3 * (0.25 + 0.9 * 0.7 - 0.5), rel=1e-12)
    assert q.q[0, 2] == pytest.approx(0.7 * 0.5 + 0.3 * (0.25 + 0.63), rel=1e-12)
    assert q.values()[0].tolist()[:2] == [0.0, 0.0]  # only the pair observed moves
    # into a terminal state the target is the reward alone: its row of Q is 0 from then on
    q.q[2] = [0.9, 0.9, 0.9]
    q.q[3, 1] = 0.4
    q.observe(3, 1, 1.0, 2, True)
    assert q.q[3, 1] == pytest.approx(0.7 * 0.4 + 0.3 * 1.0, rel=1e-12)
    assert q.q[2].tolist() == [0.0, 0.0, 0.0]
