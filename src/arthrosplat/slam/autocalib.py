"""``--camera auto``: the focal length from the video itself (self-calibration in SLAM).

Ingest wrote frames through a provisional pinhole camera (``ingest.stage.provisional_camera``:
principal point at the field-stop centre, 90° across the field stop). :func:`self_calibrate`

1. *sweeps* candidate focal lengths, log-spaced over 50–150° across the field stop: the SLAM
   runs on the first ``AUTO_SWEEP_FRAMES`` frames with each, then its keyframes, points and the
   focal length go into one bundle adjustment with a shared focal block
   (:func:`arthrosplat.slam.bundle.bundle_adjust_intrinsics`, as COLMAP's
   ``refine_focal_length``). The true focal length is a fixed point of that map; the candidate
   the refinement moves least wins, and its refined value starts
2. the *rounds*: the whole SLAM with that focal length, refined again (the marginal covariance
   of the focal block gives ``sigma_f``), until the refinement moves it by less than
   ``AUTO_CONVERGED_SHARE``. The last round's SLAM is the result, so ``trajectory.tum``,
   ``sparse/`` and ``camera.json`` all come from one camera.
3. the *σ of the estimate* (``sigma_f_total``): ``sigma_f`` counts independent pixel noise only,
   but the tracks' errors are coherent over a keyframe and over the sequence (docs/slam.md). A
   block jackknife over the keyframes (:func:`jackknife_focal_sigma`) measures the part that
   varies along the sequence; ``AUTO_TRACKING_BIAS_SHARE`` stands for the part common to all of it.

It refuses (``ArthrosplatError``) rather than guess when no candidate initialises a map (a pure
rotation, too little parallax), when ``sigma_f / f`` exceeds ``AUTO_MAX_RELATIVE_SIGMA`` or when
the rounds do not settle. The principal point and square pixels are held: an arthroscope's
optical axis passes through its field stop's centre, and with it free the focal length is
far less determined from the small baselines of a scope in a joint.
"""

from __future__ import annotations

import logging
from collections.abc import Collection
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from arthrosplat.camera import AUTO_CAMERA, Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.slam.bundle import bundle_adjust_intrinsics
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.remeasure import affine_remeasure
from arthrosplat.slam.system import NoMapError, SlamResult, run_slam
from arthrosplat.slam.tracking import normalise_illumination, to_gray

log = logging.getLogger(__name__)

#: Fields of view (degrees, across the field stop's diameter) that the focal sweep spans:
#: arthroscopes are 70–120°, endoscopes and zoomed scopes reach the ends.
AUTO_FOV_RANGE_DEG = (50.0, 150.0)
#: Candidates of the sweep, log-spaced in focal length (neighbours ~20 % apart, within the
#: bundle adjustment's reach).
AUTO_CANDIDATES = 8
#: Frames each candidate's SLAM runs on (the whole sequence when shorter).
AUTO_SWEEP_FRAMES = 60
#: A focal length whose 1σ exceeds this share of it is not determined by the motion: refused.
AUTO_MAX_RELATIVE_SIGMA = 0.02
#: The rounds of rerun + refine stop once the focal length moves less than this share ...
AUTO_CONVERGED_SHARE = 0.005
#: ... and refuse after this many rounds without settling.
AUTO_MAX_ROUNDS = 4
#: Contiguous blocks of keyframes the jackknife of ``sigma_f_total`` leaves out one at a time.
AUTO_JACKKNIFE_BLOCKS = 4
#: 1σ (share of the focal length) of the focal error that the tracks' coherent error still gives,
#: which no resampling of one sequence sees: the RMS of the refinement's error (affine
#: re-measurement and track rejection included) when started from the map that SLAM made with the
#: *true* camera of the phantom (120 frames, 384x320, seed 0): +0.30 % (common), +0.32 % (pivot),
#: −0.07 % (inout), −0.37 % (roll) -> 0.29 % (docs/slam.md). With the tracks replaced by the ground
#: truth's correspondences the same refinement returns the true focal length to 0.01 %.
AUTO_TRACKING_BIAS_SHARE = 0.0029
#: A track with an observation beyond this many robust standard deviations of the refinement's
#: errors is left out of it (3: what Gaussian errors exceed once in a few hundred) ...
AUTO_OUTLIER_MADS = 3.0
#: ... over at most this many rounds of refine, reject.
AUTO_REJECTION_ROUNDS = 6
#: Levenberg–Marquardt iterations of each focal refinement (its own setting: the SLAM's global BA
#: may be switched off with ``global_ba_iterations 0``, the self-calibration may not).
AUTO_BA_ITERATIONS = 50

_REFUSAL_FIX = "record the scope translating (not only pivoting or rolling), or calibrate it (--camera CAMERA_FILE)"


@dataclass
class AutoIntrinsics:
    """What :func:`self_calibrate` found.

    Attributes:
        camera: the self-calibrated working camera (pinhole, principal point of the provisional one).
        sigma_f: 1σ of ``camera.fx`` (px), from the last refinement's covariance (independent
            pixel noise only: what the refusals test, whether the motion determines the focal length).
        sigma_f_blocks: 1σ (px) from the spread of the refinement over the keyframe blocks
            (:func:`jackknife_focal_sigma`): the tracks' error that varies along the sequence.
        field_stop_radius_px: the field stop's radius (working px) the fields of view refer to.
        result: the SLAM run with ``camera`` (its map and trajectory go to the run folder).
        sweep: per candidate ``{"fx", "fov_deg", "registered", "median_error_px"}`` (``None``s
            when it did not initialise).
        rounds: the focal length (px) each rerun used, then the refinement's estimate.
    """

    camera: Camera
    sigma_f: float
    sigma_f_blocks: float
    field_stop_radius_px: float
    result: SlamResult
    sweep: list[dict[str, Any]]
    rounds: list[tuple[float, float]]

    @property
    def sigma_f_total(self) -> float:
        """1σ (px) of ``camera.fx`` against the true focal length: the larger of ``sigma_f`` and
        ``sigma_f_blocks`` (the jackknife holds the pixel noise too, but from few blocks) and the
        coherent tracking error ``AUTO_TRACKING_BIAS_SHARE`` in quadrature."""
        return float(np.hypot(max(self.sigma_f, self.sigma_f_blocks), AUTO_TRACKING_BIAS_SHARE * self.camera.fx))

    def record(self) -> dict[str, Any]:
        """The ``intrinsics`` entry of ``slam.json`` and the stage record (px, degrees)."""
        return {
            "source": AUTO_CAMERA,
            "fx": self.camera.fx,
            "fy": self.camera.fy,
            "cx": self.camera.cx,
            "cy": self.camera.cy,
            "sigma_f": self.sigma_f,
            "relative_sigma_f": self.sigma_f / self.camera.fx,
            # null where the map has too few keyframes for the jackknife (JSON has no infinity)
            "sigma_f_blocks": _finite_or_none(self.sigma_f_blocks),
            "sigma_f_total": _finite_or_none(self.sigma_f_total),
            "relative_sigma_f_total": _finite_or_none(self.sigma_f_total / self.camera.fx),
            "k1": 0.0,
            "fov_deg": fov_across(self.camera.fx, self.field_stop_radius_px),
            "sweep": self.sweep,
            "rounds": [{"fx_used": used, "fx_refined": refined} for used, refined in self.rounds],
            "thresholds": {
                "max_relative_sigma_f": AUTO_MAX_RELATIVE_SIGMA,
                "converged_share": AUTO_CONVERGED_SHARE,
                "tracking_bias_share": AUTO_TRACKING_BIAS_SHARE,
                "jackknife_blocks": AUTO_JACKKNIFE_BLOCKS,
            },
        }


def field_stop_radius(camera: Camera) -> float:
    """Radius (px) of the field stop the provisional ``camera`` was made for: its focal length
    gives ``PROVISIONAL_FOV_DEG`` across it."""
    from arthrosplat.ingest.stage import PROVISIONAL_FOV_DEG

    return camera.fx * float(np.tan(np.radians(PROVISIONAL_FOV_DEG) / 2))


def fov_across(focal_px: float, radius_px: float) -> float:
    """Field of view (degrees) across a field stop of ``radius_px`` through a focal length ``focal_px``."""
    return float(np.degrees(2 * np.arctan(radius_px / focal_px)))


def focal_candidates(radius_px: float) -> np.ndarray:
    """``[AUTO_CANDIDATES]`` focal lengths (px, ascending, log-spaced) whose fields of view across a
    field stop of ``radius_px`` span ``AUTO_FOV_RANGE_DEG``."""
    widest, narrowest = (radius_px / np.tan(np.radians(fov) / 2) for fov in reversed(AUTO_FOV_RANGE_DEG))
    return np.geomspace(widest, narrowest, AUTO_CANDIDATES)


def self_calibrate(
    indices: np.ndarray,
    images: np.ndarray,
    mask: np.ndarray,
    provisional: Camera,
    conf: SlamConfig,
    *,
    bad_frames: Collection[int] = (),
    ignore: np.ndarray | None = None,
) -> AutoIntrinsics:
    """Estimate the focal length of ``provisional`` (its principal point kept) from the frames.

    Arguments as :func:`arthrosplat.slam.system.run_slam` (``images [N, H, W, 3]`` uint8 at
    ``provisional``'s size, ``mask [H, W]`` bool, ``ignore [N, H, W]`` bool or ``None``).

    Raises:
        ArthrosplatError: the motion does not determine the focal length (no candidate
            initialises a map, ``sigma_f / f`` above ``AUTO_MAX_RELATIVE_SIGMA``, no convergence).
    """
    radius = field_stop_radius(provisional)

    def slam(camera: Camera, count: int) -> SlamResult:
        """The SLAM on the first ``count`` frames with ``camera``."""
        part = None if ignore is None else ignore[:count]
        return run_slam(
            indices[:count], images[:count], mask, camera, conf, progress=False, bad_frames=bad_frames, ignore=part
        )

    sweep: list[dict[str, Any]] = []
    best: tuple[float, float] | None = None  # (how far the refinement moved it, refined focal)
    head = min(len(indices), AUTO_SWEEP_FRAMES)
    for focal in focal_candidates(radius):
        camera = _with_focal(provisional, float(focal))
        entry: dict[str, Any] = {"fx": float(focal), "fov_deg": fov_across(float(focal), radius)}
        try:
            result = slam(camera, head)
        except NoMapError:
            sweep.append({**entry, "registered": None, "fx_refined": None})
            continue
        refined, _ = refine_focal(result, camera, conf)
        sweep.append({**entry, "registered": len(result.registered), "fx_refined": refined})
        # The true focal length is a fixed point of "SLAM with f, then refine f": the candidate
        # that the refinement moves least (relatively) is nearest to it.
        moved = abs(float(np.log(refined / focal))) if refined > 0 else float("inf")
        if best is None or moved < best[0]:
            best = (moved, refined)
    log.info("auto camera sweep: %s", ", ".join(f"{s['fx']:.1f}->{s['fx_refined'] or 0:.1f}px" for s in sweep))
    if best is None:
        raise ArthrosplatError(
            f"--camera auto: no focal length over {AUTO_FOV_RANGE_DEG[0]:g}-{AUTO_FOV_RANGE_DEG[1]:g}° "
            f"initialised a map from the first {head} frames: the motion does not determine the focal length "
            f"(a pure rotation or too little parallax); {_REFUSAL_FIX}"
        )
    focal = best[1]
    rounds: list[tuple[float, float]] = []
    for _ in range(AUTO_MAX_ROUNDS):
        try:
            result = slam(_with_focal(provisional, focal), len(indices))
        except NoMapError:
            if not rounds:  # the sweep's focal length maps 60 frames but not the sequence
                raise ArthrosplatError(
                    f"--camera auto: the motion does not determine the focal length (no map of all {len(indices)} "
                    f"frames initialised with the sweep's fx {focal:.1f} px: a pure rotation or too little parallax); "
                    f"{_REFUSAL_FIX}"
                ) from None
            break
        observed = focal_observations(result, indices, images, mask, conf)
        refined, sigma = refine_focal(result, _with_focal(provisional, focal), conf, obs_uv=observed)
        rounds.append((focal, refined))
        log.info("auto camera: fx %.2f -> %.2f px (sigma %.2f px)", focal, refined, sigma)
        if sigma > AUTO_MAX_RELATIVE_SIGMA * refined or not np.isfinite(sigma):
            raise ArthrosplatError(
                f"--camera auto: the motion does not determine the focal length (fx {refined:.1f} px ± {sigma:.1f}, "
                f"{100 * sigma / refined:.1f} % > {100 * AUTO_MAX_RELATIVE_SIGMA:g} %: a pure rotation or too little "
                f"parallax); "
                f"{_REFUSAL_FIX}"
            )
        if abs(refined - focal) < AUTO_CONVERGED_SHARE * focal:
            camera = _with_focal(provisional, focal)
            blocks = jackknife_focal_sigma(result, camera, conf, obs_uv=observed)
            return AutoIntrinsics(camera, sigma, blocks, radius, result, sweep, rounds)
        focal = refined
    raise ArthrosplatError(
        f"--camera auto: the focal length did not settle in {AUTO_MAX_ROUNDS} rounds "
        f"({', '.join(f'{used:.1f}->{new:.1f}' for used, new in rounds)} px); {_REFUSAL_FIX}"
    )


def focal_observations(
    result: SlamResult, indices: np.ndarray, images: np.ndarray, mask: np.ndarray, conf: SlamConfig
) -> np.ndarray:
    """``result``'s observations re-measured ``[O, 2]`` (px) by affine window alignment between
    keyframes (:func:`arthrosplat.slam.remeasure.affine_remeasure`) on the frames as the tracker
    saw them; ``indices [N]`` and ``images [N, H, W, 3]`` as :func:`self_calibrate` got them."""
    row_of = {int(frame): row for row, frame in enumerate(indices)}
    gray = {
        int(k): normalise_illumination(to_gray(images[row_of[int(k)]]), mask, conf.illumination)
        for k in result.sparse_map.keyframe_indices
    }
    return affine_remeasure(result.sparse_map, gray, conf.lk_window)


def refine_focal(
    result: SlamResult,
    camera: Camera,
    conf: SlamConfig,
    left_out: np.ndarray | None = None,
    obs_uv: np.ndarray | None = None,
) -> tuple[float, float]:
    """The focal length ``fx`` (px) and its 1σ that a bundle adjustment with a free focal block
    finds on ``result``'s map (made with ``camera``); the first keyframe holds the gauge.

    Tracks that are no fixed point of the scene (a texture sliding along an occluding contour, a
    specular glint, a track that jumped) pull the focal length although the Huber loss bounds each
    one's weight; so after each adjustment the tracks with an observation beyond
    ``AUTO_OUTLIER_MADS`` robust standard deviations are left out and the adjustment is repeated
    (from its last solution), until none is or ``AUTO_REJECTION_ROUNDS`` have passed.

    Args:
        left_out: ``[K]`` bool, keyframes whose observations are dropped (held fixed, unused); the
            first keyframe still used then holds the gauge.
        obs_uv: ``[O, 2]`` observations to use instead of the map's (:func:`focal_observations`).
    """
    smap = result.sparse_map
    count = len(smap.keyframe_indices)
    dropped = np.zeros(count, dtype=bool) if left_out is None else np.asarray(left_out, dtype=bool)
    used = np.flatnonzero(~dropped)
    if len(used) < 2:
        return camera.fx, float("inf")
    fixed = dropped.copy()
    fixed[used[0]] = True
    uv = smap.obs_uv if obs_uv is None else obs_uv
    keep = ~dropped[smap.obs_keyframe]
    K, T_cam_world, points = camera.K, invert_pose(smap.T_world_cam), smap.points
    for _ in range(AUTO_REJECTION_ROUNDS):
        refined = bundle_adjust_intrinsics(
            K,
            T_cam_world,
            points,
            smap.obs_keyframe[keep],
            smap.obs_point[keep],
            uv[keep],
            fixed,
            huber_px=conf.huber_px,
            max_iterations=AUTO_BA_ITERATIONS,
        )
        errors = refined.bundle.errors_px
        # 1.4826 x the median absolute error: the standard deviation of Gaussian errors, robustly
        outliers = errors > AUTO_OUTLIER_MADS * 1.4826 * np.median(errors)
        if not outliers.any():
            break
        bad = np.zeros(len(points), dtype=bool)
        bad[smap.obs_point[keep][outliers]] = True
        keep &= ~bad[smap.obs_point]
        K = camera.K.copy()
        K[0, 0], K[1, 1] = refined.fx, refined.fy
        T_cam_world, points = refined.bundle.T_cam_world, refined.bundle.points
    return refined.fx, refined.sigma_fx


def jackknife_focal_sigma(
    result: SlamResult,
    camera: Camera,
    conf: SlamConfig,
    blocks: int = AUTO_JACKKNIFE_BLOCKS,
    obs_uv: np.ndarray | None = None,
) -> float:
    """1σ (px) of the refined focal length from a delete-one-block jackknife over ``blocks``
    contiguous runs of keyframes: ``sqrt((B-1)/B · Σ (f_b - mean f)²)``.

    Errors that a keyframe's observations share (the appearance of its frame, its lighting, the
    baseline to its neighbours) move the estimate coherently, which the covariance of independent
    pixel errors does not see; the jackknife's spread does. ``inf`` with fewer than three keyframes
    or when a block's refinement has no gauge left. ``obs_uv`` as :func:`refine_focal`.
    """
    count = len(result.sparse_map.keyframe_indices)
    if count < 3:
        return float("inf")
    estimates = []
    for block in np.array_split(np.arange(count), min(blocks, count)):
        left_out = np.zeros(count, dtype=bool)
        left_out[block] = True
        estimates.append(refine_focal(result, camera, conf, left_out, obs_uv)[0])
    values = np.asarray(estimates)
    if not np.all(np.isfinite(values)):
        return float("inf")
    return float(np.sqrt((len(values) - 1) / len(values) * np.sum((values - values.mean()) ** 2)))


def _finite_or_none(value: float) -> float | None:
    """``value``, or ``None`` when it is not finite."""
    return value if np.isfinite(value) else None


def _with_focal(camera: Camera, fx: float) -> Camera:
    """``camera`` with focal length ``fx`` (``fy`` keeps its ratio to ``fx``)."""
    return replace(camera, fx=fx, fy=fx * camera.fy / camera.fx)
