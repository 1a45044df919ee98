"""The simulated camera: renders a back-lit mono8 frame of the part alone.

The fibres and the barrier are transparent to the back light, as on the real bench, so only
the part appears: a dark disc with an anti-aliased edge, optical blur and sensor noise. Each
grab waits (in virtual time) for the next frame period, so frame times strictly increase.

Rendering is exact up to the part's position quantised to 1/32 px: the blurred disc is
computed once per sub-pixel phase and cached (at most 32 x 32 patches). Sensor noise is drawn
once into a bank of noisy fields, of which each frame takes a randomly placed window.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np

from ..errors import DeviceConnectionError
from ..motion import NS_PER_S
from ..types import Frame
from .world import SimWorld

SUBPIXEL_PHASES = 32
_NOISE_BANK_FRAMES = 4
_RANDOM_BATCH = 1024


#: What a simulated camera's part cut by the frame's edge needs (`drivers.locator.PartLocator`):
#: the part stays inside the barrier, and the frame, centred on it, holds it whole (as
#: `microbench.config.check_sim_design` checks), so what reaches the edge is the part's blur, or
#: dark sensor noise joined to it.
EDGE_ADVICE = ("widen geometry.frame_width_px x geometry.frame_height_px (the simulated camera "
               "centres the barrier in its frame), or lower sim.noise_sigma or sim.blur_sigma_px "
               "(the part's blur and dark noise joined to it reach the edge)")


class PartRenderer:
    """The part as the simulated camera draws it: a dark disc with an anti-aliased edge and
    optical blur, added onto a field of `geometry`'s frame size (`render_onto`)."""

    def __init__(self, geometry, physics) -> None:
        g, ph = geometry, physics
        self._width = g.frame_width_px
        self._height = g.frame_height_px
        self._contrast = float(ph.part_level - ph.background_level)
        self._radius_px = g.part_radius_mm * g.px_per_mm
        self._blur = ph.blur_sigma_px
        self._half = int(math.ceil(self._radius_px + 3 * self._blur + 2))
        grid = np.arange(-self._half, self._half + 1, dtype=np.float32)
        self._grid_x, self._grid_y = np.meshgrid(grid, grid)
        self._patches: dict[tuple[int, int], np.ndarray] = {}

    def _patch(self, phase_x: int, phase_y: int) -> np.ndarray:
        key = (phase_x, phase_y)
        patch = self._patches.get(key)
        if patch is None:
            fx, fy = phase_x / SUBPIXEL_PHASES, phase_y / SUBPIXEL_PHASES
            dist = np.sqrt((self._grid_x - fx) ** 2 + (self._grid_y - fy) ** 2)
            coverage = np.clip(self._radius_px + 0.5 - dist, 0.0, 1.0) * self._contrast
            if self._blur > 0:
                coverage = cv2.GaussianBlur(coverage, (0, 0), self._blur)
            patch = np.rint(coverage).astype(np.int16)
            self._patches[key] = patch
        return patch

    def render_onto(self, field: np.ndarray, x_px: float, y_px: float) -> np.ndarray:
        """Darken `field` (int16, rows x columns) by the part centred at (x_px, y_px)."""
        qx = int(round(x_px * SUBPIXEL_PHASES))
        qy = int(round(y_px * SUBPIXEL_PHASES))
        cx, phase_x = divmod(qx, SUBPIXEL_PHASES)
        cy, phase_y = divmod(qy, SUBPIXEL_PHASES)
        patch = self._patch(phase_x, phase_y)
        h = self._half
        y0, x0 = cy - h, cx - h
        y1, x1 = y0 + patch.shape[0], x0 + patch.shape[1]
        iy0, iy1 = max(0, y0), min(self._height, y1)
        ix0, ix1 = max(0, x0), min(self._width, x1)
        if iy0 < iy1 and ix0 < ix1:
            field[iy0:iy1, ix0:ix1] += patch[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
        return field


class SimCamera(PartRenderer):
    """Camera contract over a `SimWorld`."""

    def __init__(self, world: SimWorld, seed: int) -> None:
        self.world = world
        g = world.geometry
        ph = world.physics
        super().__init__(g, ph)
        self._period_ns = max(1, int(round(ph.frame_period_s * NS_PER_S)))
        self._sequence = 0
        self._seed = int(seed)  # the noise bank below is drawn from it, once
        self._rng = np.random.default_rng(seed)
        field = self._rng.normal(float(ph.background_level), ph.noise_sigma,
                                 (_NOISE_BANK_FRAMES, 2 * self._height, 2 * self._width))
        self._fields = np.clip(np.rint(field), 0, 255).astype(np.int16)
        self._randoms = np.empty((0, 3), dtype=np.int64)
        self._closed = False

    @property
    def width_px(self) -> int:
        return self._width

    @property
    def height_px(self) -> int:
        return self._height

    def _random_window(self) -> tuple[int, int, int]:
        if len(self._randoms) == 0:
            self._randoms = np.stack([
                self._rng.integers(_NOISE_BANK_FRAMES, size=_RANDOM_BATCH),
                self._rng.integers(self._height, size=_RANDOM_BATCH),
                self._rng.integers(self._width, size=_RANDOM_BATCH)], axis=1)
        k, oy, ox = self._randoms[0]
        self._randoms = self._randoms[1:]
        return int(k), int(oy), int(ox)

    def grab(self) -> Frame:
        """Wait for the next frame period (virtual time), render, return the frame."""
        if self._closed:
            raise DeviceConnectionError("simulated camera is closed; open the bench again")
        world = self.world
        next_ns = (world.time_ns // self._period_ns + 1) * self._period_ns
        world.advance_to(next_ns)
        k, oy, ox = self._random_window()
        field = self._fields[k, oy:oy + self._height, ox:ox + self._width].copy()
        self.render_onto(field, *world.geometry.mm_to_px(*world.part_position_mm))
        image = np.clip(field, 0, 255).astype(np.uint8)
        frame = Frame(image=image, time_ns=world.time_ns, sequence=self._sequence)
        self._sequence += 1
        return frame

    def close(self) -> None:
        self._closed = True

    def state_dict(self) -> dict:
        return {"sequence": int(self._sequence), "rng": json.dumps(self._rng.bit_generator.state),
                "randoms": self._randoms.tolist(), "seed": self._seed}

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()` into a camera opened with the same seed: its noise bank is
        drawn from the seed when the camera is built, and is not in the state (ValueError for
        another seed; a state written before the seed was kept is taken as it is)."""
        seed = state.get("seed")
        if seed is not None and int(seed) != self._seed:
            raise ValueError(f"the camera state is from a simulated camera whose noise came "
                             f"from seed {int(seed)}, and this one's came from seed {self._seed}: "
                             "its frames would differ; open the bench with the session's seed")
        sequence = int(state["sequence"])
        if not 0 <= sequence < 2**32:  # a recording numbers its frames so (MCAP sequences)
            raise ValueError(f"the camera state's frame sequence {sequence} is outside "
                             "0..2**32-1")
        self._sequence = sequence
        self._rng.bit_generator.state = json.loads(str(state["rng"]))
        self._randoms = np.asarray(state["randoms"], dtype=np.int64).reshape(-1, 3)
