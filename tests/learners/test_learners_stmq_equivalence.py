"""The fast STM-Q is bitwise the reference; with M_max = 1 it is deterministic Dyna-Q."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learners import make_learner

N_ACTIONS = 3


@st.composite
def transition_sequences(draw):
    n_states = draw(st.integers(2, 12))
    n_terminal = draw(st.integers(0, 2))
    terminal_states = set(draw(st.lists(st.integers(0, n_states - 1), max_size=n_terminal)))
    rewards = st.one_of(
        st.sampled_from([0.0, 1.0, -1.0, 0.5]),
        st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False),
    )
    steps = draw(
        st.lists(
            st.tuples(
                st.integers(0, n_states - 1),
                st.integers(0, N_ACTIONS - 1),
                rewards,
                st.integers(0, n_states - 1),
            ),
            min_size=1,
            max_size=60,
        )
    )
    seq = [(s, a, r, s2, s2 in terminal_states) for s, a, r, s2 in steps]
    return n_states, seq


common = dict(
    gamma=st.floats(0.0, 0.99),
    q0=st.sampled_from([0.0, 0.0, 1.0, 0.3, -0.5, 1e-310]),
)


@settings(max_examples=150, deadline=None)
@given(
    data=transition_sequences(),
    memory=st.integers(1, 7),
    gamma=common["gamma"],
    q0=common["q0"],
    extra_sweeps=st.integers(0, 2),
)
def test_fast_stmq_is_bitwise_the_reference(data, memory, gamma, q0, extra_sweeps):
    n_states, seq = data
    kw = dict(n_states=n_states, n_actions=N_ACTIONS, seed=0, memory=memory, gamma=gamma, q0=q0)
    fast = make_learner("stmq", **kw)
    ref = make_learner("stmq-reference", **kw)
    for step, (s, a, r, s2, term) in enumerate(seq):
        for learner in (fast, ref):
            learner.observe(s, a, r, s2, term)
            for _ in range(1 + extra_sweeps * (step % 2)):
                learner.plan()
        assert fast.values().tobytes() == ref.values().tobytes(), step
    for y, v in ref.history:
        assert fast.fifo(y, v) == list(ref.fifo[(y, v)])
    assert fast.stored_observations() == ref.stored_observations()


@settings(max_examples=100, deadline=None)
@given(data=transition_sequences(), gamma=common["gamma"], q0=common["q0"])
def test_stmq_memory_one_is_deterministic_dynaq_with_full_sweeps(data, gamma, q0):
    n_states, seq = data
    kw = dict(n_states=n_states, n_actions=N_ACTIONS, seed=0, gamma=gamma, q0=q0)
    stmq = make_learner("stmq", memory=1, **kw)
    dyna = make_learner("dynaq", alpha=1.0, planning="sweep", **kw)
    for step, (s, a, r, s2, term) in enumerate(seq):
        for learner in (stmq, dyna):
            learner.observe(s, a, r, s2, term)
            learner.plan()
        assert stmq.values().tobytes() == dyna.values().tobytes(), step


@settings(max_examples=60, deadline=None)
@given(data=transition_sequences(), memory=st.integers(1, 5), gamma=common["gamma"])
def test_mbie_without_bonus_is_stmq(data, memory, gamma):
    """The MBIE-EB sweep is the STM-Q sweep plus the bonus: with beta = 0 they agree bitwise.

    Rewards are kept in [0, 0.5], so no value comes near MBIE-EB's clip at
    v_max = 1 / (1 - gamma): with rewards up to 1, a reward-1 self-loop converges to
    1 / (1 - gamma), which the rounded sums can exceed by one ulp, and MBIE-EB clips it there
    while STM-Q does not (found by hypothesis: memory 1, gamma 2.2e-07)."""
    n_states, seq = data
    kw = dict(n_states=n_states, n_actions=N_ACTIONS, seed=0, memory=memory, gamma=gamma)
    stmq = make_learner("stmq", q0=1.0, epsilon=0.0, **kw)
    mbie = make_learner("stmq-mbie", beta=0.0, **kw)
    for s, a, r, s2, term in seq:
        for learner in (stmq, mbie):
            learner.observe(s, a, 0.5 * min(max(r, 0.0), 1.0), s2, term)
            learner.plan()
        assert stmq.values().tobytes() == mbie.values().tobytes()


def test_stmq_sweep_reads_values_in_place():
    """The sweep is in place (Gauss-Seidel): a pair later in H sees the value written by an
    earlier one within the same sweep."""
    learner = make_learner("stmq", n_states=3, n_actions=1, seed=0, memory=2, epsilon=0.0)
    learner.observe(1, 0, 1.0, 2, True)   # H[0] = (1, 0): reward 1 into the goal
    learner.observe(0, 0, 0.0, 1, False)  # H[1] = (0, 0): into state 1
    learner.plan()
    assert learner.values()[1, 0] == 1.0
    assert learner.values()[0, 0] == 0.9  # read Q(1, 0) = 1.0 written earlier in the sweep
    ref = make_learner("stmq-reference", n_states=3, n_actions=1, seed=0, memory=2)
    ref.observe(0, 0, 0.0, 1, False)      # the other order: H[0] = (0, 0)
    ref.observe(1, 0, 1.0, 2, True)
    ref.plan()
    assert ref.values()[0, 0] == 0.0      # read Q(1, 0) before it was updated
    ref.plan()
    assert ref.values()[0, 0] == 0.9


def test_fifo_keeps_the_last_memory_outcomes_oldest_first():
    learner = make_learner("stmq", n_states=10, n_actions=1, seed=0, memory=3)
    for s2 in range(1, 7):
        learner.observe(0, 0, float(s2), s2, False)
        assert learner.fifo(0, 0) == [(k, float(k)) for k in range(max(1, s2 - 2), s2 + 1)]
    assert learner.stored_observations() == 3
    assert np.array_equal(learner.history(), [[0, 0]])


def test_interpreted_kernel_matches_the_compiled_one():
    """Without numba the kernels run as plain Python (the fallback): same bytes."""
    from learners import _kernels

    if not _kernels.COMPILED:
        pytest.skip("numba is not installed: the kernels already run interpreted")
    rng = np.random.default_rng(5)
    a = make_learner("stmq", n_states=20, n_actions=3, seed=0, memory=3)
    b = make_learner("stmq", n_states=20, n_actions=3, seed=0, memory=3)
    for _ in range(300):
        s, u, s2 = (int(x) for x in rng.integers(0, [20, 3, 20]))
        for learner in (a, b):
            learner.observe(s, u, float(s2 == 4), s2, s2 == 4)
        a.plan()
        _kernels.sweep.py_func(
            b.q, b.v, b.terminal, b.pairs, b.n_h, b.pool_next, b.pool_reward, b.gamma,
            b.value_floor,
        )
        assert a.values().tobytes() == b.values().tobytes()
