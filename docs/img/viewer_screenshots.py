"""Remake the viewer screenshots of docs/viewer.md: headless Chromium on a 192×160 phantom run.

    PYTHONPATH=src:tests python docs/img/viewer_screenshots.py   # about two minutes

Uses the tests' phantom run (``helpers.eval_runs.synthetic_run``) and browser driver (``helpers.browser.Browser``);
writes ``docs/img/viewer_*.png`` at 960 px wide with a 128-colour palette (under 200 KB each).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from arthrosplat.ar.annotate import project_landmarks
from arthrosplat.viewer.app import ViewerApp

from helpers.ar_runs import record_stages
from helpers.browser import Browser, free_port
from helpers.eval_runs import make_phantom, synthetic_run

OUT = Path(__file__).resolve().parent


def main() -> None:
    work = Path(tempfile.mkdtemp())
    paths = synthetic_run(
        make_phantom(work / "phantom", frames=16, width=192, height=160), work / "run", gaussians=20000
    )
    record_stages(paths)
    app = ViewerApp(paths, port=free_port())
    camera = app.session.camera
    W, H = camera.width, camera.height
    # Two measurements at nearly one place (their labels are placed apart), a landmark, a label.
    app.tool.value = "measure"
    for (u1, v1), (u2, v2) in (((0.30, 0.55), (0.62, 0.50)), ((0.31, 0.56), (0.60, 0.52))):
        app.handle_frame_click(np.array([u1 * W, v1 * H]))
        app.handle_frame_click(np.array([u2 * W, v2 * H]))
    app.tool.value, app.name_input.value = "landmark", "notch"
    for u, v in ((0.45, 0.30), (0.5, 0.7), (0.4, 0.8)):
        mark = app.handle_frame_click(np.array([u * W, v * H]))
        seen = project_landmarks(
            app.session.model, np.array([mark["point"]]), app.session.pose(0)[None], camera.K, W, H
        )
        if seen[1][0, 0]:
            break
    app.tool.value, app.name_input.value = "annotate (box)", "ligament"
    app.annotate_frame_box((0.55 * W, 0.2 * H, 0.85 * W, 0.6 * H))
    app.tool.value = "measure"
    browser = Browser(app.url, 1280, 860)
    try:
        while not app.letterboxes:
            time.sleep(0.2)
        browser.hide_notifications()
        time.sleep(3)

        def shot(name: str) -> None:
            time.sleep(2.5)
            image = browser.screenshot()
            small = cv2.resize(image, (960, round(image.shape[0] * 960 / image.shape[1])), interpolation=cv2.INTER_AREA)
            Image.fromarray(small).quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(
                OUT / f"viewer_{name}.png", optimize=True
            )

        shot("scope")
        app.display.value = "side by side"
        shot("side_by_side")
        app.display.value, app.blend.value = "frame", 0.5
        shot("blend")
        app.blend.value = 0.0
        app.free_view.value = True
        time.sleep(3)
        shot("free_3d")
    finally:
        browser.close()
        app.stop()


if __name__ == "__main__":
    main()
