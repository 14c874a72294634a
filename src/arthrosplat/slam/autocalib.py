"""``--camera auto``: the focal length from the video itself (self-calibration in SLAM).

Ingest wrote frames through a provisional pinhole camera (``ingest.stage.provisional_camera``:
principal point at the field-stop centre, 90° across the field stop). :func:`self_calibrate`

1. *sweeps* candidate focal lengths, log-spaced over 50–150° across the field stop: the SLAM
   runs on the first ``AUTO_SWEEP_FRAMES`` frames with each, then its keyframes, points and the
   focal length go into one bundle adjustment with a shared focal block
   (:func:`arthrosplat.slam.bundle_intrinsics.bundle_adjust_intrinsics`, as COLMAP's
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

With ``refine_k1`` (``--auto-k1``) every refinement frees the radial coefficient ``k1`` too, and
each round's SLAM runs on the frames re-undistorted with the round's ``k1`` (``slam/lens.py``: the
SLAM's geometry stays a pinhole's); the refinement sees the map's observations mapped back into
the distorted image, where ``k1`` acts.

It refuses (``ArthrosplatError``) rather than guess when no candidate initialises a map (a pure
rotation, too little parallax), when ``sigma_f / f`` exceeds ``AUTO_MAX_RELATIVE_SIGMA``, when
``sigma_k1`` moves the field stop's rim by more than ``AUTO_MAX_SIGMA_K1_RIM_PX``, or when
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
from arthrosplat.slam.bundle_intrinsics import bundle_adjust_intrinsics
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.lens import distort_pixels, rim_displacement_px, undistort_frames, with_k1
from arthrosplat.slam.remeasure import affine_remeasure
from arthrosplat.slam.state import NoMapError, SlamResult
from arthrosplat.slam.system import run_slam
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
#: A ``k1`` whose 1σ moves the field stop's rim (``rim_displacement_px``) by more than this (px) is
#: not determined by the motion: refused. Half a pixel: beyond it the undistortion that ``k1``
#: makes is less certain than the tracker's sub-pixel positions it is meant to correct.
AUTO_MAX_SIGMA_K1_RIM_PX = 0.5
#: The rounds of rerun + refine stop once the focal length moves less than this share (and, with
#: ``--auto-k1``, ``k1`` moves the rim by less than this share of its radius) ...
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
    k1: float = 0.0
    sigma_k1: float | None = None
    sigma_k1_blocks: float | None = None
    k1_rounds: list[tuple[float, float]] | None = None

    @property
    def sigma_k1_total(self) -> float | None:
        """1σ of ``k1`` against the truth: the larger of ``sigma_k1`` and ``sigma_k1_blocks`` (the
        tracks' coherent error, as for the focal length); ``None`` when ``k1`` was held at 0."""
        if self.sigma_k1 is None:
            return None
        return max(self.sigma_k1, self.sigma_k1_blocks if self.sigma_k1_blocks is not None else float("inf"))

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
            **self._k1_record(),
            "fov_deg": fov_across(self.camera.fx, self.field_stop_radius_px),
            "sweep": self.sweep,
            "rounds": [{"fx_used": used, "fx_refined": refined} for used, refined in self.rounds],
            "thresholds": {
                "max_relative_sigma_f": AUTO_MAX_RELATIVE_SIGMA,
                "converged_share": AUTO_CONVERGED_SHARE,
                "tracking_bias_share": AUTO_TRACKING_BIAS_SHARE,
                "jackknife_blocks": AUTO_JACKKNIFE_BLOCKS,
                "max_sigma_k1_rim_px": AUTO_MAX_SIGMA_K1_RIM_PX,
            },
        }

    def _k1_record(self) -> dict[str, Any]:
        """``k1``, its σs and their effect at the field stop's rim (px); only ``k1`` 0 when held."""
        if self.sigma_k1 is None:
            return {"k1": 0.0}

        def rim(value: float | None) -> float | None:
            if value is None or not np.isfinite(value):
                return None
            return abs(rim_displacement_px(value, self.camera.fx, self.field_stop_radius_px))

        total = self.sigma_k1_total
        return {
            "k1": self.k1,
            "sigma_k1": _finite_or_none(self.sigma_k1),
            "sigma_k1_blocks": None if self.sigma_k1_blocks is None else _finite_or_none(self.sigma_k1_blocks),
            "sigma_k1_total": None if total is None else _finite_or_none(total),
            "k1_rim_px": rim_displacement_px(self.k1, self.camera.fx, self.field_stop_radius_px),
            "sigma_k1_rim_px": rim(self.sigma_k1),
            "sigma_k1_total_rim_px": rim(total),
            "k1_rounds": [{"k1_used": used, "k1_refined": refined} for used, refined in self.k1_rounds or []],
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


@dataclass(frozen=True)
class LensFit:
    """One refinement's lens: ``fx`` (px) and ``k1`` with their 1σ (``sigma_k1`` ``None`` when held)."""

    fx: float
    sigma_fx: float
    k1: float = 0.0
    sigma_k1: float | None = None


def self_calibrate(
    indices: np.ndarray,
    images: np.ndarray,
    mask: np.ndarray,
    provisional: Camera,
    conf: SlamConfig,
    *,
    bad_frames: Collection[int] = (),
    ignore: np.ndarray | None = None,
    refine_k1: bool = False,
) -> AutoIntrinsics:
    """Estimate the focal length of ``provisional`` (its principal point kept) from the frames,
    and with ``refine_k1`` the radial coefficient ``k1`` of the lens they were seen through.

    Arguments as :func:`arthrosplat.slam.system.run_slam` (``images [N, H, W, 3]`` uint8 at
    ``provisional``'s size, ``mask [H, W]`` bool, ``ignore [N, H, W]`` bool or ``None``).

    Returns:
        the estimate; ``camera`` carries ``k1`` as its distortion (``(k1, 0, 0, 0)``) when freed,
        and ``result`` is then the SLAM on the frames undistorted with it (pinhole ``camera``'s ``K``).

    Raises:
        ArthrosplatError: the motion does not determine the focal length (no candidate
            initialises a map, ``sigma_f / f`` above ``AUTO_MAX_RELATIVE_SIGMA``, no convergence)
            or ``k1`` (its σ moves the rim by more than ``AUTO_MAX_SIGMA_K1_RIM_PX``).
    """
    radius = field_stop_radius(provisional)

    def slam(lens: Camera, count: int) -> tuple[SlamResult, np.ndarray, np.ndarray]:
        """The SLAM on the first ``count`` frames undistorted through ``lens``; also the frames and mask it saw."""
        part = None if ignore is None else ignore[:count]
        frames = undistort_frames(images[:count], mask, part, lens)
        result = run_slam(
            indices[:count],
            frames.images,
            frames.mask,
            frames.camera,
            conf,
            progress=False,
            bad_frames=bad_frames,
            ignore=frames.ignore,
        )
        return result, frames.images, frames.mask

    sweep: list[dict[str, Any]] = []
    best: tuple[float, LensFit] | None = None  # (how far the refinement moved it, refined lens)
    head = min(len(indices), AUTO_SWEEP_FRAMES)
    for focal in focal_candidates(radius):
        camera = _with_focal(provisional, float(focal))
        entry: dict[str, Any] = {"fx": float(focal), "fov_deg": fov_across(float(focal), radius)}
        try:
            result = slam(camera, head)[0]
        except NoMapError:
            sweep.append({**entry, "registered": None, "fx_refined": None})
            continue
        fit = refine_lens(result, camera, conf, refine_k1=refine_k1)
        sweep.append(
            {
                **entry,
                "registered": len(result.registered),
                "fx_refined": fit.fx,
                **({"k1": fit.k1} if refine_k1 else {}),
            }
        )
        # The true focal length is a fixed point of "SLAM with f, then refine f": the candidate
        # that the refinement moves least (relatively) is nearest to it.
        moved = abs(float(np.log(fit.fx / focal))) if fit.fx > 0 else float("inf")
        if best is None or moved < best[0]:
            best = (moved, fit)
    log.info("auto camera sweep: %s", ", ".join(f"{s['fx']:.1f}->{s['fx_refined'] or 0:.1f}px" for s in sweep))
    if best is None:
        raise ArthrosplatError(
            f"--camera auto: no focal length over {AUTO_FOV_RANGE_DEG[0]:g}-{AUTO_FOV_RANGE_DEG[1]:g}° "
            f"initialised a map from the first {head} frames: the motion does not determine the focal length "
            f"(a pure rotation or too little parallax); {_REFUSAL_FIX}"
        )
    focal, k1 = best[1].fx, best[1].k1
    rounds: list[tuple[float, float]] = []
    k1_rounds: list[tuple[float, float]] = []
    lost = ""  # why the rounds stopped early
    for _ in range(AUTO_MAX_ROUNDS):
        lens = with_k1(_with_focal(provisional, focal), k1)
        try:
            result, seen, seen_mask = slam(lens, len(indices))
        except NoMapError:
            if not rounds:  # the sweep's focal length maps 60 frames but not the sequence
                raise ArthrosplatError(
                    f"--camera auto: the motion does not determine the focal length (no map of all {len(indices)} "
                    f"frames initialised with the sweep's fx {focal:.1f} px: a pure rotation or too little parallax); "
                    f"{_REFUSAL_FIX}"
                ) from None
            lost = f"fx {focal:.1f} px{f', k1 {k1:.4f}' if refine_k1 else ''} initialised no map of the sequence"
            break
        pinhole = lens.without_distortion()
        observed = distort_pixels(focal_observations(result, indices, seen, seen_mask, conf), pinhole, k1)
        fit = refine_lens(result, pinhole, conf, obs_uv=observed, k1=k1, refine_k1=refine_k1)
        rounds.append((focal, fit.fx))
        k1_rounds.append((k1, fit.k1))
        log.info(
            "auto camera: fx %.2f -> %.2f px (sigma %.2f px), k1 %.4f -> %.4f", focal, fit.fx, fit.sigma_fx, k1, fit.k1
        )
        _refuse_undetermined(fit, radius)
        moved_k1 = abs(rim_displacement_px(fit.k1 - k1, focal, radius))
        if abs(fit.fx - focal) < AUTO_CONVERGED_SHARE * focal and moved_k1 < AUTO_CONVERGED_SHARE * radius:
            f_blocks, k1_blocks = jackknife_lens_sigma(
                result, pinhole, conf, obs_uv=observed, k1=k1, refine_k1=refine_k1
            )
            found = AutoIntrinsics(lens, fit.sigma_fx, f_blocks, radius, result, sweep, rounds)
            if refine_k1:
                found = replace(found, k1=k1, sigma_k1=fit.sigma_k1, sigma_k1_blocks=k1_blocks, k1_rounds=k1_rounds)
            return _consistent(found, refine_k1)
        focal, k1 = fit.fx, fit.k1
    raise ArthrosplatError(
        f"--camera auto: the focal length{' and k1' if refine_k1 else ''} did not settle in {len(rounds)} rounds"
        + (f" (then {lost})" if lost else "")
        + f" ({', '.join(f'{used:.1f}->{new:.1f}' for used, new in rounds)} px"
        + (f"; k1 {', '.join(f'{used:.4f}->{new:.4f}' for used, new in k1_rounds)}" if refine_k1 else "")
        + f"); {_REFUSAL_FIX}"
    )


def _consistent(estimate: AutoIntrinsics, refine_k1: bool) -> AutoIntrinsics:
    """``estimate``, or ``ArthrosplatError`` when the focal length's total σ (``sigma_f_total``: the spread
    over the keyframe blocks included) exceeds ``AUTO_MAX_RELATIVE_SIGMA``: the pixel noise alone
    may determine the focal length while the sequence's parts disagree on it, which an unmodelled
    lens distortion gives (a 53-78 % focal error on the phantom seen through k1 = -0.15, docs/slam.md)."""
    total, fx = estimate.sigma_f_total, estimate.camera.fx
    if np.isfinite(total) and total <= AUTO_MAX_RELATIVE_SIGMA * fx:
        return estimate
    hint = "" if refine_k1 else "a lens with distortion (try --auto-k1) or "
    raise ArthrosplatError(
        f"--camera auto: the parts of the sequence disagree on the focal length (fx {fx:.1f} px ± {total:.1f} "
        f"over its keyframe blocks, {100 * total / fx:.1f} % > {100 * AUTO_MAX_RELATIVE_SIGMA:g} %): {hint}"
        f"tracks that are not fixed points; {_REFUSAL_FIX}"
    )


def _refuse_undetermined(fit: LensFit, radius: float) -> None:
    """Raise ``ArthrosplatError`` when ``fit``'s focal length (relative σ above
    ``AUTO_MAX_RELATIVE_SIGMA``) or ``k1`` (σ at the rim of ``radius`` px above
    ``AUTO_MAX_SIGMA_K1_RIM_PX``) is not determined by the motion."""
    sigma, refined = fit.sigma_fx, fit.fx
    if sigma > AUTO_MAX_RELATIVE_SIGMA * refined or not np.isfinite(sigma):
        raise ArthrosplatError(
            f"--camera auto: the motion does not determine the focal length (fx {refined:.1f} px ± {sigma:.1f}, "
            f"{100 * sigma / refined:.1f} % > {100 * AUTO_MAX_RELATIVE_SIGMA:g} %: a pure rotation or too little "
            f"parallax); "
            f"{_REFUSAL_FIX}"
        )
    if fit.sigma_k1 is not None:
        rim = abs(rim_displacement_px(fit.sigma_k1, refined, radius)) if np.isfinite(fit.sigma_k1) else float("inf")
        if rim > AUTO_MAX_SIGMA_K1_RIM_PX:
            raise ArthrosplatError(
                f"--auto-k1: the motion does not determine k1 ({fit.k1:.4f} ± {fit.sigma_k1:.4f}, which moves the "
                f"field stop's rim by ± {rim:.2f} px > {AUTO_MAX_SIGMA_K1_RIM_PX:g} px: too few tracks near the rim "
                f"or too little parallax); leave out --auto-k1, or calibrate the scope "
                f"(arthrosplat calibrate-camera, --camera CAMERA_FILE)"
            )


def focal_observations(
    result: SlamResult, indices: np.ndarray, images: np.ndarray, mask: np.ndarray, conf: SlamConfig
) -> np.ndarray:
    """``result``'s observations re-measured ``[O, 2]`` (px) by affine window alignment between
    keyframes (:func:`arthrosplat.slam.remeasure.affine_remeasure`) on the frames as the tracker
    saw them; ``indices [N]`` and ``images [N, H, W, 3]`` as :func:`self_calibrate` got them
    (undistorted as the SLAM saw them, with ``--auto-k1``)."""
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
    """The focal length ``fx`` (px) and its 1σ that :func:`refine_lens` finds with ``k1`` held at 0."""
    fit = refine_lens(result, camera, conf, left_out, obs_uv)
    return fit.fx, fit.sigma_fx


def refine_lens(
    result: SlamResult,
    camera: Camera,
    conf: SlamConfig,
    left_out: np.ndarray | None = None,
    obs_uv: np.ndarray | None = None,
    *,
    k1: float = 0.0,
    refine_k1: bool = False,
) -> LensFit:
    """The focal length ``fx`` (px), and with ``refine_k1`` the radial ``k1``, with their 1σ that a
    bundle adjustment with a free intrinsics block finds on ``result``'s map (made with the pinhole
    ``camera``); the first keyframe holds the gauge.

    Tracks that are no fixed point of the scene (a texture sliding along an occluding contour, a
    specular glint, a track that jumped) pull the focal length although the Huber loss bounds each
    one's weight; so after each adjustment the tracks with an observation beyond
    ``AUTO_OUTLIER_MADS`` robust standard deviations are left out and the adjustment is repeated
    (from its last solution), until none is or ``AUTO_REJECTION_ROUNDS`` have passed.

    Args:
        left_out: ``[K]`` bool, keyframes whose observations are dropped (held fixed, unused); the
            first keyframe still used then holds the gauge.
        obs_uv: ``[O, 2]`` observations to use instead of the map's (:func:`focal_observations`);
            in the image seen through ``k1`` (the map's own are in ``camera``'s, so ``k1`` 0).
        k1: the lens the observations were seen through (the start of a free ``k1``, else held).
    """
    smap = result.sparse_map
    count = len(smap.keyframe_indices)
    dropped = np.zeros(count, dtype=bool) if left_out is None else np.asarray(left_out, dtype=bool)
    used = np.flatnonzero(~dropped)
    if len(used) < 2:
        return LensFit(camera.fx, float("inf"), k1, float("inf") if refine_k1 else None)
    fixed = dropped.copy()
    fixed[used[0]] = True
    uv = smap.obs_uv if obs_uv is None else obs_uv
    keep = ~dropped[smap.obs_keyframe]
    K, T_cam_world, points, start_k1 = camera.K, invert_pose(smap.T_world_cam), smap.points, k1
    for _ in range(AUTO_REJECTION_ROUNDS):
        refined = bundle_adjust_intrinsics(
            K,
            T_cam_world,
            points,
            smap.obs_keyframe[keep],
            smap.obs_point[keep],
            uv[keep],
            fixed,
            k1=start_k1,
            refine_k1=refine_k1,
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
        T_cam_world, points, start_k1 = refined.bundle.T_cam_world, refined.bundle.points, refined.k1
    return LensFit(refined.fx, refined.sigma_fx, refined.k1, refined.sigma_k1)


def jackknife_focal_sigma(
    result: SlamResult,
    camera: Camera,
    conf: SlamConfig,
    blocks: int = AUTO_JACKKNIFE_BLOCKS,
    obs_uv: np.ndarray | None = None,
) -> float:
    """1σ (px) of the refined focal length from :func:`jackknife_lens_sigma` with ``k1`` held at 0."""
    return jackknife_lens_sigma(result, camera, conf, blocks, obs_uv)[0]


def jackknife_lens_sigma(
    result: SlamResult,
    camera: Camera,
    conf: SlamConfig,
    blocks: int = AUTO_JACKKNIFE_BLOCKS,
    obs_uv: np.ndarray | None = None,
    *,
    k1: float = 0.0,
    refine_k1: bool = False,
) -> tuple[float, float | None]:
    """1σ of the refined focal length (px) and of ``k1`` (``None`` when held) from a delete-one-block
    jackknife over ``blocks`` contiguous runs of keyframes: ``sqrt((B-1)/B · Σ (f_b - mean f)²)``.

    Errors that a keyframe's observations share (the appearance of its frame, its lighting, the
    baseline to its neighbours) move the estimate coherently, which the covariance of independent
    pixel errors does not see; the jackknife's spread does. ``inf`` with fewer than three keyframes
    or when a block's refinement has no gauge left. ``obs_uv``, ``k1`` as :func:`refine_lens`.
    """
    count = len(result.sparse_map.keyframe_indices)
    held_k1 = None if not refine_k1 else float("inf")
    if count < 3:
        return float("inf"), held_k1
    fits = []
    for block in np.array_split(np.arange(count), min(blocks, count)):
        left_out = np.zeros(count, dtype=bool)
        left_out[block] = True
        fits.append(refine_lens(result, camera, conf, left_out, obs_uv, k1=k1, refine_k1=refine_k1))
    sigmas = []
    for values in (np.array([f.fx for f in fits]), np.array([f.k1 for f in fits])):
        if not np.all(np.isfinite(values)) or not np.all(np.isfinite([f.sigma_fx for f in fits])):
            sigmas.append(float("inf"))
            continue
        sigmas.append(float(np.sqrt((len(values) - 1) / len(values) * np.sum((values - values.mean()) ** 2))))
    return sigmas[0], (sigmas[1] if refine_k1 else None)


def _finite_or_none(value: float) -> float | None:
    """``value``, or ``None`` when it is not finite."""
    return value if np.isfinite(value) else None


def _with_focal(camera: Camera, fx: float) -> Camera:
    """``camera`` with focal length ``fx`` (``fy`` keeps its ratio to ``fx``)."""
    return replace(camera, fx=fx, fy=fx * camera.fy / camera.fx)
