"""The strict replay benchmark (`microbench bench --what replay`)."""

from __future__ import annotations

from microbench.replay_cmd import run_replay_benchmark


def test_benchmark_reports_its_figures():
    from pathlib import Path

    from replay.reader import open_recording
    recording = Path(__file__).resolve().parents[2] / "recordings" / "sim-stmq-learning.mcap"
    out = run_replay_benchmark(rounds=1)
    assert out["replay_recording"] == "sim-stmq-learning.mcap"
    assert out["replay_steps"] == sum(1 for _ in open_recording(recording).steps())
    for key in ("replay_strict_steps_per_s", "replay_decode_steps_per_s",
                "replay_locate_frames_per_s", "replay_open_loop_steps_per_s"):
        assert out[key] > 0
