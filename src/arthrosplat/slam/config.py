"""Settings of the SLAM stage (kept free of heavy imports: the CLI reads the defaults here)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SlamConfig:
    """Every setting of the SLAM stage (recorded in the stage record; a change reruns the stage).

    Attributes:
        max_points: tracks kept per frame; new corners are sampled at keyframes up to this number.
        min_point_distance_px: least distance between two tracks (and of a new corner to a track).
        illumination: photometric normalisation before tracking, ``local`` / ``scope`` / ``clahe``
            / ``none`` (``tracking.normalise_illumination``; ``local`` measured best, docs/slam.md).
        lk_window, lk_levels: Lucas–Kanade window size (px) and pyramid levels.
        fb_threshold_px: forward–backward tracking error above which a track ends.
        border_px: tracks end this close to the field-of-view edge.
        pnp_threshold_px: PnP-RANSAC inlier threshold.
        min_pnp_inliers: fewest inliers for a pose; below it the frame counts as lost.
        keyframe_similarity: a keyframe is made when less than this share of the last keyframe's
            tracks is still tracked (the paper's point-set similarity).
        keyframe_motion_px: ... or when the shared tracks moved more than this on average since
            the last keyframe (the authors' fork's criterion).
        keyframe_min_gap: frames at least between two keyframes.
        init_min_median_parallax_deg: median parallax the two-view initialisation needs.
        min_parallax_deg: least parallax for triangulating a point.
        ba_window: keyframes optimised by the local bundle adjustment (older ones fixed).
        ba_iterations, global_ba_iterations: trust-region iterations of local and global BA.
        huber_px: Huber threshold of bundle adjustment, pixels.
        max_reprojection_px: observations beyond this error after BA are dropped; points left
            with fewer than two are removed.
        dark_threshold: frames whose mean grey level (0–255) in the field of view is below this
            are skipped as ``dark``.
        blur_ratio: frames whose Laplacian variance is below this share of the recent median are
            skipped as ``blurred``.
        relocalise_keyframes: recent keyframes tried, newest first, when tracking fails.
        reinit_after: consecutive lost frames after which a new map is started.
        seed: seed of the RANSAC samplers.
    """

    max_points: int = 800
    min_point_distance_px: float = 8.0
    illumination: str = "local"
    lk_window: int = 21
    lk_levels: int = 3
    fb_threshold_px: float = 0.5
    border_px: int = 6
    pnp_threshold_px: float = 2.0
    min_pnp_inliers: int = 30
    keyframe_similarity: float = 0.7
    keyframe_motion_px: float = 15.0
    keyframe_min_gap: int = 1
    init_min_median_parallax_deg: float = 2.0
    min_parallax_deg: float = 1.0
    ba_window: int = 10
    ba_iterations: int = 15
    global_ba_iterations: int = 50
    huber_px: float = 2.0
    max_reprojection_px: float = 3.0
    dark_threshold: float = 12.0
    blur_ratio: float = 0.15
    relocalise_keyframes: int = 3
    reinit_after: int = 10
    seed: int = 0

    def validate(self) -> None:
        """Raise ``ArthrosplatError`` naming the first unusable setting."""
        from arthrosplat.errors import ArthrosplatError

        checks = [
            (self.max_points >= 50, f"max_points must be at least 50, got {self.max_points}"),
            (self.illumination in ("local", "scope", "clahe", "none"),
             f"illumination must be local, scope, clahe or none, got {self.illumination!r}"),
            (0.0 <= self.keyframe_similarity <= 1.0,
             f"keyframe_similarity must be within 0..1, got {self.keyframe_similarity}"),
            (self.keyframe_motion_px > 0, f"keyframe_motion_px must be positive, got {self.keyframe_motion_px}"),
            (self.ba_window >= 2, f"ba_window must be at least 2 keyframes, got {self.ba_window}"),
            (self.pnp_threshold_px > 0, f"pnp_threshold_px must be positive, got {self.pnp_threshold_px}"),
            (self.min_pnp_inliers >= 6, f"min_pnp_inliers must be at least 6, got {self.min_pnp_inliers}"),
            (self.lk_window >= 5 and self.lk_levels >= 0, "lk_window must be ≥ 5 px and lk_levels ≥ 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise ArthrosplatError(f"slam: {message}")
