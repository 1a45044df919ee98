"""How much recording costs per step, for `microbench bench --what recording`.

`run_recording_benchmark()` writes `n_steps` steps (one push, one frame, one step record, with
one `write_full_step` call, as the event loop's recorder sink does) of synthetic data into a
temporary MCAP file and reports the wall time per step in µs and the file size per step in
bytes. The frames imitate the bench's: a dark disc on
a bright back-lit field with Gaussian noise.

Measured on the 2-core development machine with other jobs keeping both cores busy (load
about 5; 128x128 mono8, one chunk per step, mean / median µs per step, bytes per step): raw +
no compression (the default) 49 / 27 µs, 16.9 kB; raw + lz4 104 / 60 µs, 16.2 kB; raw + zstd
132 / 84 µs, 9.5 kB; png 435 / 267 µs, 10.8 kB. With `steps_per_chunk=16` the raw default
costs 38 / 12 µs. (Those figures are of three calls per step, write_push, write_frame and
write_step; write_full_step, timed here since, has a median of 22-39 µs for the default, depending on the load.) Of
the default's median, about 7 µs is the write system call, 4 µs the chunk's CRC and the rest
Python (the mcap library's writer took 45 µs for the same step
before the recorder packed its records itself; see replay/writer.py). Inside the learning
loop the same work costs about twice as much as here, its caches being cold after the
simulation's own work. The writer also keeps about 100 bytes per chunk in memory (the chunk
index, packed, written in the summary at close): 10 MB per 100k steps at one chunk per step.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.types import Action, Frame, PushReport

from .records import StepRecord
from .writer import SessionRecorder


def synthetic_frames(n: int, size_px: int = 128, noise: float = 4.0, seed: int = 0) -> list[np.ndarray]:
    """`n` mono8 frames of a dark disc (radius size/10) wandering on a bright noisy field."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size_px, 0:size_px]
    frames = []
    cx, cy = size_px / 2, size_px / 2
    for _ in range(n):
        cx = float(np.clip(cx + rng.normal(0, 1), 20, size_px - 20))
        cy = float(np.clip(cy + rng.normal(0, 1), 20, size_px - 20))
        field = np.full((size_px, size_px), 220.0)
        field[(xx - cx) ** 2 + (yy - cy) ** 2 < (size_px / 10) ** 2] = 40.0
        field += rng.normal(0, noise, field.shape)
        frames.append(np.clip(field, 0, 255).astype(np.uint8))
    return frames


def _push(i: int, t_ns: int) -> PushReport:
    return PushReport(
        action=Action.from_index(i % 6), contact=bool(i % 3), commanded_approach_mm=1.0,
        commanded_push_mm=1.4, commanded_retract_mm=0.0, reached_approach_mm=1.0,
        reached_push_mm=1.39, reached_retract_mm=0.0, approach_s=0.1, push_s=0.05,
        retract_s=0.1, start_time_ns=t_ns, end_time_ns=t_ns + 250_000_000, moved_px=1.5,
    )


def run_recording_benchmark(
    n_steps: int = 2000,
    *,
    size_px: int = 128,
    frame_format: str = "raw",
    compression: str = "none",
    steps_per_chunk: int = 1,
    directory: str | Path | None = None,
) -> dict:
    """Write `n_steps` steps (push + frame + step) and measure.

    Returns a JSON-able dict: `us_per_step` (mean wall time of write_full_step: push, frame
    and step, including the per-step flush and the StepRecord's construction; the frame
    and the PushReport, which the bench makes anyway, are not timed),
    `us_per_step_median` and `us_per_step_p99` (the median is the figure least disturbed by
    other processes on the machine), `bytes_per_step` (file size
    after close divided by n_steps), `close_ms`, and the settings used.
    """
    frames = synthetic_frames(min(n_steps, 64), size_px)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = SessionRecorder(
            path, session_id="benchmark", frame_format=frame_format, compression=compression,
            steps_per_chunk=steps_per_chunk,
        )
        t_ns = 0
        durations = np.empty(n_steps)
        clock = time.perf_counter
        for i in range(n_steps):
            report = _push(i, t_ns)  # the bench makes it anyway: not timed
            frame = Frame(image=frames[i % len(frames)], time_ns=report.end_time_ns, sequence=i + 1)
            t_ns = report.end_time_ns
            start = clock()
            rec.write_full_step(
                report, frame,
                StepRecord(
                    episode=0, step=i, global_step=i, state=i % 3000, action=i % 6, reward=0.0,
                    next_state=(i + 1) % 3000, terminal=False, x_px=10.0, y_px=11.0,
                    next_x_px=10.5, next_y_px=11.5, frame_sequence=i, next_frame_sequence=i + 1,
                    time_ns=t_ns,
                ),
                episode=0, step=i,
            )
            durations[i] = clock() - start
        start = time.perf_counter()
        rec.close()
        close_s = time.perf_counter() - start
        size = path.stat().st_size
    return {
        "n_steps": n_steps,
        "frame_px": [size_px, size_px],
        "frame_format": frame_format,
        "compression": compression,
        "steps_per_chunk": steps_per_chunk,
        "us_per_step": round(1e6 * float(durations.mean()), 2),
        "us_per_step_median": round(1e6 * float(np.median(durations)), 2),
        "us_per_step_p99": round(1e6 * float(np.percentile(durations, 99)), 2),
        "bytes_per_step": round(size / n_steps, 1),
        "raw_frame_bytes": size_px * size_px,
        "close_ms": round(1e3 * close_s, 3),
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    for fmt in ("raw", "png"):
        for comp in ("none", "lz4", "zstd"):
            for k in (1, 16):
                print(json.dumps(run_recording_benchmark(frame_format=fmt, compression=comp, steps_per_chunk=k)))
