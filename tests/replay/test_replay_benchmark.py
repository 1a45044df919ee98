"""The strict replay benchmark (`microbench bench --what replay`)."""

from __future__ import annotations

from microbench.replay_cmd import run_replay_benchmark


def test_benchmark_reports_its_figures():
    from pathlib import Path

    from replay.reader import open_recording
    recording = Path(__file__).resolve().parents[2] / "recordings" / "sim-stmq-learning.mcap"
    out = run_replay_benchmark(rounds=2)
    assert out["replay_recording"] == "sim-stmq-learning.mcap"
    assert out["replay_steps"] == sum(1 for _ in open_recording(recording).steps())
    for key in ("replay_strict_steps_per_s", "replay_decode_steps_per_s",
                "replay_locate_frames_per_s", "replay_open_loop_steps_per_s"):
        assert out[key] > 0
    # the open-loop rate is the median of its rounds, which are reported for their spread
    rounds = out["replay_open_loop_steps_per_s_rounds"]
    assert len(rounds) == 2 and all(rate > 0 for rate in rounds)
    assert abs(out["replay_open_loop_steps_per_s"] - sum(rounds) / 2) <= 0.1


def test_ctrl_c_in_the_benchmark_s_own_recording_stops_it_and_leaves_no_checkpoint(
        tmp_path, monkeypatch):
    """Without recordings/ (an installed package) the benchmark records a session first. A
    Ctrl-C in it used to be the session's: that learning ended, wrote
    `microbench-interrupted-*.ckpt.npz` into the current folder, and the benchmark went on
    and printed figures of the cut recording (exit 0)."""
    import os
    import signal

    import pytest

    import microbench.learn
    import microbench.replay_cmd as replay_cmd
    monkeypatch.setattr(replay_cmd, "BENCHMARK_RECORDING", tmp_path / "absent.mcap")
    monkeypatch.chdir(tmp_path)
    real_learn = microbench.learn.learn

    def learn_with_ctrl_c(*args, **kwargs):
        def hook(session):
            observe, calls = session.learner.observe, []

            def observe_then_ctrl_c(*step):
                calls.append(1)
                if len(calls) == 20:
                    os.kill(os.getpid(), signal.SIGINT)
                return observe(*step)
            session.learner.observe = observe_then_ctrl_c
        return real_learn(*args, session_hook=hook, **kwargs)
    monkeypatch.setattr(microbench.learn, "learn", learn_with_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        run_replay_benchmark(rounds=1)
    assert list(tmp_path.iterdir()) == []
