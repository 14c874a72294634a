"""The composed frame of the scope's view: the input frame with the labels, landmarks and
measurements projected into it, the model rendered from the scope's pose blended in or beside it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from arthrosplat.ar.context import LIGHTINGS
from arthrosplat.ar.label_check import exported_suggestion
from arthrosplat.ar.session import ArRun
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, project_points
from arthrosplat.viewer.overlay import MEASUREMENT_COLOUR, Label, click_hint, draw_labels, measurement_text

DISPLAYS = ("frame", "side by side")
"""What the scope's view shows: the frame, or the frame and the model rendered from its pose."""


def compose_frame(
    session: ArRun,
    frame: int,
    display: str = DISPLAYS[0],
    lighting: str = LIGHTINGS[0],
    blend: float = 0.0,
    scale: int = 1,
    pending: Sequence[np.ndarray] = (),
) -> np.ndarray:
    """The input frame ``[h·scale, w·scale, 3]`` (or two side by side) with labels, landmarks and
    measurements projected into it, the ``pending`` points (a measurement's first point, working
    pixels) marked, and the labels' texts placed apart (``overlay.draw_labels``).

    ``blend``: 0..1, how much of the model rendered from the scope's pose (lit as ``lighting``
    says, ``arthrosplat.ar.context.LIGHTINGS``) is mixed into the frame under the overlay;
    ``display``: one of ``DISPLAYS``, *side by side* adds the rendered view on the right;
    ``scale``: an integer upscaling of the working-resolution frame, drawn at that size.
    """
    import cv2

    from arthrosplat.ar.annotate import overlay, uncertain_band

    camera = session.camera
    image = session.frame_image(frame)
    rendered = session.render_frame(frame, lighting) if blend > 0 or display == DISPLAYS[1] else None
    if rendered is not None and blend > 0:
        image = np.round((1 - blend) * image.astype(np.float32) + blend * rendered).astype(np.uint8)

    def up(picture: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        if scale == 1:
            return picture
        return cv2.resize(picture, (picture.shape[1] * scale, picture.shape[0] * scale), interpolation=interpolation)

    def at(uv) -> tuple[float, float]:
        return float(uv[0]) * scale, float(uv[1]) * scale

    T = session.pose(frame)
    layers, bands, texts = [], [], []
    for record in session.labels():
        try:
            ids = session.label_ids(record)
        except ArthrosplatError:
            continue
        indices, coverage = session.label_coverage(ids, np.array([frame]))
        mask = session.label_masks(indices, coverage)[0]
        layers.append((up(mask.astype(np.uint8), cv2.INTER_NEAREST) > 0, record["color"]))
        band = uncertain_band(coverage[0]) & session.fov_mask
        bands.append((up(band.astype(np.uint8), cv2.INTER_NEAREST) > 0, record["color"]))
        if mask.any():
            rows, cols = np.nonzero(mask)
            texts.append(Label(record["name"], at((cols.mean() + 0.5, rows.mean() + 0.5)), tuple(record["color"])))
        suggestion = exported_suggestion(session.paths.annotations_dir / record["name"])
        hint = click_hint(record["name"], suggestion, frame)
        if hint:  # where one click would help most (ar.label_check)
            texts.append(Label(hint, at((6.0, 12.0 + 14.0 * len(bands))), tuple(record["color"])))
    marks = session.landmarks()
    markers = []
    if marks:
        uv, visible = session.project_landmarks(marks, T[None])
        for j, mark in enumerate(marks):
            if visible[0, j]:
                markers.append((*at(uv[0, j]), mark["color"], ""))
                texts.append(Label(mark["name"], at(uv[0, j]), tuple(mark["color"])))
    lines = []
    for record in session.measurements():
        if record.get("p1") and record.get("p2"):
            uv, z = project_points(camera.K, invert_pose(T), np.array([record["p1"], record["p2"]], float))
            if np.isfinite(uv).all() and (z > 0).all():
                lines.append((at(uv[0]), at(uv[1]), MEASUREMENT_COLOUR, ""))
                texts.append(Label(measurement_text(record), at(0.5 * (uv[0] + uv[1])), MEASUREMENT_COLOUR))
    for uv in pending:
        markers.append((*at(uv), MEASUREMENT_COLOUR, ""))
    shown = draw_labels(
        overlay(up(image), layers, markers, lines, bands=bands), texts, avoid=[(a, b) for a, b, _, _ in lines]
    )
    if display == DISPLAYS[1]:
        assert rendered is not None
        return np.concatenate([shown, up(rendered)], axis=1)
    return shown
