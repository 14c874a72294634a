"""The viser app: the scope's view as the main canvas, the free 3D view one toggle away, and the tools.

**The scope's view** (the default): the client's camera is put at the scope's pose and the
composed frame (:meth:`ViewerApp.compose_frame`: the video frame with its labels, landmarks and
measurements, the model rendered from the scope's pose blended over it or beside it) is the
scene's background image, letterboxed to the browser's canvas (``viewer.overlay.Letterbox``).
A click's canvas position maps back to a frame pixel, and the tools work on the frame exactly
as the CLI does (``ArRun.measure``, ``ArRun.landmark_at``, a box or points prompt on the scope's
view). Play, pause and the frame slider step through the registered frames at the recording's
frame rate, the overlay projected into each.

**The free 3D view**: the model, the camera path, the keyframes' frustums and the current
frame's frustum (red); a click there is a ray, intersected with the model by
``arthrosplat.ar.picking.pick_rays`` (the visible surface, rendered, not the nearest centre).

Every tool is a method of :class:`ViewerApp` taking plain arrays (a frame pixel, a click's world
ray, a box in a view's pixels), so it can be driven without a browser; the viser callbacks only
translate a browser event into such a call. The record list (measurements, labels, landmarks)
is renamed, deleted and undone through ``arthrosplat.ar.edits`` and exported as CSV / JSON, with
a screenshot of the composed frame and the labels' overlay video.

The app is built in layers, each a module using only those below it:

- ``viewer.state``: the state every layer reads (``ViewerState``) and the status line;
- ``viewer.scene``: the free 3D view's scene nodes (``FreeScene``);
- ``viewer.compose`` and ``viewer.scope``: the composed frame, and the scope's view in the
  browsers with playback (``ScopeView``);
- ``viewer.records``: the record list, its edits and the exports (``RecordList``);
- ``viewer.tools``: what a click or a drag does (``ViewerTools``);
- this module: the server (bound to 127.0.0.1 unless asked, behind ``viewer.access``'s guard),
  the panel's controls and the browser callbacks (``ViewerApp``).

Views from the browser are ``viewer.view.View``s.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np

from arthrosplat.ar.context import LIGHTINGS
from arthrosplat.ar.edits import RecordEditor
from arthrosplat.ar.session import ArRun
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths
from arthrosplat.viewer.access import TOKEN_PARAMETER, AccessGuard, start_guarded_server
from arthrosplat.viewer.compose import DISPLAYS
from arthrosplat.viewer.records import NO_RECORD
from arthrosplat.viewer.tools import HINTS, TOOLS, ViewerTools
from arthrosplat.viewer.view import View

log = logging.getLogger(__name__)


class ViewerApp(ViewerTools):
    """The browser viewer of one run.

    Args:
        paths: the run folder.
        host, port: where viser listens (127.0.0.1 unless asked otherwise); port 0 picks a free one.
            A port in use, a port outside 0..65535 or a host not of this machine raise ArthrosplatError.
        device: torch device for renders.

    Only the page opened from :attr:`url` (it carries this start's random token) may connect; other
    pages, other origins and rebound host names get 403 (``arthrosplat.viewer.access``).
    """

    def __init__(self, paths: RunPaths, host: str = "127.0.0.1", port: int = 8080, device: str = "cpu") -> None:
        from arthrosplat.ingest import read_frames_index
        from arthrosplat.viewer.address import check_listen_address

        check_listen_address(host, port)
        self.paths = paths
        self.session = ArRun(paths, device=device)
        self.editor = RecordEditor(paths)
        self.lock = threading.RLock()
        self.pending = []
        self.pending_pixels = []
        self.last_measurement = None
        self.indices, self.poses = self.session.trajectory
        self.fps = float(read_frames_index(paths).get("fps", 25.0)) or 25.0
        self.listed = []
        self.player = None
        self.playing = threading.Event()
        self.letterboxes = {}
        self.current_frame = int(self.indices[0])
        self.current_image = np.zeros((8, 8, 3), np.uint8)
        self.display_scale = 1
        self.access = AccessGuard(host)
        self.server = start_guarded_server(host, port, self.access)
        if port and self.server.get_port() != port:
            # Taken between the check and the server's bind: viser moved to the next port on its own.
            taken = self.server.get_port()
            self.server.stop()
            raise ArthrosplatError(
                f"port {port} on {host} was taken while the viewer started (viser fell back to "
                f"{taken}); choose another with --port, or --port 0 for a free one"
            )
        self._add_scene()
        self._add_gui()
        self.show_frame(self.current_frame)
        self.refresh_records()

        self._apply_view_mode()

        @self.server.on_client_connect
        def _(client) -> None:
            @client.camera.on_update
            def _(_camera) -> None:
                # The camera (and the canvas's size) arrive with the browser's first camera report:
                # only then can the camera be placed; the letterbox follows the window's size.
                shown = self.letterboxes.get(client.client_id)
                if shown is None or (not self.free_view.value and shown.canvas_aspect != client.camera.aspect):
                    self._guard(lambda: self._set_client_view(client))

        @self.server.on_client_disconnect
        def _(client) -> None:
            self.letterboxes.pop(client.client_id, None)

        log.info("viewer: %d Gaussians, %d registered frames, %s", len(self.session.model), len(self.indices), self.url)

    @property
    def url(self) -> str:
        """The address to open: the page, with this start's token (without it, 403)."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}/?{TOKEN_PARAMETER}={self.access.token}"

    def stop(self) -> None:
        self.pause()
        self.server.stop()

    # --- gui -----------------------------------------------------------------------------
    def _add_gui(self) -> None:
        gui = self.server.gui
        # Docked, not floating: the canvas (and the frame on it) ends where the panel begins.
        gui.main_panel.dock_right()
        self.free_view = gui.add_checkbox("free 3D view", initial_value=False)
        with gui.add_folder("recording"):
            self.frame_slider = gui.add_slider(
                "frame", min=0, max=max(0, len(self.indices) - 1), step=1, initial_value=0
            )
            self.play_button = gui.add_button("play")
            self.frame_text = gui.add_markdown("")
            self.display = gui.add_dropdown("display", DISPLAYS, initial_value=DISPLAYS[0])
            self.blend = gui.add_slider("model over frame", min=0.0, max=1.0, step=0.05, initial_value=0.0)
            # A run trained with the scope's light model renders either as the scope saw the frame
            # or as the evenly lit tissue splat.ply holds; without the model both are the SH colours.
            self.lighting = gui.add_dropdown(
                "model lighting", LIGHTINGS, initial_value=LIGHTINGS[0], disabled=self.session.photometric is None
            )
        with gui.add_folder("tools"):
            self.tool = gui.add_dropdown("tool", TOOLS, initial_value=TOOLS[0])
            self.hint = gui.add_markdown(f"*{HINTS[TOOLS[0]]}*")
            self.name_input = gui.add_text("name", initial_value="structure")
            self.length_input = gui.add_number("known length (mm)", initial_value=10.0, min=0.0)
            scale_button = gui.add_button("set scale from last measurement")
            self.status = gui.add_markdown(self._scale_text())
        with gui.add_folder("records"):
            self.record_list = gui.add_markdown("")
            self.record_choice = gui.add_dropdown("record", (NO_RECORD,), initial_value=NO_RECORD)
            self.rename_input = gui.add_text("new name", initial_value="")
            rename_button = gui.add_button("rename")
            delete_button = gui.add_button("delete")
            undo_button = gui.add_button("undo")
        with gui.add_folder("export"):
            export_button = gui.add_button("records (CSV + JSON)")
            screenshot_button = gui.add_button("screenshot (PNG)")
            video_button = gui.add_button("overlay video (MP4) + label masks")

        @self.frame_slider.on_update
        def _(_event) -> None:
            frame = int(self.indices[int(self.frame_slider.value)])
            if frame != self.current_frame:
                self._guard(lambda: self.show_frame(frame))

        @self.play_button.on_click
        def _(_event) -> None:
            self.pause() if self.playing.is_set() else self.play()

        for control in (self.display, self.blend, self.lighting):
            control.on_update(lambda _event: self._guard(lambda: self.show_frame(self.current_frame)))

        @self.free_view.on_update
        def _(_event) -> None:
            self._guard(self._apply_view_mode)

        @self.tool.on_update
        def _(_event) -> None:
            self.pending, self.pending_pixels = [], []
            self.hint.content = f"*{HINTS[str(self.tool.value)]}*"
            self._guard(lambda: self.show_frame(self.current_frame))

        @scale_button.on_click
        def _(_event) -> None:
            self._guard(lambda: self.set_scale(float(self.length_input.value)))

        @rename_button.on_click
        def _(_event) -> None:
            self._guard(lambda: self.rename_record(str(self.record_choice.value), str(self.rename_input.value)))

        @delete_button.on_click
        def _(_event) -> None:
            self._guard(lambda: self.delete_record(str(self.record_choice.value)))

        @undo_button.on_click
        def _(_event) -> None:
            self._guard(self.undo)

        @export_button.on_click
        def _(event) -> None:
            self._guard(lambda: self._send(event.client, self.export_records()))

        @screenshot_button.on_click
        def _(event) -> None:
            self._guard(lambda: self._send(event.client, self.screenshot()))

        @video_button.on_click
        def _(_event) -> None:
            self._guard(self.save)

        self._add_pointer_tools()

    def _add_pointer_tools(self) -> None:
        """Clicks and drags on the canvas: on the frame in the scope's view, rays in the free 3D view."""

        @self.server.scene.on_click()
        def _(event) -> None:
            if self.free_view.value:
                view = self._client_view(event.client)
                self._guard(
                    lambda: self.handle_click(
                        np.asarray(event.ray_origin), np.asarray(event.ray_direction), view, screen_pos=event.screen_pos
                    )
                )
                return
            uv = self.canvas_to_frame(event.client_id, event.screen_pos)
            if uv is None:
                self.say("that click is beside the frame; click on the frame")
                return
            self._guard(lambda: self.handle_frame_click(uv))

        @self.server.scene.on_rect_select()
        def _(event) -> None:
            if self.free_view.value:
                view = self._client_view(event.client)
                if view is None:
                    return
                box = (
                    event.screen_min[0] * view.width,
                    event.screen_min[1] * view.height,
                    event.screen_max[0] * view.width,
                    event.screen_max[1] * view.height,
                )
                self._guard(lambda: self.annotate_view(view, box=box, name=str(self.name_input.value)))
                return
            low = self.canvas_to_frame(event.client_id, event.screen_min, clip=True)
            high = self.canvas_to_frame(event.client_id, event.screen_max, clip=True)
            if low is None or high is None:
                return
            box = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
            self._guard(lambda: self.annotate_frame_box(box))

    def _send(self, client, files: list[Path]) -> None:
        """Offer what an export wrote to the browser that asked, as downloads (it stays in the run too)."""
        if client is None:
            return
        for path in files:
            client.send_file_download(path.name, path.read_bytes())

    def _client_view(self, client) -> View | None:
        try:
            camera = client.camera
            return View.from_viser(camera.position, camera.wxyz, camera.fov, camera.aspect)
        except (AssertionError, AttributeError, ZeroDivisionError):
            return None
