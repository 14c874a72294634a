"""Checked picking: every pick judged on what the model itself shows before it is answered.

:class:`PickChecker` refuses input pixels outside the image or the field of view
(:meth:`~PickChecker.check_in_view`), and turns input pixels into :class:`~arthrosplat.ar.uncertainty.CheckedPicks`
(:meth:`~PickChecker.pick_checked`): the local checks (hole, translucent, edge, specular) with a snap
to the nearest reliable pixel, the multi-view check with a move to the surface layer the nearby views
agree on, and the calibrated σ along and across the ray (``ar.uncertainty``, ``docs/ar.md``).
"""

from __future__ import annotations

import numpy as np

from arthrosplat.ar.context import RunContext
from arthrosplat.ar.picking import SurfacePicks, pick_pixels
from arthrosplat.ar.uncertainty import (
    CheckedPicks,
    local_reason,
    pick_features,
    reliable_pixels,
    snap_offsets,
    view_disagreement,
    window_range,
)
from arthrosplat.errors import ArthrosplatError


class PickChecker:
    """Picks on the run of ``context`` (its model, poses and camera; its ``settings`` and ``reliability``)."""

    def __init__(self, context: RunContext) -> None:
        self.context = context

    def check_in_view(self, uv_input: np.ndarray) -> None:
        """Refuse input pixels ``uv_input [P, 2]`` outside the image or the scope's field of view,
        saying so (they are what the user gave, not a hole in the model)."""
        run = self.context
        native = run.mapping.native
        uv = run.mapping.to_working(uv_input)
        for (u, v), (x, y) in zip(np.asarray(uv_input, np.float64).reshape(-1, 2), uv):
            if not (0 <= u < native.width and 0 <= v < native.height):
                raise ArthrosplatError(f"pixel ({u:g}, {v:g}) is outside the image ({native.width}×{native.height})")
            col, row = int(np.floor(x)), int(np.floor(y))
            H, W = run.fov_mask.shape
            if not (0 <= col < W and 0 <= row < H and run.fov_mask[row, col]):
                raise ArthrosplatError(f"pixel ({u:g}, {v:g}) is outside the field of view (the scope's disc)")

    def pick(self, frame: int, uv_input: np.ndarray) -> SurfacePicks:
        """Visible surface points at input pixels ``uv_input [P, 2]`` of input frame ``frame``."""
        run = self.context
        uv = run.mapping.to_working(uv_input)
        return pick_pixels(run.model, run.pose(frame), run.camera.K, uv, run.settings)

    def pick_checked(self, frame: int, uv_input: np.ndarray) -> CheckedPicks:
        """Judged picks at input pixels ``uv_input [P, 2]`` of ``frame``: each answered (perhaps snapped
        to a reliable pixel within ``snap_px``) with its calibrated σ, or refused with a reason code."""
        run = self.context
        rel = run.reliability
        uv = run.mapping.to_working(np.asarray(uv_input, dtype=np.float64).reshape(-1, 2))
        pose = run.pose(frame)
        picks = pick_pixels(run.model, pose, run.camera.K, uv, run.settings)
        # What the tool would answer without the checks (the evaluation's "before").
        raw = picks.points.copy()
        outside = self._crop_outside(frame, uv)
        centre = run.settings.context_px
        codes = local_reason(
            picks.crop_depth, picks.crop_alpha, run.settings.min_alpha, rel, outside[:, centre, centre]
        )
        snapped = np.full((len(uv), 2), np.nan)
        snap_code: list[str | None] = [None] * len(uv)
        refused = [p for p, c in enumerate(codes) if c is not None]
        if refused:
            reliable = reliable_pixels(picks.crop_depth[refused], picks.crop_alpha[refused], rel, outside[refused])
            offsets = snap_offsets(reliable, rel.snap_px)
            movable = [p for p, o in zip(refused, offsets) if np.isfinite(o).all()]
            if movable:
                snapped[movable] = offsets[np.isfinite(offsets).all(axis=1)]
                again = pick_pixels(run.model, pose, run.camera.K, uv[movable] + snapped[movable], run.settings)
                again_codes = local_reason(
                    again.crop_depth,
                    again.crop_alpha,
                    run.settings.min_alpha,
                    rel,
                    self._crop_outside(frame, uv[movable] + snapped[movable])[:, centre, centre],
                )
                for j, p in enumerate(movable):
                    if again_codes[j] is None:
                        snap_code[p], codes[p] = codes[p], None
                        _replace(picks, p, again, j)
                    else:
                        snapped[p] = np.nan
        views = np.full(len(uv), np.nan)
        free_space = np.full(len(uv), np.nan)
        others = run.nearby_frames(frame)
        depths, poses = np.zeros((0, 1, 1)), np.zeros((0, 4, 4))
        if others and picks.valid.any():
            depths = np.stack([run.view_depth(f) for f in others])
            poses = np.stack([run.pose(f) for f in others])
            views, free_space = view_disagreement(picks.points, poses, run.camera.K, depths, rel.max_views_px_margin)
        relayered = np.zeros(len(uv), dtype=bool)
        for p in range(len(uv)):
            if codes[p] is None and views[p] > rel.max_views:
                # A floater (or a second layer) owns the pixel in this view only: take the other
                # layer of the pixel that the nearby views do agree on, if there is one.
                alternative = self._agreeing_layer(picks, p, others, depths, poses)
                if alternative is None:
                    codes[p] = "views"
                    continue
                t, views[p] = alternative
                picks.points[p] = picks.origins[p] + t * picks.directions[p]
                picks.distance[p] = t
                relayered[p] = True
                snap_code[p] = "views"
        points = picks.points.copy()
        span = window_range(picks.crop_depth, rel.edge_px)[:, centre, centre]
        # Depth relative to the frame's typical depth (the expected-depth map's median, along the ray).
        typical = float(np.nanmedian(run.view_depth(frame))) if np.isfinite(run.view_depth(frame)).any() else np.nan
        far = (
            picks.distance
            * (picks.crop_depth[:, centre, centre] / np.maximum(picks.rendered_distance, 1e-12))
            / typical
        )
        features = pick_features(picks.spread, views, span, picks.cosine, picks.focal, far)
        along, lateral = rel.sigma_model.relative_sigmas(features)
        refused_rows = np.array([c is not None for c in codes], dtype=bool)
        points[refused_rows] = np.nan
        return CheckedPicks(
            points,
            raw,
            picks.directions,
            picks.distance,
            along * picks.distance,
            lateral * picks.distance,
            features,
            codes,
            snapped,
            uv + np.nan_to_num(snapped),
            snap_code,
            picks.alpha,
            free_space,
            relayered,
        )

    def _agreeing_layer(
        self, picks: SurfacePicks, p: int, frames: list[int], depths: np.ndarray, poses: np.ndarray
    ) -> tuple[float, float] | None:
        """``(distance, disagreement)`` of the layer of pick ``p`` other than its own that the nearby
        views agree on best (within ``max_views``; layers of ≥ 0.05 weight), else ``None``."""
        rel = self.context.reliability
        own = picks.distance[p]
        layers = [
            t for t, w in picks.layers[p] if w >= 0.05 and abs(t - own) > self.context.settings.layer_tolerance * own
        ]
        if not layers or not frames:
            return None
        t = np.array(layers)
        candidates = picks.origins[p] + t[:, None] * picks.directions[p]
        disagreement, _ = view_disagreement(candidates, poses, self.context.camera.K, depths, rel.max_views_px_margin)
        if not np.isfinite(disagreement).any():
            return None
        best = int(np.nanargmin(disagreement))
        return (float(t[best]), float(disagreement[best])) if disagreement[best] <= rel.max_views else None

    def _crop_outside(self, frame: int, uv: np.ndarray) -> np.ndarray:
        """``[P, S, S]`` bool: the crop pixels that are specular or outside the field of view."""
        half = self.context.settings.context_px
        bad = self.context.specular(frame) | ~self.context.fov_mask
        H, W = bad.shape
        cols = np.floor(uv[:, 0]).astype(np.int64)[:, None] + np.arange(-half, half + 1)[None]
        rows = np.floor(uv[:, 1]).astype(np.int64)[:, None] + np.arange(-half, half + 1)[None]
        inside = ((rows >= 0) & (rows < H))[:, :, None] & ((cols >= 0) & (cols < W))[:, None, :]
        out = bad[np.clip(rows, 0, H - 1)[:, :, None], np.clip(cols, 0, W - 1)[:, None, :]]
        return out | ~inside


def _replace(picks: SurfacePicks, row: int, other: SurfacePicks, other_row: int) -> None:
    """Put ``other``'s pick ``other_row`` into ``picks`` at ``row`` (a snap), array by array."""
    for name in (
        "points",
        "sigma",
        "origins",
        "directions",
        "distance",
        "rendered_distance",
        "alpha",
        "neighbours",
        "spread",
        "cosine",
        "crop_depth",
        "crop_alpha",
        "focal",
    ):
        getattr(picks, name)[row] = getattr(other, name)[other_row]
    picks.gaussians[row] = other.gaussians[other_row]
    picks.layers[row] = other.layers[other_row]
