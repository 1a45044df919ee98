"""Locating the part in a frame: threshold, contours, intensity-weighted moments.

The part is dark on a back-lit field (fibres and barrier are transparent), so one dark blob
of about the part's area is expected. The centroid is the moment centroid of the blob's
darkness below the threshold, which is unbiased for a symmetric blurred disc and accurate to
a small fraction of a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import NotFoundKind, PartNotFound
from .geometry import BenchGeometry
from .settings import check_ranges, setting
from .types import Frame, Location


#: What to do about a part cut by the frame's edge, for a camera that has no advice of its own
#: (a recording's frames, a plugin's camera); each backend's camera gives its own, naming the
#: keys that place the part in its frame (`PartLocator`'s `edge_advice`).
EDGE_ADVICE = "move it into the field of view"


@dataclass(frozen=True)
class LocatorConfig:
    threshold: int = setting(
        0, 0, 255, "grey level separating part from field; 0 picks it per frame (Otsu)")
    min_contrast: int = setting(
        30, 1, 255, "smallest field-minus-part grey difference that counts as a part")
    min_area_fraction: float = setting(
        0.5, 0.0, 1.0, "smallest blob area accepted, as a fraction of the part's area")
    max_area_fraction: float = setting(
        1.6, 1.0, 100.0, "largest blob area accepted, as a fraction of the part's area")
    speck_area_px: int = setting(6, 0, 10_000, "dark blobs smaller than this are noise")

    def __post_init__(self) -> None:
        check_ranges(self, "locator.")


class PartLocator:
    """Frame -> `Location`; raises `PartNotFound` with the reason and its `NotFoundKind`.

    `edge_advice` is what the reason of a part cut by the frame's edge says to do, for the
    camera the frames come from (`drivers.real_config.EDGE_ADVICE`,
    `drivers.sim.camera.EDGE_ADVICE`)."""

    def __init__(self, geometry: BenchGeometry, config: LocatorConfig | None = None,
                 edge_advice: str = EDGE_ADVICE) -> None:
        self.geometry = geometry
        self.config = config or LocatorConfig()
        self.edge_advice = edge_advice
        area = geometry.part_area_px()
        self.min_area_px = self.config.min_area_fraction * area
        self.max_area_px = self.config.max_area_fraction * area

    def locate(self, frame: Frame) -> Location:
        image = frame.image
        if image.ndim != 2 or image.dtype != np.uint8:
            raise PartNotFound(f"frame {frame.sequence} is not mono8 (shape {image.shape}, "
                               f"dtype {image.dtype})", kind=NotFoundKind.NOT_MONO8)
        cfg = self.config
        if cfg.threshold:
            threshold = float(cfg.threshold)
            _, binary = cv2.threshold(image, threshold, 255, cv2.THRESH_BINARY_INV)
        else:
            threshold, binary = cv2.threshold(image, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
        low, high = int(image.min()), int(image.max())
        if high - low < cfg.min_contrast:
            raise PartNotFound(f"frame {frame.sequence} has no dark part: grey levels span "
                               f"{low}..{high}, less than the {cfg.min_contrast} levels of contrast "
                               "expected (check the back light and exposure)",
                               kind=NotFoundKind.NO_CONTRAST)
        # The outer boundary of every dark region, also of one inside another's hole: the part
        # within the dark outline of a barrier wholly in view (RETR_EXTERNAL lost it there).
        contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        if hierarchy is not None:
            contours = [c for c, h in zip(contours, hierarchy[0]) if h[3] < 0]
        blobs = []
        boxes = []  # of every dark blob, specks too
        for contour in contours:
            x, y, w, h = cv2.boundingRect(contour)
            boxes.append((x, y, w, h))
            if w * h < cfg.speck_area_px:
                continue
            area = cv2.contourArea(contour)
            if area < cfg.speck_area_px:
                continue
            blobs.append((area, (x, y, w, h), contour))
        height, width = image.shape

        def at_edge(box) -> bool:
            x, y, w, h = box
            return x == 0 or y == 0 or x + w >= width or y + h >= height

        def cut_by_edge(box) -> PartNotFound:
            x, y, w, h = box
            return PartNotFound(
                f"frame {frame.sequence}: the part is cut by the image edge (bounding box x={x}, "
                f"y={y}, w={w}, h={h}); {self.edge_advice}", kind=NotFoundKind.CUT_BY_EDGE)

        if not blobs:
            raise PartNotFound(f"frame {frame.sequence}: no dark blob larger than "
                               f"{cfg.speck_area_px} px; put the part in view (the field is "
                               "bright, the part dark)", kind=NotFoundKind.NO_BLOB)
        plausible = [b for b in blobs if self.min_area_px <= b[0] <= self.max_area_px]
        if len(plausible) > 1:
            where = ", ".join(f"({bx + bw / 2:.0f}, {by + bh / 2:.0f})"
                              for _, (bx, by, bw, bh), _ in plausible)
            raise PartNotFound(f"frame {frame.sequence}: {len(plausible)} part-sized blobs, at "
                               f"{where} px (expected one); remove the dust or the second part",
                               kind=NotFoundKind.SEVERAL_BLOBS)
        if not plausible:
            area, box, _ = max(blobs, key=lambda b: b[0])
            if area < self.min_area_px and at_edge(box):  # most of the part outside the frame
                raise cut_by_edge(box)
            too_small = area < self.min_area_px
            size = "small" if too_small else "large"
            raise PartNotFound(
                f"frame {frame.sequence}: implausible blob area {area:.0f} px, too {size} for "
                f"the part (expected {self.min_area_px:.0f}..{self.max_area_px:.0f} px); "
                "check that the part is in view and alone, the back light, and [geometry] "
                "part_radius_mm and px_per_mm (or the calibration's)",
                kind=NotFoundKind.TOO_SMALL if too_small else NotFoundKind.TOO_LARGE)
        area, (x, y, w, h), contour = plausible[0]
        if at_edge((x, y, w, h)):
            raise cut_by_edge((x, y, w, h))
        x0, y0 = max(0, x - 2), max(0, y - 2)
        x1, y1 = min(width, x + w + 2), min(height, y + h + 2)
        roi = image[y0:y1, x0:x1].astype(np.float32)
        weights = np.clip(threshold - roi, 0.0, None)
        # Only the blob's own pixels: a speck of dust within its bounding box is not the part.
        # Labelled only when another dark blob reaches into the box (a third of the cost of
        # locating, for the few frames with dust there; a hole of the blob is not searched).
        if sum(1 for bx, by, bw, bh in boxes
               if bx < x1 and by < y1 and bx + bw > x0 and by + bh > y0) > 1:
            _, labels = cv2.connectedComponents(binary[y0:y1, x0:x1], connectivity=8)
            cx, cy = (int(v) for v in contour[0, 0])
            weights[labels != labels[cy - y0, cx - x0]] = 0.0
        m = cv2.moments(weights)
        if m["m00"] <= 0:
            raise PartNotFound(f"frame {frame.sequence}: blob without darkness below threshold",
                               kind=NotFoundKind.NO_DARKNESS)
        x_px = x0 + m["m10"] / m["m00"]
        y_px = y0 + m["m01"] / m["m00"]
        x_mm, y_mm = self.geometry.px_to_mm(x_px, y_px)
        return Location(x_px=float(x_px), y_px=float(y_px), x_mm=x_mm, y_mm=y_mm,
                        area_px=float(area))
