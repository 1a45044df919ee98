"""Pictures for people: a frame with the barrier, pusher axes, goal and located part drawn on it."""

from __future__ import annotations

import cv2
import numpy as np

from drivers.geometry import BenchGeometry
from drivers.types import Location

PUSHER_COLOURS_BGR = ((60, 60, 230), (60, 200, 60), (230, 120, 40))
GOAL_COLOUR_BGR = (0, 220, 255)
#: Radius of the ring drawn around the goal pixel, in frame px.
GOAL_RING_PX = 3
#: OpenCV font scale of the pusher numbers (0.6: 13 px high).
LABEL_SCALE = 0.6
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px
_SCALE = 1 << _SHIFT


def _pt(x: float, y: float, zoom: int) -> tuple[int, int]:
    return (int(round((x + 0.5) * zoom * _SCALE - 0.5 * _SCALE)),
            int(round((y + 0.5) * zoom * _SCALE - 0.5 * _SCALE)))


def draw_label(out: np.ndarray, text: str, origin: tuple[int, int], ink, box,
               scale: float = LABEL_SCALE) -> None:
    """`text` in `ink` at `origin` (its baseline's left end) on a filled `box` colour, readable
    on the grey frame, the dark part and a black value map alike (OpenCV 5 draws a thicker
    text wider, so an outline of the same text would not line up)."""
    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = origin
    cv2.rectangle(out, (x - 2, y - height - 3), (x + width + 2, y + baseline), box, -1)
    cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, ink, 1, cv2.LINE_AA)


def draw_overlay(image: np.ndarray, geometry: BenchGeometry, location: Location | None,
                 goal_px: tuple[int, int] | None, travel_mm: float,
                 tips_mm: tuple[float, ...] | None = None, zoom: int = 4) -> np.ndarray:
    """A BGR picture `zoom` times the frame's size: the frame in grey, the barrier (white
    circle), each pusher's axis over its travel (coloured line, home end marked and numbered),
    the tips at `tips_mm` if given, the goal pixel (yellow square in a yellow ring) and the
    located part (magenta circle and cross)."""
    grey = cv2.resize(image, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
    out = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    ppm = geometry.px_per_mm
    cx, cy = geometry.centre_px
    r_barrier = int(round(geometry.barrier_radius_mm * ppm * zoom * _SCALE))
    cv2.circle(out, _pt(cx, cy, zoom), r_barrier, (255, 255, 255), 1, cv2.LINE_AA, _SHIFT)
    for i, axis in enumerate(geometry.pushers):
        colour = PUSHER_COLOURS_BGR[i % len(PUSHER_COLOURS_BGR)]
        home = axis.tip_px(0.0, ppm)
        end = axis.tip_px(travel_mm, ppm)
        cv2.line(out, _pt(*home, zoom), _pt(*end, zoom), colour, 1, cv2.LINE_AA, _SHIFT)
        cv2.circle(out, _pt(*home, zoom), 3 * _SCALE, colour, -1, cv2.LINE_AA, _SHIFT)
        draw_label(out, str(i), (int((home[0] + 2) * zoom), int((home[1] + 2) * zoom)),
                   (20, 20, 20), colour)  # dark on the pusher's colour
        if tips_mm is not None:
            tip = axis.tip_px(tips_mm[i], ppm)
            r_tip = int(round(geometry.tip_radius_mm * ppm * zoom * _SCALE))
            cv2.circle(out, _pt(*tip, zoom), max(r_tip, 2 * _SCALE), colour, -1, cv2.LINE_AA, _SHIFT)
    if goal_px is not None:
        gx, gy = goal_px
        half = 0.5
        cv2.rectangle(out, _pt(gx - half, gy - half, zoom), _pt(gx + half, gy + half, zoom),
                      GOAL_COLOUR_BGR, 1, cv2.LINE_AA, _SHIFT)
        for thickness, ink in ((3, (40, 40, 40)), (1, GOAL_COLOUR_BGR)):  # a pixel is small
            cv2.circle(out, _pt(gx, gy, zoom), GOAL_RING_PX * zoom * _SCALE, ink, thickness,
                       cv2.LINE_AA, _SHIFT)  # at any zoom: a ring, outlined, finds it
    if location is not None:
        r_part = int(round(geometry.part_radius_mm * ppm * zoom * _SCALE))
        centre = _pt(location.x_px, location.y_px, zoom)
        cv2.circle(out, centre, r_part, (255, 0, 255), 1, cv2.LINE_AA, _SHIFT)
        arm = 4 * zoom * _SCALE
        cv2.line(out, (centre[0] - arm, centre[1]), (centre[0] + arm, centre[1]), (255, 0, 255), 1,
                 cv2.LINE_AA, _SHIFT)
        cv2.line(out, (centre[0], centre[1] - arm), (centre[0], centre[1] + arm), (255, 0, 255), 1,
                 cv2.LINE_AA, _SHIFT)
    return out
