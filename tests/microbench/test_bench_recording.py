"""`microbench bench --what recording`: the learning-throughput ratio and its companions."""

from __future__ import annotations

import json

from microbench.benchmarks import bench_recording


def test_bench_recording_reports_both_ratios_and_cleans_up(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    result = bench_recording(episodes=1, rounds=2)
    json.dumps(result)
    assert len(result["recording_throughput_ratios"]) == 2
    a, b = result["recording_throughput_ratios"]
    assert abs(result["recording_throughput_ratio"] - (a + b) / 2) < 0.002  # the median
    assert 0 < result["recording_throughput_ratio"] < 2 and 0 < result["recording_cpu_ratio"] < 2
    assert result["recording_cost_fraction"] == round(1 - result["recording_throughput_ratio"], 3)
    assert result["learn_steps_per_s"] > 0 and result["learn_recorded_steps_per_s"] > 0
    # a raw 128x128 frame, a push and a step per step, plus the episode's snapshot
    assert result["recording_bytes_per_step"] > 16384
    assert list(tmp_path.iterdir()) == []  # nothing left in the temporary folder
