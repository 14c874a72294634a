"""``arthrosplat track`` (issue 28): the pieces (frame sources and their real-time dropping, the
camera check, the output folder's safety, the label warp) quickly; end to end on a tiny phantom
(labels land on a second recording, a blackout is survived, ``device:`` through a fake OpenCV
capture, the refusals, the viewer's live mode) under ``slow``."""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.cli import main as cli_main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_image, write_image


class FakeCapture:
    """Stands in for ``cv2.VideoCapture``: ``frames`` (RGB) delivered as BGR at ``fps`` in real time."""

    def __init__(self, frames: list[np.ndarray], fps: float = 25.0) -> None:
        self.frames = frames
        self.fps = fps
        self.position = 0
        self.released = False
        self.start: float | None = None

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def read(self):
        if self.start is None:
            self.start = time.perf_counter()
        if self.position >= len(self.frames):
            return False, None
        delay = self.start + self.position / self.fps - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        image = cv2.cvtColor(self.frames[self.position], cv2.COLOR_RGB2BGR)
        self.position += 1
        return True, image

    def get(self, prop: int) -> float:
        return self.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def release(self) -> None:
        self.released = True


def _fake_device(monkeypatch, frames: list[np.ndarray], fps: float = 25.0) -> list[FakeCapture]:
    opened: list[FakeCapture] = []

    def factory(index: int) -> FakeCapture:
        assert index == 0
        opened.append(FakeCapture(frames, fps))
        return opened[-1]

    monkeypatch.setattr(cv2, "VideoCapture", factory)
    return opened


# --- quick: the pieces ---------------------------------------------------------------------------


def test_device_names():
    from arthrosplat.track.source import device_index

    assert device_index("device:0") == 0
    assert device_index("device:12") == 12
    assert device_index("clip.mp4") is None
    with pytest.raises(ArthrosplatError, match="device:N"):
        device_index("device:cam")


def test_a_device_drops_frames_rather_than_falling_behind(monkeypatch):
    """A consumer three times slower than the device gets the newest frames, in order, and the
    ones it had no time for are counted as dropped — never queued."""
    from arthrosplat.track.source import open_feed

    frames = [np.full((16, 24, 3), i, np.uint8) for i in range(30)]
    opened = _fake_device(monkeypatch, frames, fps=100.0)
    feed = open_feed("device:0", realtime=False)
    assert feed.live and (feed.width, feed.height, feed.fps) == (24, 16, 100.0)
    got = []
    for frame in feed.frames:
        got.append(frame.index)
        assert frame.image[0, 0, 0] == frame.index  # RGB of the right frame
        time.sleep(0.03)
    feed.close()
    assert got == sorted(got) and len(set(got)) == len(got)
    assert len(got) < 20 and feed.dropped >= 10
    assert len(got) + feed.dropped == 30
    assert opened[0].released


def test_a_file_without_realtime_gives_every_frame_and_with_it_drops(tmp_path):
    from arthrosplat.track.source import open_feed

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(12):
        write_image(folder / f"{i:03d}.png", np.full((8, 8, 3), i * 10, np.uint8))
    feed = open_feed(str(folder), realtime=False, default_fps=200.0)
    assert [f.index for f in feed.frames] == list(range(12)) and not feed.live
    feed = open_feed(str(folder), realtime=True, default_fps=200.0)
    got = []
    for frame in feed.frames:
        got.append(frame.index)
        time.sleep(0.02)
    feed.close()
    assert feed.live and got == sorted(got) and len(got) < 12 and feed.dropped > 0


def test_a_missing_device_is_refused(monkeypatch):
    from arthrosplat.track.source import open_feed

    class Closed(FakeCapture):
        def isOpened(self) -> bool:  # noqa: N802
            return False

    monkeypatch.setattr(cv2, "VideoCapture", lambda index: Closed([]))
    with pytest.raises(ArthrosplatError, match="cannot open capture device 3"):
        open_feed("device:3", realtime=True)


def test_camera_check():
    from arthrosplat.track.model import check_camera

    working = Camera(192, 160, 200.0, 200.0, 96.0, 80.0)
    check_camera(Camera(384, 320, 400.0, 400.0, 192.0, 160.0), working)  # the same scope, twice the size
    with pytest.raises(ArthrosplatError, match="camera mismatch"):
        check_camera(Camera(192, 160, 260.0, 260.0, 96.0, 80.0), working)
    with pytest.raises(ArthrosplatError, match="aspect"):
        check_camera(Camera(192, 108, 200.0, 200.0, 96.0, 54.0), working)


def test_labels_are_chosen_by_name(tmp_path):
    from arthrosplat.run import RunPaths
    from arthrosplat.track.model import select_labels

    paths = RunPaths(tmp_path)
    saved = [{"name": "acl"}, {"name": "pcl"}]
    assert select_labels(saved, None, paths) == saved
    assert select_labels(saved, ["pcl"], paths) == [saved[1]]
    with pytest.raises(ArthrosplatError, match="no label 'mcl'"):
        select_labels(saved, ["mcl"], paths)
    with pytest.raises(ArthrosplatError, match="has no labels"):
        select_labels([], None, paths)


def test_out_folder_is_never_in_run_nor_a_users_folder(tmp_path):
    from arthrosplat.track.outputs import prepare_out_dir

    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ArthrosplatError, match="inside RUN"):
        prepare_out_dir(run / "tracked", run, "clip.mp4")
    with pytest.raises(ArthrosplatError, match="inside RUN"):
        prepare_out_dir(run, run, "clip.mp4")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ArthrosplatError, match="not empty"):
        prepare_out_dir(mine, run, "clip.mp4")
    earlier = tmp_path / "earlier"
    (earlier / "annotations" / "acl").mkdir(parents=True)
    (earlier / "track.json").write_text("{}")
    (earlier / "notes.txt").write_text("keep")
    prepare_out_dir(earlier, run, "clip.mp4")
    assert not (earlier / "track.json").exists() and not (earlier / "annotations").exists()
    assert (earlier / "notes.txt").read_text() == "keep"


def _scene_model(tmp_path):
    """A TrackModel-like object for the renderer: the ligament scene (a patch in front of a floor,
    labelled), its camera, and poses around it."""
    from types import SimpleNamespace

    from arthrosplat.track.model import TrackLabel

    from helpers.ar_runs import AR_CAMERA, ligament_scene, scene_poses

    model, patch = ligament_scene()
    poses = scene_poses()
    member = patch.astype(np.float32)
    fov = np.ones((AR_CAMERA.height, AR_CAMERA.width), bool)
    track_model = SimpleNamespace(
        camera=AR_CAMERA, fov=fov, gaussians=model, labels=[TrackLabel("near", (255, 0, 0), member)], landmarks=[]
    )
    return track_model, poses


def test_warped_render_matches_a_render_at_the_new_pose(tmp_path):
    """The async label render: an older render warped by its depth to the frame's pose agrees with a
    render made at that pose (IoU of the masks), and the warp to the same pose changes nothing."""
    from arthrosplat.track.render import LowResRenderer

    model, poses = _scene_model(tmp_path)
    renderer = LowResRenderer(model, scale=0.5)
    T_a = poses[1]
    step = poses[2][:3, 3] - poses[1][:3, 3]
    T_b = T_a.copy()
    T_b[:3, 3] += 0.25 * step  # 0.17 units sideways at depth ~6 (the patch moves by ~2 px)
    a = renderer.render(T_a)
    direct = renderer.label_masks(renderer.render(T_b))[0]
    warped = renderer.label_masks(a, T_a, T_b)[0]
    stale = renderer.label_masks(a)[0]
    iou = lambda x, y: (x & y).sum() / max((x | y).sum(), 1)  # noqa: E731
    assert direct.any()
    assert iou(warped, direct) > 0.97
    assert iou(stale, direct) < 0.9  # the move matters, and the warp takes it out
    assert np.array_equal(renderer.label_masks(a, T_a, T_a)[0], stale)


# --- end to end on a tiny phantom ------------------------------------------------------------------

TINY = ("--long-side", "0", "--estimator", "stereo", "--iterations", "60", "--init-points", "500",
        "--max-gaussians", "3000", "--checkpoint-every", "30")
ACL = 7


def _cli(*argv) -> int:
    return cli_main(["-q", *map(str, argv)])


def _digest(folder: Path) -> dict[str, str]:
    files = (p for p in sorted(folder.rglob("*")) if p.is_file())
    return {str(p.relative_to(folder)): hashlib.md5(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def tracked_world(tmp_path_factory):
    """RUN from a 32-frame 192x160 phantom (``common``, seed 0) with label ``acl`` (from the GT mask of
    frame 12) and a landmark; a second 24-frame recording (``pivot``, seed 3, probe and speculars);
    a copy of RUN before it had labels."""
    from arthrosplat.phantom import PhantomConfig, generate

    root = tmp_path_factory.mktemp("track")
    first, second = root / "first", root / "second"
    generate(first, PhantomConfig(frames=32, width=192, height=160))
    generate(second, PhantomConfig(frames=24, width=192, height=160, motion="pivot", seed=3, instruments=True,
                                   speculars=True))
    run = root / "run"
    assert _cli("reconstruct", first / "video.mp4", "--out", run, *TINY) == 0
    shutil.copytree(run, root / "unlabelled", symlinks=True)
    mask = read_image(first / "gt" / "labels" / "000012.png", unchanged=True) == ACL
    write_image(root / "acl.png", mask.astype(np.uint8) * 255)
    assert _cli("annotate", run, "--frame", 12, "--mask", root / "acl.png", "--name", "acl", "--no-video",
                "--no-refine-edges") == 0
    rows, cols = np.nonzero(mask)
    assert _cli("landmark", run, "--frame", 12, "--at", f"{cols.mean() + 0.5},{rows.mean() + 0.5}",
                "--name", "acl_centre") == 0
    return {"root": root, "run": run, "first": first, "second": second, "unlabelled": root / "unlabelled"}


def _ious(out: Path, phantom: Path, frames) -> list[float]:
    result = []
    for frame in frames:
        gt = read_image(phantom / "gt" / "labels" / f"{frame:06d}.png", unchanged=True) == ACL
        pred = read_image(out / "annotations" / "acl" / f"{frame:06d}.png", grayscale=True) > 127
        assert pred.shape == gt.shape
        result.append((pred & gt).sum() / max((pred | gt).sum(), 1))
    return result


@pytest.mark.slow
def test_labels_land_on_a_second_recording(tracked_world, tmp_path, capsys):
    w = tracked_world
    before = _digest(w["run"])
    out = tmp_path / "tracked"
    capsys.readouterr()
    assert _cli("track", w["run"], w["second"] / "video.mp4", "--out", out) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "track.json").read_text())
    for key in ("frames", "tracked", "lost", "fps", "latency_ms_p95"):
        assert key in summary and summary[key] == printed[key]
    rows = summary["per_frame"]
    assert summary["frames"] == len(rows) == 24
    assert {r["status"] for r in rows} <= {"tracked", "relocalised", "lost"}
    assert all(r["latency_ms"] > 0 for r in rows)
    assert summary["tracked"] == sum(r["status"] != "lost" for r in rows) >= 18
    located = [r["frame"] for r in rows if r["status"] != "lost"]
    assert float(np.mean(_ious(out, w["second"], located))) > 0.6  # the ACL where the new recording shows it
    lost = [r["frame"] for r in rows if r["status"] == "lost"]
    assert all(not read_image(out / "annotations" / "acl" / f"{f:06d}.png", grayscale=True).any() for f in lost)
    stamps = [line.split()[0] for line in (out / "trajectory.tum").read_text().splitlines() if not line.startswith("#")]
    assert len(stamps) == len(located)
    marks = json.loads((out / "landmarks.json").read_text())
    assert marks["frames"] == [r["frame"] for r in rows]
    track = marks["landmarks"]["acl_centre"]
    assert len(track) == 24 and sum(p is not None for p in track) >= 12
    assert all(track[i] is None for i, r in enumerate(rows) if r["status"] == "lost")
    from arthrosplat.video import probe_video

    width, height, _, count = probe_video(out / "overlay.mp4")
    assert (width, height, count) == (192, 160, 24)
    assert _digest(w["run"]) == before  # RUN is only read


@pytest.mark.slow
def test_a_blackout_is_lost_then_relocalised(tracked_world, tmp_path):
    """Frames 10-14 black (0.2 s of the 25 fps recording): lost, and localised again within 5 frames."""
    w = tracked_world
    folder = tmp_path / "dark"
    folder.mkdir()
    for path in sorted((w["second"] / "frames").glob("*.png")):
        image = read_image(path)
        if 10 <= int(path.stem) < 15:
            image[:] = 0
        write_image(folder / path.name, image)
    out = tmp_path / "tracked"
    assert _cli("track", w["run"], folder, "--out", out) == 0
    status = {r["frame"]: r["status"] for r in json.loads((out / "track.json").read_text())["per_frame"]}
    assert all(status[f] == "lost" for f in range(10, 15))
    assert status[9] != "lost"
    assert any(status[f] != "lost" for f in range(15, 20))


@pytest.mark.slow
def test_a_capture_device_is_tracked_live(tracked_world, tmp_path, monkeypatch):
    """``device:0`` through a fake OpenCV capture at 25 fps: frames are processed at the device's rate
    (dropped, not queued, when the tracker is slower), labelled, and the capture released."""
    w = tracked_world
    frames = [read_image(p) for p in sorted((w["second"] / "frames").glob("*.png"))]
    opened = _fake_device(monkeypatch, frames, fps=25.0)
    out = tmp_path / "live"
    assert _cli("track", w["run"], "device:0", "--out", out) == 0
    summary = json.loads((out / "track.json").read_text())
    assert summary["live"] and summary["device"]
    assert summary["frames"] + summary["dropped"] == 24 and summary["frames"] >= 3
    assert summary["tracked"] >= summary["frames"] // 2
    frames_done = [r["frame"] for r in summary["per_frame"]]
    assert frames_done == sorted(frames_done)
    assert all((out / "annotations" / "acl" / f"{f:06d}.png").is_file() for f in frames_done)
    assert opened[0].released


@pytest.mark.slow
def test_bad_input_is_refused_in_one_line(tracked_world, tmp_path, capsys):
    w = tracked_world
    video = w["second"] / "video.mp4"
    capsys.readouterr()
    incomplete = tmp_path / "incomplete"
    assert _cli("ingest", video, "--out", incomplete, "--long-side", "0") == 0
    capsys.readouterr()
    cases = [
        ((incomplete, video, "--out", tmp_path / "a"), "incomplete"),
        ((w["unlabelled"], video, "--out", tmp_path / "b"), "has no labels"),
        ((w["run"], video, "--out", tmp_path / "c", "--labels", "mcl"), "no label 'mcl'"),
        ((w["run"], video, "--out", w["run"] / "inside"), "inside RUN"),
    ]
    other = Camera(192, 160, 300.0, 300.0, 96.0, 80.0)
    other.save(tmp_path / "other.json")
    cases.append(((w["run"], video, "--out", tmp_path / "d", "--camera", tmp_path / "other.json"), "camera mismatch"))
    for argv, message in cases:
        assert _cli("track", *argv) == 2, message
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (w["run"] / "inside").exists()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_viewer_live_mode_processes_frames_and_serves_the_status(tracked_world):
    pytest.importorskip("viser", reason="the viewer needs the optional package viser")
    import urllib.error
    import urllib.request

    from arthrosplat.run import RunPaths
    from arthrosplat.viewer.live import LiveViewer

    w = tracked_world
    app = LiveViewer(RunPaths(w["run"]), str(w["second"] / "video.mp4"), port=_free_port())
    try:
        deadline = time.time() + 40
        while app.status()["running"] and time.time() < deadline:
            time.sleep(0.2)
        status = app.status()
        assert not status["running"] and "error" not in status
        assert status["frames"] >= 3 and status["frames"] + status["dropped"] == 24
        assert status["tracked"] >= status["frames"] // 2 and status["fps"] > 0
        assert "tracked" in app.status_text.content or "relocalised" in app.status_text.content
        assert app.current is not None and app.current.shape == (160, 192, 3)
        with urllib.request.urlopen(app.url, timeout=10) as page:  # the page, with the token
            assert page.status == 200
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(app.url.split("?")[0], timeout=10)  # without it: 403
    finally:
        app.stop()
    assert not any(t.name == "live-viewer" and t.is_alive() for t in threading.enumerate())


def test_view_takes_a_live_source():
    from arthrosplat.cli import build_parser

    args = build_parser().parse_args(["view", "RUN", "--source", "device:0", "--camera", "cam.json"])
    assert (args.source, args.camera) == ("device:0", "cam.json")
    assert build_parser().parse_args(["view", "RUN"]).source is None
    args = build_parser().parse_args(["track", "RUN", "clip.mp4", "--out", "DIR", "--realtime", "--labels", "acl,pcl"])
    assert (args.run, args.video, args.out, args.realtime, args.labels) == ("RUN", "clip.mp4", "DIR", True, "acl,pcl")


@pytest.mark.slow
def test_the_render_process_renders_what_the_renderer_does(tmp_path):
    """``worker.RenderWorker`` (a child process reading splat.ply, poses on its stdin, the result in
    shared memory) gives the same render as ``LowResRenderer.render`` in process, newest pose first."""
    from arthrosplat.track.render import LowResRenderer
    from arthrosplat.track.worker import RenderWorker

    from helpers.ar_runs import save_model_ply

    model, poses = _scene_model(tmp_path)
    save_model_ply(model.gaussians, tmp_path / "splat.ply")
    renderer = LowResRenderer(model, scale=0.5)
    worker = RenderWorker(renderer, str(tmp_path / "splat.ply"))
    try:
        for T in poses[:2]:
            T_done, got = worker.render_now(T)
            assert np.array_equal(T_done, T)
            want = renderer.render(T)
            for a, b in zip(got, want):
                np.testing.assert_allclose(a, b, atol=1e-5)
        worker.request(poses[2])
        worker.request(poses[3])  # supersedes the request before it, unless that one started already
        T_done, _ = worker.render_now(poses[3])
        assert np.array_equal(T_done, poses[3]) and worker.renders <= 5
    finally:
        worker.close()
    assert worker.process.returncode == 0


def _far_or_near_model(depth: float):
    """A two-keyframe map (keyframes 1 unit apart) of points at ``depth`` units, seen by keyframe 0
    exactly as the test frame sees them: the same image and pixels whatever ``depth`` is."""
    from arthrosplat.slam.relocalise import describe, grid_points
    from arthrosplat.slam.tracking import normalise_illumination, to_gray
    from arthrosplat.track.model import TrackModel

    w, h = 192, 160
    cam = Camera(width=w, height=h, fx=150.0, fy=150.0, cx=w / 2, cy=h / 2)
    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.5)
    texture = cv2.normalize(texture, None, 20, 235, cv2.NORM_MINMAX).astype(np.uint8)
    image = np.repeat(texture[..., None], 3, axis=2)
    fov = np.ones((h, w), dtype=bool)
    gray = normalise_illumination(to_gray(image), fov)
    uv = grid_points(fov, 6)
    rays = np.column_stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))])
    points = rays * (depth * rng.uniform(0.9, 1.1, len(uv)))[:, None]  # keyframe 0 is the world frame
    kf_T = np.stack([np.eye(4), np.eye(4)])
    kf_T[1, 0, 3] = 1.0
    ids = np.arange(len(uv), dtype=np.int64)
    model = TrackModel(
        paths=None,  # type: ignore[arg-type]
        camera=cam,
        fov=fov,
        points=points,
        kf_indices=np.array([0, 1]),
        kf_T_world_cam=kf_T,
        kf_gray=np.stack([gray, gray]),
        kf_obs=[(ids, uv), (ids[:0], uv[:0])],
        database=describe(gray, uv, 8.0),
        database_points=ids,
        gaussians=None,
        labels=[],
        landmarks=[],
        measurements=[],
        unit="arbitrary",
        native=cam,
        undistorted=False,
    )
    return model, image


def test_a_pose_the_map_cannot_pin_down_is_lost_not_guessed():
    """Issue 28: the same frame, the same matches — against a map whose points lie 4 keyframe
    spacings away the pose is found; against one whose points lie 5000 spacings away (the position
    is then free along the lateral-shift / rotation ambiguity, although every match fits to a
    pixel) the frame is ``lost``. The old tracker called both ``relocalised``."""
    from arthrosplat.track.localise import LOST, RELOCALISED, Localiser

    near, image = _far_or_near_model(4.0)
    result = Localiser(near).process(image)
    assert result.status == RELOCALISED
    assert result.T_world_cam is not None and np.abs(result.T_world_cam[:3, 3]).max() < 1e-2
    assert result.position_sigma < 0.05

    far, image = _far_or_near_model(5000.0)
    result = Localiser(far).process(image)
    assert result.status == LOST and result.T_world_cam is None
    assert result.position_sigma > 1.0


def test_position_sigma_grows_with_depth_and_noise():
    from arthrosplat.track.confidence import position_sigma

    rng = np.random.default_rng(3)
    K = np.array([[150.0, 0, 96], [0, 150.0, 80], [0, 0, 1]])
    rays = np.column_stack([rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)])
    sig = []
    for depth in (2.0, 20.0, 200.0):
        X = rays * depth * rng.uniform(0.9, 1.1, 200)[:, None]
        uv = X[:, :2] / X[:, 2:] * 150.0 + [96, 80]
        sig.append(position_sigma(K, np.eye(4), X, uv))
        noisy = position_sigma(K, np.eye(4), X, uv + rng.normal(0, 3.0, uv.shape))
        assert noisy > 3 * sig[-1]  # σ follows the residuals (3 px against the 0.5 px floor)
    assert sig[0] < sig[1] < sig[2]
    assert position_sigma(K, np.eye(4), X[:3], uv[:3]) == float("inf")
