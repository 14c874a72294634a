"""The pure parts of the viewer's scope canvas: number formatting, label placement, the letterbox."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.viewer.overlay import Label, Letterbox, draw_labels, format_length, place_labels, segment_boxes


@pytest.mark.parametrize(
    ("value", "sigma", "unit", "text"),
    [
        (35.43, 2.14, "mm", "35.4 ± 2.1 mm"),
        (35.43, 12.3, "mm", "35 ± 12 mm"),
        (104.0, 10.0, "mm", "104 ± 10 mm"),
        (0.1234, 0.0345, "run", "0.123 ± 0.035 units"),
        (35.43, None, "mm", "35.4 mm"),
        (35.43, 0.0, "mm", "35.4 mm"),
        (1234.5, 0.5, "mm", "1234.50 ± 0.50 mm"),
        (float("nan"), 1.0, "mm", "— mm"),
    ],
)
def test_format_length(value, sigma, unit, text):
    assert format_length(value, sigma, unit) == text


def test_measurement_text_has_no_scientific_notation():
    """Issue 30: σ was printed as ``± 1e+01 mm``."""
    from arthrosplat.viewer.overlay import measurement_text

    record = {"euclidean": 35.43, "euclidean_sigma": 12.3, "unit": "mm", "geodesic": 38.06, "geodesic_sigma": 13.0}
    assert measurement_text(record) == "35 ± 12 mm (surface 38 ± 13 mm)"
    assert "e+" not in measurement_text({"euclidean": 1234.5, "euclidean_sigma": 51.0, "unit": "mm"})


def overlaps(corners: np.ndarray, sizes: np.ndarray) -> int:
    count = 0
    for i in range(len(corners)):
        for j in range(i):
            a0, b0 = corners[i], corners[j]
            a1, b1 = a0 + sizes[i], b0 + sizes[j]
            count += bool(min(a1[0], b1[0]) > max(a0[0], b0[0]) and min(a1[1], b1[1]) > max(a0[1], b0[1]))
    return count


def test_labels_at_one_place_do_not_overlap():
    anchors = np.array([[100.0, 80.0]] * 5 + [[104.0, 82.0]] * 3)
    sizes = np.array([[60.0, 14.0]] * 8)
    corners = place_labels(anchors, sizes, (320, 240))
    assert overlaps(corners, sizes) == 0
    assert (corners >= 0).all() and (corners + sizes <= [320, 240]).all()
    # The first label takes the nearest spot, right above its anchor.
    np.testing.assert_allclose(corners[0], [106.0, 66.0])
    # Near the image's edge the labels stay inside it.
    corners = place_labels(np.array([[318.0, 2.0]] * 3), sizes[:3], (320, 240))
    assert (corners >= 0).all() and (corners + sizes[:3] <= [320, 240]).all() and overlaps(corners, sizes[:3]) == 0


def test_labels_keep_off_the_lines_they_name():
    """A measurement's value is not printed over its own (slanted) line when there is room beside it."""
    line = ((20.0, 80.0), (180.0, 40.0))
    anchor = np.array([[100.0, 60.0]])
    size = np.array([[50.0, 14.0]])
    obstacles = segment_boxes([line], 2.0)
    (corner,) = place_labels(anchor, size, (200, 120), obstacles)
    box = np.array([*corner, *(corner + size[0])])
    assert not any(min(box[2], o[2]) > max(box[0], o[0]) and min(box[3], o[3]) > max(box[1], o[1]) for o in obstacles)
    # Without the line, the nearest spot (right above the anchor) crosses it.
    (plain,) = place_labels(anchor, size, (200, 120))
    plain_box = np.array([*plain, *(plain + size[0])])
    assert any(
        min(plain_box[2], o[2]) > max(plain_box[0], o[0]) and min(plain_box[3], o[3]) > max(plain_box[1], o[1])
        for o in obstacles
    )


def test_drawn_labels_are_separate_boxes():
    image = np.full((120, 200, 3), 200, np.uint8)
    drawn = draw_labels(image, [Label("12.0 mm", (100, 60), (0, 255, 0)), Label("12.1 mm", (100, 60), (0, 255, 0))])
    import cv2

    boxes = (drawn.sum(axis=2) < 300).astype(np.uint8)
    count, _ = cv2.connectedComponents(boxes)
    assert count - 1 == 2, "two separate label boxes (not one drawn over the other)"


def test_letterbox_round_trip_and_bars():
    box = Letterbox(96, 80, 16 / 9)
    assert box.padded_size == (142, 80) and box.offset == (23, 0)
    np.testing.assert_allclose(box.to_image(box.to_screen((10.5, 20.5))), [10.5, 20.5])
    assert box.to_image((0.05, 0.5)) is None, "a click on the bar is not on the frame"
    tall = Letterbox(96, 80, 0.5)
    assert tall.padded_size == (96, 192) and tall.pad(np.ones((80, 96, 3), np.uint8)).shape == (192, 96, 3)


def test_a_labels_uncertain_band_is_hatched_in_its_colour_and_the_rest_untouched():
    """Issue 30: labels with their confidence band — the pixels whose rendered weight is split between
    the label and the rest (share within 0.2–0.8) are hatched, one pixel in four along the diagonals."""
    from arthrosplat.ar.annotate import BAND_STRIPE_PX, overlay, uncertain_band

    coverage = np.zeros((20, 30))
    coverage[:, 10:20] = np.linspace(0.0, 1.0, 10)[None]  # a blurred edge from 0 to 1
    band = uncertain_band(coverage)
    assert band[:, 12:18].all() and not band[:, :12].any() and not band[:, 18:].any()
    image = np.full((20, 30, 3), 50, dtype=np.uint8)
    out = overlay(image, bands=[(band, (255, 0, 0))])
    changed = (out != image).any(axis=2)
    rows, cols = np.nonzero(changed)
    assert changed.sum() == (band & ((np.indices(band.shape).sum(axis=0) % BAND_STRIPE_PX) == 0)).sum() > 0
    assert band[rows, cols].all() and (out[rows, cols] == (255, 0, 0)).all()
