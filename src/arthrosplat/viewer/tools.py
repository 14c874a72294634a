"""The tools: what a click or a drag does, on the frame (the scope's view) or as a ray in the free
3D view; measure, landmark, annotate (box, click), grow or shrink a label, calibrate.

Each tool is a method taking plain arrays (a frame pixel, a click's world ray, a box in a view's
pixels), so it can be driven without a browser; on the frame it works exactly as the CLI does
(``ArRun.measure``, ``ArRun.landmark_at``, a box or points prompt on the scope's view).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from arthrosplat.ar.picking import pick_rays
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, project_points
from arthrosplat.viewer.overlay import measurement_text
from arthrosplat.viewer.records import RecordList
from arthrosplat.viewer.view import View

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


class ViewerTools(RecordList):
    """The tools of the *tools* folder, applied to the current frame or the free 3D view."""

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
