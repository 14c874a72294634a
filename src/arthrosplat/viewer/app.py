"""The viser app: the model, the camera path, the input frame with its AR overlay, and the tools.

Every tool is a method of :class:`ViewerApp` taking plain arrays (a click's world ray, a box
in a view's pixels), so it can be driven without a browser; the viser callbacks only translate a
browser event into such a call. Viser reports a click as a ray (origin, direction) and no hit
point: the ray is intersected with the model by ``arthrosplat.ar.picking.pick_rays`` — the
visible surface, rendered, not the splat whose centre is nearest.

Views from the browser: viser's camera follows OpenCV's axes (+z forward, +y down), its
``wxyz``/``position`` are camera→world, ``fov`` is vertical; a view is rendered at most
``VIEW_LONG_SIDE`` pixels on its long side for the tools that need one (annotation by box, the
geodesic of a measurement made in the 3D view).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.ar.picking import pick_rays
from arthrosplat.ar.session import LIGHTINGS, ArRun
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, make_pose, project_points, quat_wxyz_to_rotmat, rotmat_to_quat_wxyz
from arthrosplat.run import RunPaths
from arthrosplat.viewer.access import TOKEN_PARAMETER, AccessGuard, start_guarded_server

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)

VIEW_LONG_SIDE = 320
TOOLS = ("measure", "landmark", "annotate (click)", "add to label (click)", "remove from label (click)", "calibrate")
DISPLAYS = ("input + overlay", "side by side", "blend")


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
        from arthrosplat.viewer.address import check_listen_address

        check_listen_address(host, port)
        self.paths = paths
        self.session = ArRun(paths, device=device)
        self.lock = threading.RLock()
        self.pending: list[np.ndarray] = []
        self.last_measurement: dict[str, Any] | None = None
        self.indices, self.poses = self.session.trajectory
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
        self.show_frame(int(self.indices[0]))
        log.info("viewer: %d Gaussians, %d registered frames, %s", len(self.session.model), len(self.indices), self.url)

    @property
    def url(self) -> str:
        """The address to open: the page, with this start's token (without it, 403)."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}/?{TOKEN_PARAMETER}={self.access.token}"

    def stop(self) -> None:
        self.server.stop()

    # --- scene ---------------------------------------------------------------------------
    def _add_scene(self) -> None:
        model = self.session.model
        self.extent = float(np.linalg.norm(np.ptp(self.poses[:, :3, 3], axis=0))) or float(
            np.median(np.linalg.norm(model.means.numpy() - self.poses[0, :3, 3], axis=1))
        )
        self._draw_splats()
        centres = self.poses[:, :3, 3]
        if len(centres) > 1:
            segments = np.stack([centres[:-1], centres[1:]], axis=1)
            self.server.scene.add_line_segments(
                "/camera_path", segments, (255, 200, 0), thickness=2.0, thickness_units="screen"
            )
        camera = self.session.camera
        fov = 2 * np.arctan(camera.height / (2 * camera.fy))
        self.frustum_fov, self.frustum_aspect = float(fov), camera.width / camera.height
        keyframes = self._keyframe_indices()
        frustum_scale = 0.05 * max(self.extent, 1e-6)
        for index in keyframes:
            row = int(np.nonzero(self.indices == index)[0][0])
            T = self.poses[row]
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
        self.current_frustum: viser.CameraFrustumHandle | None = None
        self.frustum_scale = frustum_scale
        for mark in self.session.landmarks():
            self._draw_landmark(mark)
        for number, record in enumerate(self.session.measurements()[-20:]):
            if record.get("p1") and record.get("p2"):
                self._draw_measurement(record, f"saved{number}")
        # Start behind the first camera, looking at the model's centre: model, path and frustums in view.
        first = self.poses[0]
        centre = np.median(model.means.numpy().astype(np.float64), axis=0)
        distance = float(np.linalg.norm(centre - first[:3, 3])) or 1.0
        self.server.initial_camera.position = tuple(centre - first[:3, 2] * 2.0 * distance)
        self.server.initial_camera.look_at = tuple(centre)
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
        model = self.session.model
        self.splats = self.server.scene.add_gaussian_splats(
            "/model",
            centers=model.means.numpy().astype(np.float32),
            covariances=model.covariances().astype(np.float32),
            rgbs=self.splat_colours().astype(np.float32),
            opacities=model.opacities.numpy().astype(np.float32)[:, None],
        )

    def _draw_landmark(self, mark: dict[str, Any]) -> None:
        radius = 0.01 * max(self.extent, 1e-6)
        self.server.scene.add_icosphere(
            f"/landmarks/{mark['name']}", radius=radius, color=tuple(mark["color"]), position=tuple(mark["point"])
        )
        self.server.scene.add_label(f"/landmarks/{mark['name']}/label", mark["name"])

    def _draw_measurement(self, record: dict[str, Any], name: str) -> None:
        p1, p2 = np.asarray(record["p1"], float), np.asarray(record["p2"], float)
        path = np.asarray(record.get("geodesic_path") or [p1, p2], float)
        segments = np.stack([path[:-1], path[1:]], axis=1)
        self.server.scene.add_line_segments(
            f"/measurements/{name}", segments, (0, 255, 120), thickness=3.0, thickness_units="screen"
        )
        self.server.scene.add_label(
            f"/measurements/{name}/label", _distance_text(record), position=tuple(0.5 * (p1 + p2))
        )

    # --- gui -----------------------------------------------------------------------------
    def _add_gui(self) -> None:
        gui = self.server.gui
        self.frame_slider = gui.add_slider("frame", min=0, max=max(0, len(self.indices) - 1), step=1, initial_value=0)
        self.display = gui.add_dropdown("display", DISPLAYS, initial_value=DISPLAYS[0])
        # A run trained with the scope's light model renders either as the scope saw the frame
        # or as the evenly lit tissue splat.ply holds; without the model both are the SH colours.
        self.lighting = gui.add_dropdown(
            "rendered view lighting", LIGHTINGS, initial_value=LIGHTINGS[0], disabled=self.session.photometric is None
        )
        self.frame_image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="input frame")
        self.tool = gui.add_dropdown("click tool", TOOLS, initial_value=TOOLS[0])
        self.name_input = gui.add_text("name", initial_value="structure")
        self.length_input = gui.add_number("known length (mm)", initial_value=10.0, min=0.0)
        scale_button = gui.add_button("set scale from last measurement")
        save_button = gui.add_button("save (export label masks + overlay video)")
        self.status = gui.add_markdown(self._scale_text())

        @self.frame_slider.on_update
        def _(_event) -> None:
            self.show_frame(int(self.indices[int(self.frame_slider.value)]))

        @self.display.on_update
        def _(_event) -> None:
            self.show_frame(self.current_frame)

        @self.lighting.on_update
        def _(_event) -> None:
            self.show_frame(self.current_frame)

        @scale_button.on_click
        def _(_event) -> None:
            self._guard(lambda: self.set_scale(float(self.length_input.value)))

        @save_button.on_click
        def _(_event) -> None:
            self._guard(self.save)

        @self.server.scene.on_click()
        def _(event) -> None:
            view = self._client_view(event.client)
            self._guard(
                lambda: self.handle_click(
                    np.asarray(event.ray_origin), np.asarray(event.ray_direction), view, screen_pos=event.screen_pos
                )
            )

        @self.server.scene.on_rect_select()
        def _(event) -> None:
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

    # --- frame view ----------------------------------------------------------------------
    def compose_frame(self, frame: int, display: str = DISPLAYS[0], lighting: str = LIGHTINGS[0]) -> np.ndarray:
        """The input frame ``[h, w, 3]`` (or two side by side) with labels, landmarks and measurements.

        ``display``: one of ``DISPLAYS``; the rendered view (side by side, blend) is lit as
        ``lighting`` says (``arthrosplat.ar.session.LIGHTINGS``).
        """
        from arthrosplat.ar.annotate import overlay, project_landmarks

        session = self.session
        camera = session.camera
        image = session.frame_image(frame)
        T = session.pose(frame)
        layers = []
        for record in session.labels():
            try:
                ids = session.label_ids(record)
            except ArthrosplatError:
                continue
            layers.append((session.render_label(ids, np.array([frame]))[1][0], record["color"]))
        marks = session.landmarks()
        markers = []
        if marks:
            uv, visible = project_landmarks(
                session.model, np.array([m["point"] for m in marks]), T[None], camera.K, camera.width, camera.height
            )
            markers = [(uv[0, j, 0], uv[0, j, 1], m["color"], m["name"]) for j, m in enumerate(marks) if visible[0, j]]
        lines = []
        for record in session.measurements()[-20:] + ([self.last_measurement] if self.last_measurement else []):
            if record and record.get("p1") and record.get("p2"):
                uv, z = project_points(camera.K, invert_pose(T), np.array([record["p1"], record["p2"]], float))
                if np.isfinite(uv).all() and (z > 0).all():
                    lines.append((tuple(uv[0]), tuple(uv[1]), (0, 255, 120), _distance_text(record)))
        shown = overlay(image, layers, markers, lines)
        if display == DISPLAYS[0]:
            return shown
        rendered = session.render_frame(frame, lighting)
        if display == DISPLAYS[1]:
            return np.concatenate([shown, rendered], axis=1)
        return np.round(0.5 * shown.astype(np.float32) + 0.5 * rendered).astype(np.uint8)

    def show_frame(self, frame: int) -> None:
        """Put frame ``frame`` (with its overlay) in the panel and on its frustum in the scene."""
        with self.lock:
            self.current_frame = int(frame)
            image = self.compose_frame(self.current_frame, str(self.display.value), str(self.lighting.value))
            self.frame_image.image = image
            T = self.session.pose(frame)
            self.current_frustum = self.server.scene.add_camera_frustum(
                "/current_frame",
                fov=self.frustum_fov,
                aspect=self.frustum_aspect,
                scale=2 * self.frustum_scale,
                color=(255, 80, 80),
                image=image[:, : self.session.camera.width],
                wxyz=rotmat_to_quat_wxyz(T[:3, :3]),
                position=T[:3, 3],
            )

    def current_view(self) -> View:
        camera = self.session.camera
        return View(self.session.pose(self.current_frame), camera.K, camera.width, camera.height)

    # --- tools ---------------------------------------------------------------------------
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
        """Apply the selected click tool to a click ray (world origin ``[3]``, direction ``[3]``)."""
        tool = str(self.tool.value)
        if tool in ("annotate (click)", "add to label (click)", "remove from label (click)"):
            view = view or self.current_view()
            if screen_pos is None:
                uv, _ = project_points(view.K, invert_pose(view.T_world_cam), (origin + direction)[None])
                point_px = uv[0]
            else:
                point_px = np.array([screen_pos[0] * view.width, screen_pos[1] * view.height])
            if tool == "annotate (click)":
                return self.annotate_view(view, points=point_px[None], name=str(self.name_input.value))
            return self.edit_label(view, point_px, add=tool == "add to label (click)", name=str(self.name_input.value))
        point, sigma = self.pick(origin, direction, view)
        if tool == "landmark":
            record = self.session.add_landmark(str(self.name_input.value), point, sigma=sigma)
            self._draw_landmark(record)
            self.say(f"landmark **{record['name']}** at {np.round(point, 4).tolist()}")
            self.show_frame(self.current_frame)
            return record
        self.pending.append(np.concatenate([point, [sigma], direction / np.linalg.norm(direction)]))
        if len(self.pending) < 2:
            self.say("first point set; click the second")
            return None
        first, second = self.pending[:2]
        self.pending = []
        record = self.measure_points(first, second, view)
        if tool == "calibrate":
            self.set_scale(float(self.length_input.value))
        return record

    def measure_points(self, first: np.ndarray, second: np.ndarray, view: View | None) -> dict[str, Any]:
        """Distances between two picks (``[x, y, z, σ, dx, dy, dz]`` each); shown, drawn and saved."""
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
        self.last_measurement = record
        self.session.save_measurements([record])
        self._draw_measurement(record, "last")
        self.say(f"measured: {_distance_text(record)}")
        self.show_frame(self.current_frame)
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
        from arthrosplat.ar.session import EDIT_WEIGHT, check_name

        exists = any(r.get("name") == check_name(name) for r in self.session.labels())
        trimap = np.where(mask, 255, np.where(alpha[0].numpy() > 0.5, 0, 128)).astype(np.uint8)
        constraint = self.session.view_constraint(
            self.current_frame,
            trimap,
            "box" if box is not None else "points",
            EDIT_WEIGHT if exists else 1.0,
            view.T_world_cam,
            view.K,
        )
        record = self.session.segment_label(
            name, self.current_frame, view=constraint, prompt=prompt, mask_pixels=int(np.count_nonzero(mask))
        )
        return self._label_changed(record)

    def edit_label(self, view: View, point_px: np.ndarray, *, add: bool, name: str) -> dict[str, Any]:
        """An add / remove click (``view``'s pixels) on label ``name``: hard seeds, the label re-solved."""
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
        return self._label_changed(record)

    def _label_changed(self, record: dict[str, Any]) -> dict[str, Any]:
        self._draw_splats()
        self.show_frame(self.current_frame)
        self.say(f"label **{record['name']}**: {len(record['gaussians'])} Gaussians")
        return record

    def save(self) -> list[dict[str, Any]]:
        """Export every label's masks and overlay video (the JSON state is saved as it changes)."""
        summaries = [self.session.export_label(record["name"]) for record in self.session.labels()]
        self.say(f"saved {len(summaries)} label(s) to {self.paths.annotations_dir}")
        return summaries


def _distance_text(record: dict[str, Any]) -> str:
    unit = "mm" if record.get("unit") == "mm" else "units"
    if record.get("euclidean") is None:
        return f"refused ({record['reason']})" if record.get("reason") else "no surface"
    sigma = float(record.get("euclidean_sigma") or 0.0)
    sigma = sigma if sigma > 1e-6 * abs(record["euclidean"]) else 0.0  # round-off, not uncertainty
    text = f"{record['euclidean']:.3g} ± {sigma:.1g} {unit}"
    if record.get("geodesic") is not None:
        text += f" (surface {record['geodesic']:.3g} {unit})"
    return text
