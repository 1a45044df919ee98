"""Each learner's greedy policy becomes optimal on small MDPs of known optimal values;
STM-Q's values approach Q* on a stochastic grid, Dyna-Q's last-outcome model is biased."""

from __future__ import annotations

import numpy as np
import pytest

from learners import distance_initial_values, make_learner

from learners_mdps import chain, greedy_policy, run, stochastic_grid

GAMMA = 0.9


def _params(name: str, mdp, **extra):
    p = dict(extra)
    if name == "stmq-goal":
        # distance to the goal: the chain's index gap / the grid's Manhattan distance
        n = mdp.n_states
        goal = int(np.flatnonzero(mdp.terminal)[0])
        if mdp.name == "chain":
            d = np.abs(np.arange(n) - goal).astype(float)
        else:
            w = int(round(np.sqrt(n)))
            xs, ys = np.arange(n) % w, np.arange(n) // w
            d = np.abs(xs - goal % w) + np.abs(ys - goal // w).astype(float)
        p["q0"] = distance_initial_values(d, mdp.n_actions, GAMMA, 1.0)
    if name == "stmq-local":
        # the chain on a row of pixels, the grid on its square of pixels
        n = mdp.n_states
        w = n if mdp.name == "chain" else int(round(np.sqrt(n)))
        s = np.arange(n)
        p["goal_state"] = int(np.flatnonzero(mdp.terminal)[0])
        p["state_pixels"] = np.stack([s % w, s // w], axis=1)
        p.setdefault("radius_px", 1.5)
    if name in ("qlearning", "dynaq"):
        p.setdefault("alpha", 0.2)
    return p


ALL = ["qlearning", "dynaq", "stmq", "stmq-reference", "prioritized", "stmq-mbie", "stmq-goal",
       "stmq-local"]


@pytest.mark.parametrize("name", ALL)
def test_greedy_policy_optimal_on_deterministic_chain(name):
    mdp = chain(8)
    learner = make_learner(
        name, n_states=mdp.n_states, n_actions=2, seed=3, gamma=GAMMA, **_params(name, mdp)
    )
    run(learner, mdp, 3000, seed=11)
    q_star = mdp.optimal_q(GAMMA)
    policy = greedy_policy(learner)
    live = ~mdp.terminal
    assert np.all(policy[live] == 1), policy
    if name not in ("qlearning", "dynaq", "stmq-mbie"):
        # exact model-based values on a deterministic chain
        np.testing.assert_allclose(learner.values()[live], q_star[live], atol=1e-9)


# Q-learning's fixed step size needs many more samples on the stochastic grid.
GRID_STEPS = {"qlearning": 40000, "stmq-reference": 6000, "prioritized": 8000}


@pytest.mark.parametrize("name", ALL)
def test_greedy_policy_optimal_on_stochastic_grid(name):
    mdp = stochastic_grid()
    extra = {"memory": 60} if name.startswith("stmq") else {}
    if name == "stmq-reference":
        extra = {"memory": 30}
    if name == "qlearning":
        extra = {"alpha": 0.05}
    if name == "dynaq":
        # a small step: the planning updates then average the successive last outcomes
        # (with large steps the last-outcome model's bias shows, see the test below)
        extra = {"alpha": 0.02, "planning_steps": 5}
    learner = make_learner(
        name, n_states=mdp.n_states, n_actions=4, seed=5, gamma=GAMMA, epsilon=0.2,
        **_params(name, mdp, **extra),
    )
    run(learner, mdp, GRID_STEPS.get(name, 20000), seed=7)
    policy = greedy_policy(learner)
    v_pi = mdp.policy_values(policy, GAMMA)
    v_star = mdp.optimal_q(GAMMA).max(axis=1)
    live = ~mdp.terminal
    # the greedy policy's own value equals the optimum (exactly: ties are exact, gaps wide)
    assert np.max(v_star[live] - v_pi[live]) < 1e-9, (v_star - v_pi).round(4)


def test_stmq_values_approach_q_star_on_stochastic_grid():
    mdp = stochastic_grid()
    q_star = mdp.optimal_q(GAMMA)
    learner = make_learner("stmq", n_states=16, n_actions=4, seed=1, memory=400, epsilon=0.5)
    run(learner, mdp, 40000, seed=2)
    err = np.abs(learner.values() - q_star)[~mdp.terminal]
    assert err.max() < 0.03, err.max()


def test_dynaq_last_outcome_model_is_biased_on_stochastic_grid():
    """With its model planned to convergence, Dyna-Q computes the values of the deterministic
    MDP made of the last outcomes, far from Q*; STM-Q on the same transitions does not."""
    mdp = stochastic_grid()
    q_star = mdp.optimal_q(GAMMA)
    dyna = make_learner(
        "dynaq", n_states=16, n_actions=4, seed=1, alpha=1.0, planning="sweep", epsilon=0.5
    )
    stmq = make_learner("stmq", n_states=16, n_actions=4, seed=1, memory=400, epsilon=0.5)
    rng = np.random.default_rng(4)
    s = 0
    for _ in range(40000):
        a = int(rng.integers(4))
        s2 = int(rng.choice(16, p=mdp.P[s, a]))
        done = bool(mdp.terminal[s2])
        for learner in (dyna, stmq):
            learner.observe(s, a, mdp.reward(s2), s2, done)
        s = 0 if done else s2
    for _ in range(300):
        dyna.plan()
        stmq.plan()
    live = ~mdp.terminal
    dyna_err = np.abs(dyna.values() - q_star)[live]
    stmq_err = np.abs(stmq.values() - q_star)[live]
    assert stmq_err.max() < 0.03
    assert dyna_err.max() > 0.1
    # and the bias is the last-outcome model's: Dyna-Q's values are exactly the fixed point
    # of the deterministic model it keeps
    nxt = dyna.model_next.reshape(16, 4)
    v = dyna.values().max(axis=1)
    target = mdp.terminal[nxt].astype(float) + GAMMA * np.where(mdp.terminal[nxt], 0.0, v[nxt])
    np.testing.assert_allclose(dyna.values()[live], target[live], atol=1e-9)


def test_prioritized_sweeping_plans_until_every_residual_is_below_theta():
    """With a budget it never uses up, one plan() leaves every seen pair within theta of its
    backup on the model (the queue is empty). The queue's pruning of stale entries, which
    happens during planning, used to leave the pairs queued after it unplanned until the next
    step (plan() kept popping the list the pruning had replaced)."""
    rng = np.random.default_rng(2)
    theta = 1e-9
    n_states, n_actions, goal = 6, 2, 5
    learner = make_learner("prioritized", n_states=n_states, n_actions=n_actions, seed=0,
                           gamma=GAMMA, planning_steps=10**6, theta=theta)
    for step in range(200):
        s, a, s2 = int(rng.integers(goal)), int(rng.integers(n_actions)), int(rng.integers(n_states))
        reward = 1.0 if s2 == goal else float(rng.choice([0.0, 0.2]))
        learner.observe(s, a, reward, s2, s2 == goal)
        learner.plan()
        residuals = [learner._priority(k) for k in range(learner.pr_state.size)]
        assert max(residuals) <= theta, (step, max(residuals))
        assert learner.n_queued == 0, step


def test_prioritized_sweeping_replans_the_predecessors_of_a_state_found_terminal():
    """A state first seen as an ordinary state and later reported terminal has V = 0 from then
    on: the pairs whose model leads into it are backed up again (their value was left at
    what V had been, 0.9 here, though the model says 0)."""
    learner = make_learner("prioritized", n_states=4, n_actions=1, seed=0, epsilon=0.0,
                           gamma=GAMMA, planning_steps=100)
    learner.observe(1, 0, 1.0, 2, True)
    learner.plan()
    learner.observe(0, 0, 0.0, 1, False)
    learner.plan()
    assert learner.values()[:2, 0].tolist() == [GAMMA, 1.0]
    learner.observe(3, 0, 0.0, 1, True)  # state 1 is terminal after all
    learner.plan()
    assert learner.values()[:, 0].tolist() == [0.0, 0.0, 0.0, 0.0]
