"""The scope's view in a real browser (issue 30): headless Chromium, driven over the DevTools
protocol like a user (``helpers.browser.Browser``): clicks and drags on the frame, the page's buttons,
the frame slider's keys; the results are read from the run's record files and from the page.

Skips without viser (the ``viewer`` extra) or Chromium, as ``test_viewer`` does.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs the optional package viser: pip install 'arthrosplat[viewer]'")

from arthrosplat.ar.records import load_list
from arthrosplat.geometry import invert_pose, project_points

from helpers.ar_runs import AR_CAMERA as CAMERA
from helpers.ar_runs import ligament_scene, make_run, scene_poses
from helpers.browser import Browser, find_chromium, free_port


def wait_for(condition, what: str, timeout_s: float = 30.0, app=None):
    """Poll ``condition()`` until it is truthy (returned), else fail saying ``what`` never happened."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.25)
    status = f"; the viewer says: {app.status.content}" if app is not None else ""
    raise AssertionError(f"{what} did not happen within {timeout_s:g} s{status}")


@pytest.fixture(scope="module")
def scope(tmp_path_factory):
    """The viewer on the ligament scene (frames 0, 2, .. 8) and a browser showing its scope view."""
    from arthrosplat.viewer.app import ViewerApp

    find_chromium()
    model, _ = ligament_scene()
    paths = make_run(tmp_path_factory.mktemp("scope_run"), model, scene_poses())
    app = ViewerApp(paths, host="127.0.0.1", port=free_port())
    browser = Browser(app.url, width=1000, height=700)
    try:
        wait_for(lambda: app.letterboxes, "the page's first camera report")
        browser.hide_notifications()
        # Until the panel has docked, the canvas is the whole window: wait for the letterbox of its final size.
        wait_for(lambda: settled(app, browser), "the canvas's letterbox")
        yield app, browser
    finally:
        browser.close()
        app.stop()


def settled(app, browser) -> bool:
    x, y, width, height = browser.canvas()
    (letterbox,) = app.letterboxes.values()
    return width < 900 and abs(letterbox.canvas_aspect - width / height) < 1e-3


def on_page(app, browser, uv) -> tuple[float, float]:
    """Where working pixel ``uv`` of the current frame is on the page (CSS px)."""
    x, y, width, height = browser.canvas()
    (client_id,) = app.letterboxes
    sx, sy = app.frame_to_canvas(client_id, np.asarray(uv, dtype=np.float64))
    return x + sx * width, y + sy * height


def viewer_measurements(app) -> list[dict]:
    return [r for r in load_list(app.paths.ar_dir / "measurements.json", "measurements") if r.get("source") == "viewer"]


def test_two_clicks_on_the_frame_measure(scope):
    from arthrosplat.ar.session import ArRun
    from arthrosplat.viewer.overlay import measurement_text

    app, browser = scope
    app.tool.value = "measure"
    wait_for(lambda: "click two points on the frame" in browser.text(), "the measure tool's hint")
    before = len(viewer_measurements(app))
    browser.click(*on_page(app, browser, (10.5, 70.5)))
    wait_for(lambda: "first point set" in browser.text(), "the first point's confirmation")
    browser.click(*on_page(app, browser, (85.5, 70.5)))
    saved = wait_for(lambda: viewer_measurements(app)[before:], "the measurement")[-1]
    # The CLI's measurement of the same two pixels (input pixels = 2 × working); the click lands
    # within a CSS pixel of them (about 0.15 working px here).
    expected = ArRun(app.paths).measure(0, [(21.0, 141.0)], [(171.0, 141.0)])[0]
    assert saved["frame"] == 0
    np.testing.assert_allclose(saved["from"], expected["from"], atol=0.5)
    assert saved["euclidean"] == pytest.approx(expected["euclidean"], rel=0.02)
    text = measurement_text(saved)
    assert "±" in text and "e+" not in text and "e-" not in text
    wait_for(lambda: text in browser.text(), f"the measurement {text!r} in the page's record list")


def test_dragging_a_box_labels_the_structure(scope):
    model, member = ligament_scene()
    app, browser = scope
    app.tool.value = "annotate (box)"
    app.name_input.value = "acl"
    wait_for(lambda: "drag a box around the structure" in browser.text(), "the box tool's hint")
    shown = browser.screenshot()
    browser.drag(on_page(app, browser, (28, 12)), on_page(app, browser, (80, 52)))
    label = wait_for(
        lambda: next((r for r in load_list(app.paths.ar_dir / "labels.json", "labels") if r["name"] == "acl"), None),
        "the label",
        app=app,
    )
    ids = np.asarray(label["gaussians"])
    assert member[ids].mean() > 0.85 and member[ids].sum() > 0.8 * member.sum()
    wait_for(lambda: "acl" in browser.text(), "the label in the page's record list")
    # The frame on the page now shows the label (tint, outline, name) over the patch.
    x0, y0 = map(int, on_page(app, browser, (40, 20)))
    x1, y1 = map(int, on_page(app, browser, (70, 45)))

    def redrawn():
        now = browser.screenshot()
        return np.abs(now[y0:y1, x0:x1].astype(float) - shown[y0:y1, x0:x1]).mean() > 5

    wait_for(redrawn, "the label's overlay on the frame")


def test_delete_a_measurement_and_undo(scope):
    from arthrosplat.viewer.overlay import measurement_text

    app, browser = scope
    app.tool.value = "measure"
    app.handle_frame_click(np.array([20.5, 60.5]))
    app.handle_frame_click(np.array([70.5, 62.5]))
    made = viewer_measurements(app)[-1]
    app.rename_record(app.record_choice.options[len(viewer_measurements(app)) - 1], "probe")
    listed = f"probe {measurement_text(made)}"  # its row in the page's record list
    wait_for(lambda: listed in browser.text(), "the measurement named probe in the page's list")
    app.record_choice.value = next(o for o in app.record_choice.options if "probe" in o)
    browser.press_button("delete")
    wait_for(lambda: not [r for r in viewer_measurements(app) if r.get("name") == "probe"], "the deletion", app=app)
    wait_for(lambda: listed not in browser.text(), "the measurement leaving the page's list")
    assert "deleted measurement 'probe'" in browser.text()
    assert made["p1"] not in [r.get("p1") for r in viewer_measurements(app)]
    browser.press_button("undo")
    back = wait_for(lambda: [r for r in viewer_measurements(app) if r.get("name") == "probe"], "the undo", app=app)
    assert back[0]["p1"] == made["p1"] and back[0]["euclidean"] == made["euclidean"]
    wait_for(lambda: listed in browser.text(), "the measurement back in the page's list")


def green_near(image: np.ndarray, point: tuple[float, float], radius: int = 3) -> bool:
    """Whether the measurement colour (0, 255, 120) is drawn within ``radius`` px of ``point``."""
    x, y = int(round(point[0])), int(round(point[1]))
    patch = image[max(y - radius, 0) : y + radius + 1, max(x - radius, 0) : x + radius + 1].astype(int)
    return bool(((patch[..., 1] > 170) & (patch[..., 0] < 110) & (np.abs(patch[..., 2] - 120) < 70)).any())


def test_scrubbing_moves_the_overlay_with_the_frame(scope):
    """The slider's arrow keys step through the frames; a measurement's line is drawn where its
    points project in each frame, not where it was made."""
    app, browser = scope
    app.tool.value = "measure"
    if app.current_frame != 0:
        app.show_frame(0)
    app.handle_frame_click(np.array([10.5, 70.5]))
    record = app.handle_frame_click(np.array([85.5, 70.5]))
    points = np.array([record["p1"], record["p2"]])

    def line_on_page(frame: int, fraction: float) -> tuple[float, float]:
        uv, _ = project_points(CAMERA.K, invert_pose(app.session.pose(frame)), points)
        return on_page(app, browser, uv[0] + fraction * (uv[1] - uv[0]))

    wait_for(lambda: green_near(browser.screenshot(), line_on_page(0, 0.15)), "the line on frame 0")
    browser.evaluate("document.querySelector('[role=slider]').focus()")
    for _ in range(2):
        for kind in ("keyDown", "keyUp"):
            browser.call(
                "Input.dispatchKeyEvent", type=kind, key="ArrowRight", code="ArrowRight", windowsVirtualKeyCode=39
            )
    wait_for(lambda: app.current_frame == 4, "the frame slider's step to frame 4")
    assert np.hypot(*np.subtract(line_on_page(4, 0.15), line_on_page(0, 0.15))) > 10, "the test needs motion"
    wait_for(
        lambda: all(green_near(browser.screenshot(), line_on_page(4, f)) for f in (0.15, 0.3)),
        "the line where frame 4 sees it",
    )
    assert not green_near(browser.screenshot(), line_on_page(0, 0.15)), "the line stayed where frame 0 saw it"
    wait_for(lambda: "frame 4 (0.40 s), 3 of 5" in browser.text(), "the frame's number and time")
