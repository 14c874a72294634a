"""The tracking loop: ``Tracker`` (one frame in → pose, label masks, landmarks, overlay out), used
by ``arthrosplat track`` (:func:`track`, which writes ``DIR``) and by the viewer's live mode.

Per frame: the input frame is rectified to RUN's working camera (ingest's ``Rectifier``), localised
(:mod:`.localise`), the model rendered once at low resolution at the pose (:mod:`.render`: label
coverage, depth), every ``refine_every``-th localised frame refined by render-and-compare, and the
masks and landmark pixels mapped back to the input's resolution (``ar.pixels.InputMapping``).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths
from arthrosplat.track.localise import LOST, Localiser, LocaliseSettings
from arthrosplat.track.model import TrackModel, check_camera, load_track_model

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackSettings:
    """``render_scale``: the per-frame render's size relative to RUN's working size;
    ``refine_every``: render-and-compare on every n-th localised frame (0: never), at a grid of
    ``refine_grid_px`` render pixels;
    ``render_async``: render in a process of its own and warp its newest render to each frame
    (``worker.RenderWorker``), else render every frame at its pose before answering;
    ``localise``: :class:`LocaliseSettings`."""

    render_scale: float = 0.5
    refine_every: int = 1
    refine_grid_px: int = 12
    render_async: bool = True
    localise: LocaliseSettings = LocaliseSettings()


class FrameOutput(NamedTuple):
    """One frame's answer at the input's resolution: ``status``, ``T_world_cam`` (``None`` when
    lost), ``masks [L, H, W]`` bool, landmark pixels ``[M, 2]`` and ``visible [M]``, the number of
    pose inliers and of render-and-compare matches (0 when not refined) and the localiser's
    ``position_sigma`` (1-σ of the camera centre, RUN units; ``nan`` when not computed)."""

    status: str
    T_world_cam: np.ndarray | None
    masks: np.ndarray
    landmarks_uv: np.ndarray
    landmarks_visible: np.ndarray
    inliers: int
    refined: int
    position_sigma: float = float("nan")


class Tracker:
    """Localises frames of a recording from ``camera`` against ``model`` and renders its labels."""

    def __init__(self, model: TrackModel, camera: Camera, settings: TrackSettings = TrackSettings()) -> None:
        from arthrosplat.ar.pixels import InputMapping
        from arthrosplat.ingest.rectify import Rectifier
        from arthrosplat.track.render import LowResRenderer
        from arthrosplat.track.worker import RenderWorker

        check_camera(camera, model.camera)
        work = model.camera
        undistort = model.undistorted or camera.has_distortion
        self.rectifier = Rectifier.build(camera, max(work.width, work.height), undistort)
        if (self.rectifier.working.width, self.rectifier.working.height) != (work.width, work.height):
            raise ArthrosplatError(
                f"camera mismatch: the recording's frames become {self.rectifier.working.width}x"
                f"{self.rectifier.working.height} at RUN's working size, RUN's are {work.width}x{work.height}"
            )
        self.mapping = InputMapping(camera, work, undistort)
        self.identity = (camera.width, camera.height) == (work.width, work.height) and not undistort
        self.model = model
        self.camera = camera
        self.settings = settings
        self.localiser = Localiser(model, settings.localise)
        self.renderer = LowResRenderer(model, settings.render_scale, grid_px=settings.refine_grid_px)
        self.worker = RenderWorker(self.renderer, str(model.paths.splat_ply)) if settings.render_async else None
        self.localised = 0

    def close(self) -> None:
        """Stop the render thread."""
        if self.worker is not None:
            self.worker.close()

    def _render(self, T: np.ndarray):
        """``(T_render, render)`` for a frame at ``T``: this pose's own render, or (asynchronously) the
        newest one when it is near enough to warp, asking for ``T`` next."""
        if self.worker is None:
            return T, self.renderer.render(T)
        got = self.worker.newest()
        if got is None or self._far(got[0], T):
            return self.worker.render_now(T)
        self.worker.request(T)
        return got

    def _far(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """Too far apart to warp one view into the other (a relocalisation's jump)."""
        step = np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) / self.localiser.step_scale
        cos = np.clip((np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        return bool(step > 1.0 or np.degrees(np.arccos(cos)) > 8.0)

    def step(self, image: np.ndarray) -> FrameOutput:
        """Process one input frame ``image [H, W, 3]`` uint8 RGB (the recording's own size)."""
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise ArthrosplatError(
                f"camera mismatch: a frame is {image.shape[1]}x{image.shape[0]}, the camera is "
                f"{self.camera.width}x{self.camera.height} (give the recording's camera with --camera)"
            )
        working = self.rectifier.apply(image)
        result = self.localiser.process(working)
        n_labels, n_marks = len(self.model.labels), len(self.model.landmarks)
        if result.T_world_cam is None:
            masks = np.zeros((n_labels, self.camera.height, self.camera.width), dtype=bool)
            nothing = np.full((n_marks, 2), np.nan)
            return FrameOutput(LOST, None, masks, nothing, np.zeros(n_marks, bool), 0, 0, result.position_sigma)
        T = result.T_world_cam
        T_render, rendered = self._render(T)
        refined = 0
        self.localised += 1
        every = self.settings.refine_every
        if every > 0 and self.localised % every == 0:
            T_refined, refined = self.renderer.refine(rendered, result.gray, T, T_render)
            if refined:
                T = T_refined
                self.localiser.correct(T)
        masks = self.renderer.label_masks(rendered, T_render, T)
        uv, visible = self.renderer.landmarks(rendered, T, T_render)
        if not self.identity:
            masks = np.stack([self.mapping.mask_to_input(m) for m in masks]) if n_labels else masks
            uv = self.mapping.to_input(uv) if n_marks else uv
        if not n_labels:
            masks = np.zeros((0, self.camera.height, self.camera.width), dtype=bool)
        return FrameOutput(result.status, T, masks, uv, visible, result.inliers, refined, result.position_sigma)

    def overlay(self, image: np.ndarray, out: FrameOutput, fps: float | None = None) -> np.ndarray:
        """``image`` with the labels, landmarks, RUN's measurements and the status drawn (input pixels).

        The look of ``ar.annotate.overlay`` (tinted masks with their outline, dots with names, lines
        with their length), drawn with OpenCV alone: it runs on every frame of a live feed.
        """
        import cv2

        drawn = np.ascontiguousarray(image, dtype=np.uint8).copy()
        for mask, label in zip(out.masks, self.model.labels):
            if not mask.any():
                continue
            tint = np.asarray(label.color, dtype=np.float32)
            drawn[mask] = (0.55 * drawn[mask] + 0.45 * tint).astype(np.uint8)
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(drawn, contours, -1, tuple(int(c) for c in label.color), 1, cv2.LINE_AA)
        font = cv2.FONT_HERSHEY_SIMPLEX
        for j, mark in enumerate(self.model.landmarks):
            if not out.landmarks_visible[j]:
                continue
            centre = (int(round(out.landmarks_uv[j, 0] - 0.5)), int(round(out.landmarks_uv[j, 1] - 0.5)))
            colour = tuple(int(c) for c in mark.get("color", (255, 255, 0)))
            cv2.circle(drawn, centre, 3, colour, -1, cv2.LINE_AA)
            cv2.putText(drawn, str(mark["name"]), (centre[0] + 5, centre[1] - 4), font, 0.35, colour, 1, cv2.LINE_AA)
        if out.T_world_cam is not None:
            for a, b, colour, text in self._measurement_lines(out.T_world_cam):
                p, q = (
                    (int(round(a[0] - 0.5)), int(round(a[1] - 0.5))),
                    (int(round(b[0] - 0.5)), int(round(b[1] - 0.5))),
                )
                cv2.line(drawn, p, q, colour, 1, cv2.LINE_AA)
                mid = ((p[0] + q[0]) // 2 + 4, (p[1] + q[1]) // 2 - 4)
                cv2.putText(drawn, text, mid, font, 0.35, colour, 1, cv2.LINE_AA)
        text = out.status if fps is None else f"{out.status}  {fps:.1f} fps"
        colour = (255, 80, 80) if out.status == LOST else (120, 255, 120)
        cv2.putText(drawn, text, (6, 16), font, 0.45, colour, 1, cv2.LINE_AA)
        return drawn

    def _measurement_lines(
        self, T_world_cam: np.ndarray
    ) -> list[tuple[tuple[float, float], tuple[float, float], Any, str]]:
        from arthrosplat.geometry import invert_pose, project_points
        from arthrosplat.viewer.overlay import format_length

        lines = []
        K = self.model.camera.K
        for record in self.model.measurements:
            if record.get("p1") is None or record.get("p2") is None or record.get("euclidean") is None:
                continue
            ends = np.array([record["p1"], record["p2"]], dtype=np.float64)
            uv, z = project_points(K, invert_pose(T_world_cam), ends)
            if not (z > 0).all():
                continue
            if not self.identity:
                uv = self.mapping.to_input(uv)
            text = format_length(record["euclidean"], record.get("euclidean_sigma"), record.get("unit", "mm"))
            lines.append(
                ((float(uv[0, 0]), float(uv[0, 1])), (float(uv[1, 0]), float(uv[1, 1])), (255, 255, 255), text)
            )
        return lines


def _finite_or_none(value: float) -> float | None:
    """A JSON-safe number: ``None`` for ``nan``/``inf``."""
    return round(float(value), 6) if np.isfinite(value) else None


def resolve_camera(model: TrackModel, camera_path: str | None) -> Camera:
    """``--camera`` (any format ``Camera.load`` reads), default RUN's own input camera."""
    if camera_path is None:
        return model.native
    return Camera.load(camera_path)


def track(
    run: str | Path,
    video: str,
    out: str | Path,
    *,
    camera: str | None = None,
    realtime: bool = False,
    labels: list[str] | None = None,
    settings: TrackSettings = TrackSettings(),
    write_video: bool = True,
) -> dict[str, Any]:
    """``arthrosplat track``: localise every frame of ``video`` in RUN and write ``out`` (see
    :mod:`.outputs`). Returns ``track.json``'s totals."""
    from arthrosplat.ingest import read_frames_index
    from arthrosplat.progress import progress_bar
    from arthrosplat.track.outputs import TrackOutputs, prepare_out_dir
    from arthrosplat.track.source import device_index, open_feed

    t_start = time.perf_counter()
    paths = RunPaths(Path(run))
    out = Path(out)
    model = load_track_model(paths, labels, descriptor_size_px=settings.localise.descriptor_size_px)
    cam = resolve_camera(model, camera)
    run_fps = float(read_frames_index(paths).get("fps", 25.0))
    tracker = Tracker(model, cam, settings)  # before the source opens: a live one is read from then on
    try:
        feed = open_feed(video, realtime=realtime, default_fps=run_fps)
    except BaseException:
        tracker.close()
        raise
    if (feed.width, feed.height) != (cam.width, cam.height):
        feed.close()
        tracker.close()
        raise ArthrosplatError(
            f"camera mismatch: {video} is {feed.width}x{feed.height}, the camera is {cam.width}x{cam.height} "
            "(give the recording's camera with --camera)"
        )
    try:
        prepare_out_dir(out, paths.root, video)
        outputs = TrackOutputs(
            out, [lb.name for lb in model.labels], [m["name"] for m in model.landmarks], feed.fps, write_video
        )
    except BaseException:
        feed.close()
        tracker.close()
        raise
    started: float | None = None
    cpu_start = 0.0
    try:
        bar = progress_bar(feed.frames, desc="track", unit="frame", total=None if feed.live else None)
        for frame in bar:
            t0, c0 = time.perf_counter(), time.thread_time()
            if started is None:
                started, cpu_start = t0, time.process_time()
            result = tracker.step(frame.image)
            picture = tracker.overlay(frame.image, result) if write_video else None
            latency = (time.perf_counter() - t0) * 1000.0
            outputs.add(
                frame.index,
                result.status,
                latency,
                result.T_world_cam,
                result.masks,
                result.landmarks_uv,
                result.landmarks_visible,
                picture,
                inliers=result.inliers,
                position_sigma=_finite_or_none(result.position_sigma),
                cpu_ms=round((time.thread_time() - c0) * 1000.0, 3),
            )
    except BaseException:
        outputs.abort()
        raise
    finally:
        feed.close()
        tracker.close()
    cpu = time.process_time() - cpu_start if started is not None else 0.0
    render_cpu = tracker.worker.cpu_s if tracker.worker is not None else 0.0
    wall = time.perf_counter() - (started if started is not None else time.perf_counter())
    startup = (started if started is not None else time.perf_counter()) - t_start
    summary = outputs.finish(
        wall,
        startup,
        feed.dropped,
        model.unit,
        video=str(video),
        run=str(paths.root),
        live=feed.live,
        device=device_index(video) is not None,
        source_fps=feed.fps,
        render_scale=settings.render_scale,
        refine_every=settings.refine_every,
        render_async=settings.render_async,
        cpu_s=round(cpu, 3),
        render_cpu_s=round(render_cpu, 3),
        load_average=round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        renders=tracker.worker.renders if tracker.worker is not None else None,
    )
    log.info(
        "track: %d frames, %d tracked, %d lost, %.1f fps",
        summary["frames"],
        summary["tracked"],
        summary["lost"],
        summary["fps"] or 0,
    )
    return summary
