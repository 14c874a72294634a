"""``calibrate-camera``: a scope's intrinsics and lens model from a video of a calibration board.

Zhang's method as OpenCV implements it (``cv2.calibrateCameraExtended`` for the pinhole model with
OpenCV distortion, ``cv2.fisheye.calibrate`` for the equidistant fisheye), with what a scope needs
around it (``docs/calibration.md``):

1. Up to :data:`MAX_CANDIDATE_FRAMES` frames spread over the input are read; the board is detected in
   each (ChArUco: ``cv2.aruco.CharucoDetector``, partial views welcome; chessboard:
   ``cv2.findChessboardCornersSB`` + ``cv2.cornerSubPix``).
2. The field stop (the picture is a disc) is detected on the same frames
   (``arthrosplat.ingest.mask.detect_field_of_view``); corners outside it or within
   :func:`rim_margin_px` of its rim are dropped (vignetted, blurred, refined against the black
   surround). Blurred views (Laplacian variance under :data:`BLUR_RATIO` × the median) and
   near-duplicates of the previous view are skipped.
3. At most :data:`MAX_FRAMES` views are chosen greedily for coverage: each pick adds the most new
   cells of a :data:`COVERAGE_GRID` × :data:`COVERAGE_GRID` grid over the field of view and the most
   new tilt bins (board pose angles from a first calibration).
4. The calibration runs on the chosen views; views whose residual is an outlier are dropped once.
   Refused (``ArthrosplatError``, the reason and the fix) below :data:`MIN_FRAMES` views, below
   :data:`MIN_COVERAGE` of the field of view's cells, below :data:`MIN_TILT_SPREAD_DEG` of tilt
   spread, above :data:`MAX_RMS_PX` RMS or :data:`MAX_FOCAL_SIGMA` relative σ of the focal length.

Pixel frames: detections and OpenCV's matrices use integer pixel centres; the returned
:class:`~arthrosplat.camera.Camera` has ``cx, cy`` + 0.5 (``docs/conventions.md``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.intrinsics.board import Board

log = logging.getLogger(__name__)

MODELS = ("pinhole", "fisheye")
#: Frames read at most, evenly spread over the input (a board video is usually longer than needed).
MAX_CANDIDATE_FRAMES = 300
#: Views used by the calibration at most: more add run time, not accuracy, once coverage is reached.
MAX_FRAMES = 40
#: Fewest usable views: Zhang's method needs 3 planes; a lens model with 5 coefficients wants many more.
MIN_FRAMES = 8
#: Fewest corners in a view, and fewest distinct board rows and columns among them (not a line).
MIN_CORNERS = 12
_MIN_LINES = 3
#: The coverage grid: cells per side over the field of view's bounding box; a cell counts as in
#: the field of view when at least half of it is.
COVERAGE_GRID = 8
#: Least share of the field of view's cells holding a used corner: the lens model is extrapolated,
#: not fitted, where no corner was seen (a board only in the centre leaves the rim's distortion open).
MIN_COVERAGE = 0.5
#: Least spread of the board's orientation (largest angle between two views' board normals, degrees):
#: with parallel boards the focal length trades against distance and is not determined.
MIN_TILT_SPREAD_DEG = 20.0
#: Largest RMS reprojection error, pixels: above it the detections or the lens model are wrong
#: (a good board video calibrates to 0.1-0.4 px).
MAX_RMS_PX = 1.0
#: Largest 1σ relative uncertainty of fx and fy.
MAX_FOCAL_SIGMA = 0.005
#: Corners closer to the field stop's rim than this share of the image's shorter side (at least
#: :data:`_MIN_RIM_MARGIN_PX`) are dropped.
RIM_MARGIN_FRACTION = 0.02
_MIN_RIM_MARGIN_PX = 5.0
#: A view is blurred when its Laplacian variance over the board is under this share of the median.
BLUR_RATIO = 0.3
#: A view is a near-duplicate of the previous kept one when it has the same corners, moved by less
#: than this RMS, pixels.
DUPLICATE_PX = 2.0
#: A view is an outlier when its RMS exceeds this multiple of the median view's (and 0.5 px).
OUTLIER_VIEW_FACTOR = 3.0
#: Frames sampled for the field-stop detection.
_FIELD_SAMPLES = 30
#: Tilt bins for the selection: 10° rings, 4 azimuth quadrants (boards under 5° share one bin).
_TILT_RING_DEG = 10.0
_TILT_WEIGHT = 4.0
_CRITERIA = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


@dataclass
class View:
    """The board in one input frame: corner ids ``[N]`` and pixels ``[N, 2]`` (OpenCV frame)."""

    index: int
    ids: np.ndarray
    pixels: np.ndarray
    sharpness: float = 0.0
    cells: frozenset[int] = frozenset()
    tilt_bin: tuple[int, int] = (0, 0)


@dataclass
class Fit:
    """One calibration: ``K`` ``[3, 3]`` (OpenCV frame), ``D`` coefficients, per view poses and residuals."""

    model: str
    K: np.ndarray
    D: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    residuals: list[np.ndarray]  # per view [N, 2] projected − detected, pixels
    sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # fx fy cx cy coefficients

    @property
    def rms_px(self) -> float:
        residuals = np.concatenate(self.residuals)
        return float(np.sqrt((residuals**2).sum(axis=1).mean()))

    def view_rms(self) -> np.ndarray:
        return np.array([float(np.sqrt((r**2).sum(axis=1).mean())) for r in self.residuals])

    def normals(self) -> np.ndarray:
        """Board normals in the camera frame ``[V, 3]``, turned towards the camera's back (z > 0)."""
        import cv2

        normals = np.array([cv2.Rodrigues(r)[0][:, 2] for r in self.rvecs])
        return normals * np.where(normals[:, 2:] < 0, -1.0, 1.0)


@dataclass
class Calibration:
    """What ``calibrate-camera`` found: the camera, its figures and what they were computed from."""

    camera: Camera
    fit: Fit
    views: list[View]
    field_of_view: Any  # arthrosplat.ingest.mask.FieldOfView
    coverage: dict[str, Any]
    summary: dict[str, Any]


def rim_margin_px(width: int, height: int) -> float:
    return max(_MIN_RIM_MARGIN_PX, RIM_MARGIN_FRACTION * min(width, height))


def coefficient_names(model: str, count: int) -> tuple[str, ...]:
    names = ("k1", "k2", "k3", "k4") if model == "fisheye" else ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    return names[:count]


# --- reading ---------------------------------------------------------------------------------------


def read_views(video: str | Path, board: Board) -> tuple[list[View], Any, int]:
    """Detect the board in up to :data:`MAX_CANDIDATE_FRAMES` frames of ``video``.

    Returns ``(views, field_of_view, frames_read)``: the views in input order (every detection), the
    field of view (``FieldOfView`` at native resolution) and how many frames were read.
    """
    import cv2

    from arthrosplat.ingest.mask import channel_max, detect_field_of_view
    from arthrosplat.ingest.source import open_source
    from arthrosplat.progress import progress_bar

    source = open_source(video)
    indices = _spread(source.count, MAX_CANDIDATE_FRAMES)
    sampled = {int(indices[i]) for i in _spread(len(indices), _FIELD_SAMPLES)}
    views, brightness = [], []
    for index, image in progress_bar(source.read(indices), total=len(indices), desc="board", unit="frame"):
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if index in sampled:
            brightness.append(channel_max(image))
        found = board.detect(gray)
        if found is not None:
            ids, pixels = found
            views.append(View(int(index), ids, pixels, _sharpness(gray, pixels)))
    return views, detect_field_of_view(np.stack(brightness)), len(indices)


def _spread(count: int, most: int) -> np.ndarray:
    """At most ``most`` indices ``[K]`` int64 evenly spread over ``range(count)``."""
    return np.unique(np.linspace(0, count - 1, min(count, most)).round()).astype(np.int64)


def _sharpness(gray: np.ndarray, pixels: np.ndarray) -> float:
    """Variance of the Laplacian over the corners' bounding box (higher: sharper)."""
    import cv2

    low = np.maximum(np.floor(pixels.min(axis=0)).astype(int), 0)
    high = np.ceil(pixels.max(axis=0)).astype(int) + 1
    patch = gray[low[1] : high[1], low[0] : high[0]]
    return float(cv2.Laplacian(patch, cv2.CV_64F).var()) if patch.size else 0.0


# --- filtering and selection -----------------------------------------------------------------------


def usable_views(views: list[View], board: Board, fov_mask: np.ndarray) -> list[View]:
    """Corners inside the field stop and off its rim; views with enough of them, sharp, not repeated.

    ``fov_mask``: ``[H, W]`` bool, True inside the field of view. Cells of the coverage grid are set.
    """
    import cv2

    height, width = fov_mask.shape
    distance = cv2.distanceTransform(np.pad(fov_mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    margin = rim_margin_px(width, height)
    cell_of = _cell_grid(fov_mask)
    median = float(np.median([v.sharpness for v in views])) if views else 0.0
    kept: list[View] = []
    for view in views:
        column, row = np.round(view.pixels).astype(int).T
        inside = (column >= 0) & (column < width) & (row >= 0) & (row < height)
        inside[inside] = distance[row[inside], column[inside]] >= margin
        ids, pixels = view.ids[inside], view.pixels[inside]
        lines = board.cols - 1
        if len(ids) < MIN_CORNERS or min(len(set(ids % lines)), len(set(ids // lines))) < _MIN_LINES:
            continue
        if view.sharpness < BLUR_RATIO * median:
            log.debug("frame %d: blurred (sharpness %.0f, median %.0f)", view.index, view.sharpness, median)
            continue
        if kept and np.array_equal(kept[-1].ids, ids):
            moved = float(np.sqrt(((kept[-1].pixels - pixels) ** 2).sum(axis=1).mean()))
            if moved < DUPLICATE_PX:
                continue
        cells = frozenset(int(c) for c in cell_of[row[inside], column[inside]] if c >= 0)
        kept.append(View(view.index, ids, pixels, view.sharpness, cells))
    return kept


def _cell_grid(fov_mask: np.ndarray) -> np.ndarray:
    """``[H, W]`` int: the coverage cell of each pixel, −1 outside the cells counted in the field of view."""
    rows, columns = np.nonzero(fov_mask)
    top, left = rows.min(), columns.min()
    cell_h = (rows.max() + 1 - top) / COVERAGE_GRID
    cell_w = (columns.max() + 1 - left) / COVERAGE_GRID
    r = np.clip(((np.arange(fov_mask.shape[0]) - top) // cell_h), -1, COVERAGE_GRID).astype(int)
    c = np.clip(((np.arange(fov_mask.shape[1]) - left) // cell_w), -1, COVERAGE_GRID).astype(int)
    valid = (r[:, None] >= 0) & (r[:, None] < COVERAGE_GRID) & (c[None, :] >= 0) & (c[None, :] < COVERAGE_GRID)
    cell = np.where(valid, r[:, None] * COVERAGE_GRID + c[None, :], -1)
    share = np.bincount(cell[valid & fov_mask], minlength=COVERAGE_GRID**2) / np.maximum(
        np.bincount(cell[valid], minlength=COVERAGE_GRID**2), 1
    )
    counted = share >= 0.5
    return np.where(valid & counted[np.maximum(cell, 0)], cell, -1)


def fov_cells(fov_mask: np.ndarray) -> int:
    """How many coverage cells lie (at least half) in the field of view."""
    return int(len(np.unique(_cell_grid(fov_mask))) - 1)


def select_views(views: list[View], count: int, use_tilt: bool) -> list[View]:
    """Greedily the ``count`` views that add the most new coverage cells (and tilt bins).

    A view's gain: Σ over its cells of 1 / (1 + views already covering it), plus
    :data:`_TILT_WEIGHT` / (1 + views already in its tilt bin) when ``use_tilt``. Returned in input order.
    """
    if len(views) <= count:
        return list(views)
    cell_count: dict[int, int] = {}
    tilt_count: dict[tuple[int, int], int] = {}
    chosen: list[int] = []
    remaining = set(range(len(views)))
    while len(chosen) < count:

        def gain(i: int) -> tuple[float, int]:
            view = views[i]
            score = sum(1.0 / (1 + cell_count.get(c, 0)) for c in view.cells)
            if use_tilt:
                score += _TILT_WEIGHT / (1 + tilt_count.get(view.tilt_bin, 0))
            return score, len(view.ids)

        best = max(sorted(remaining), key=gain)
        remaining.discard(best)
        chosen.append(best)
        for c in views[best].cells:
            cell_count[c] = cell_count.get(c, 0) + 1
        tilt_count[views[best].tilt_bin] = tilt_count.get(views[best].tilt_bin, 0) + 1
    return [views[i] for i in sorted(chosen)]


def tilt_bin(normal: np.ndarray) -> tuple[int, int]:
    """``(ring, quadrant)`` of a board normal ``[3]`` (z > 0): 10° tilt rings, azimuth quadrants."""
    tilt = math.degrees(math.acos(min(1.0, abs(float(normal[2])))))
    if tilt < 5.0:
        return 0, 0
    quadrant = int((math.atan2(normal[1], normal[0]) + math.pi) // (math.pi / 2)) % 4
    return 1 + int(tilt // _TILT_RING_DEG), quadrant


def tilt_spread_deg(normals: np.ndarray) -> float:
    """Largest angle between two board normals ``[V, 3]``, degrees."""
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))


# --- calibration -----------------------------------------------------------------------------------


def fit(views: list[View], board: Board, model: str, size: tuple[int, int]) -> Fit:
    """Calibrate ``model`` on ``views``; ``size`` is ``(width, height)``. σ of the intrinsics included."""
    import cv2

    corners = board.corner_points()
    objects = [corners[v.ids] for v in views]
    images = [v.pixels for v in views]
    try:
        if model == "fisheye":
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3) for o in objects],
                [p.reshape(-1, 1, 2) for p in images],
                size,
                np.zeros((3, 3)),  # outputs: without CALIB_USE_INTRINSIC_GUESS OpenCV initialises them
                np.zeros(4),
                flags=flags,
                criteria=_CRITERIA,
            )
            sigma = None
        else:
            _, K, D, rvecs, tvecs, sigma, _, _ = cv2.calibrateCameraExtended(
                [o.astype(np.float32) for o in objects],
                [p.astype(np.float32) for p in images],
                size,
                np.zeros((3, 3)),
                np.zeros(5),
                flags=0,
                criteria=_CRITERIA,
            )
    except cv2.error as exc:
        reason = str(exc).strip().splitlines()[-1]
        raise ArthrosplatError(
            f"the {model} calibration did not converge on {len(views)} board views ({reason}); "
            f"show the board larger and tilted, or try the other --model"
        ) from None
    D = np.asarray(D, np.float64).ravel()
    rvecs = [np.asarray(r, np.float64).ravel() for r in rvecs]
    tvecs = [np.asarray(t, np.float64).ravel() for t in tvecs]
    residuals = [project(model, K, D, r, t, o) - p for r, t, o, p in zip(rvecs, tvecs, objects, images)]
    result = Fit(model, np.asarray(K, np.float64), D, rvecs, tvecs, residuals)
    if sigma is not None:
        result.sigma = np.asarray(sigma, np.float64).ravel()[: 4 + len(D)]
    else:
        result.sigma = intrinsic_sigma(result, objects)
    return result


def project(
    model: str, K: np.ndarray, D: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Board points ``[N, 3]`` mm → pixels ``[N, 2]`` (OpenCV frame) through ``model``."""
    import cv2

    points = np.ascontiguousarray(points, np.float64).reshape(-1, 1, 3)
    if model == "fisheye":
        projected, _ = cv2.fisheye.projectPoints(points, rvec.reshape(1, 1, 3), tvec.reshape(1, 1, 3), K, D)
    else:
        projected, _ = cv2.projectPoints(points, rvec, tvec, K, D)
    return projected.reshape(-1, 2)


def intrinsic_sigma(result: Fit, objects: list[np.ndarray], step: float = 1e-6) -> np.ndarray:
    """1σ of ``fx fy cx cy`` and the coefficients, as ``calibrateCameraExtended`` computes it.

    The Gauss–Newton covariance ``s² (JᵀJ)⁻¹`` of all parameters (intrinsics shared, six pose
    parameters per view), ``s² = Σ r² / (2N − P)``; J by central differences. The poses are
    eliminated per view (Schur complement), so the cost is linear in the views.
    """
    intrinsics = np.concatenate([[result.K[0, 0], result.K[1, 1], result.K[0, 2], result.K[1, 2]], result.D])
    p = len(intrinsics)

    def residual(params: np.ndarray, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
        K = np.array([[params[0], 0.0, params[2]], [0.0, params[1], params[3]], [0.0, 0.0, 1.0]])
        return project(result.model, K, params[4:], pose[:3], pose[3:], points).ravel()

    reduced = np.zeros((p, p))
    squares, observations = 0.0, 0
    for rvec, tvec, points, r in zip(result.rvecs, result.tvecs, objects, result.residuals):
        pose = np.concatenate([rvec, tvec])
        J = np.zeros((2 * len(points), p + 6))
        for k in range(p + 6):
            scale = step * max(1.0, abs(intrinsics[k])) if k < p else step
            delta = np.zeros(p + 6)
            delta[k] = scale
            plus = residual(intrinsics + delta[:p], pose + delta[p:], points)
            minus = residual(intrinsics - delta[:p], pose - delta[p:], points)
            J[:, k] = (plus - minus) / (2 * scale)
        A, B, C = J[:, :p].T @ J[:, :p], J[:, :p].T @ J[:, p:], J[:, p:].T @ J[:, p:]
        reduced += A - B @ np.linalg.solve(C, B.T)
        squares += float((r**2).sum())
        observations += r.size
    variance = squares / max(1, observations - p - 6 * len(objects))
    return np.sqrt(np.diag(np.linalg.inv(reduced)) * variance)


def pose_of(view: View, board: Board, result: Fit) -> np.ndarray:
    """The board normal ``[3]`` of ``view`` (z > 0) under ``result``'s intrinsics (``solvePnP``)."""
    import cv2

    pixels = np.ascontiguousarray(view.pixels, np.float64).reshape(-1, 1, 2)
    if result.model == "fisheye":
        normalised = cv2.fisheye.undistortPoints(pixels, result.K, result.D)
    else:
        normalised = cv2.undistortPoints(pixels, result.K, result.D)
    _, rvec, _ = cv2.solvePnP(board.corner_points()[view.ids], normalised, np.eye(3), None)
    normal = cv2.Rodrigues(rvec)[0][:, 2]
    return normal if normal[2] > 0 else -normal


# --- the command's procedure -----------------------------------------------------------------------


def calibrate_camera(video: str | Path, board: Board, model: str = "pinhole") -> Calibration:
    """Calibrate from the board video (or image folder) ``video``; refusals are ``ArthrosplatError``
    (a ``model`` not in :data:`MODELS`, which the command's choices rule out, is a ``ValueError``)."""
    if model not in MODELS:
        raise ValueError(f"--model {model!r}: use one of {', '.join(MODELS)}")
    detected, fov, frames_read = read_views(video, board)
    if not detected:
        kind = "ChArUco board" if board.kind == "charuco" else "chessboard"
        dictionary = f", --dictionary {board.dictionary}" if board.kind == "charuco" else ""
        raise ArthrosplatError(
            f"no {kind} {board.cols}x{board.rows} found in any of the {frames_read} frames read from {video}; "
            f"check --board, --squares (squares across x down, not inner corners){dictionary} and that the "
            f"board is lit and in focus"
        )
    fov_mask = fov.mask()
    views = usable_views(detected, board, fov_mask)
    if len(views) < MIN_FRAMES:
        raise ArthrosplatError(
            f"too few board views: {len(views)} usable of {len(detected)} detections in {frames_read} frames "
            f"(need {MIN_FRAMES}: each with {MIN_CORNERS}+ corners inside the field stop, sharp, not a repeat); "
            f"film the board longer, moving it slowly through the field of view"
        )
    size = (fov.width, fov.height)
    chosen = select_views(views, MAX_FRAMES, use_tilt=False)
    result = fit(chosen, board, model, size)
    if len(views) > MAX_FRAMES:
        # Tilts need intrinsics: a first calibration on a coverage-only choice gives them.
        for view in views:
            view.tilt_bin = tilt_bin(pose_of(view, board, result))
        chosen = select_views(views, MAX_FRAMES, use_tilt=True)
        result = fit(chosen, board, model, size)
    per_view = result.view_rms()
    outliers = per_view > max(0.5, OUTLIER_VIEW_FACTOR * float(np.median(per_view)))
    if outliers.any() and len(chosen) - int(outliers.sum()) >= MIN_FRAMES:
        log.info(
            "dropped %d outlier view(s): frames %s", outliers.sum(), [v.index for v, o in zip(chosen, outliers) if o]
        )
        chosen = [v for v, o in zip(chosen, outliers) if not o]
        result = fit(chosen, board, model, size)
    coverage = _coverage(chosen, fov_mask, result)
    camera = _camera(result, size)
    summary = _summary(camera, result, chosen, coverage, len(detected), frames_read)
    _refuse_poor(result, coverage, len(chosen))
    return Calibration(camera, result, chosen, fov, coverage, summary)


def _coverage(views: list[View], fov_mask: np.ndarray, result: Fit) -> dict[str, Any]:
    covered = set().union(*(v.cells for v in views))
    cells = fov_cells(fov_mask)
    normals = result.normals()
    tilts = np.degrees(np.arccos(np.clip(normals[:, 2], -1.0, 1.0)))
    return {
        "fraction": round(len(covered) / max(1, cells), 4),
        "cells_covered": len(covered),
        "cells_in_field_of_view": cells,
        "grid": f"{COVERAGE_GRID}x{COVERAGE_GRID}",
        "tilt_spread_deg": round(tilt_spread_deg(normals), 2),
        "tilt_deg": [round(float(tilts.min()), 2), round(float(tilts.max()), 2)],
    }


def _camera(result: Fit, size: tuple[int, int]) -> Camera:
    """The calibration as our ``camera.json`` (``cx, cy`` + 0.5), validated as any camera file is."""
    coefficients = [float(d) for d in result.D]
    data = {
        "width": size[0],
        "height": size[1],
        "fx": float(result.K[0, 0]),
        "fy": float(result.K[1, 1]),
        "cx": float(result.K[0, 2]) + 0.5,
        "cy": float(result.K[1, 2]) + 0.5,
        "distortion_model": "fisheye" if result.model == "fisheye" else "opencv",
        "distortion": coefficients,
    }
    return Camera.from_dict(data, source="the calibration")


def _summary(
    camera: Camera, result: Fit, views: list[View], coverage: dict[str, Any], detections: int, frames_read: int
) -> dict[str, Any]:
    names = ("fx", "fy", "cx", "cy", *coefficient_names(result.model, len(result.D)))
    return {
        "model": result.model,
        "rms_px": round(result.rms_px, 4),
        "frames_used": len(views),
        "frames": [v.index for v in views],
        "corners_used": int(sum(len(v.ids) for v in views)),
        "detections": detections,
        "frames_read": frames_read,
        "sigma": {name: float(f"{s:.4g}") for name, s in zip(names, result.sigma)},
        "coverage": coverage,
        "camera": {**camera.to_dict(), "distortion_model": camera.distortion_model},
        "thresholds": {
            "min_frames": MIN_FRAMES,
            "min_coverage": MIN_COVERAGE,
            "min_tilt_spread_deg": MIN_TILT_SPREAD_DEG,
            "max_rms_px": MAX_RMS_PX,
            "max_focal_sigma": MAX_FOCAL_SIGMA,
        },
        "units": {"rms_px": "pixels", "sigma": "1σ; fx fy cx cy in pixels, coefficients unitless", "tilt": "degrees"},
    }


def _refuse_poor(result: Fit, coverage: dict[str, Any], views: int) -> None:
    """Refuse a calibration that the views do not determine, naming the figure and the fix."""
    if coverage["fraction"] < MIN_COVERAGE:
        raise ArthrosplatError(
            f"poor coverage: the board's corners reach only {100 * coverage['fraction']:.0f}% of the field of "
            f"view's cells (need {100 * MIN_COVERAGE:.0f}%), so the distortion towards the rim is not determined; "
            f"show the board near the rim all round, not only in the centre"
        )
    if coverage["tilt_spread_deg"] < MIN_TILT_SPREAD_DEG:
        raise ArthrosplatError(
            f"the board's tilt varies by only {coverage['tilt_spread_deg']:.1f}° over the {views} views (need "
            f"{MIN_TILT_SPREAD_DEG:g}°), so the focal length is not determined; tilt the board 20-45° to "
            f"different sides"
        )
    if result.rms_px > MAX_RMS_PX:
        raise ArthrosplatError(
            f"reprojection error {result.rms_px:.2f} px RMS (limit {MAX_RMS_PX:g} px): the lens model does not "
            f"fit; check --squares and --square-mm, or try --model "
            f"{'pinhole' if result.model == 'fisheye' else 'fisheye'} for a wide-angle scope"
        )
    for name, value, sigma in (("fx", result.K[0, 0], result.sigma[0]), ("fy", result.K[1, 1], result.sigma[1])):
        if not sigma <= MAX_FOCAL_SIGMA * value:
            raise ArthrosplatError(
                f"the focal length is not determined: {name} = {value:.1f} ± {sigma:.1f} px "
                f"({100 * sigma / value:.2f}%, limit {100 * MAX_FOCAL_SIGMA:g}%); add tilted, closer views"
            )
