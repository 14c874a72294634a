"""Annotation: a prompt on one frame → a mask → the model's Gaussians → a mask on every frame.

- Prompt → mask: the user's own mask, or a box / clicked points segmented by SAM through
  ``transformers`` from local weights, or without weights by OpenCV's GrabCut seeded by the
  prompt (box: outside is background; points: a disc around each is foreground).
- Mask → Gaussians: each Gaussian's blending weight inside the mask and over the whole frame
  (``blending_weights``: hidden Gaussians have none); a Gaussian joins the label when most of its
  visible weight falls inside the mask. Only the visible surface under the mask is labelled —
  not, as with picking by projected centre, whatever lies behind it.
- Label → frames: render the label's indicator as a colour channel; the share of each pixel's
  weight that belongs to the label, thresholded at ½, is the mask in that view.
- Landmarks: a 3D point projected into every frame, visible where the surface a pick finds at its
  pixel (the layer that owns it, as the landmark was picked) is not in front of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.ar.model import GaussianModel, blending_weights, render, render_coverage
from arthrosplat.ar.picking import pick_views
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, project_points

#: How many of its pick's σ a landmark may lie behind the rendered expected depth and still be seen.
LANDMARK_SIGMAS = 2.0
#: A label's uncertain band: pixels whose rendered weight is between these shares the label's (the mask
#: takes ½); the model sees the label's edge blurred over them, so which side they belong to is a guess.
BAND_LOW, BAND_HIGH = 0.2, 0.8
#: The band's hatching: one pixel of every this many along the diagonals.
BAND_STRIPE_PX = 4

#: Highlight colours given to labels in turn (RGB 0..255).
PALETTE = ((255, 64, 64), (64, 200, 255), (255, 200, 0), (120, 255, 120), (255, 96, 255), (255, 160, 64))


def box_mask(shape: tuple[int, int], box: Sequence[float]) -> np.ndarray:
    """``[H, W]`` bool: pixels whose centre lies in ``box`` ``(x0, y0, x1, y1)`` (pixel coordinates)."""
    H, W = shape
    x0, y0, x1, y1 = box
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    return ((v >= min(y0, y1)) & (v <= max(y0, y1)))[:, None] & ((u >= min(x0, x1)) & (u <= max(x0, x1)))[None, :]


def grabcut_mask(
    image: np.ndarray,
    *,
    box: Sequence[float] | None = None,
    points: np.ndarray | None = None,
    point_radius: float = 6.0,
    iterations: int = 5,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Segment the structure a prompt designates with GrabCut (no weights needed).

    Args:
        image: ``[H, W, 3]`` uint8 RGB.
        box: ``(x0, y0, x1, y1)``: the object lies inside, everything outside is background.
        points: ``[P, 2]`` clicked pixels on the object; a disc of ``point_radius`` px around each
            is certain foreground, the rest "probably background" (or, with a box, "probably foreground").
        valid: ``[H, W]`` bool field of view; outside is certain background.

    Returns:
        ``[H, W]`` bool mask.
    """
    import cv2

    if box is None and (points is None or len(points) == 0):
        raise ArthrosplatError("a prompt needs a box or at least one point")
    H, W = image.shape[:2]
    labels = np.full((H, W), cv2.GC_PR_BGD, dtype=np.uint8)
    if box is not None:
        labels[:] = cv2.GC_BGD
        labels[box_mask((H, W), box)] = cv2.GC_PR_FGD
    if points is not None and len(points):
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        for pu, pv in np.asarray(points, dtype=np.float64).reshape(-1, 2):
            labels[(u - pu) ** 2 + (v - pv) ** 2 <= point_radius**2] = cv2.GC_FGD
    if valid is not None:
        labels[~np.asarray(valid, dtype=bool)] = cv2.GC_BGD
    if not np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD)).any():
        raise ArthrosplatError("the prompt covers no pixel of the frame")
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    bgr = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    cv2.setRNGSeed(0)
    # rect=None is what OpenCV takes with GC_INIT_WITH_MASK; its stubs want a Sequence[int] regardless.
    cv2.grabCut(bgr, labels, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    return np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))


def sam_mask(
    image: np.ndarray,
    weights: str | Path,
    *,
    box: Sequence[float] | None = None,
    points: np.ndarray | None = None,
    device: str = "cpu",
) -> np.ndarray:
    """Segment with SAM (``transformers.SamModel``) loaded from a local folder.

    ``weights`` is a folder written by ``save_pretrained`` (model and processor), e.g. a
    downloaded ``facebook/sam-vit-base``; nothing is fetched. Pixel prompts use our continuous
    coordinates (SAM's are the same up to the sub-pixel offset, below its resolution).

    Returns:
        ``[H, W]`` bool mask (SAM's single-mask output, the best for an unambiguous prompt).
    """
    import torch
    from transformers import SamModel, SamProcessor

    folder = Path(weights)
    if not (folder / "config.json").is_file():
        raise ArthrosplatError(f"no SAM model in {folder} (expected a save_pretrained folder with config.json)")
    if box is None and (points is None or len(points) == 0):
        raise ArthrosplatError("a prompt needs a box or at least one point")
    processor = SamProcessor.from_pretrained(str(folder), local_files_only=True)
    # transformers' typed wrapper of ``to`` drops the bound self and so rejects the device argument.
    model = SamModel.from_pretrained(str(folder), local_files_only=True).to(device).eval()  # type: ignore[arg-type]
    prompt: dict[str, list[Any]] = {}
    if box is not None:
        prompt["input_boxes"] = [[[float(c) for c in box]]]
    if points is not None and len(points):
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2).tolist()
        prompt["input_points"] = [[pts]]
        prompt["input_labels"] = [[[1] * len(pts)]]
    inputs = processor(images=np.ascontiguousarray(image, dtype=np.uint8), return_tensors="pt", **prompt)
    with torch.no_grad():
        outputs = model(
            **{
                k: v.to(device) if hasattr(v, "to") else v
                for k, v in inputs.items()
                if k not in ("original_sizes", "reshaped_input_sizes")
            },
            multimask_output=False,
        )
    masks = processor.image_processor.post_process_masks(
        outputs.pred_masks.cpu(), inputs["original_sizes"], inputs["reshaped_input_sizes"]
    )
    return np.asarray(masks[0][0, 0], dtype=bool)


def gaussians_under_mask(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    mask: np.ndarray,
    *,
    min_share: float = 0.5,
    min_weight: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussians of the visible surface under ``mask`` in one view.

    Args:
        T_world_cam: ``[4, 4]``; ``K``: ``[3, 3]``; ``mask``: ``[height, width]`` bool.
        min_share: least fraction of a Gaussian's visible weight that must fall inside the mask.
        min_weight: least weight inside the mask (in pixels' worth: Σ over masked pixels of wᵢ).

    Returns:
        ``ids [M]`` int64 of the selected Gaussians and ``share [N]`` float64 (inside / total weight).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (height, width):
        raise ValueError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the view is {width}x{height}")
    maps = np.stack([mask.astype(np.float32), np.ones_like(mask, dtype=np.float32)])[None]
    weights, _, _ = blending_weights(model, T_world_cam, K, width, height, maps)
    inside, total = weights[0, :, 0], weights[0, :, 1]
    share = np.where(total > 0, inside / np.maximum(total, 1e-12), 0.0)
    ids = np.nonzero((share >= min_share) & (inside >= min_weight))[0].astype(np.int64)
    return ids, share


def label_masks(
    model: GaussianModel,
    ids: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    threshold: float = 0.5,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The label's mask in every view: ``[F, H, W]`` bool from poses ``T_world_cam [F, 4, 4]``.

    A pixel is inside when at least ``threshold`` of its rendered weight belongs to the label's
    Gaussians ``ids``; ``valid [H, W]`` (the field of view) cuts the masks.
    """
    member = np.zeros(len(model), dtype=np.float32)
    member[np.asarray(ids, dtype=np.int64)] = 1.0
    masks = render_coverage(model, member, T_world_cam, K, width, height) >= threshold
    if valid is not None:
        masks &= np.asarray(valid, dtype=bool)[None]
    return masks


def refine_edges(
    image: np.ndarray, coverage: np.ndarray, band_px: int = 1, iterations: int = 1, valid: np.ndarray | None = None
) -> np.ndarray:
    """Snap a projected label to the frame's edges: GrabCut in a band around its boundary.

    ``coverage [H, W]`` (the label's share of each pixel's rendered weight, 0..1): pixels more than
    ``band_px`` inside the ½ contour are certain foreground, more than ``band_px`` outside certain
    background; the band between is "probably" either as the render says, and GrabCut's colour
    models of this very frame decide it. Where the frame offers no contrast the render stands.

    Returns:
        ``[H, W]`` bool mask (the plain ½ threshold when either side is empty).
    """
    import cv2

    inside = np.asarray(coverage) >= 0.5
    if valid is not None:
        inside &= np.asarray(valid, dtype=bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band_px + 1, 2 * band_px + 1))
    sure_fg = cv2.erode(inside.astype(np.uint8), kernel) > 0
    sure_bg = cv2.dilate(inside.astype(np.uint8), kernel) == 0
    if valid is not None:
        sure_bg |= ~np.asarray(valid, dtype=bool)
    if not sure_fg.any() or not sure_bg.any():
        return inside
    labels = np.where(inside, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    labels[sure_fg] = cv2.GC_FGD
    labels[sure_bg] = cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)
    cv2.grabCut(  # type: ignore[call-overload]  # rect=None with GC_INIT_WITH_MASK, as above
        cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2BGR),
        labels,
        None,
        bgd,
        fgd,
        iterations,
        cv2.GC_INIT_WITH_MASK,
    )
    return np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))


def label_silhouettes(
    model: GaussianModel,
    ids: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """``[F, H, W]`` bool: where the label's Gaussians alone would cover a pixel (alpha ≥ ½), in front
    of whatever hides them. Against :func:`label_masks` it tells the occluded part of the label."""
    ids = np.asarray(ids, dtype=np.int64)
    alone = GaussianModel(
        model.means[ids], model.quats[ids], model.scales[ids], model.opacities[ids], model.sh[ids], model.sh_degree
    )
    import torch

    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    out = np.zeros((len(T), height, width), dtype=bool)
    if len(ids):
        ones = torch.ones(len(ids), 1, dtype=torch.float32, device=model.device)
        with torch.no_grad():
            for start in range(0, len(T), 8):
                _, alpha = render(alone, T[start : start + 8], K, width, height, mode="RGB", features=ones)
                out[start : start + 8] = alpha.cpu().numpy() >= 0.5
    if valid is not None:
        out &= np.asarray(valid, dtype=bool)[None]
    return out


def project_landmarks(
    model: GaussianModel,
    points: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    sigmas: np.ndarray | None = None,
    tolerance: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Where landmarks ``points [L, 3]`` appear in views ``T_world_cam [F, 4, 4]``, and whether they are seen.

    A landmark is visible in a view when it projects inside the image, in front of the camera, and
    the surface a pick finds at its pixel (:func:`arthrosplat.ar.picking.pick_views`: the layer that
    owns the pixel, as the landmark itself was picked) is not nearer along the ray than the landmark
    by more than ``tolerance`` (relative) or, when wider, ``LANDMARK_SIGMAS`` times its pick's 1σ
    (``sigmas [L]``, run units). Judged by the same rule that placed it, a landmark is always seen
    in the view it was picked in; a pixel without surface hides nothing.

    Returns:
        ``uv [F, L, 2]`` pixel positions (nan behind the camera) and ``visible [F, L]`` bool.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    F, L = len(T), len(points)
    own_sigma = np.zeros(L) if sigmas is None else np.nan_to_num(np.asarray(sigmas, dtype=np.float64).reshape(L))
    uv = np.full((F, L, 2), np.nan)
    visible = np.zeros((F, L), dtype=bool)
    if L == 0 or F == 0:
        return uv, visible
    z = np.zeros((F, L))
    for frame in range(F):
        uv[frame], z[frame] = project_points(K, invert_pose(T[frame]), points)
    inside = (
        np.isfinite(uv).all(axis=2)
        & (uv[..., 0] >= 0)
        & (uv[..., 0] < width)
        & (uv[..., 1] >= 0)
        & (uv[..., 1] < height)
        & (z > 0)
    )
    frames, marks = np.nonzero(inside)
    for start in range(0, len(frames), 64):
        f, m = frames[start : start + 64], marks[start : start + 64]
        picks = pick_views(model, T[f], K, uv[f, m])
        own = np.linalg.norm(points[m] - T[f, :3, 3], axis=1)  # the landmark's distance along the ray
        slack = np.maximum(tolerance * own, LANDMARK_SIGMAS * own_sigma[m])
        visible[f, m] = ~np.isfinite(picks.distance) | (picks.distance >= own - slack)
    return uv, visible


def uncertain_band(coverage: np.ndarray, low: float = BAND_LOW, high: float = BAND_HIGH) -> np.ndarray:
    """Pixels ``[H, W]`` bool where a label's share of the rendered weight (``coverage [H, W]``, 0..1)
    lies strictly between ``low`` and ``high``: the model cannot say whether they are the label's.

    >>> uncertain_band(np.array([[0.0, 0.3, 0.5, 0.9, 1.0]])).tolist()
    [[False, True, True, False, False]]
    """
    coverage = np.asarray(coverage, dtype=np.float64)
    return (coverage > low) & (coverage < high)


def overlay(
    image: np.ndarray,
    masks: Sequence[tuple[np.ndarray, Sequence[int]]] = (),
    markers: Sequence[tuple[float, float, Sequence[int], str]] = (),
    lines: Sequence[tuple[tuple[float, float], tuple[float, float], Sequence[int], str]] = (),
    alpha: float = 0.45,
    bands: Sequence[tuple[np.ndarray, Sequence[int]]] = (),
) -> np.ndarray:
    """Draw the AR overlay on an RGB frame ``[H, W, 3]`` uint8 (returns a copy).

    ``masks``: (mask [H, W] bool, colour) blended with ``alpha`` and outlined; ``bands``: (band
    [H, W] bool, colour), a label's uncertain band (:func:`uncertain_band`) hatched in its colour
    (diagonal stripes: the frame stays readable through it); ``markers``: (u, v, colour, text);
    ``lines``: ((u1, v1), (u2, v2), colour, text) — pixel coordinates.
    """
    import cv2

    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    rows, cols = np.indices(out.shape[:2])
    stripes = (rows + cols) % BAND_STRIPE_PX == 0
    for band, colour in bands:
        hatch = np.asarray(band, dtype=bool) & stripes
        out[hatch] = np.asarray(colour, dtype=np.uint8)
    for mask, colour in masks:
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            continue
        tint = np.asarray(colour, dtype=np.float32)
        out[mask] = np.round((1 - alpha) * out[mask] + alpha * tint).astype(np.uint8)
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in colour), 1, cv2.LINE_AA)
    scale = max(1, round(max(out.shape[:2]) / 400))
    for a, b, colour, text in lines:
        pa = (int(round(a[0] - 0.5)), int(round(a[1] - 0.5)))
        pb = (int(round(b[0] - 0.5)), int(round(b[1] - 0.5)))
        cv2.line(out, pa, pb, tuple(int(c) for c in colour), scale, cv2.LINE_AA)
        if text:
            mid = ((pa[0] + pb[0]) // 2 + 4, (pa[1] + pb[1]) // 2 - 4)
            cv2.putText(
                out, text, mid, cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale, tuple(int(c) for c in colour), scale, cv2.LINE_AA
            )
    for u, v, colour, text in markers:
        centre = (int(round(u - 0.5)), int(round(v - 0.5)))
        cv2.drawMarker(out, centre, tuple(int(c) for c in colour), cv2.MARKER_CROSS, 8 * scale, scale, cv2.LINE_AA)
        if text:
            cv2.putText(
                out,
                text,
                (centre[0] + 5, centre[1] - 5),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4 * scale,
                tuple(int(c) for c in colour),
                scale,
                cv2.LINE_AA,
            )
    return out
