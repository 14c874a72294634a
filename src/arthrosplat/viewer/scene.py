"""The free 3D view's scene: the splats (tinted by the labels), the camera path, the keyframes'
frustums, and the landmarks and measurements in 3D, their labels placed apart.

Everything here is hidden while the scope's view is shown (the model is in the composed frame
then); viser 1.1.1 still composites hidden splats, so the splat node is removed, not hidden.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, project_points, rotmat_to_quat_wxyz
from arthrosplat.viewer.overlay import MEASUREMENT_COLOUR, measurement_text
from arthrosplat.viewer.state import ViewerState

if TYPE_CHECKING:
    import viser


class FreeScene(ViewerState):
    """The scene nodes of the free 3D view, drawn from the session's model, poses and records."""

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
