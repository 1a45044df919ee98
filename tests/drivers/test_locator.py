"""The part locator against the simulator's truth, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.backends import open_bench
from drivers.errors import NotFoundKind, PartNotFound
from drivers.locator import PartLocator
from drivers.types import Frame


@pytest.fixture(scope="module")
def bench():
    return open_bench("sim", seed=2)


def test_median_error_against_true_position_is_under_a_tenth_of_a_pixel(bench):
    rng = np.random.default_rng(1)
    errors = []
    g = bench.geometry
    for _ in range(400):
        r = g.centroid_radius_mm * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        observation = bench.reset_part(r * np.cos(a), r * np.sin(a))
        true_px = g.mm_to_px(*bench.world.part_position_mm)
        errors.append(np.hypot(observation.location.x_px - true_px[0],
                               observation.location.y_px - true_px[1]))
    assert np.median(errors) < 0.1
    assert np.max(errors) < 0.3


def _frame(image):
    return Frame(image=image, time_ns=0, sequence=0)


def _render(bench, *centres_px, size=None):
    camera = bench.camera
    h, w = camera.height_px, camera.width_px
    field = np.full((h, w), 210, dtype=np.int16)
    for x, y in centres_px:
        camera.render_onto(field, x, y)
    return np.clip(field, 0, 255).astype(np.uint8)


def test_empty_frame_raises(bench):
    locator = PartLocator(bench.geometry)
    with pytest.raises(PartNotFound, match="no dark part"):
        locator.locate(_frame(np.full((128, 128), 210, np.uint8)))


def test_two_parts_raise(bench):
    locator = PartLocator(bench.geometry)
    image = _render(bench, (35.0, 64.0), (92.0, 64.0))
    with pytest.raises(PartNotFound, match="2 part-sized blobs"):
        locator.locate(_frame(image))


def test_part_cut_by_the_edge_raises(bench):
    locator = PartLocator(bench.geometry)
    image = _render(bench, (64.0, 8.0))
    with pytest.raises(PartNotFound, match="edge|implausible"):
        locator.locate(_frame(image))
    image = _render(bench, (64.0, 19.6))  # nearly whole, touching the top edge
    with pytest.raises(PartNotFound, match="edge"):
        locator.locate(_frame(image))


def test_implausible_area_raises(bench):
    locator = PartLocator(bench.geometry)
    image = np.full((128, 128), 210, np.uint8)
    image[60:66, 60:66] = 40  # a speck of dust, far smaller than the part
    with pytest.raises(PartNotFound, match="implausible blob area"):
        locator.locate(_frame(image))


def test_not_mono8_raises(bench):
    locator = PartLocator(bench.geometry)
    with pytest.raises(PartNotFound, match="not mono8"):
        locator.locate(_frame(np.zeros((128, 128, 3), np.uint8)))


@pytest.mark.parametrize("dust", [(45, 45, 3), (80, 80, 4), (43, 62, 1)])
def test_dust_beside_the_part_does_not_move_its_centroid(bench, dust):
    """A speck of dust that is not part of the blob (here in a corner of the part's bounding
    box, or just beside its edge) is no part of the part's darkness: the centroid is the
    blob's. It used to be taken in with the blob's bounding box and moved the centroid by up
    to a quarter of a pixel."""
    locator = PartLocator(bench.geometry)
    x, y = 64.3, 63.7
    clean = locator.locate(_frame(_render(bench, (x, y))))
    image = _render(bench, (x, y))
    dx, dy, size = dust
    image[dy:dy + size, dx:dx + size] = 40
    dusty = locator.locate(_frame(image))
    assert dusty.x_px == pytest.approx(clean.x_px, abs=1e-6)
    assert dusty.y_px == pytest.approx(clean.y_px, abs=1e-6)


def test_a_frame_without_dust_near_the_part_is_not_labelled(bench, monkeypatch):
    """Separating the part's blob from dust in its bounding box (connected components) costs
    about a third of the locating; a frame with no other dark blob near the part (nearly
    every frame) gives the same centroid without it."""
    import cv2

    locator = PartLocator(bench.geometry)
    calls = []
    label = cv2.connectedComponents

    def counting(*args, **kwargs):
        calls.append(1)
        return label(*args, **kwargs)

    image = _render(bench, (64.3, 63.7))
    expected = locator.locate(_frame(image))
    monkeypatch.setattr(cv2, "connectedComponents", counting)
    image[5:8, 5:8] = 40  # dust far from the part: no labelling needed
    assert locator.locate(_frame(image)).x_px == expected.x_px
    assert calls == []
    image[45:48, 45:48] = 40  # dust in the part's bounding box: labelled, and left out
    dusty = locator.locate(_frame(image))
    assert calls and dusty.x_px == pytest.approx(expected.x_px, abs=1e-6)


@pytest.mark.parametrize("x", [0.0, -5.0, -15.0])
def test_a_part_mostly_outside_the_frame_is_said_cut_by_the_edge(bench, x):
    """A part more than half out of the frame leaves a blob smaller than a part: it was
    reported as an implausible blob area, which sends the user to [geometry]'s part size
    instead of to the part's position. Every refusal says what to do."""
    locator = PartLocator(bench.geometry)
    with pytest.raises(PartNotFound, match="cut by the image edge.*move it into the field of view"):
        locator.locate(_frame(_render(bench, (x, 64.0))))


@pytest.mark.parametrize("backend", ["sim", "hil"])
def test_a_simulated_part_cut_by_the_edge_is_told_the_simulators_keys(bench, backend):
    """The simulated camera has no real.camera.roi, which the advice named on every backend:
    its frame, centred on the barrier, is the geometry's frame size, and what reaches the edge
    is the part's blur or noise joined to it."""
    image = _render(bench, (0.0, 64.0))
    simulated = open_bench(backend, seed=2)
    try:
        with pytest.raises(PartNotFound) as info:
            simulated.locator.locate(_frame(image))
    finally:
        simulated.close()
    assert info.value.kind is NotFoundKind.CUT_BY_EDGE
    reason = info.value.reason
    assert "real.camera.roi" not in reason
    assert "widen geometry.frame_width_px x geometry.frame_height_px" in reason
    assert "sim.noise_sigma" in reason and "sim.blur_sigma_px" in reason


def test_each_refusal_says_what_to_do(bench):
    locator = PartLocator(bench.geometry)
    image = np.full((128, 128), 210, np.uint8)
    image[60:66, 60:66] = 40  # dust only
    with pytest.raises(PartNotFound, match="too small for the part.*check that the part is in view"):
        locator.locate(_frame(image))
    with pytest.raises(PartNotFound, match=r"2 part-sized blobs, at \(\d+, 64\), \(\d+, 64\) px.*remove the dust"):
        locator.locate(_frame(_render(bench, (35.0, 64.0), (92.0, 64.0))))
    with pytest.raises(PartNotFound, match="too large for the part"):
        locator.locate(_frame(_render(bench, (50.0, 64.0), (80.0, 64.0))))  # two touching


def _dust_only():
    image = np.full((128, 128), 210, np.uint8)
    image[60:66, 60:66] = 40
    return image


@pytest.mark.parametrize("image, kind", [
    (lambda bench: np.zeros((128, 128, 3), np.uint8), NotFoundKind.NOT_MONO8),
    (lambda bench: np.full((128, 128), 210, np.uint8), NotFoundKind.NO_CONTRAST),
    (lambda bench: np.where(np.arange(128) % 2, 40, 210).astype(np.uint8)[None, :].repeat(128, 0),
     NotFoundKind.NO_BLOB),  # dark columns one pixel wide: specks only
    (lambda bench: _render(bench, (35.0, 64.0), (92.0, 64.0)), NotFoundKind.SEVERAL_BLOBS),
    (lambda bench: _render(bench, (0.0, 64.0)), NotFoundKind.CUT_BY_EDGE),
    (lambda bench: _render(bench, (64.0, 19.6)), NotFoundKind.CUT_BY_EDGE),
    (lambda bench: _dust_only(), NotFoundKind.TOO_SMALL),
    (lambda bench: _render(bench, (50.0, 64.0), (80.0, 64.0)), NotFoundKind.TOO_LARGE),
])
def test_each_refusal_has_the_kind_a_caller_acts_on(bench, image, kind):
    """A caller picks its advice from `kind` (the load check of a simulated design does), not
    from the words of the reason, which may change."""
    with pytest.raises(PartNotFound) as info:
        PartLocator(bench.geometry).locate(_frame(image(bench)))
    assert info.value.kind is kind


def test_a_part_within_the_dark_outline_of_a_barrier_wholly_in_view_is_found(bench):
    """A real barrier's wall shows as a dark ring on the back light. With the whole ring in
    view the part lies inside the ring's hole, and only outer boundaries were searched: the
    ring was the one blob, 'too large for the part', and the part was never seen."""
    import cv2

    locator = PartLocator(bench.geometry)
    x, y = 58.4, 71.2
    clean = locator.locate(_frame(_render(bench, (x, y))))
    image = _render(bench, (x, y))
    centre = tuple(int(round(c)) for c in bench.geometry.centre_px)
    cv2.circle(image, centre, 56, 90, 3, cv2.LINE_AA)  # the barrier's wall, clear of the part
    ringed = locator.locate(_frame(image))
    assert ringed.x_px == pytest.approx(clean.x_px, abs=0.05)
    assert ringed.y_px == pytest.approx(clean.y_px, abs=0.05)
    assert ringed.area_px == pytest.approx(clean.area_px, rel=0.05)
