"""The viewer in a real browser: Debian's Chromium, headless, screenshots the viser page.

The browser tests skip when Chromium is missing (`.ci/run` installs it); the whole file skips
without viser (the ``viewer`` extra). The tool logic is driven through the app's own
handlers with the ray a click at a known pixel would send.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs the optional package viser: pip install 'arthrosplat[viewer]'")

from helpers.ar_runs import AR_CAMERA as CAMERA
from helpers.ar_runs import ligament_scene, make_run, scene_poses
from helpers.browser import CHROMIUM_FLAGS, Browser, find_chromium, free_port


def screenshot(chromium: str, url: str, out: Path, budget_ms: int = 15000) -> np.ndarray:
    from arthrosplat.io import read_image

    # Chromium's helper processes can still be writing the profile as the browser exits.
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        result = subprocess.run(
            [
                chromium,
                *CHROMIUM_FLAGS,
                f"--virtual-time-budget={budget_ms}",
                f"--user-data-dir={profile}",
                f"--screenshot={out}",
                url,
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert result.returncode == 0 and out.is_file(), result.stderr[-2000:]
    return read_image(out).astype(np.float64)


def red_fraction(image: np.ndarray) -> float:
    """Share of pixels of the 3D canvas showing the red patch's splats (away from the GUI panel on
    the right, viser's notification at the top left and the red axis of its gizmo at the bottom left)."""
    canvas = image[160:520, 60:450]
    red = (canvas[..., 0] > 150) & (canvas[..., 0] - canvas[..., 2] > 80) & (canvas[..., 0] - canvas[..., 1] > 80)
    return float(red.mean())


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    from arthrosplat.viewer.app import ViewerApp

    model, member = ligament_scene()
    paths = make_run(tmp_path_factory.mktemp("viewer_run"), model, scene_poses())
    app = ViewerApp(paths, host="127.0.0.1", port=free_port())
    yield app
    app.stop()


def test_viewer_binds_localhost_and_prints_url(viewer):
    assert viewer.url.startswith("http://127.0.0.1:")
    assert viewer.server.get_host() == "127.0.0.1"


@pytest.fixture
def free_view(viewer):
    """The viewer in its free 3D view (it opens on the scope's view) for the test. The frame shown
    on its frustum is a picture of the same splats: hidden, so that what a screenshot shows of the
    patch can only come from the splats."""
    viewer.free_view.value = True
    viewer.current_frustum.visible = False
    yield viewer
    viewer.free_view.value = False


def test_page_loads_and_splats_are_drawn(free_view, tmp_path):
    viewer = free_view
    chromium = find_chromium()
    # The page streams the scene over a websocket in real time; on a loaded machine it may not be
    # complete within the first virtual-time budget, so allow two longer tries.
    for budget_ms in (15000, 30000, 60000):
        image = screenshot(chromium, viewer.url, tmp_path / "shot.png", budget_ms)
        if red_fraction(image) > 0.01:
            break
    assert image.shape[:2] == (600, 800)
    assert image[:, :450].std() > 20, "the canvas is blank"
    assert red_fraction(image) > 0.01, "the red patch's splats are not drawn"


@pytest.mark.slow
def test_screenshot_without_splats_shows_no_patch(free_view, tmp_path):
    """Control for the test above: with the splat node hidden the red disappears."""
    viewer = free_view
    chromium = find_chromium()
    viewer.splats.visible = False
    try:
        image = screenshot(chromium, viewer.url, tmp_path / "shot.png")
    finally:
        viewer.splats.visible = True
    assert red_fraction(image) < 0.001


def click_ray(T_world_cam: np.ndarray, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    K = CAMERA.K
    direction = T_world_cam[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    return T_world_cam[:3, 3].copy(), direction / np.linalg.norm(direction)


def test_two_clicks_measure_end_to_end(viewer):
    """Two click rays → picked surface points → distances shown, drawn and saved."""
    from arthrosplat.ar.session import ArRun
    from arthrosplat.viewer.view import View

    viewer.tool.value = "measure"
    T = viewer.poses[0]
    view = View(T, CAMERA.K, CAMERA.width, CAMERA.height)
    assert viewer.handle_click(*click_ray(T, 10.5, 70.5), view) is None
    record = viewer.handle_click(*click_ray(T, 85.5, 70.5), view)
    # Same two pixels through the CLI's path (frame 0, input pixels = 2 × working).
    expected = ArRun(viewer.paths).measure(0, [(21.0, 141.0)], [(171.0, 141.0)])[0]
    np.testing.assert_allclose(record["p1"], expected["p1"], atol=1e-3)
    np.testing.assert_allclose(record["p2"], expected["p2"], atol=1e-3)
    assert record["euclidean"] == pytest.approx(expected["euclidean"], rel=1e-3)
    assert record["geodesic"] == pytest.approx(expected["geodesic"], rel=2e-2)
    assert "measured" in viewer.status.content
    saved = json.loads((viewer.paths.ar_dir / "measurements.json").read_text())
    assert saved[-1]["source"] == "viewer"
    # Set the scale from it, then a landmark, then a box annotation on the current frame.
    viewer.set_scale(20.0)
    assert ArRun(viewer.paths).scale.mm_per_unit == pytest.approx(20.0 / record["euclidean"])
    viewer.tool.value = "landmark"
    viewer.name_input.value = "tip"
    mark = viewer.handle_click(*click_ray(T, 48.5, 60.5), view)
    assert ArRun(viewer.paths).landmarks()[-1]["name"] == "tip" and np.isfinite(mark["point"]).all()


def test_box_annotation_labels_the_patch(viewer):
    from arthrosplat.viewer.view import View

    model, member = ligament_scene()
    T = viewer.poses[0]
    view = View(T, CAMERA.K, CAMERA.width, CAMERA.height)
    record = viewer.annotate_view(view, box=(28, 12, 80, 52), name="acl")
    ids = np.asarray(record["gaussians"])
    assert member[ids].mean() > 0.85 and member[ids].sum() > 0.8 * member.sum()
    image = viewer.compose_frame(0, "side by side")
    assert image.shape == (CAMERA.height, 2 * CAMERA.width, 3)
    with pytest.raises(Exception, match="name"):
        viewer.annotate_view(view, box=(28, 12, 80, 52), name="../escape")


def test_rendered_view_lighting_switch(viewer):
    """The side-by-side render follows the lighting dropdown; a run without a photometric model
    has it disabled and both lightings give its SH colours."""
    from arthrosplat.ar.context import LIGHTINGS

    assert viewer.session.photometric is None and viewer.lighting.disabled
    assert tuple(viewer.lighting.options) == LIGHTINGS
    seen = viewer.compose_frame(0, "side by side", LIGHTINGS[0])
    even = viewer.compose_frame(0, "side by side", LIGHTINGS[1])
    np.testing.assert_array_equal(seen, even)
    np.testing.assert_array_equal(seen[:, viewer.session.camera.width :], viewer.session.render_frame(0))


def test_view_command_prints_the_url_and_serves_the_page(viewer):
    """`arthrosplat view RUN --port P` in a subprocess: the printed URL is on 127.0.0.1 and answers."""
    import sys
    import time
    import urllib.request

    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "arthrosplat", "view", str(viewer.paths.root), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = None
        deadline = time.time() + 120
        while time.time() < deadline and url is None:
            line = process.stdout.readline()
            if not line and process.poll() is not None:
                break
            if line.startswith("arthrosplat viewer: "):
                url = line.split()[2]
        assert url is not None and url.startswith(f"http://127.0.0.1:{port}/?token="), url
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read(2000).lower()
    finally:
        process.terminate()
        process.wait(timeout=30)


@pytest.mark.slow
def test_real_click_in_the_browser_places_a_landmark(viewer):
    """A mouse click sent to the headless Chromium (DevTools protocol) reaches the app as a ray,
    is intersected with the model and stored as a landmark on the visible surface."""
    import time

    from arthrosplat.ar.session import ArRun

    viewer.free_view.value = True
    viewer.tool.value = "landmark"
    viewer.name_input.value = "clicked"
    browser = Browser(viewer.url)
    try:
        deadline = time.time() + 90
        while not viewer.server.get_clients() and time.time() < deadline:
            time.sleep(0.5)
        assert viewer.server.get_clients(), "the page never connected to the viewer"
        placed = None
        while placed is None and time.time() < deadline:
            time.sleep(2.0)  # let the scene stream in (and the panel dock) before (re)trying
            # The middle of the canvas, left of the docked GUI panel, shows the model (the free view looks at it).
            x, y, width, height = browser.canvas()
            browser.click(x + 0.5 * width, y + 0.5 * height)
            for _ in range(10):
                placed = next((m for m in ArRun(viewer.paths).landmarks() if m["name"] == "clicked"), None)
                if placed:
                    break
                time.sleep(0.5)
    finally:
        browser.close()
        viewer.free_view.value = False
    assert placed is not None, f"the click never reached the tool; status: {viewer.status.content}"
    depth = placed["point"][2]
    assert min(abs(depth - 4.5), abs(depth - 6.0)) < 0.01, "the landmark is not on the visible surface"


def test_add_and_remove_clicks_refine_the_label(viewer):
    """The viewer's add / remove click tools put hard seeds on the clicked Gaussians and re-solve the label."""
    from arthrosplat.viewer.view import View

    T = viewer.poses[0]
    view = View(T, CAMERA.K, CAMERA.width, CAMERA.height)
    before = set(viewer.annotate_view(view, box=(28, 12, 80, 52), name="edits")["gaussians"])
    viewer.name_input.value = "edits"
    viewer.tool.value = "remove from label (click)"
    record = viewer.handle_click(*click_ray(T, 54.5, 32.5), view)
    assert record["hard_bg"] and not set(record["hard_bg"]) & set(record["gaussians"])
    assert set(record["gaussians"]) < before
    viewer.tool.value = "add to label (click)"
    record = viewer.handle_click(*click_ray(T, 54.5, 32.5), view)
    assert record["hard_fg"] and not record["hard_bg"] and set(record["hard_fg"]) <= set(record["gaussians"])


def test_record_list_exports_csv_json_screenshot_and_video(viewer):
    """The export buttons: the record list as CSV and JSON, the composed frame as PNG, one overlay video."""
    import csv

    from arthrosplat.io import read_image
    from arthrosplat.viewer.overlay import measurement_text

    viewer.tool.value = "measure"
    viewer.handle_frame_click(np.array([10.5, 70.5]))
    record = viewer.handle_frame_click(np.array([85.5, 70.5]))
    csv_path, json_path = viewer.export_records()
    rows = list(csv.DictReader(csv_path.open()))
    stored = json.loads(json_path.read_text())
    assert len(rows) == len(stored) == len(viewer.listed)
    assert rows[len(viewer.session.measurements()) - 1]["text"] == measurement_text(record)
    assert {row["kind"] for row in rows} >= {"measurement"} and stored[0]["kind"] == "measurement"
    (png,) = viewer.screenshot()
    np.testing.assert_array_equal(read_image(png), viewer.current_image)
    viewer.save()
    assert (viewer.export_dir / "overlay.mp4").stat().st_size > 1000


def test_play_steps_through_the_frames_and_pause_stops(viewer):
    import time

    viewer.show_frame(int(viewer.indices[0]))
    viewer.play()
    try:
        deadline = time.time() + 30
        while viewer.current_frame == int(viewer.indices[0]) and time.time() < deadline:
            time.sleep(0.05)
        assert viewer.current_frame != int(viewer.indices[0]) and viewer.play_button.label == "pause"
    finally:
        viewer.pause()
    stopped = viewer.current_frame
    time.sleep(3.0 / viewer.fps)
    assert viewer.current_frame == stopped and viewer.play_button.label == "play"


def test_labels_of_measurements_at_one_place_are_apart_in_3d(viewer):
    """Issue 30: two measurements at the same place printed their labels on top of each other."""
    anchor = np.array([0.2, -0.1, 4.5])
    first, second = viewer._spread_label_positions([anchor, anchor.copy()])
    assert np.linalg.norm(first - second) > 0.02
    to_camera = np.linalg.inv(viewer.session.pose(viewer.current_frame))
    depth = (to_camera @ np.append(anchor, 1))[2]
    for position in (first, second):  # each stays at its anchor's depth
        assert (to_camera @ np.append(position, 1))[2] == pytest.approx(depth)


def test_free_view_toggle_shows_the_model_and_the_scope_frustum(viewer):
    # The scope's view opens first, with no splats at all (viser draws hidden ones as a grey veil).
    assert viewer.splats is None and not viewer.current_frustum.visible
    viewer.free_view.value = True
    try:
        assert viewer.splats is not None and viewer.current_frustum.visible
        assert all(node.visible for node in viewer.free_view_nodes)
    finally:
        viewer.free_view.value = False
    assert viewer.splats is None and not viewer.current_frustum.visible


def test_frame_click_outside_the_frame_says_so(viewer):
    from arthrosplat.errors import ArthrosplatError

    viewer.tool.value = "landmark"
    with pytest.raises(ArthrosplatError, match="outside the image"):
        viewer.handle_frame_click(np.array([-3.0, 10.0]))


def test_the_composed_frame_is_a_function_of_the_session(viewer):
    """``viewer.compose.compose_frame`` needs no viewer: the app's frame is it, with the pending first
    point of a measurement marked only on the current frame."""
    from arthrosplat.viewer.compose import compose_frame

    frame = int(viewer.indices[0])
    viewer.show_frame(frame)
    viewer.pending_pixels = []
    plain = compose_frame(viewer.session, frame)
    np.testing.assert_array_equal(viewer.compose_frame(frame), plain)
    marked = compose_frame(viewer.session, frame, pending=[np.array([40.5, 30.5])])
    changed = np.argwhere((marked != plain).any(axis=2))
    assert len(changed) and np.abs(changed - [30, 40]).max() < 12  # a marker at (u, v) = (40.5, 30.5), nothing else
