"""`microbench/Push-v0` as Gymnasium-based agents use it (microbench/gym_env.py): in vector
environments (`gym.make_vec`, `AsyncVectorEnv` worker processes), under the standard wrappers
(`RecordEpisodeStatistics`) and with `rgb_array` frames as `RecordVideo` takes them.

A vector env's `reset(seed=S)` seeds its copy i with S + i; as a seeded `reset` rebuilds the
bench from that seed, copy i then runs exactly the episodes of a `PushEnv(seed=S + i)`, and
Gymnasium 1.x's next-step autoreset makes the step after an episode's end the next episode's
`reset`. Sync and async (fork or spawn) vector envs give the same trajectories, and `close`
ends the workers, after an interrupt too.
"""

from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import microbench  # noqa: F401 - registers the environment
from drivers.types import N_ACTIONS
from microbench.task import PushTask

TINY = str(Path(__file__).resolve().parents[2] / "recordings" / "tiny.toml")
SEED, STEPS, LIMIT = 30, 40, 6  # an episode is truncated after LIMIT steps: several autoresets


def _actions(num_envs: int) -> np.ndarray:
    return np.random.default_rng(0).integers(N_ACTIONS, size=(STEPS, num_envs))


def _vector_rollout(envs, actions) -> list:
    """What a vector env returns from `reset(seed=SEED)` and then each row of `actions`."""
    obs, info = envs.reset(seed=SEED)
    record = [(obs.tolist(), info["x_px"].tolist(), info["y_px"].tolist())]
    for row in actions:
        obs, reward, terminated, truncated, info = envs.step(row)
        record.append((obs.tolist(), reward.tolist(), terminated.tolist(), truncated.tolist(),
                       info["x_px"].tolist(), info["y_px"].tolist()))
    return record


def _make_vec(mode: str, **vector_kwargs):
    return gym.make_vec("microbench/Push-v0", num_envs=2, vectorization_mode=mode,
                        vector_kwargs=vector_kwargs, config=TINY, max_episode_steps=LIMIT)


def _single_rollout(seed: int, actions) -> list:
    """One `PushEnv(seed=seed)`, unseeded resets, driven as a next-step autoreset vector env
    drives its copies: the step after `terminated` or `truncated` is a `reset` (reward 0)."""
    env = gym.make("microbench/Push-v0", config=TINY, seed=seed, max_episode_steps=LIMIT)
    try:
        state, info = env.reset()
        record, done = [(state, info["x_px"], info["y_px"])], False
        for action in actions:
            if done:
                (state, info), reward, terminated, truncated = env.reset(), 0.0, False, False
            else:
                state, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            record.append((state, reward, terminated, truncated, info["x_px"], info["y_px"]))
        return record
    finally:
        env.close()


def test_a_seeded_vector_env_runs_copy_i_as_the_push_env_of_seed_plus_i_and_repeats():
    actions = _actions(2)
    envs = _make_vec("sync")
    try:
        first = _vector_rollout(envs, actions)
        again = _vector_rollout(envs, actions)  # the same object, reseeded mid-episode
    finally:
        envs.close()
    assert again == first
    starts = first[0][0]
    assert starts[0] != starts[1], "copies seeded differently start in different states"
    for i in range(2):  # each copy's episodes ended (and it autoreset) more than once
        assert sum(step[2][i] or step[3][i] for step in first[1:-1]) >= 2
    for i in range(2):
        copy_i = [tuple(field[i] for field in step) for step in first]
        assert copy_i == _single_rollout(SEED + i, actions[:, i])


@pytest.mark.parametrize("context", [None, "spawn"])  # None: Linux's default (fork)
def test_an_async_vector_env_gives_the_sync_trajectories_and_ends_its_workers(context):
    """`make_vec`'s env constructors pickle to `spawn` workers (which import microbench again
    and find the environment registered)."""
    actions = _actions(2)
    envs = _make_vec("sync")
    try:
        expected = _vector_rollout(envs, actions)
    finally:
        envs.close()
    envs = _make_vec("async", **({} if context is None else {"context": context}))
    workers = list(envs.processes)
    try:
        assert _vector_rollout(envs, actions) == expected
    finally:
        envs.close()
    assert [w.exitcode for w in workers] == [0, 0]


def test_close_after_an_interrupt_with_a_step_pending_ends_the_workers():
    """A Ctrl-C that lands while the agent waits on the workers leaves a `step` pending;
    `close()` then collects it and ends every worker, leaving no process behind."""
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("microbench/Push-v0", config=TINY, max_episode_steps=LIMIT)] * 2)
    workers = list(envs.processes)
    try:
        envs.reset(seed=SEED)
        for row in _actions(2)[:5]:
            envs.step(row)
        envs.step_async(np.array([1, 4]))
        raise KeyboardInterrupt  # as from the agent's loop, between step_async and step_wait
    except KeyboardInterrupt:
        with pytest.warns(UserWarning, match="pending call to `step`"):
            envs.close()
    finally:
        envs.close()  # a no-op once closed
    assert [w.exitcode for w in workers] == [0, 0]
    assert not any(w.is_alive() for w in workers)


def test_record_episode_statistics_gives_the_episode_return_and_length():
    env = gym.wrappers.RecordEpisodeStatistics(
        gym.make("microbench/Push-v0", config=TINY, max_episode_steps=3))
    try:
        env.reset(seed=5)
        for _ in range(3):
            _, _, terminated, truncated, info = env.step(0)
        assert truncated and not terminated
        assert (info["episode"]["r"], info["episode"]["l"]) == (0.0, 3)
        # the same start, with the goal where the first push leaves the part: return 1 in 1 step
        start, _ = env.reset(seed=5)
        reached, *_ = env.step(1)
        assert reached != start
        env.reset(seed=5)
        push_env = env.unwrapped
        goal_px = tuple(int(v) for v in push_env.task.state_pixels[reached])
        push_env.task = PushTask(push_env.bench.geometry,
                                 replace(push_env.config.task, goal_px=goal_px))
        state, reward, terminated, truncated, info = env.step(1)
        assert (state, reward, terminated) == (push_env.task.goal_state, 1.0, True)
        assert (info["episode"]["r"], info["episode"]["l"]) == (1.0, 1)
    finally:
        env.close()


def test_rgb_array_frames_are_what_record_video_takes():
    """HxWx3 uint8 frames and a positive `render_fps` (RecordVideo's clip rate), from one env
    and from each copy of a vector env."""
    env = gym.make("microbench/Push-v0", config=TINY, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        env.step(1)
        later = env.render()
        assert env.metadata["render_fps"] > 0
    finally:
        env.close()
    for picture in (frame, later):
        assert picture.dtype == np.uint8 and picture.ndim == 3 and picture.shape[2] == 3
    assert frame.shape == later.shape and not np.array_equal(frame, later)
    envs = gym.make_vec("microbench/Push-v0", num_envs=2, config=TINY, render_mode="rgb_array")
    try:
        envs.reset(seed=0)
        frames = envs.render()
        assert envs.metadata["render_fps"] == env.metadata["render_fps"]
    finally:
        envs.close()
    assert len(frames) == 2
    assert all(f.shape == frame.shape and f.dtype == np.uint8 for f in frames)
