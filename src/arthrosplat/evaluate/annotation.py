"""Annotation anchoring: one seed mask of a structure, a mask on every frame, mIoU against the GT.

The seed is the GT mask of the structure (default the anterior cruciate ligament, ``acl``) in the
first frame where it is visible. Our side is the AR annotation tool (the seed mask lifted onto the
Gaussians and rendered into every frame), given to :func:`evaluate_masks` as its masks; the
baseline here is a weight-free video-mask propagation: the previous frame's mask warped along
dense optical flow (OpenCV DIS or Farnebäck), standing in for the paper's Cutie.

IoU and the boundary F-score (2 px, as DAVIS scores contours) are taken on the frames where the
GT structure covers at least ``min_pixels`` pixels; a frame where a method predicts nothing there
scores 0.

:func:`evaluate_annotation` is the stage's annotation part: any tool's ``annotate`` (the stage
passes the AR session's ``annotate_mask``) and the flow baseline, seeded alike, scored alike.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_image, write_json

if TYPE_CHECKING:
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.ground_truth import GroundTruth

AnnotateFn = Callable[[int, np.ndarray], dict[int, np.ndarray]]
"""``annotate(seed_frame, seed_mask [H, W] bool) -> {frame: mask [H, W] bool}``: the annotation tool seeded
on input frame ``seed_frame`` with a mask in GT resolution, returning its masks for the frames it covers."""

Click = tuple[int, float, float, bool]
"""A correction click: ``(frame, u, v, add)`` in GT pixel coordinates (centres at +0.5); ``add``
says the pixel belongs to the structure (``False``: remove what is there)."""

CorrectFn = Callable[[int, np.ndarray, Sequence[Click]], dict[int, np.ndarray]]
"""``correct(seed_frame, seed_mask, clicks) -> {frame: mask}``: the same tool seeded the same way and
then given the correction ``clicks`` (the tool's own ``--add`` / ``--remove``)."""

#: Names accepted for a structure besides its own ``labels.json`` name.
STRUCTURE_ALIASES: dict[str, tuple[str, ...]] = {
    "acl": ("anterior_cruciate_ligament", "anterior cruciate ligament"),
    "pcl": ("posterior_cruciate_ligament", "posterior cruciate ligament"),
}


def structure_label(names: dict[int, str], structure: str) -> int:
    """The label id of ``structure`` in ``names`` (``labels.json``: id → name), by name or alias."""
    wanted = structure.strip().lower()
    for label, name in names.items():
        name = name.lower()
        if name == wanted or wanted in STRUCTURE_ALIASES.get(name, ()) or name in STRUCTURE_ALIASES.get(wanted, ()):
            return int(label)
    raise ArthrosplatError(f"structure {structure!r} is not in labels.json; known: {', '.join(names.values())}")


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two ``[H, W]`` bool masks; ``nan`` when both are empty."""
    pred = np.asarray(pred, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    union = np.count_nonzero(pred | gt)
    return float("nan") if union == 0 else float(np.count_nonzero(pred & gt) / union)


def boundary(mask: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool: the mask's pixels with a 4-neighbour outside it (the image border is outside)."""
    mask = np.asarray(mask, dtype=bool)
    padded = np.pad(mask, 1, constant_values=False)
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~interior


def boundary_f(pred: np.ndarray, gt: np.ndarray, tolerance_px: float = 2.0) -> float:
    """Boundary F-score (DAVIS' F): harmonic mean of boundary precision and recall within ``tolerance_px``.

    Precision: share of the predicted mask's boundary pixels within ``tolerance_px`` (Euclidean,
    pixel centres) of a GT boundary pixel; recall the other way round. ``nan`` when both masks are
    empty, 0 when only one is.
    """
    from scipy.ndimage import distance_transform_edt

    bp, bg = boundary(pred), boundary(gt)
    if not bp.any() and not bg.any():
        return float("nan")
    if not bp.any() or not bg.any():
        return 0.0
    to_gt = distance_transform_edt(~bg)
    to_pred = distance_transform_edt(~bp)
    precision = float(np.mean(to_gt[bp] <= tolerance_px))
    recall = float(np.mean(to_pred[bg] <= tolerance_px))
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def first_visible(gt_masks: dict[int, np.ndarray], min_pixels: int) -> int | None:
    """The smallest frame index whose GT mask has ≥ ``min_pixels`` pixels, or ``None``."""
    for frame in sorted(gt_masks):
        if np.count_nonzero(gt_masks[frame]) >= min_pixels:
            return frame
    return None


CLICK_MIN_DEPTH_PX = 3.0
"""How far inside an error region a correction click must land (a click covers a 2.5 px disc)."""


def correction_click(
    pred: np.ndarray, gt: np.ndarray, min_depth_px: float = CLICK_MIN_DEPTH_PX
) -> tuple[float, float, bool] | None:
    """Where a user fixes ``pred`` with one click (the click simulation of interactive segmentation
    benchmarks, as in RITM): at the pixel deepest inside the thickest error region, an *add* click
    where the structure was missed, a *remove* click where something else was taken.

    Args:
        pred, gt: ``[H, W]`` bool; the image border counts as the regions' edge.
        min_depth_px: the least distance from the click to the error region's edge. A thinner
            error is a boundary a click cannot point at (a click covers a disc of 2.5 px,
            ``segment3d.click_gaussians``), so it gets none.

    Returns:
        ``(u, v, add)`` (pixel centre coordinates), or ``None`` when no error is that thick.

    Example:
        >>> gt = np.zeros((9, 9), bool); gt[2:7, 2:7] = True
        >>> correction_click(np.zeros_like(gt), gt)
        (4.5, 4.5, True)
    """
    from scipy.ndimage import distance_transform_edt

    pred = np.asarray(pred, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    if pred.shape != gt.shape:
        raise ValueError(f"masks differ in size: {pred.shape} and {gt.shape}")
    depth = {
        add: distance_transform_edt(np.pad(region, 1))[1:-1, 1:-1]
        for add, region in ((True, gt & ~pred), (False, pred & ~gt))
    }
    add = bool(depth[True].max() >= depth[False].max())
    if depth[add].max() < min_depth_px:
        return None
    v, u = np.unravel_index(int(depth[add].argmax()), gt.shape)
    return float(u) + 0.5, float(v) + 0.5, add


WRONG_BELOW = 0.85
"""A frame whose IoU is below this is wrong, and gets the correction click (issue 16's goal)."""


def worst_frame_click(
    predicted: dict[int, np.ndarray],
    gt_masks: dict[int, np.ndarray],
    scores: dict[int, float],
    wrong_below: float = WRONG_BELOW,
) -> Click | None:
    """The one correction click a user gives: on the scored frame with the lowest score (of
    ``scores``, frame → IoU) that has an error a click can point at (:func:`correction_click`).

    Only a wrong frame gets one: IoU below ``wrong_below`` (issue 16's goal). On a frame that is
    already right, the thickest error is a strip along an attachment, and a click there takes
    Gaussians of both sides.

    Returns:
        ``(frame, u, v, add)`` in GT pixels, or ``None`` when no wrong frame has such an error.
    """
    wrong = (f for f, v in scores.items() if np.isfinite(v) and v < wrong_below)
    for frame in sorted(wrong, key=lambda f: scores[f]):
        gt = gt_masks[frame]
        click = correction_click(prediction_at(predicted, frame, gt.shape), gt)
        if click is not None:
            return frame, *click
    return None


def evaluate_masks(
    predicted: dict[int, np.ndarray],
    gt_masks: dict[int, np.ndarray],
    min_pixels: int,
    metric: Callable[[np.ndarray, np.ndarray], float] | None = None,
) -> dict[int, float]:
    """IoU (or ``metric(pred, gt)``, e.g. :func:`boundary_f`) per frame where the GT structure has
    ≥ ``min_pixels`` pixels; a missing prediction counts as empty."""
    metric = iou if metric is None else metric
    scores = {}
    for frame, gt in sorted(gt_masks.items()):
        if np.count_nonzero(gt) < min_pixels:
            continue
        scores[frame] = metric(prediction_at(predicted, frame, gt.shape), gt)
    return scores


def prediction_at(predicted: dict[int, np.ndarray], frame: int, shape: tuple[int, int]) -> np.ndarray:
    """A method's mask of ``frame`` at the GT's ``shape`` ``(H, W)``: resized when the method
    predicts at another size, empty when it predicts nothing there."""
    pred = predicted.get(frame)
    if pred is None:
        return np.zeros(shape, dtype=bool)
    return resize_mask(pred, shape) if pred.shape != shape else np.asarray(pred, dtype=bool)


def resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of a bool mask to ``shape`` ``(H, W)``."""
    import cv2

    return cv2.resize(np.asarray(mask, dtype=np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0


def dense_flow(target_gray: np.ndarray, source_gray: np.ndarray, method: str = "dis") -> np.ndarray:
    """Flow ``[H, W, 2]`` (pixels, x then y) from each pixel of ``target_gray`` to where it is in ``source_gray``.

    ``method``: ``"dis"`` (OpenCV DIS, medium preset) or ``"farneback"``. Both images ``[H, W]`` uint8.
    """
    import cv2

    if method == "dis":
        # the stubs make the output argument required; OpenCV allocates it when it is None
        flow = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        return flow.calc(target_gray, source_gray, None)  # type: ignore[call-overload]
    if method == "farneback":
        return cv2.calcOpticalFlowFarneback(target_gray, source_gray, None, 0.5, 4, 21, 5, 5, 1.1, 0)
    raise ValueError(f"unknown optical-flow method {method!r} (dis or farneback)")


def warp_mask(
    mask: np.ndarray, flow: np.ndarray, reverse_flow: np.ndarray | None = None, consistency_px: float = 1.0
) -> np.ndarray:
    """Backward-warp a bool mask ``[H, W]`` with ``flow [H, W, 2]`` (target pixel → source pixel).

    With ``reverse_flow`` (source → target) a target pixel whose round trip misses by more than
    ``consistency_px + 5 %`` of the flow is dropped: it was hidden in the source (uncovered
    background behind a moving structure), where the smooth flow field would otherwise drag the
    mask along and let it grow frame after frame.
    """
    import cv2

    H, W = mask.shape
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    map_x, map_y = xs + flow[..., 0], ys + flow[..., 1]
    warped = (
        cv2.remap(
            mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
        )
        >= 0.5
    )
    if reverse_flow is not None:
        back = cv2.remap(reverse_flow, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        miss = np.linalg.norm(flow + back, axis=-1)
        warped &= miss <= consistency_px + 0.05 * np.linalg.norm(flow, axis=-1)
    return warped


def propagate_by_flow(
    images: list[np.ndarray],
    seed_row: int,
    seed_mask: np.ndarray,
    fov_mask: np.ndarray | None = None,
    method: str = "dis",
    consistency_check: bool = True,
) -> list[np.ndarray]:
    """The baseline: carry ``seed_mask`` from ``images[seed_row]`` to every other image along optical flow.

    Each image's mask is the neighbouring (towards the seed) image's mask warped by the dense flow
    between the two, so errors accumulate as in any propagation method without re-detection;
    ``consistency_check`` drops pixels failing the forward–backward flow check (see :func:`warp_mask`).

    Args:
        images: the sequence in order, ``[H, W, 3]`` uint8 RGB each.
        seed_row: position of the seed image in ``images``.
        seed_mask: ``[H, W]`` bool.
        fov_mask: ``[H, W]`` bool; masks are cut to it.

    Returns:
        One ``[H, W]`` bool mask per image (the seed's is ``seed_mask`` itself).
    """
    import cv2

    gray = [cv2.cvtColor(np.asarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY) for image in images]
    masks: list[np.ndarray | None] = [None] * len(images)
    masks[seed_row] = seed = np.asarray(seed_mask, dtype=bool)
    for step in (1, -1):
        row, previous = seed_row + step, seed
        while 0 <= row < len(images):
            flow = dense_flow(gray[row], gray[row - step], method)
            reverse = dense_flow(gray[row - step], gray[row], method) if consistency_check else None
            mask = warp_mask(previous, flow, reverse)
            masks[row] = previous = mask if fov_mask is None else mask & fov_mask
            row += step
    return [m for m in masks if m is not None]


def summarise(
    scores: dict[int, float], prefix: str, boundary_scores: dict[int, float] | None = None
) -> dict[str, float]:
    """``{prefix}_miou``, ``{prefix}_iou_median``, ``{prefix}_frames`` from per-frame IoUs, and
    ``{prefix}_boundary_f`` (mean boundary F, 2 px) when ``boundary_scores`` are given."""
    values = np.array([v for v in scores.values() if np.isfinite(v)])
    if len(values) == 0:
        return {f"{prefix}_frames": 0}
    out = {
        f"{prefix}_miou": float(values.mean()),
        f"{prefix}_iou_median": float(np.median(values)),
        f"{prefix}_frames": int(len(values)),
    }
    if boundary_scores is not None:
        f = np.array([v for v in boundary_scores.values() if np.isfinite(v)])
        if len(f):
            out[f"{prefix}_boundary_f"] = float(f.mean())
    return out


def pixel_scores(
    predicted: dict[int, np.ndarray],
    gt_masks: dict[int, np.ndarray],
    prefix: str,
    fov: np.ndarray | None = None,
) -> dict[str, float]:
    """Pixel precision and recall summed over every frame of ``gt_masks`` (frame → ``[H, W]`` bool,
    the seed left out by the caller), and the labelled area where the structure is out of view.

    ``{prefix}_precision``: Σ|pred ∩ gt| / Σ|pred|; ``{prefix}_recall``: Σ|pred ∩ gt| / Σ|gt| (a frame
    where the structure is out of view adds its labelled pixels to Σ|pred| only). In the frames whose
    GT mask is empty: ``{prefix}_out_of_view_frames``, and the labelled share of the field of view
    (``fov [H, W]`` bool; the whole frame without it), its mean ``{prefix}_out_of_view_share`` and
    largest ``{prefix}_out_of_view_share_max`` (fractions, the goal is ≤ 0.01). A ratio with nothing
    to divide is left out.

    >>> gt = {0: np.eye(4, dtype=bool), 1: np.zeros((4, 4), bool)}
    >>> pred = {0: np.eye(4, dtype=bool) | np.eye(4, k=1, dtype=bool), 1: np.eye(4, dtype=bool)}
    >>> {k: round(v, 3) for k, v in pixel_scores(pred, gt, "x").items()}
    {'x_precision': 0.364, 'x_recall': 1.0, 'x_out_of_view_frames': 1, 'x_out_of_view_share': 0.25, \
'x_out_of_view_share_max': 0.25}
    """
    hit = labelled = present = 0
    shares: list[float] = []
    for frame, gt in sorted(gt_masks.items()):
        gt = np.asarray(gt, dtype=bool)
        pred = prediction_at(predicted, frame, gt.shape)
        area = gt.size if fov is None or fov.shape != gt.shape else int(np.count_nonzero(fov))
        if fov is not None and fov.shape == gt.shape:
            pred = pred & fov
        hit += int(np.count_nonzero(pred & gt))
        labelled += int(np.count_nonzero(pred))
        present += int(np.count_nonzero(gt))
        if not gt.any():
            shares.append(np.count_nonzero(pred) / max(area, 1))
    out: dict[str, float] = {}
    if labelled:
        out[f"{prefix}_precision"] = hit / labelled
    if present:
        out[f"{prefix}_recall"] = hit / present
    out[f"{prefix}_out_of_view_frames"] = len(shares)
    if shares:
        out[f"{prefix}_out_of_view_share"] = float(np.mean(shares))
        out[f"{prefix}_out_of_view_share_max"] = float(np.max(shares))
    return out


def plot_iou_histogram(path: str | Path, scores_by_method: dict[str, Iterable[float]]) -> None:
    """Histogram of per-frame IoU for each method, overlaid (the paper's Fig. 4b)."""
    from arthrosplat.evaluate.plots import new_figure, save_figure

    fig, ax = new_figure()
    bins = np.linspace(0, 1, 21)
    for method, scores in scores_by_method.items():
        values = np.array([v for v in scores if np.isfinite(v)])
        if len(values):
            ax.hist(values, bins=bins, alpha=0.55, label=f"{method} (mIoU {values.mean():.3f})")
    ax.set_xlabel("IoU per frame")
    ax.set_ylabel("frames")
    ax.set_title("annotation accuracy")
    ax.legend()
    save_figure(fig, path)


# --- the stage's annotation part -----------------------------------------------------------------


def gt_structure_masks(gt: GroundTruth, frames: list[int], label: int) -> dict[int, np.ndarray]:
    """GT masks ``[H, W]`` bool of part ``label`` for those ``frames`` that have a GT label image."""
    masks = {}
    for frame in frames:
        labels = gt.labels(frame)
        if labels is not None:
            masks[frame] = labels == label
    return masks


def evaluate_annotation(
    annotate: AnnotateFn | None,
    gt: GroundTruth,
    registered: list[int],
    ingested: list[int],
    conf: EvaluateConfig,
    eval_dir: Path,
    notes: list[str],
    run_images: Callable[[int], np.ndarray] | None = None,
    correct: CorrectFn | None = None,
) -> dict[str, float]:
    """mIoU and boundary F (2 px) of ``annotate`` (ours) and of the flow baseline on the registered frames
    showing the structure.

    Both are seeded with the GT mask of the first registered frame where the structure covers
    ``seed_pixels`` (default: where it is visible);
    that seed frame itself is not scored. The baseline runs over every ingested frame in order
    (the video it would see), on the phantom's frames when they are beside ``gt_dir`` (input
    resolution), else on ``run_images(frame)``. With ``correct``, one correction click
    (:func:`correction_click`) on the worst frame of ours is
    given to the tool and the whole sequence scored again (``annotation_click_*``).
    """
    label = structure_label(gt.names, conf.structure)
    gt_masks = gt_structure_masks(gt, registered, label)
    seed_pixels = conf.min_structure_pixels if conf.seed_pixels is None else conf.seed_pixels
    seed = first_visible(gt_masks, seed_pixels)
    if seed is None:
        notes.append(f"annotation: {conf.structure} covers ≥ {seed_pixels} px in no registered frame")
        return {}
    scored = {f: m for f, m in gt_masks.items() if f != seed}
    out: dict[str, float] = {"annotation_seed_frame": int(seed)}
    scores: dict[str, dict[int, float]] = {}

    def score(key: str, prefix: str, predicted: dict[int, np.ndarray]) -> None:
        scores[key] = evaluate_masks(predicted, scored, conf.min_structure_pixels)
        boundary = evaluate_masks(predicted, scored, conf.min_structure_pixels, boundary_f)
        out.update(summarise(scores[key], prefix, boundary))
        out.update(pixel_scores(predicted, scored, prefix, gt.fov_mask))  # precision, recall, out of view

    if annotate is not None:
        predicted = annotate(seed, gt_masks[seed])
        score("ours", "annotation", predicted)
        if correct is not None:
            click = worst_frame_click(predicted, gt_masks, scores["ours"])
            if click is None:
                notes.append(
                    f"annotation: no frame of ours is wrong (IoU < {WRONG_BELOW}) by an error "
                    f"{CLICK_MIN_DEPTH_PX:g} px thick; no correction click"
                )
            else:
                score("ours_click", "annotation_click", correct(seed, gt_masks[seed], [click]))
                out["annotation_click_frame"] = int(click[0])
                out["annotation_click_add"] = int(click[3])  # 1: an add click, 0: a remove click
    if "baseline" not in conf.skip:
        order = sorted(ingested)
        images = []
        for frame in order:
            if gt.frames_dir is not None and (gt.frames_dir / f"{frame:06d}.png").is_file():
                images.append(read_image(gt.frames_dir / f"{frame:06d}.png"))
            elif run_images is not None:
                images.append(run_images(frame))
            else:
                notes.append("baseline: no frames to propagate through")
                images = []
                break
        if images and seed in order:
            shape = gt_masks[seed].shape
            images = [im if im.shape[:2] == shape else _resize_image(im, shape) for im in images]
            fov = gt.fov_mask if gt.fov_mask is not None and gt.fov_mask.shape == shape else None
            masks = propagate_by_flow(images, order.index(seed), gt_masks[seed], fov, method=conf.flow)
            score("baseline", "baseline", {f: m for f, m in zip(order, masks)})
        elif images:
            notes.append(f"baseline: the seed frame {seed} was not ingested")
    if scores:
        plot_iou_histogram(
            eval_dir / "annotation_iou.png",
            {
                {"ours": "ours", "ours_click": "ours + 1 click"}.get(k, f"optical flow ({conf.flow})"): v.values()
                for k, v in scores.items()
            },
        )
        write_json(eval_dir / "annotation_iou.json", {k: {str(f): s for f, s in v.items()} for k, v in scores.items()})
    return out


def _resize_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
