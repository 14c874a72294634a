"""Settings of the SLAM stage, and the flags of those the command line sets (declared once, here).

Kept free of heavy imports: ``arthrosplat slam --help`` builds its options from these fields'
:func:`~arthrosplat.options.flag` metadata (``slam/cli.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from arthrosplat.options import ConfigError, flag

#: The values of ``--illumination`` (``tracking.normalise_illumination``).
ILLUMINATIONS = ("local", "scope", "clahe", "none")


@dataclass(frozen=True)
class SlamConfig:
    """Every setting of the SLAM stage (recorded in the stage record; a change reruns the stage).

    Frozen: derive a variant with ``dataclasses.replace(conf, field=value)``. Construction
    validates (:meth:`validate`), so an unusable setting fails before any work starts, with a
    :class:`~arthrosplat.options.ConfigError` (a ``ValueError`` that the CLI prints as one line).
    The fields with :func:`~arthrosplat.options.flag` metadata are the command-line options
    (``slam/cli.py``).

    Attributes:
        max_points: tracks kept per frame; new corners are sampled at keyframes up to this number.
        min_point_distance_px: least distance between two tracks (and of a new corner to a track).
        resample_min_missing_share: new corners are sampled at a keyframe only when more than this
            share of ``max_points`` is missing.
        illumination: photometric normalisation before tracking, ``local`` / ``scope`` / ``clahe``
            / ``none`` (``tracking.normalise_illumination``; ``local`` measured best, docs/slam.md).
        exclude_speculars: no track starts or stays on a specular highlight
            (``tracking.excluded_pixels``). Off by default: on small frames it costs the two-view
            initialisation its margin (docs/slam.md, "Specular highlights"). The user's ignore masks
            (``--masks``) are always honoured.
        lk_window, lk_levels: Lucas–Kanade window size (px) and pyramid levels.
        fb_threshold_px: forward–backward tracking error above which a track ends.
        border_px: tracks end this close to the field-of-view edge.
        prediction_min_points: fewest tracked map points for the constant-velocity pose
            prediction to guide the tracker (else tracks start from their previous position).
        pnp_threshold_px: PnP-RANSAC inlier threshold.
        min_pnp_inliers: fewest inliers for a pose; below it the frame counts as lost.
        keyframe_similarity: a keyframe is made when less than this share of the last keyframe's
            tracks is still tracked (the paper's point-set similarity).
        keyframe_motion_px: ... or when the shared tracks moved more than this on average since
            the last keyframe (the authors' fork's criterion).
        keyframe_min_map_points: ... or when fewer tracks than this have a map point.
        keyframe_min_gap: frames at least between two keyframes.
        init_min_tracks: the initialisation reference is restarted when fewer of its tracks than
            this survive ...
        init_min_track_share: ... or less than this share of them.
        init_min_displacement_px: median track displacement from the reference before a
            two-view initialisation is tried.
        init_threshold_px: RANSAC inlier threshold of the two-view initialisation (essential matrix).
        init_min_points: fewest triangulated points a two-view initialisation must give.
        init_min_median_parallax_deg: median parallax the two-view initialisation needs.
        min_parallax_deg: least parallax for triangulating a point.
        ba_window: keyframes optimised by the local bundle adjustment (older ones fixed).
        ba_iterations, global_ba_iterations: trust-region iterations of local and global BA.
        global_ba_refine_iterations: iterations of the second global BA, after the first one's
            outlier filter.
        ba_tolerance: a local BA stops once a step lowers the robust cost by less than this share
            (it is redone at the next keyframe anyway).
        global_ba_tolerance: the same for a BA over all keyframes (initialisation, final).
        huber_px: Huber threshold of bundle adjustment, pixels.
        max_reprojection_px: observations beyond this error after BA are dropped; points left
            with fewer than two are removed.
        dark_threshold: frames whose mean grey level (0–255) in the field of view is below this
            are skipped as ``dark``.
        blur_ratio: frames whose Laplacian variance is below this share of the recent median are
            skipped as ``blurred``.
        blur_history: good frames whose Laplacian variance makes that recent median.
        blur_min_history: frames needed in that history before the blur test applies.
        relocalise_keyframes: recent keyframes tried, newest first, when tracking fails.
        relocalise_descriptors: when that fails too, match SIFT descriptors of the frame's grid pixels
            to those every keyframe stored for its map points and solve PnP-RANSAC
            (``slam.relocalise``): this recovers views that turned or jumped too far for tracking.
        descriptor_size_px: keypoint diameter of those descriptors.
        descriptor_ratio: Lowe's ratio test of a descriptor match.
        relocalise_grid_px: a lost frame is described every this many pixels (a dense grid).
        relocalise_ransac_iterations: PnP-RANSAC iterations over descriptor matches (many are
            outliers, unlike tracks).
        reinit_after: consecutive lost frames after which a new map is started.
        merge_segments: at the end, merge every other map into the largest by a similarity
            (Sim(3)) when one of its keyframes relocalises there; else their frames stay lost.
        merge_min_points: fewest PnP inliers of that keyframe for a merge.
        merge_scale_radius_px: an inlier's depth ratio (the scale) uses the other map's nearest
            point in that keyframe within this distance.
        merge_fuse_px: inliers this close to one of the other map's points fuse the two points
            (they tie the merged maps together in the global bundle adjustment).
        merge_fuse_depth: an inlier within ``merge_scale_radius_px`` whose depth ratio agrees
            with the scale to this share fuses too (17 fused points instead of 2 on the 15 fps
            orbit, whose merged ATE fell from 1.96 to 0.35 mm).
        seed: seed of the RANSAC samplers.
        auto_k1: with ``--camera auto``, self-calibrate the lens's radial ``k1`` with the focal
            length (``--auto-k1``; ``slam/autocalib.py``, the two passes of ``slam/autok1.py``).
    """

    max_points: int = field(
        default=800,
        metadata=flag(
            "--max-points",
            "points tracked per frame; new ones are sampled at keyframes (default: %(default)s)",
            metavar="N",
        ),
    )
    min_point_distance_px: float = 8.0
    resample_min_missing_share: float = 0.1
    illumination: str = field(
        default="local",
        metadata=flag(
            "--illumination",
            "photometric normalisation before tracking: local mean/std, a per-frame model of the "
            "scope's exposure and radial fall-off, CLAHE or none "
            "(default: %(default)s)",
            choices=ILLUMINATIONS,
        ),
    )
    exclude_speculars: bool = field(
        default=False,
        metadata=flag(
            "--exclude-speculars",
            "keep tracks off specular highlights (they move with the light, not the tissue); "
            "off by default, see docs/slam.md",
        ),
    )
    lk_window: int = 21
    lk_levels: int = 3
    fb_threshold_px: float = 0.5
    border_px: int = 6
    prediction_min_points: int = 8
    pnp_threshold_px: float = field(
        default=2.0,
        metadata=flag(
            "--pnp-threshold-px",
            "PnP-RANSAC inlier threshold in pixels (default: %(default)s)",
            metavar="PX",
            unit="px",
        ),
    )
    min_pnp_inliers: int = 30
    keyframe_similarity: float = field(
        default=0.7,
        metadata=flag(
            "--keyframe-similarity",
            "new keyframe when less than this share of the last keyframe's points is still "
            "tracked (default: %(default)s)",
            metavar="SHARE",
            unit="share",
        ),
    )
    keyframe_motion_px: float = field(
        default=15.0,
        metadata=flag(
            "--keyframe-motion-px",
            "new keyframe when the shared points moved more than this on average since the "
            "last keyframe (default: %(default)s)",
            metavar="PX",
            unit="px",
        ),
    )
    keyframe_min_map_points: int = 60
    keyframe_min_gap: int = 1
    init_min_tracks: int = 60
    init_min_track_share: float = 0.3
    init_min_displacement_px: float = 8.0
    init_threshold_px: float = 1.0
    init_min_points: int = 60
    init_min_median_parallax_deg: float = 2.0
    min_parallax_deg: float = 1.0
    ba_window: int = field(
        default=10,
        metadata=flag(
            "--ba-window",
            "keyframes optimised by the sliding-window bundle adjustment; older ones are "
            "held fixed (default: %(default)s)",
            metavar="N",
        ),
    )
    ba_iterations: int = 15
    global_ba_iterations: int = 50
    global_ba_refine_iterations: int = 25
    ba_tolerance: float = 1e-4
    global_ba_tolerance: float = 1e-7
    huber_px: float = 2.0
    max_reprojection_px: float = 3.0
    dark_threshold: float = 12.0
    blur_ratio: float = 0.15
    blur_history: int = 30
    blur_min_history: int = 5
    relocalise_keyframes: int = 3
    relocalise_descriptors: bool = True
    descriptor_size_px: float = 8.0
    descriptor_ratio: float = 0.8
    relocalise_grid_px: int = 2
    relocalise_ransac_iterations: int = 1000
    reinit_after: int = 2
    merge_segments: bool = True
    merge_min_points: int = 20
    merge_scale_radius_px: float = 6.0
    merge_fuse_px: float = 1.5
    merge_fuse_depth: float = 0.05
    seed: int = field(default=0, metadata=flag("--seed", "seed of every random choice (default: %(default)s)"))
    auto_k1: bool = field(
        default=False,
        metadata=flag(
            "--auto-k1",
            "with --camera auto: estimate the lens's radial distortion k1 with the focal length, then ingest "
            "again undistorting with the estimate and redo slam with it held (two passes; refused when the motion "
            "does not determine k1, docs/slam.md)",
        ),
    )

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` naming the first unusable setting
        (construction calls it; ``run.check_config`` calls it again)."""
        positive = (
            "min_point_distance_px",
            "fb_threshold_px",
            "pnp_threshold_px",
            "keyframe_motion_px",
            "init_threshold_px",
            "huber_px",
            "descriptor_size_px",
            "merge_scale_radius_px",
            "merge_fuse_px",
            "merge_fuse_depth",
            "max_reprojection_px",
            "ba_tolerance",
            "global_ba_tolerance",
        )
        at_least = {
            "max_points": 50,
            "lk_window": 5,
            "lk_levels": 0,
            "border_px": 0,
            "prediction_min_points": 3,
            "min_pnp_inliers": 6,
            "keyframe_min_map_points": 0,
            "keyframe_min_gap": 1,
            "init_min_tracks": 8,
            "init_min_points": 8,
            "ba_window": 2,
            "ba_iterations": 1,
            "global_ba_iterations": 0,
            "global_ba_refine_iterations": 0,
            "blur_history": 1,
            "blur_min_history": 1,
            "relocalise_keyframes": 0,
            "reinit_after": 1,
            "relocalise_grid_px": 1,
            "relocalise_ransac_iterations": 10,
            "merge_min_points": 6,
        }
        shares = (
            "resample_min_missing_share",
            "keyframe_similarity",
            "init_min_track_share",
            "blur_ratio",
            "descriptor_ratio",
        )
        non_negative = (
            "init_min_displacement_px",
            "init_min_median_parallax_deg",
            "min_parallax_deg",
            "dark_threshold",
        )
        checks = [
            (
                isinstance(self.exclude_speculars, bool),
                f"exclude_speculars must be true or false, got {self.exclude_speculars!r}",
            ),
            (
                isinstance(self.merge_segments, bool),
                f"merge_segments must be true or false, got {self.merge_segments!r}",
            ),
            (isinstance(self.auto_k1, bool), f"auto_k1 must be true or false, got {self.auto_k1!r}"),
            (
                isinstance(self.relocalise_descriptors, bool),
                f"relocalise_descriptors must be true or false, got {self.relocalise_descriptors!r}",
            ),
            (
                self.illumination in ILLUMINATIONS,
                f"illumination must be local, scope, clahe or none, got {self.illumination!r}",
            ),
            (
                self.blur_min_history <= self.blur_history,
                f"blur_min_history ({self.blur_min_history}) must not exceed blur_history ({self.blur_history})",
            ),
        ]
        checks += [
            (getattr(self, name) > 0, f"{name} must be positive, got {getattr(self, name)}") for name in positive
        ]
        checks += [
            (getattr(self, name) >= low, f"{name} must be at least {low}, got {getattr(self, name)}")
            for name, low in at_least.items()
        ]
        checks += [
            (0.0 <= getattr(self, name) <= 1.0, f"{name} must be within 0..1, got {getattr(self, name)}")
            for name in shares
        ]
        checks += [
            (getattr(self, name) >= 0, f"{name} must not be negative, got {getattr(self, name)}")
            for name in non_negative
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"slam: {message}")
