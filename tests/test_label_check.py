"""``ar.label_check``: a label's per-frame confidence from its uncertain band and its frame's image."""

from __future__ import annotations

import numpy as np

from helpers.label_images import disc_image


def _disc_coverage(shift: float = 0.0, radius: float = 12.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    return ((u - 32 - shift) ** 2 + (v - 32) ** 2 <= radius**2).astype(np.float32)


def test_the_image_agrees_with_a_label_on_its_edges_and_not_with_a_shifted_one():
    from arthrosplat.ar.label_check import image_agreement

    image, truth = disc_image()
    assert image_agreement(image, truth.astype(np.float32)) > 0.95
    # The projection 3 px off: GrabCut moves the edge back onto the disc, the two masks part.
    assert image_agreement(image, _disc_coverage(shift=3.0)) < 0.9
    assert image_agreement(image, np.zeros((64, 64), np.float32)) == 1.0


def test_frame_confidence_falls_with_the_band_and_with_the_image():
    from arthrosplat.ar.label_check import frame_confidence

    image, truth = disc_image()
    sure = frame_confidence(image, truth.astype(np.float32))
    assert sure["confidence"] > 0.95 and sure["uncertain_px"] == 0
    shifted = frame_confidence(image, _disc_coverage(shift=3.0))
    assert shifted["confidence"] < 0.9 and shifted["image_agreement"] < 0.9
    doubtful = truth.astype(np.float32) * 0.6                 # the model gives every pixel 0.6 to the label
    half = frame_confidence(image, doubtful)
    assert half["confidence"] < 0.1 and half["uncertain_px"] == int(truth.sum())
    empty = frame_confidence(image, np.zeros((64, 64), np.float32))
    assert empty == {"confidence": 1.0, "image_agreement": None, "uncertain_px": 0}


def test_the_suggested_click_is_the_least_sure_frame_that_shows_the_label():
    from arthrosplat.ar.label_check import suggest_click_frame

    rows = [{"frame": 0, "visible_px": 300, "confidence": 0.97}, {"frame": 5, "visible_px": 80, "confidence": 0.55},
            {"frame": 6, "visible_px": 0, "confidence": 0.2}, {"frame": 7, "visible_px": 200, "confidence": 0.7}]
    assert suggest_click_frame(rows)["frame"] == 5
    assert suggest_click_frame(rows[:1]) is None               # every shown frame is sure: no hint
    assert suggest_click_frame([]) is None


def test_the_viewer_hint_reads_an_exported_labels_visibility(tmp_path):
    import json

    from arthrosplat.ar.label_check import exported_suggestion
    from arthrosplat.viewer.overlay import click_hint

    assert exported_suggestion(tmp_path / "none") is None
    (tmp_path / "visibility.json").write_text(json.dumps(
        [{"frame": 2, "visible_px": 50, "confidence": 0.4}, {"frame": 3, "visible_px": 70, "confidence": 0.95}]))
    suggestion = exported_suggestion(tmp_path)
    assert suggestion["frame"] == 2
    assert click_hint("acl", suggestion, 3) == "acl: least sure on frame 2 (confidence 0.40): a click there helps most"
    assert click_hint("acl", None, 3) is None
