"""The output folder of ``arthrosplat track`` (``DIR``):

- ``trajectory.tum``: camera→world of every localised frame, RUN's world frame and units
  (timestamp = input frame index / the recording's fps);
- ``annotations/NAME/%06d.png``: each label's mask on every processed frame (255 inside), at the
  new recording's own resolution, empty on a lost frame;
- ``landmarks.json``: ``{"frames": [...], "landmarks": {NAME: [[u, v] | null, ...]}}``, input pixels;
- ``overlay.mp4``: the frames with labels, landmarks, RUN's saved measurements and the status;
- ``track.json``: per frame ``status`` and ``latency_ms``; totals ``frames``, ``tracked``, ``lost``,
  ``fps``, ``latency_ms_p95`` (and ``relocalised``, ``dropped``, ``startup_s``, …).

Every file is written atomically (``arthrosplat.io``); the overlay video is encoded by a thread
fed through a short queue, so encoding overlaps the tracking of the next frames.
"""

from __future__ import annotations

import logging
import queue
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import write_image, write_json
from arthrosplat.track.model import label_path

log = logging.getLogger(__name__)

OUTPUT_NAMES = ("trajectory.tum", "annotations", "landmarks.json", "overlay.mp4", "track.json")


def prepare_out_dir(out: Path, run_root: Path, video: str) -> None:
    """Refuse an output folder inside RUN (RUN is never written) or the input, or a non-empty folder
    that holds no earlier ``track.json`` (the user's); an earlier track output is replaced."""
    out_r, run_r = out.resolve(), run_root.resolve()
    if out_r == run_r or run_r in out_r.parents:
        raise ArthrosplatError(f"--out {out} lies inside RUN {run_root}: the tracker never writes into RUN")
    video_path = Path(video)
    if video_path.exists() and (out_r == video_path.resolve() or video_path.resolve() in out_r.parents):
        raise ArthrosplatError(f"--out {out} is or lies inside the input {video}")
    if out.exists() and not out.is_dir():
        raise ArthrosplatError(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "track.json").is_file():
            raise ArthrosplatError(f"--out {out} is not empty and holds no earlier track output: choose another folder")
        for name in OUTPUT_NAMES:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    out.mkdir(parents=True, exist_ok=True)


class VideoSink:
    """``overlay.mp4`` encoded by a thread from a bounded queue of RGB frames (even sizes made so)."""

    def __init__(self, path: Path, fps: float) -> None:
        from arthrosplat.video import write_video

        self.queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=8)
        self.error: BaseException | None = None
        self.count = 0

        def frames() -> Iterator[np.ndarray]:
            while (item := self.queue.get()) is not None:
                yield item

        def work() -> None:
            try:
                self.count = write_video(path, frames(), fps)
            except BaseException as exc:  # noqa: BLE001 - re-raised by close()
                self.error = exc
                while self.queue.get() is not None:  # let put() go on until close()
                    pass

        self.thread = threading.Thread(target=work, name="track-overlay", daemon=True)
        self.thread.start()

    def put(self, image: np.ndarray) -> None:
        H, W = image.shape[:2]
        self.queue.put(np.pad(image, ((0, H % 2), (0, W % 2), (0, 0))) if H % 2 or W % 2 else image)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error


class ImageSink:
    """Mask PNGs written (atomically, ``io.write_image``) by a thread from a bounded queue: the
    encoding and the file system's sync do not hold up the tracking loop."""

    def __init__(self) -> None:
        self.queue: queue.Queue[tuple[Path, np.ndarray] | None] = queue.Queue(maxsize=64)
        self.error: BaseException | None = None

        def work() -> None:
            while (item := self.queue.get()) is not None:
                if self.error is None:
                    try:
                        write_image(*item)
                    except BaseException as exc:  # noqa: BLE001 - re-raised by put() / close()
                        self.error = exc

        self.thread = threading.Thread(target=work, name="track-masks", daemon=True)
        self.thread.start()

    def put(self, path: Path, image: np.ndarray) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put((path, image))

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error


class TrackOutputs:
    """Collects the per-frame results and writes ``DIR``'s files."""

    def __init__(
        self, out: Path, label_names: list[str], landmark_names: list[str], fps: float, video: bool = True
    ) -> None:
        self.out = out
        self.fps = fps
        self.label_names = label_names
        self.landmark_names = landmark_names
        self.rows: list[dict[str, Any]] = []
        self.poses: list[tuple[int, np.ndarray]] = []
        self.landmark_uv: dict[str, list[list[float] | None]] = {n: [] for n in landmark_names}
        for name in label_names:
            (out / "annotations" / name).mkdir(parents=True, exist_ok=True)
        self.video = VideoSink(out / "overlay.mp4", fps) if video else None
        self.images = ImageSink()

    def add(
        self,
        frame: int,
        status: str,
        latency_ms: float,
        T_world_cam: np.ndarray | None,
        masks: np.ndarray,
        landmarks_uv: np.ndarray,
        landmarks_visible: np.ndarray,
        overlay: np.ndarray | None,
        **extra: Any,
    ) -> None:
        """One processed frame: ``masks [L, H, W]`` bool at the input size, landmark input pixels
        ``[M, 2]`` with ``visible [M]``, the overlay image (or ``None``)."""
        for name, mask in zip(self.label_names, masks):
            self.images.put(label_path(self.out, name, frame), mask.astype(np.uint8) * 255)
        for j, name in enumerate(self.landmark_names):
            seen = j < len(landmarks_visible) and bool(landmarks_visible[j])
            self.landmark_uv[name].append([float(landmarks_uv[j, 0]), float(landmarks_uv[j, 1])] if seen else None)
        if T_world_cam is not None:
            self.poses.append((frame, T_world_cam))
        self.rows.append({"frame": int(frame), "status": status, "latency_ms": round(float(latency_ms), 3), **extra})
        if self.video is not None and overlay is not None:
            self.video.put(overlay)

    def abort(self) -> None:
        """Stop the writer threads after a failure: what they wrote so far stays, as after a kill."""
        for sink in (self.images, self.video):
            if sink is None:
                continue
            try:
                sink.close()
            except BaseException:  # noqa: BLE001 - the failure that aborted the run is the one to report
                log.debug("track: a writer failed while stopping", exc_info=True)

    def finish(self, wall_s: float, startup_s: float, dropped: int, unit: str, **extra: Any) -> dict[str, Any]:
        """Write the trajectory, ``landmarks.json`` and ``track.json``; return ``track.json``'s totals."""
        from arthrosplat.geometry import write_tum

        self.images.close()
        if self.video is not None:
            self.video.close()
        frames = [r["frame"] for r in self.rows]
        if self.poses:
            idx = np.array([f for f, _ in self.poses], dtype=np.float64)
            write_tum(self.out / "trajectory.tum", idx / self.fps, np.stack([T for _, T in self.poses]))
        else:
            write_tum(self.out / "trajectory.tum", np.zeros(0), np.zeros((0, 4, 4)))
        write_json(self.out / "landmarks.json", {"frames": frames, "pixels": "input", "landmarks": self.landmark_uv})
        statuses = [r["status"] for r in self.rows]
        latency = np.array([r["latency_ms"] for r in self.rows], dtype=np.float64)
        n = len(self.rows)
        totals = {
            "frames": n,
            "tracked": sum(s != "lost" for s in statuses),
            "relocalised": statuses.count("relocalised"),
            "lost": statuses.count("lost"),
            "fps": round(n / wall_s, 2) if wall_s > 0 else None,
            "latency_ms_p95": round(float(np.percentile(latency, 95)), 2) if n else None,
            "latency_ms_median": round(float(np.median(latency)), 2) if n else None,
            # The loop's own CPU time per frame (its thread's): what a frame costs on a core of its own.
            "cpu_ms_p95": round(float(np.percentile([r.get("cpu_ms", 0.0) for r in self.rows], 95)), 2) if n else None,
            "cpu_ms_median": round(float(np.median([r.get("cpu_ms", 0.0) for r in self.rows])), 2) if n else None,
            "dropped": int(dropped),
            "wall_s": round(wall_s, 3),
            "startup_s": round(startup_s, 3),
            "unit": unit,
            **extra,
        }
        write_json(self.out / "track.json", {**totals, "per_frame": self.rows})
        return totals
