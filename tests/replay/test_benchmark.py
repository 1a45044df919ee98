"""The recording benchmark runs and reports per-step figures."""

from __future__ import annotations

import json

from replay.benchmark import run_recording_benchmark


def test_benchmark_reports_cost_and_size(tmp_path):
    result = run_recording_benchmark(200, directory=tmp_path)
    json.dumps(result)
    assert result["n_steps"] == 200
    assert result["us_per_step"] > 0 and result["us_per_step_median"] > 0
    # raw mono8 128x128 frame + push + step, uncompressed: a little over the frame's 16384 bytes
    assert 16384 < result["bytes_per_step"] < 17500
    assert list(tmp_path.iterdir()) == []  # cleaned up
