"""The learning problem: pixels as states, one goal pixel, reward 1 on reaching it.

The state is the pixel under the part's centroid, numbered row by row over the pixels the
centroid can reach (`drivers.pixel_grid.PixelGrid`, which the replay backends share). A
centroid that noise puts just outside that set counts as the nearest reachable pixel. The goal state is
absorbing: reaching it ends the episode with reward 1; every other transition gives 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.geometry import BenchGeometry
from drivers.pixel_grid import PixelGrid
from drivers.settings import SettingError, check_ranges, setting
from drivers.types import N_ACTIONS, Location


@dataclass(frozen=True)
class TaskConfig:
    """Where the goal is. `goal_mm` places it in bench mm from the barrier centre, so the same
    setting serves any camera scale; `goal_px`, when given, names the pixel instead (on a real
    bench, the pixel picked in the camera image).

    The default goal lies by the barrier, 1.5 mm from the centre towards the lower right, near
    one of the spots where long pushes collect the part: with it the simulated bench shows the
    paper's push-length effect (README, "Results")."""

    goal_mm: tuple[float, ...] = setting(
        (0.975, 1.175), -1000.0, 1000.0,
        "goal position (x, y) in mm from the barrier centre (x right, y down, as the image)")
    goal_px: tuple[int, ...] = setting(
        (), 0, 100_000, "goal pixel (x, y) instead of goal_mm; empty to use goal_mm")

    def __post_init__(self) -> None:
        check_ranges(self, "task.")
        if len(self.goal_mm) != 2:
            raise SettingError("task.goal_mm", self.goal_mm, "[x, y] in mm from the barrier centre")
        if len(self.goal_px) not in (0, 2):
            raise SettingError("task.goal_px", self.goal_px, "[] or [x, y] in pixels")


class PushTask:
    """States, goal and rewards over a bench geometry."""

    n_actions = N_ACTIONS

    def __init__(self, geometry: BenchGeometry, config: TaskConfig | None = None) -> None:
        self.geometry = geometry
        self.config = config or TaskConfig()
        self.grid = PixelGrid(geometry)
        self.n_states = self.grid.n_states
        self.state_pixels = self.grid.state_pixels
        if self.config.goal_px:
            key, value = "task.goal_px", list(self.config.goal_px)
            gx, gy = (int(v) for v in self.config.goal_px)
        else:
            key, value = "task.goal_mm", list(self.config.goal_mm)
            gx, gy = (int(round(v)) for v in geometry.mm_to_px(*self.config.goal_mm))
        goal_state = self.grid.state_at(gx, gy)
        if goal_state < 0:
            reach_mm = geometry.centroid_radius_mm
            where = (f"at most {reach_mm:.3f} mm from the barrier centre" if key == "task.goal_mm"
                     else f"at most {reach_mm * geometry.px_per_mm:.1f} px from the centre "
                          f"{geometry.centre_px}")
            raise SettingError(key, value,
                               f"a point the part's centre can reach (inside the barrier, {where})")
        self.goal_px = (gx, gy)
        self.goal_state = goal_state

    # --- observation -> state -----------------------------------------------------------
    def state_of(self, location: Location) -> int:
        """The state of a located part: its pixel, or the nearest reachable pixel."""
        return self.grid.state_of(location.x_px, location.y_px)

    def reward(self, next_state: int) -> float:
        return 1.0 if next_state == self.goal_state else 0.0

    def is_terminal(self, state: int) -> bool:
        return state == self.goal_state

    # --- resets ---------------------------------------------------------------------
    def random_start_state(self, rng: np.random.Generator) -> int:
        """A state drawn uniformly among all but the goal."""
        k = int(rng.integers(self.n_states - 1))
        return k if k < self.goal_state else k + 1

    def start_position_mm(self, state: int, rng: np.random.Generator) -> tuple[float, float]:
        """A point inside pixel `state`'s cell that the part's centre can occupy."""
        x_px, y_px = (float(v) for v in self.state_pixels[state])
        g = self.geometry
        limit_mm = g.centroid_radius_mm
        for _ in range(64):
            px = x_px + float(rng.uniform(-0.45, 0.45))
            py = y_px + float(rng.uniform(-0.45, 0.45))
            x_mm, y_mm = g.px_to_mm(px, py)
            if math.hypot(x_mm, y_mm) <= limit_mm:
                return x_mm, y_mm
        # A rim pixel whose cell barely enters the disc: its cell's nearest point to the centre.
        x_mm, y_mm = g.px_to_mm(x_px, y_px)
        r = math.hypot(x_mm, y_mm)
        scale = limit_mm / r if r > limit_mm else 1.0
        return x_mm * scale, y_mm * scale

    def distances_to_goal_px(self) -> np.ndarray:
        """Euclidean distance of every state's pixel to the goal pixel (float64, n_states):
        the correctly rounded square root of an exact sum of squares, the same bits on every
        machine."""
        d = (self.state_pixels - np.asarray(self.goal_px, dtype=np.int64)).astype(np.float64)
        return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
