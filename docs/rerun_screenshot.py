"""Make docs/rerun_view.png: what `microbench view` shows, drawn with OpenCV and matplotlib.

The Rerun viewer needs a GPU (wgpu); where none is available (CI, this container: the
headless viewer panics with "Failed to get render context") this draws the same panels from
the same recording: the camera frame with the part, goal, barrier, pusher axes, tips and the
push (microbench.overlay), the learnt value map V(x) = max_u Q(x,u) of the last episode
(microbench.rerun_sink.value_map, as logged to Rerun, here on a log colour scale) with the
goal and axes, and the steps per
episode (the learning curve). The two image panels sit side by side, the learning curve below
them, so that the picture stays readable at the README's width; episodes are numbered from 1
in all three, as the learning curve and `microbench learn` count them (Rerun's `episode`
timeline counts from 0).

    microbench learn --episodes 20 --seed 1 --record run.mcap
    python docs/rerun_screenshot.py run.mcap docs/rerun_view.png
"""

from __future__ import annotations

import io
import sys

import cv2
import numpy as np

from drivers.types import Location
from microbench.overlay import (GOAL_COLOUR_BGR, GOAL_RING_PX, PUSHER_COLOURS_BGR, draw_label,
                                draw_overlay)
from microbench.rerun_sink import geometry_from_config_toml, value_map
from replay import find_segments, open_recording

ZOOM = 4
TEXT_SCALE = 0.62  # OpenCV font scale of the panels' captions (about 14 px high)
GAP_PX = 6


def _captioned(panel: np.ndarray, lines: list[str]) -> np.ndarray:
    """`panel` under a dark strip holding `lines` in white, so no caption covers the image."""
    line_px = 26
    strip = np.full((line_px * len(lines) + 8, panel.shape[1], 3), 30, np.uint8)
    for k, text in enumerate(lines):
        draw_label(strip, text, (8, line_px * (k + 1)), (255, 255, 255), (30, 30, 30), TEXT_SCALE)
    return cv2.vconcat([strip, panel])


def _pt(x, y):
    return (int(round((x + 0.5) * ZOOM)), int(round((y + 0.5) * ZOOM)))


def camera_panel(recording, config, geometry, task, steps_before_end: int = 3) -> np.ndarray:
    steps = list(recording.steps())
    last_episode = steps[-1].episode
    in_last = [s for s in steps if s.episode == last_episode]
    chosen = in_last[max(len(in_last) - 1 - steps_before_end, 0)]
    tips = [0.0] * len(geometry.pushers)
    push = None
    for p in recording.pushes():
        if (p.episode, p.step) > (chosen.episode, chosen.step):
            break
        tips[p.report.action.stage] = p.report.reached_retract_mm
        push = p
    frame = next(f for f in recording.frames() if f.sequence == chosen.next_frame_sequence)
    location = Location(chosen.next_x_px, chosen.next_y_px, 0.0, 0.0, 0.0)
    out = draw_overlay(frame.image, geometry, location, task.goal_px, config.geometry.travel_mm,
                       tips_mm=tuple(tips), zoom=ZOOM)
    if push is not None:
        r = push.report
        axis = geometry.pushers[r.action.stage]
        a = axis.tip_px(r.reached_approach_mm, geometry.px_per_mm)
        b = axis.tip_px(r.reached_push_mm, geometry.px_per_mm)
        colour = (60, 230, 60) if r.contact else (60, 60, 240)
        cv2.line(out, _pt(*a), _pt(*b), colour, 3, cv2.LINE_AA)
    what = (f"push {chosen.step + 1} of {len(in_last)}: {push.report.action} - "
            f"{'contact' if push.report.contact else 'miss'}" if push is not None else "")
    return _captioned(out, [f"camera, episode {chosen.episode + 1}, state {chosen.next_state}",
                            what])


def value_panel(recording, config, geometry, task) -> np.ndarray:
    snapshot = recording.last_snapshot()
    v = value_map(task, snapshot.q)
    top = float(v.max()) or 1.0
    # log colour scale over three decades (values decay by gamma per push from the goal);
    # the Rerun view's colormap is linear over [0, max]
    low = top * 1e-3
    scaled = np.log10(np.clip(v, low, top) / low) / np.log10(top / low)
    grey = np.clip(scaled * 255.0, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(grey, cv2.COLORMAP_VIRIDIS)
    colour[v == 0] = (0, 0, 0)  # unreachable (and unvalued) pixels: "no data", as in Rerun
    out = cv2.resize(colour, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST)
    ppm = geometry.px_per_mm
    for i, axis in enumerate(geometry.pushers):
        c = PUSHER_COLOURS_BGR[i % len(PUSHER_COLOURS_BGR)]
        cv2.line(out, _pt(*axis.tip_px(0.0, ppm)), _pt(*axis.tip_px(config.geometry.travel_mm, ppm)),
                 c, 1, cv2.LINE_AA)
    gx, gy = task.goal_px
    cv2.rectangle(out, (gx * ZOOM, gy * ZOOM), ((gx + 1) * ZOOM, (gy + 1) * ZOOM), GOAL_COLOUR_BGR, 1)
    cv2.circle(out, _pt(gx, gy), GOAL_RING_PX * ZOOM, GOAL_COLOUR_BGR, 1, cv2.LINE_AA)
    _colour_bar(out, low, top)
    return _captioned(out, [f"V(x) = max_u Q(x,u) after episode {snapshot.episode + 1}",
                            "log colour scale; black: V = 0 or not a state"])


def _colour_bar(out: np.ndarray, low: float, top: float) -> None:
    """The value panel's colour scale, bottom right: viridis from `low` to `top` (log), 150 px
    high, less on a panel too short for it (a 32 px frame is 128 px here)."""
    height, width = min(150, out.shape[0] - 60), 14
    x0, y0 = out.shape[1] - width - 58, out.shape[0] - height - 40
    ramp = np.linspace(255, 0, height).astype(np.uint8)[:, None].repeat(width, axis=1)
    out[y0:y0 + height, x0:x0 + width] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)
    cv2.rectangle(out, (x0 - 1, y0 - 1), (x0 + width, y0 + height), (200, 200, 200), 1)
    for text, y in ((f"{top:.2g}", y0 + 6), (f"{low:.2g}", y0 + height)):
        cv2.putText(out, text, (x0 + width + 6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(out, "V (log)", (x0 - 14, y0 + height + 22), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (255, 255, 255), 1, cv2.LINE_AA)


def curve_panel(recording, height: int, width: int) -> np.ndarray:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    episodes = list(recording.episodes())
    fig, ax = plt.subplots(figsize=(width / 100, height / 100), dpi=100)
    ax.semilogy([e.index + 1 for e in episodes], [e.steps for e in episodes], "o-",
                color="#0072B2")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, steps=[1, 2, 5, 10]))
    ax.set_xlabel("episode", fontsize=12)
    ax.set_ylabel("steps to the goal (pushes)", fontsize=12)
    ax.tick_params(labelsize=11)
    ax.set_title(f"learning curve: {recording.learner}, seed {recording.seed}", fontsize=13)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    picture = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_COLOR)
    return cv2.resize(picture, (width, height), interpolation=cv2.INTER_AREA)


def main(mcap: str, out: str) -> None:
    recording = open_recording(find_segments(mcap))
    config, geometry, task = geometry_from_config_toml(recording.config_toml)
    left = camera_panel(recording, config, geometry, task)
    right = value_panel(recording, config, geometry, task)
    top = cv2.hconcat([left, np.full((left.shape[0], GAP_PX, 3), 40, np.uint8), right])
    curve = curve_panel(recording, int(left.shape[0] * 0.62), top.shape[1])
    picture = cv2.vconcat([top, np.full((GAP_PX, top.shape[1], 3), 40, np.uint8), curve])
    if not cv2.imwrite(out, picture):
        raise SystemExit(f"could not write {out}")
    print(f"{out}: {picture.shape[1]}x{picture.shape[0]}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
