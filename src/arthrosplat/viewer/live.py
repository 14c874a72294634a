"""The viewer's live mode: ``arthrosplat view RUN --source VIDEO|device:N``.

The incoming frames (a capture device, or a file played at its own rate) are localised in RUN
by the tracker of ``arthrosplat track`` (``arthrosplat.track.command.Tracker``), and each
frame with its overlay (RUN's labels, landmarks and measurements) becomes the page's background
image, with the tracking status and the frame rate in the side panel. Frames the tracker has no
time for are dropped, never queued. Nothing is written: the live view only shows.

``LiveViewer.status()`` is what the panel shows, as a dict (tests and scripts read it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from arthrosplat.run import RunPaths

log = logging.getLogger(__name__)


class LiveViewer:
    """Serves the live overlay of ``source`` tracked in the run ``paths`` on ``host:port``."""

    def __init__(
        self, paths: RunPaths, source: str, *, host: str = "127.0.0.1", port: int = 8080, camera: str | None = None
    ) -> None:
        from arthrosplat.ingest import read_frames_index
        from arthrosplat.track.command import Tracker, resolve_camera
        from arthrosplat.track.model import load_track_model
        from arthrosplat.track.source import open_feed
        from arthrosplat.viewer.access import AccessGuard, start_guarded_server
        from arthrosplat.viewer.address import check_listen_address

        check_listen_address(host, port)
        model = load_track_model(paths)
        self.tracker = Tracker(model, resolve_camera(model, camera))
        self.feed = open_feed(source, realtime=True, default_fps=float(read_frames_index(paths).get("fps", 25.0)))
        self.access = AccessGuard(host)
        self.server = start_guarded_server(host, port, self.access)
        self.server.gui.configure_theme(control_width="medium")
        self.status_text = self.server.gui.add_markdown("**live**: starting")
        self.lock = threading.Lock()
        self._status: dict[str, Any] = {
            "source": source,
            "frames": 0,
            "tracked": 0,
            "lost": 0,
            "dropped": 0,
            "status": "starting",
            "fps": 0.0,
            "running": True,
        }
        self.current: np.ndarray | None = None
        self._times: deque[float] = deque(maxlen=30)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="live-viewer", daemon=True)
        self.thread.start()
        log.info("live viewer on %s: %s", source, self.url)

    @property
    def url(self) -> str:
        from arthrosplat.viewer.access import TOKEN_PARAMETER

        return f"http://{self.server.get_host()}:{self.server.get_port()}/?{TOKEN_PARAMETER}={self.access.token}"

    def status(self) -> dict[str, Any]:
        """What the panel shows: frames processed, tracked, lost, dropped, the last status and fps."""
        with self.lock:
            return dict(self._status)

    def _loop(self) -> None:
        try:
            for frame in self.feed.frames:
                if self._stop.is_set():
                    break
                out = self.tracker.step(frame.image)
                now = time.perf_counter()
                self._times.append(now)
                fps = (len(self._times) - 1) / (self._times[-1] - self._times[0]) if len(self._times) > 1 else 0.0
                picture = self.tracker.overlay(frame.image, out, fps)
                with self.lock:
                    s = self._status
                    s["frames"] += 1
                    s["tracked" if out.status != "lost" else "lost"] += 1
                    s.update(status=out.status, fps=round(fps, 2), dropped=self.feed.dropped, frame=frame.index)
                    self.current = picture
                self._show(picture)
        except Exception as exc:  # noqa: BLE001 - a broken source ends the stream, the page says why
            log.error("live viewer: %s", exc)
            with self.lock:
                self._status["error"] = str(exc)
        finally:
            with self.lock:
                self._status["running"] = False
            self._show(None)

    def _show(self, picture: np.ndarray | None) -> None:
        s = self.status()
        text = (
            f"**live** `{s['source']}`: **{s['status']}**, {s['fps']:.1f} fps  \n"
            f"frames {s['frames']}, tracked {s['tracked']}, lost {s['lost']}, dropped {s['dropped']}"
            + ("" if s["running"] else "  \n(stream ended)")
        )
        self.status_text.content = text
        if picture is not None:
            for client in self.server.get_clients().values():
                client.scene.set_background_image(picture, format="jpeg", jpeg_quality=85)

    def stop(self) -> None:
        self._stop.set()
        self.feed.close()
        self.thread.join(timeout=10.0)
        self.server.stop()
