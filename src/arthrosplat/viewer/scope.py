"""The scope's view: the browser's camera at the scope's pose with the composed frame as the
scene's background (letterboxed to the canvas), the map between canvas and frame pixels, the
free 3D view toggle, and playback through the registered frames.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from arthrosplat.ar.context import LIGHTINGS
from arthrosplat.geometry import rotmat_to_quat_wxyz
from arthrosplat.viewer.compose import DISPLAYS, compose_frame
from arthrosplat.viewer.overlay import Letterbox
from arthrosplat.viewer.scene import FreeScene
from arthrosplat.viewer.view import View

DISPLAY_LONG_SIDE = 720
"""The composed frame is sent at least this many pixels on its long side (small working frames
are scaled up first, so the overlay's lines and text are drawn sharp rather than stretched)."""


class ScopeView(FreeScene):
    """The current frame, shown in every browser (scope's view) or as a frustum (free 3D view)."""

    def _apply_view_mode(self) -> None:
        """Show the scope's view (frame as background, camera at the scope) or the free 3D view."""
        free = bool(self.free_view.value)
        self._draw_splats()
        for node in [self.current_frustum, *self.free_view_nodes, *self.record_nodes]:
            if node is not None:
                node.visible = free
        for client in self.server.get_clients().values():
            self._set_client_view(client)

    def _set_client_view(self, client) -> None:
        """Put ``client``'s camera at the scope's pose with the frame behind (or outside, free view);
        nothing before the browser's first camera report (its camera callback calls this again)."""
        if not _has_reported(client):
            return
        with client.atomic():
            self._letterbox(client)
            if self.free_view.value:
                client.scene.set_background_image(None)
                client.camera.position = tuple(self.outside_position)
                client.camera.look_at = tuple(self.outside_look_at)
                client.camera.up_direction = tuple(self.outside_up)
                client.camera.fov = math.radians(50)
                return
            self._place_scope_camera(client)
            self._send_background(client)

    def _place_scope_camera(self, client) -> None:
        T = self.session.pose(self.current_frame)
        letterbox = self._letterbox(client)
        camera = self.session.camera
        padded_height = letterbox.padded_size[1] / self.display_scale
        client.camera.position = tuple(T[:3, 3])
        client.camera.look_at = tuple(T[:3, 3] + T[:3, 2])
        client.camera.up_direction = tuple(-T[:3, 1])
        # The canvas shows the padded frame: its vertical field of view, so that a ray through the
        # canvas passes through the frame pixel drawn there.
        client.camera.fov = float(2 * np.arctan(padded_height / (2 * camera.fy)))

    def _letterbox(self, client) -> Letterbox:
        height, width = self.current_image.shape[:2]
        try:
            aspect = float(client.camera.aspect)
        except (AssertionError, ZeroDivisionError):
            aspect = 16 / 9  # the browser has not told its canvas size yet
        letterbox = Letterbox(width, height, aspect)
        self.letterboxes[client.client_id] = letterbox
        return letterbox

    def _send_background(self, client) -> None:
        letterbox = self._letterbox(client)
        # PNG keeps a still frame's thin overlay lines and their colours exact; JPEG keeps up with playback.
        image = letterbox.pad(self.current_image)
        if self.playing.is_set():
            client.scene.set_background_image(image, format="jpeg", jpeg_quality=90)
        else:
            client.scene.set_background_image(image, format="png")

    def canvas_to_frame(self, client_id: int, screen_pos, clip: bool = False) -> np.ndarray | None:
        """A canvas position (0..1 across, down) of a browser → the working-resolution frame pixel
        ``[2]`` it shows, or ``None`` beside the frame (``clip``: the nearest frame pixel instead).
        A click on the rendered half of *side by side* is the same pixel of the frame."""
        letterbox = self.letterboxes.get(client_id)
        if letterbox is None:
            return None
        if clip:
            x0, y0 = letterbox.offset
            padded_w, padded_h = letterbox.padded_size
            low = np.array([x0 / padded_w, y0 / padded_h])
            high = np.array([(x0 + letterbox.width - 0.5) / padded_w, (y0 + letterbox.height - 0.5) / padded_h])
            screen_pos = np.clip(np.asarray(screen_pos, dtype=np.float64), low, high)
        uv = letterbox.to_image(screen_pos)
        if uv is None:
            return None
        uv = uv / self.display_scale
        uv[0] %= self.session.camera.width
        return uv

    def frame_to_canvas(self, client_id: int, uv: np.ndarray) -> tuple[float, float]:
        """The inverse of :meth:`canvas_to_frame` (the frame half): where a frame pixel is on a canvas."""
        return self.letterboxes[client_id].to_screen(np.asarray(uv, dtype=np.float64) * self.display_scale)

    def play(self) -> None:
        """Step through the registered frames at the recording's frame rate (from the current one, looping)."""
        if self.playing.is_set():
            return
        self.playing.set()
        self.play_button.label = "pause"
        self.player = threading.Thread(target=self._play, name="viewer-playback", daemon=True)
        self.player.start()

    def pause(self) -> None:
        self.playing.clear()
        if self.player is not None and self.player is not threading.current_thread():
            self.player.join(timeout=10)
        self.player = None
        self.play_button.label = "play"

    def _play(self) -> None:
        period = 1.0 / self.fps
        while self.playing.is_set():
            started = time.monotonic()
            row = (int(self.frame_slider.value) + 1) % len(self.indices)
            self.frame_slider.value = row  # type: ignore[misc]  # viser's setter; its callback shows the frame
            time.sleep(max(0.0, period - (time.monotonic() - started)))

    def compose_frame(
        self,
        frame: int,
        display: str = DISPLAYS[0],
        lighting: str = LIGHTINGS[0],
        blend: float = 0.0,
        scale: int = 1,
    ) -> np.ndarray:
        """:func:`arthrosplat.viewer.compose.compose_frame` of this run, with the pending first point
        of a measurement when ``frame`` is the current one."""
        pending = self.pending_pixels if frame == self.current_frame else []
        return compose_frame(self.session, frame, display, lighting, blend, scale, pending)

    def show_frame(self, frame: int) -> None:
        """Show frame ``frame`` with its overlay: the browsers' background, its frustum in the 3D view."""
        with self.lock:
            if frame != self.current_frame:
                self.pending, self.pending_pixels = [], []
            self.current_frame = int(frame)
            row = int(np.nonzero(self.indices == self.current_frame)[0][0])
            if int(self.frame_slider.value) != row:
                self.frame_slider.value = row  # type: ignore[misc]  # viser's setter (mypy: no asymmetric properties)
            camera = self.session.camera
            self.display_scale = max(1, math.ceil(DISPLAY_LONG_SIDE / max(camera.width, camera.height)))
            self.current_image = self.compose_frame(
                self.current_frame,
                str(self.display.value),
                str(self.lighting.value),
                float(self.blend.value),
                self.display_scale,
            )
            seconds = self.current_frame / self.fps
            self.frame_text.content = f"frame {self.current_frame} ({seconds:.2f} s), {row + 1} of {len(self.indices)}"
            T = self.session.pose(frame)
            frame_only = self.current_image[:, : camera.width * self.display_scale]
            self.current_frustum = self.server.scene.add_camera_frustum(
                "/current_frame",
                fov=self.frustum_fov,
                aspect=self.frustum_aspect,
                scale=2 * self.frustum_scale,
                color=(255, 80, 80),
                image=frame_only[:: self.display_scale, :: self.display_scale],
                wxyz=rotmat_to_quat_wxyz(T[:3, :3]),
                position=T[:3, 3],
                visible=bool(self.free_view.value),
            )
            if not self.free_view.value:
                for client in self.server.get_clients().values():
                    if client.client_id in self.letterboxes:  # else its first camera report will
                        with client.atomic():
                            self._place_scope_camera(client)
                            self._send_background(client)

    def current_view(self) -> View:
        camera = self.session.camera
        return View(self.session.pose(self.current_frame), camera.K, camera.width, camera.height)


def _has_reported(client) -> bool:
    """Whether a browser has sent its first camera report (viser asserts on its camera before it)."""
    try:
        return client.camera.update_timestamp > 0
    except AssertionError:
        return False
