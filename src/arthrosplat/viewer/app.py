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

Views from the browser: viser's camera follows OpenCV's axes (+z forward, +y down), its
``wxyz``/``position`` are camera→world, ``fov`` is vertical; a view is rendered at most
``VIEW_LONG_SIDE`` pixels on its long side for the tools that need one in the 3D view.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.ar.context import LIGHTINGS
from arthrosplat.ar.edits import Edit, RecordEditor
from arthrosplat.ar.label_check import exported_suggestion
from arthrosplat.ar.picking import pick_rays
from arthrosplat.ar.session import ArRun
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, make_pose, project_points, quat_wxyz_to_rotmat, rotmat_to_quat_wxyz
from arthrosplat.io import atomic_path, jsonable, write_bytes_atomic, write_image, write_json
from arthrosplat.run import RunPaths
from arthrosplat.viewer.access import TOKEN_PARAMETER, AccessGuard, start_guarded_server
from arthrosplat.viewer.overlay import Label, Letterbox, click_hint, draw_labels, format_length

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)

VIEW_LONG_SIDE = 320
DISPLAY_LONG_SIDE = 720
"""The composed frame is sent at least this many pixels on its long side (small working frames
are scaled up first, so the overlay's lines and text are drawn sharp rather than stretched)."""
TOOLS = (
    "measure",
    "landmark",
    "annotate (box)",
    "annotate (click)",
    "add to label (click)",
    "remove from label (click)",
    "calibrate",
)
HINTS = {
    "measure": "click two points on the frame",
    "landmark": "click the point to mark (it is named by *name*)",
    "annotate (box)": "drag a box around the structure (it is named by *name*)",
    "annotate (click)": "click on the structure (it is named by *name*)",
    "add to label (click)": "click where the label *name* should grow",
    "remove from label (click)": "click where the label *name* should shrink",
    "calibrate": "click the two ends of a known length, then press *set scale*",
}
"""The one-line hint shown while each tool is selected."""
DISPLAYS = ("frame", "side by side")
MEASUREMENT_COLOUR = (0, 255, 120)
NO_RECORD = "(no records yet)"


@dataclass(frozen=True)
class View:
    """A pinhole view: ``T_world_cam [4, 4]``, ``K [3, 3]``, ``width``, ``height``."""

    T_world_cam: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @classmethod
    def from_viser(cls, position, wxyz, fov: float, aspect: float, long_side: int = VIEW_LONG_SIDE) -> View:
        """From a viser camera (``fov`` vertical, radians; ``aspect`` width / height)."""
        if aspect >= 1:
            width, height = long_side, max(8, round(long_side / aspect))
        else:
            width, height = max(8, round(long_side * aspect)), long_side
        f = 0.5 * height / np.tan(0.5 * fov)
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        return cls(
            make_pose(quat_wxyz_to_rotmat(np.asarray(wxyz, float)), np.asarray(position, float)), K, width, height
        )

    def focal(self) -> float:
        return float(self.K[0, 0])


class ViewerApp:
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
        self.pending: list[np.ndarray] = []
        self.pending_pixels: list[np.ndarray] = []
        self.last_measurement: dict[str, Any] | None = None
        self.indices, self.poses = self.session.trajectory
        self.fps = float(read_frames_index(paths).get("fps", 25.0)) or 25.0
        self.listed: list[tuple[str, dict[str, Any]]] = []
        self.player: threading.Thread | None = None
        self.playing = threading.Event()
        # What each browser's canvas shows: the letterbox of the frame on it (scope view).
        self.letterboxes: dict[int, Letterbox] = {}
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

    # --- scene ---------------------------------------------------------------------------
    def _add_scene(self) -> None:
        model = self.session.model
        self.extent = float(np.linalg.norm(np.ptp(self.poses[:, :3, 3], axis=0))) or float(
            np.median(np.linalg.norm(model.means.numpy() - self.poses[0, :3, 3], axis=1))
        )
        self.splats: viser.GaussianSplatHandle | None = None
        # Everything of the free 3D view, hidden while the scope's view is shown (the model is in
        # the composed frame then, rendered from the scope's pose).
        self.free_view_nodes: list[Any] = []
        centres = self.poses[:, :3, 3]
        if len(centres) > 1:
            segments = np.stack([centres[:-1], centres[1:]], axis=1)
            self.free_view_nodes.append(
                self.server.scene.add_line_segments(
                    "/camera_path", segments, (255, 200, 0), thickness=2.0, thickness_units="screen"
                )
            )
        camera = self.session.camera
        fov = 2 * np.arctan(camera.height / (2 * camera.fy))
        self.frustum_fov, self.frustum_aspect = float(fov), camera.width / camera.height
        frustum_scale = 0.05 * max(self.extent, 1e-6)
        for index in self._keyframe_indices():
            row = int(np.nonzero(self.indices == index)[0][0])
            T = self.poses[row]
            self.free_view_nodes.append(
                self.server.scene.add_camera_frustum(
                    f"/keyframes/{int(index):06d}",
                    fov=self.frustum_fov,
                    aspect=self.frustum_aspect,
                    scale=frustum_scale,
                    color=(120, 120, 255),
                    thickness=1.5,
                    thickness_units="screen",
                    wxyz=rotmat_to_quat_wxyz(T[:3, :3]),
                    position=T[:3, 3],
                )
            )
        self.current_frustum: viser.CameraFrustumHandle | None = None
        self.frustum_scale = frustum_scale
        self.record_nodes: list[Any] = []
        # The free view starts behind the first camera, looking at the model's centre.
        first = self.poses[0]
        centre = np.median(model.means.numpy().astype(np.float64), axis=0)
        distance = float(np.linalg.norm(centre - first[:3, 3])) or 1.0
        self.outside_position = centre - first[:3, 2] * 2.0 * distance
        self.outside_look_at, self.outside_up = centre, -first[:3, 1]
        self.server.initial_camera.position = tuple(first[:3, 3])
        self.server.initial_camera.look_at = tuple(first[:3, 3] + first[:3, 2] * distance)
        self.server.initial_camera.up = tuple(-first[:3, 1])

    def _keyframe_indices(self) -> np.ndarray:
        from arthrosplat.slam import load_sparse_map

        try:
            keyframes = load_sparse_map(self.paths).keyframe_indices
        except (ArthrosplatError, OSError, ValueError):
            keyframes = self.indices[:: max(1, len(self.indices) // 20)]
        return np.intersect1d(np.asarray(keyframes, dtype=np.int64), self.indices)

    def splat_colours(self) -> np.ndarray:
        """Per-Gaussian display colour ``[N, 3]`` in 0..1: the model's, tinted by each label's highlight."""
        rgb = self.session.model.rgb()
        for record in self.session.labels():
            try:
                ids = self.session.label_ids(record)
            except ArthrosplatError:
                continue
            rgb[ids] = 0.35 * rgb[ids] + 0.65 * np.asarray(record["color"], float) / 255.0
        return rgb

    def _draw_splats(self) -> None:
        """The model's splats, in the free 3D view only: viser 1.1.1 still composites hidden splats
        (a grey veil over the scope's frame), so the scope's view has none (``splats`` is ``None``)."""
        if self.splats is not None:
            self.splats.remove()
            self.splats = None
        if not self.free_view.value:
            return
        model = self.session.model
        self.splats = self.server.scene.add_gaussian_splats(
            "/model",
            centers=model.means.numpy().astype(np.float32),
            covariances=model.covariances().astype(np.float32),
            rgbs=self.splat_colours().astype(np.float32),
            opacities=model.opacities.numpy().astype(np.float32)[:, None],
        )

    def _draw_records_3d(self) -> None:
        """The landmarks and measurements in the free 3D view (redrawn whole after each change),
        the measurements' labels moved apart as the scope's current view would place them."""
        for node in self.record_nodes:
            node.remove()  # and its label, a child node (hidden with it, too)
        self.record_nodes = []
        visible = self.free_view.value
        radius = 0.01 * max(self.extent, 1e-6)
        for number, mark in enumerate(self.session.landmarks()):
            self.record_nodes.append(
                self.server.scene.add_icosphere(
                    f"/landmarks/{number}",
                    radius=radius,
                    color=tuple(mark["color"]),
                    position=tuple(mark["point"]),
                    visible=visible,
                )
            )
            self.server.scene.add_label(f"/landmarks/{number}/label", mark["name"])
        drawn = [r for r in self.session.measurements() if r.get("p1") and r.get("p2")]
        positions = self._spread_label_positions([0.5 * (np.asarray(r["p1"]) + np.asarray(r["p2"])) for r in drawn])
        for number, (record, position) in enumerate(zip(drawn, positions)):
            p1, p2 = np.asarray(record["p1"], float), np.asarray(record["p2"], float)
            path = np.asarray(record.get("geodesic_path") or [p1, p2], float)
            segments = np.stack([path[:-1], path[1:]], axis=1)
            self.record_nodes.append(
                self.server.scene.add_line_segments(
                    f"/measurements/{number}",
                    segments,
                    MEASUREMENT_COLOUR,
                    thickness=3.0,
                    thickness_units="screen",
                    visible=visible,
                )
            )
            self.server.scene.add_label(
                f"/measurements/{number}/label", measurement_text(record), position=tuple(position)
            )

    def _spread_label_positions(self, anchors: list[np.ndarray]) -> list[np.ndarray]:
        """World positions for labels at world ``anchors``: placed apart in the current frame's image
        (``overlay.place_labels``) and put back at each anchor's depth, so that two measurements at
        one place do not print on top of each other."""
        from arthrosplat.viewer.overlay import place_labels

        if not anchors:
            return []
        camera = self.session.camera
        T = self.session.pose(self.current_frame)
        points = np.asarray(anchors, dtype=np.float64)
        uv, z = project_points(camera.K, invert_pose(T), points)
        if not (np.isfinite(uv).all() and (z > 0).all()):
            return list(points)
        # A 3D label is about 14 px tall and 18 characters of 7 px wide on a canvas ~480 px high:
        # that box in the frame's pixels. Labels may reach past the frame (they are drawn in 3D).
        sizes = np.array([[7.0 * 18, 14.0]] * len(points)) * camera.height / 480
        corners = place_labels(uv, sizes, (camera.width * 4, camera.height * 4))
        centres = corners + 0.5 * sizes
        rays = np.linalg.inv(camera.K) @ np.concatenate([centres, np.ones((len(centres), 1))], axis=1).T
        in_camera = (rays * (np.asarray(z).reshape(1, -1) / rays[2:3])).T
        return list((T[:3, :3] @ in_camera.T).T + T[:3, 3])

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

    def _guard(self, action) -> None:
        try:
            with self.lock:
                action()
        except ArthrosplatError as exc:
            self.say(f"**error:** {exc}")

    def say(self, text: str) -> None:
        self.status.content = f"{text}\n\n{self._scale_text()}"

    def _scale_text(self) -> str:
        scale = self.session.scale
        if scale.mm_per_unit is None:
            return "scale: none (arbitrary units) — measure a known length and press *set scale*"
        return f"scale: {scale.mm_per_unit:.4g} mm per unit (from {scale.source})"

    # --- the scope's view and the free 3D view --------------------------------------------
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

    # --- frame view ----------------------------------------------------------------------
    def compose_frame(
        self,
        frame: int,
        display: str = DISPLAYS[0],
        lighting: str = LIGHTINGS[0],
        blend: float = 0.0,
        scale: int = 1,
    ) -> np.ndarray:
        """The input frame ``[h·scale, w·scale, 3]`` (or two side by side) with labels, landmarks and
        measurements projected into it, the pending first point of a measurement, and the labels'
        texts placed apart (``overlay.draw_labels``).

        ``blend``: 0..1, how much of the model rendered from the scope's pose (lit as ``lighting``
        says, ``arthrosplat.ar.session.LIGHTINGS``) is mixed into the frame under the overlay;
        ``display``: one of ``DISPLAYS``, *side by side* adds the rendered view on the right;
        ``scale``: an integer upscaling of the working-resolution frame, drawn at that size.
        """
        import cv2

        from arthrosplat.ar.annotate import overlay, uncertain_band

        session = self.session
        camera = session.camera
        image = session.frame_image(frame)
        rendered = session.render_frame(frame, lighting) if blend > 0 or display == DISPLAYS[1] else None
        if rendered is not None and blend > 0:
            image = np.round((1 - blend) * image.astype(np.float32) + blend * rendered).astype(np.uint8)

        def up(picture: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
            if scale == 1:
                return picture
            return cv2.resize(
                picture, (picture.shape[1] * scale, picture.shape[0] * scale), interpolation=interpolation
            )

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
        for uv in self.pending_pixels if frame == self.current_frame else []:
            markers.append((*at(uv), MEASUREMENT_COLOUR, ""))
        shown = draw_labels(
            overlay(up(image), layers, markers, lines, bands=bands), texts, avoid=[(a, b) for a, b, _, _ in lines]
        )
        if display == DISPLAYS[1]:
            assert rendered is not None
            return np.concatenate([shown, up(rendered)], axis=1)
        return shown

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

    # --- tools on the frame ----------------------------------------------------------------
    def handle_frame_click(self, uv: np.ndarray) -> dict[str, Any] | None:
        """Apply the selected tool to a click at working pixel ``uv [2]`` of the current frame."""
        tool = str(self.tool.value)
        uv = np.asarray(uv, dtype=np.float64)
        uv_input = self.session.mapping.to_input(uv[None])[0]
        if tool == "annotate (box)":
            self.say("drag a box around the structure (a click is not a box)")
            return None
        if tool in ("annotate (click)", "add to label (click)", "remove from label (click)"):
            self.session.check_in_view(uv_input[None])
            if tool == "annotate (click)":
                return self.annotate_view(self.current_view(), points=uv[None], name=str(self.name_input.value))
            return self.edit_label(
                self.current_view(), uv, add=tool == "add to label (click)", name=str(self.name_input.value)
            )
        if tool == "landmark":
            name = str(self.name_input.value)
            before = next((m for m in self.session.landmarks() if m.get("name") == name), None)
            record = self.session.landmark_at(name, self.current_frame, uv_input)
            self._note_added("landmark", before, record, self.session.landmarks())
            self.say(f"landmark **{record['name']}** placed")
            self._records_changed()
            return record
        self.session.check_in_view(uv_input[None])
        self.pending_pixels.append(uv)
        if len(self.pending_pixels) < 2:
            self.say("first point set; click the second")
            self.show_frame(self.current_frame)
            return None
        first, second = self.session.mapping.to_input(np.array(self.pending_pixels[:2]))
        self.pending_pixels = []
        (record,) = self.session.measure(self.current_frame, first[None], second[None])
        if record.get("euclidean") is None:
            self.say(f"refused: {record.get('reason', 'no reliable surface')}; click two other points")
            self.show_frame(self.current_frame)
            return record
        return self._keep_measurement({**record, "source": "viewer"}, calibrate=tool == "calibrate")

    def annotate_frame_box(self, box: tuple[float, float, float, float]) -> dict[str, Any] | None:
        """A box dragged on the current frame (working pixels ``u0, v0, u1, v1``): a new label, or
        one more prompt on label *name*, with the box tool; other tools ignore a drag."""
        if str(self.tool.value) != "annotate (box)":
            self.say(f"a drag does nothing with *{self.tool.value}*: {HINTS[str(self.tool.value)]}")
            return None
        u0, v0, u1, v1 = box
        if u1 - u0 < 2 or v1 - v0 < 2:
            raise ArthrosplatError("the box is too small: drag a box around the structure")
        return self.annotate_view(self.current_view(), box=box, name=str(self.name_input.value))

    # --- tools in the 3D view ----------------------------------------------------------------
    def pick(self, origin: np.ndarray, direction: np.ndarray, view: View | None) -> tuple[np.ndarray, float]:
        """The visible surface point ``[3]`` (and its calibrated σ along the ray) hit by a click ray.

        The click is judged by the local checks of ``arthrosplat measure`` (hole, translucent layer,
        depth edge) and refused with the reason; a click ray has no frame image or neighbouring
        views, so there is no specular or multi-view check and no snap here: the user clicks again.
        """
        from arthrosplat.ar.uncertainty import REASONS, local_reason, pick_features, window_range

        focal = view.focal() if view is not None else float(self.session.camera.fx)
        settings = self.session.settings
        picks = pick_rays(self.session.model, origin[None], direction[None], focal, settings)
        code = local_reason(picks.crop_depth, picks.crop_alpha, settings.min_alpha, self.session.reliability)[0]
        if code is not None:
            raise ArthrosplatError(f"refused: {REASONS[code]}; click a nearby point")
        # Depth relative to the current frame's typical depth, as for a pick in a frame.
        typical = float(np.nanmedian(self.session.view_depth(self.current_frame)))
        centre = settings.context_px
        c = picks.crop_depth[0, centre, centre] / max(float(picks.rendered_distance[0]), 1e-12)
        span = window_range(picks.crop_depth, self.session.reliability.edge_px)[:, centre, centre]
        features = pick_features(
            picks.spread, np.array([np.nan]), span, picks.cosine, picks.focal, picks.distance * c / typical
        )
        along, _ = self.session.reliability.sigma_model.relative_sigmas(features)
        return picks.points[0], float(along[0] * picks.distance[0])

    def handle_click(
        self,
        origin: np.ndarray,
        direction: np.ndarray,
        view: View | None = None,
        screen_pos: tuple[float, float] | None = None,
    ) -> dict[str, Any] | None:
        """Apply the selected tool to a click ray of the 3D view (world origin ``[3]``, direction ``[3]``)."""
        tool = str(self.tool.value)
        if tool in ("annotate (box)", "annotate (click)", "add to label (click)", "remove from label (click)"):
            view = view or self.current_view()
            if screen_pos is None:
                uv, _ = project_points(view.K, invert_pose(view.T_world_cam), (origin + direction)[None])
                point_px = uv[0]
            else:
                point_px = np.array([screen_pos[0] * view.width, screen_pos[1] * view.height])
            if tool == "annotate (box)":
                self.say("drag a box around the structure (a click is not a box)")
                return None
            if tool == "annotate (click)":
                return self.annotate_view(view, points=point_px[None], name=str(self.name_input.value))
            return self.edit_label(view, point_px, add=tool == "add to label (click)", name=str(self.name_input.value))
        point, sigma = self.pick(origin, direction, view)
        if tool == "landmark":
            name = str(self.name_input.value)
            before = next((m for m in self.session.landmarks() if m.get("name") == name), None)
            record = self.session.add_landmark(name, point, sigma=sigma)
            self._note_added("landmark", before, record, self.session.landmarks())
            self.say(f"landmark **{record['name']}** at {np.round(point, 4).tolist()}")
            self._records_changed()
            return record
        self.pending.append(np.concatenate([point, [sigma], direction / np.linalg.norm(direction)]))
        if len(self.pending) < 2:
            self.say("first point set; click the second")
            return None
        first, second = self.pending[:2]
        self.pending = []
        return self.measure_points(first, second, view, calibrate=tool == "calibrate")

    def measure_points(
        self, first: np.ndarray, second: np.ndarray, view: View | None, calibrate: bool = False
    ) -> dict[str, Any]:
        """Distances between two picks of the 3D view (``[x, y, z, σ, dx, dy, dz]`` each); shown, drawn
        and saved (``calibrate``: then the scale is set from it, ``known length``)."""
        from arthrosplat.ar.geodesic import surface_geodesic
        from arthrosplat.ar.measure import euclidean_with_sigma, geodesic_sigma
        from arthrosplat.ar.model import render_depth

        p1, p2, s1, s2, r1, r2 = first[:3], second[:3], first[3], second[3], first[4:], second[4:]
        scale = self.session.scale
        d, ds = euclidean_with_sigma(p1[None], p2[None], r1[None], r2[None], np.array([s1]), np.array([s2]))
        model = self.session.reliability.sigma_model
        ds = model.length_sigma(ds, d)
        record: dict[str, Any] = {
            "euclidean": scale.apply(d[0]),
            "euclidean_sigma": scale.apply(ds[0]),
            "geodesic": None,
            "unit": scale.unit,
            "scale_source": scale.source,
            "mm_per_unit": scale.mm_per_unit,
            "p1": p1.tolist(),
            "p2": p2.tolist(),
            "p1_sigma": float(s1),
            "p2_sigma": float(s2),
            "point_unit": "run",
            "source": "viewer",
        }
        view = view or self.current_view()
        depth, _ = render_depth(self.session.model, view.T_world_cam, view.K, view.width, view.height)
        path = surface_geodesic(depth, view.K, view.T_world_cam, p1, p2)
        if path is not None:
            record.update(
                geodesic=scale.apply(path.length),
                geodesic_sigma=scale.apply(
                    float(
                        model.length_sigma(
                            np.asarray(geodesic_sigma(path.start_tangent, path.end_tangent, r1, r2, s1, s2)),
                            np.asarray(path.length),
                        )
                    )
                ),
                geodesic_path=path.points.tolist(),
            )
        return self._keep_measurement(record, calibrate=calibrate)

    def _keep_measurement(self, record: dict[str, Any], calibrate: bool) -> dict[str, Any]:
        """Save a measurement (undoable), show it, and with ``calibrate`` set the scale from it."""
        self.last_measurement = record
        (saved,) = self.session.save_measurements([record])
        self._note_added("measurement", None, saved, self.session.measurements())
        self.say(f"measured: {measurement_text(record)}")
        if calibrate:
            self.set_scale(float(self.length_input.value))
        self._records_changed()
        return record

    def set_scale(self, length_mm: float) -> dict[str, Any]:
        """Calibrate the run from the last measurement's two points being ``length_mm`` apart."""
        if self.last_measurement is None:
            raise ArthrosplatError("measure the known length first (two clicks), then set the scale")
        record = self.session.calibrate_points(
            np.asarray(self.last_measurement["p1"]), np.asarray(self.last_measurement["p2"]), length_mm, source="viewer"
        )
        self.say(f"scale set: {record['mm_per_unit']:.4g} mm per unit")
        return record

    def annotate_view(self, view: View, *, box=None, points=None, name: str = "structure") -> dict[str, Any]:
        """Segment a prompt (box or points in ``view``'s pixels) on the rendered view and label its Gaussians."""
        import os

        import torch

        from arthrosplat.ar.annotate import grabcut_mask, sam_mask
        from arthrosplat.ar.model import render

        with torch.no_grad():
            out, alpha = render(self.session.model, view.T_world_cam, view.K, view.width, view.height, mode="RGB")
        image = np.round(np.clip(out[0].numpy(), 0, 1) * 255).astype(np.uint8)
        sam = os.environ.get("ARTHROSPLAT_SAM")
        if sam:
            mask = sam_mask(image, sam, box=box, points=points, device=self.session.device)
        else:
            mask = grabcut_mask(image, box=box, points=points, valid=alpha[0].numpy() > 0.5)
        if not mask.any():
            raise ArthrosplatError("no visible Gaussian under the selection")
        prompt = {
            "method": "sam" if sam else "grabcut",
            "view": "viewer",
            **({"box": list(map(float, box))} if box is not None else {}),
            **({"points": np.asarray(points, float).tolist()} if points is not None else {}),
        }
        # The same 3D segmentation as `arthrosplat annotate`: a new label, or one more prompt on it.
        from arthrosplat.ar.labels import EDIT_WEIGHT
        from arthrosplat.ar.store import check_name

        before = next((r for r in self.session.labels() if r.get("name") == check_name(name)), None)
        trimap = np.where(mask, 255, np.where(alpha[0].numpy() > 0.5, 0, 128)).astype(np.uint8)
        constraint = self.session.view_constraint(
            self.current_frame,
            trimap,
            "box" if box is not None else "points",
            EDIT_WEIGHT if before is not None else 1.0,
            view.T_world_cam,
            view.K,
        )
        record = self.session.segment_label(
            name, self.current_frame, view=constraint, prompt=prompt, mask_pixels=int(np.count_nonzero(mask))
        )
        return self._label_changed(before, record)

    def edit_label(self, view: View, point_px: np.ndarray, *, add: bool, name: str) -> dict[str, Any]:
        """An add / remove click (``view``'s pixels) on label ``name``: hard seeds, the label re-solved."""
        before = next((r for r in self.session.labels() if r.get("name") == name), None)
        record = self.session.click_edit_view(
            name,
            self.current_frame,
            view.T_world_cam,
            view.K,
            view.width,
            view.height,
            np.asarray(point_px, float)[None],
            add=add,
        )
        return self._label_changed(before, record)

    def _label_changed(self, before: dict[str, Any] | None, record: dict[str, Any]) -> dict[str, Any]:
        self._note_added("label", before, record, self.session.labels())
        self.say(f"label **{record['name']}**: {len(record['gaussians'])} Gaussians")
        self._records_changed()
        return record

    # --- the record list -----------------------------------------------------------------------
    def _note_added(
        self, kind: str, before: dict[str, Any] | None, record: dict[str, Any], records: list[dict[str, Any]]
    ) -> None:
        """Note a record the tools just wrote (replacing ``before``, or new) so that *undo* takes it back."""
        stored = jsonable(record, nonfinite_as_null=True)
        index = records.index(stored) if stored in records else len(records)
        self.editor.record(Edit(kind, before, stored, index))

    def refresh_records(self) -> None:
        """The record list in the panel (a table) and the choice of record to rename or delete."""
        listed: list[tuple[str, dict[str, Any]]] = []
        listed += [("measurement", r) for r in self.session.measurements()]
        listed += [("label", r) for r in self.session.labels()]
        listed += [("landmark", r) for r in self.session.landmarks()]
        self.listed = listed
        rows = [f"| {n + 1} | {kind} | {title} |" for n, (kind, title) in enumerate(self._titles(listed))]
        self.record_list.content = (
            "\n".join(["| # | kind | record |", "|---|---|---|", *rows])
            if rows
            else "*no measurements, labels or landmarks yet*"
        )
        options = tuple(f"{n + 1}. {kind}: {title}" for n, (kind, title) in enumerate(self._titles(listed)))
        self.record_choice.options = options or (NO_RECORD,)
        self.record_choice.value = options[-1] if options else NO_RECORD  # type: ignore[misc]  # viser's setter

    @staticmethod
    def _titles(listed: list[tuple[str, dict[str, Any]]]) -> list[tuple[str, str]]:
        titles = []
        for kind, record in listed:
            if kind == "measurement":
                name = f"**{record['name']}** " if record.get("name") else ""
                titles.append((kind, f"{name}{measurement_text(record)}"))
            elif kind == "label":
                titles.append((kind, f"**{record.get('name')}** ({len(record.get('gaussians', []))} Gaussians)"))
            else:
                titles.append((kind, f"**{record.get('name')}**"))
        return titles

    def chosen(self, choice: str) -> tuple[str, dict[str, Any]]:
        """The record a choice of the *record* dropdown names (``"3. measurement: …"``)."""
        number = choice.split(".", 1)[0]
        if not number.isdigit() or not 1 <= int(number) <= len(self.listed):
            raise ArthrosplatError("choose a record in the list first")
        return self.listed[int(number) - 1]

    def rename_record(self, choice: str, name: str) -> Edit:
        """Rename the chosen record (``choice``: an option of the *record* dropdown) to ``name``."""
        if not name.strip():
            raise ArthrosplatError("type the new name in *new name* first")
        kind, record = self.chosen(choice)
        edit = self.editor.rename(kind, record, name.strip())
        self.say(edit.describe())
        self._records_changed()
        return edit

    def delete_record(self, choice: str) -> Edit:
        """Delete the chosen record (``choice``: an option of the *record* dropdown); *undo* brings it back."""
        kind, record = self.chosen(choice)
        edit = self.editor.delete(kind, record)
        self.say(f"{edit.describe()} (*undo* brings it back)")
        self._records_changed()
        return edit

    def undo(self) -> Edit | None:
        """Take back the last change of the record list (an addition, rename or deletion)."""
        edit = self.editor.undo()
        self.say("nothing to undo" if edit is None else f"undone: {edit.inverse().describe()}")
        if edit is not None:
            self._records_changed()
        return edit

    def _records_changed(self) -> None:
        if any(kind == "label" for kind, _ in self.listed) or self.session.labels():
            self._draw_splats()
        self._draw_records_3d()
        self.refresh_records()
        self.show_frame(self.current_frame)

    # --- export ------------------------------------------------------------------------------
    @property
    def export_dir(self) -> Path:
        """``RUN/ar/export/``: what the viewer's export buttons write."""
        return self.paths.ar_dir / "export"

    def export_records(self) -> list[Path]:
        """The record list as ``records.csv`` (one row a record) and ``records.json`` (the records
        whole) in :attr:`export_dir`; returns their paths."""
        listed = [("measurement", r) for r in self.session.measurements()]
        listed += [("label", r) for r in self.session.labels()]
        listed += [("landmark", r) for r in self.session.landmarks()]
        columns = ["kind", "name", "text", "value", "sigma", "unit", "surface", "surface_sigma", "frame", "x", "y", "z"]
        table = io.StringIO()
        writer = csv.writer(table, lineterminator="\n")
        writer.writerow(columns)
        for kind, record in listed:
            point = record.get("point") or [None, None, None]
            if kind == "measurement":
                row = [
                    kind,
                    record.get("name", ""),
                    measurement_text(record),
                    record.get("euclidean"),
                    record.get("euclidean_sigma"),
                    "mm" if record.get("unit") == "mm" else "units",
                    record.get("geodesic"),
                    record.get("geodesic_sigma"),
                    record.get("frame"),
                ]
            else:
                text = f"{len(record.get('gaussians', []))} Gaussians" if kind == "label" else ""
                row = [kind, record.get("name", ""), text, None, None, None, None, None, record.get("frame")]
            writer.writerow(["" if value is None else value for value in row + list(point)])
        csv_path, json_path = self.export_dir / "records.csv", self.export_dir / "records.json"
        write_bytes_atomic(csv_path, table.getvalue().encode("utf-8"))
        write_json(json_path, jsonable([{"kind": k, **r} for k, r in listed], nonfinite_as_null=True))
        self.say(f"exported {len(listed)} record(s) to {csv_path} and {json_path.name}")
        return [csv_path, json_path]

    def screenshot(self) -> list[Path]:
        """The composed frame as shown (overlay, blend, side by side) as ``frame_NNNNNN.png`` in :attr:`export_dir`."""
        path = self.export_dir / f"frame_{self.current_frame:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, self.current_image)
        self.say(f"screenshot: {path}")
        return [path]

    def save(self) -> list[dict[str, Any]]:
        """Export every label's masks and overlay video (``ArRun.export_label``) and one overlay video of
        all labels and landmarks, ``overlay.mp4`` in :attr:`export_dir` (the records are saved as they change)."""
        import shutil
        import tempfile

        summaries = [self.session.export_label(record["name"]) for record in self.session.labels()]
        masks = {}
        for record in self.session.labels():
            try:
                masks[record["name"]] = self.session.render_label(self.session.label_ids(record))
            except ArthrosplatError:
                continue
        path = self.export_dir / "overlay.mp4"
        with tempfile.TemporaryDirectory(prefix="arthrosplat-overlay-") as scratch:
            # The encoder picks its container from the name: encode outside, then move in whole.
            video = self.session.write_overlay_video(Path(scratch) / "overlay.mp4", masks)
            with atomic_path(path) as tmp:
                shutil.copyfile(video, tmp)
        self.say(f"saved {len(summaries)} label(s) to {self.paths.annotations_dir}; overlay video {path}")
        return summaries


def _has_reported(client) -> bool:
    """Whether a browser has sent its first camera report (viser asserts on its camera before it)."""
    try:
        return client.camera.update_timestamp > 0
    except AssertionError:
        return False


def measurement_text(record: dict[str, Any]) -> str:
    """A measurement for people: ``35.4 ± 2.1 mm (surface 38.1 ± 2.3 mm)``, or why it was refused."""
    if record.get("euclidean") is None:
        return f"refused ({record['reason']})" if record.get("reason") else "no surface"
    unit = str(record.get("unit"))
    value = float(record["euclidean"])
    sigma = float(record.get("euclidean_sigma") or 0.0)
    sigma = sigma if sigma > 1e-6 * abs(value) else 0.0  # round-off, not uncertainty
    text = format_length(value, sigma, unit)
    if record.get("geodesic") is not None:
        surface_sigma = float(record.get("geodesic_sigma") or 0.0)
        surface_sigma = surface_sigma if surface_sigma > 1e-6 * abs(float(record["geodesic"])) else 0.0
        text += f" (surface {format_length(float(record['geodesic']), surface_sigma, unit)})"
    return text
