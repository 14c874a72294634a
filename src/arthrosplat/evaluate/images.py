"""Rendering fidelity inside the field-of-view mask: PSNR and SSIM as scikit-image defines them.

Outside the scope's field stop the input is black and a render is whatever the background is;
counting those pixels would inflate PSNR (the paper's COLMAP remark is about the same effect).
Both metrics therefore average over the FOV mask only. With a full mask they equal
``skimage.metrics.peak_signal_noise_ratio`` and ``structural_similarity`` exactly.

:func:`fov_scores` also gives both with the frame's specular highlights left out
(``ingest.specular.specular_mask`` of the input frame, the detection training keeps out of its
loss): a highlight follows the light, not the tissue, so a static model cannot reproduce it at a
held-out pose, and its squared error is large. The pair of figures tells how much of a PSNR gap
the highlights explain.

LPIPS is not computed: it needs pretrained network weights (AlexNet/VGG), which are not shipped
and cannot be fetched here.

:func:`evaluate_images` is the stage's rendering part: both metrics of the AR session's renders on
the training and held-out frames of :func:`training_split`, with side-by-side PNGs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage

if TYPE_CHECKING:
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.run import RunPaths


def _as_float(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, dtype=np.float64)
    return image if image.ndim == 3 else image[..., None]


def _check(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    if pred.shape != gt.shape:
        raise ValueError(f"image shapes differ: {pred.shape} vs {gt.shape}")
    if mask is None:
        return np.ones(gt.shape[:2], dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != gt.shape[:2]:
        raise ValueError(f"mask shape {mask.shape} does not match image {gt.shape[:2]}")
    if not mask.any():
        raise ValueError("mask is empty")
    return mask


def masked_psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, data_range: float = 255.0) -> float:
    """PSNR (dB) over the pixels inside ``mask``, all channels: ``10 log10(R² / MSE)``.

    Args:
        pred, gt: ``[H, W, 3]`` or ``[H, W]`` images on the same scale (uint8: ``data_range`` 255).
        mask: ``[H, W]`` bool, ``None`` for every pixel. ``inf`` for identical images.
    """
    mask = _check(pred, gt, mask)
    diff = _as_float(pred)[mask] - _as_float(gt)[mask]
    mse = float(np.mean(diff**2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(data_range**2 / mse))


def ssim_map(
    pred: np.ndarray,
    gt: np.ndarray,
    data_range: float = 255.0,
    *,
    gaussian_weights: bool = True,
    sigma: float = 1.5,
    win_size: int = 7,
    use_sample_covariance: bool = False,
    k1: float = 0.01,
    k2: float = 0.03,
) -> tuple[np.ndarray, int]:
    """Per-pixel SSIM ``[H, W, C]`` computed exactly as ``skimage.metrics.structural_similarity(full=True)``.

    ``gaussian_weights`` uses the σ = 1.5, 11 × 11 Gaussian window of Wang et al. (with
    ``use_sample_covariance=False`` that is their definition, also what 3DGS reports); otherwise a
    ``win_size`` uniform window. Borders are reflected as scikit-image does.

    Returns:
        The SSIM map and ``pad``, the border width scikit-image leaves out of its mean.
    """
    x = _as_float(pred)
    y = _as_float(gt)
    if gaussian_weights:
        truncate = 3.5
        win_size = 2 * int(truncate * sigma + 0.5) + 1

        def window(image: np.ndarray) -> np.ndarray:
            return ndimage.gaussian_filter(image, sigma=(sigma, sigma, 0), truncate=truncate, mode="reflect")
    else:

        def window(image: np.ndarray) -> np.ndarray:
            return ndimage.uniform_filter(image, size=(win_size, win_size, 1), mode="reflect")

    count = win_size**2
    norm = count / (count - 1) if use_sample_covariance else 1.0
    ux, uy = window(x), window(y)
    vx = norm * (window(x * x) - ux * ux)
    vy = norm * (window(y * y) - uy * uy)
    vxy = norm * (window(x * y) - ux * uy)
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    S = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux**2 + uy**2 + c1) * (vx + vy + c2))
    return S, (win_size - 1) // 2


def masked_ssim(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray | None = None,
    data_range: float = 255.0,
    *,
    exclude: np.ndarray | None = None,
    **options,
) -> float:
    """Mean SSIM over the pixels inside ``mask`` (and away from the image border), averaged over channels.

    Pixels outside the mask are set to 0 in both images first, so that whatever a render shows
    outside the field stop does not leak into the windows of pixels near its edge. With a full
    mask this is ``structural_similarity(pred, gt, data_range=..., channel_axis=-1, **options)``.
    ``exclude``: ``[H, W]`` bool pixels left out of the mean only (they stay in their neighbours'
    windows, as they are in the image). ``options`` are those of :func:`ssim_map`.
    """
    mask = _check(pred, gt, mask)
    keep = mask[..., None] if np.asarray(gt).ndim == 3 else mask
    S, pad = ssim_map(np.where(keep, pred, 0), np.where(keep, gt, 0), data_range, **options)
    inside = mask.copy()
    if exclude is not None:
        inside &= ~np.asarray(exclude, dtype=bool)
    if pad:
        inside[:pad, :] = inside[-pad:, :] = False
        inside[:, :pad] = inside[:, -pad:] = False
    if not inside.any():
        raise ValueError("mask has no pixel away from the image border")
    return float(np.mean(S[inside]))


def fov_scores(pred: np.ndarray, gt: np.ndarray, fov: np.ndarray | None = None) -> dict[str, float]:
    """PSNR (dB) and SSIM of a render inside the field of view, with and without the specular highlights.

    Args:
        pred, gt: ``[H, W, 3]`` uint8 RGB render and input frame (the highlights are found in ``gt``).
        fov: ``[H, W]`` bool field of view, ``None`` for the whole image.

    Returns:
        ``psnr``, ``ssim`` (:func:`masked_psnr`, :func:`masked_ssim` inside ``fov``),
        ``psnr_no_specular``, ``ssim_no_specular`` (the same, the highlights of
        ``ingest.specular.specular_mask(gt, fov)`` left out) and ``specular_share`` (their share of
        the field of view). Without a highlight the pairs are equal.
    """
    from arthrosplat.ingest.specular import specular_mask

    fov = _check(pred, gt, fov)
    highlight = specular_mask(np.asarray(gt, dtype=np.uint8), fov)
    keep = fov & ~highlight
    out = {"psnr": masked_psnr(pred, gt, fov), "ssim": masked_ssim(pred, gt, fov)}
    if keep.any():
        out["psnr_no_specular"] = masked_psnr(pred, gt, keep)
        out["ssim_no_specular"] = masked_ssim(pred, gt, fov, exclude=highlight)
    else:
        out["psnr_no_specular"] = out["ssim_no_specular"] = float("nan")
    out["specular_share"] = float(highlight.sum() / fov.sum())
    return out


def side_by_side(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """``[H, 3W, 3]`` uint8: ground truth | render | amplified absolute error (×4), outside ``mask`` dimmed."""
    gt = np.asarray(gt, dtype=np.uint8)
    pred = np.asarray(pred, dtype=np.uint8)
    error = np.clip(4.0 * np.abs(gt.astype(np.float64) - pred.astype(np.float64)).mean(axis=-1), 0, 255)
    error = np.repeat(error[..., None], 3, axis=-1).astype(np.uint8)
    if mask is not None:
        error[~np.asarray(mask, dtype=bool)] //= 4
    return np.concatenate([gt, pred, error], axis=1)


def write_side_by_side(path: str | Path, gt: np.ndarray, pred: np.ndarray, mask: np.ndarray | None = None) -> None:
    """Write :func:`side_by_side` as PNG."""
    from arthrosplat.io import write_image

    write_image(path, side_by_side(gt, pred, mask))


# --- the stage's rendering part ------------------------------------------------------------------


def training_split(paths: RunPaths) -> tuple[list[int], list[int]] | None:
    """``(train frames, held-out frames)`` from ``RUN/splat/train.json``, or ``None`` without it."""
    from arthrosplat.io import read_json

    path = paths.splat_dir / "train.json"
    if not path.is_file():
        return None
    metrics = read_json(path, "training summary").get("metrics", {})
    train = [int(f["frame"]) for f in metrics.get("train", {}).get("frames", [])]
    test = [
        int(f["frame"])
        for key in ("heldout_keyframes", "heldout_frames")
        for f in metrics.get(key, {}).get("frames", [])
    ]
    return train, test


def evaluate_images(
    ar_run: Any, split: tuple[list[int], list[int]], conf: EvaluateConfig, eval_dir: Path
) -> dict[str, float]:
    """Masked PSNR / SSIM of renders at the run's poses against the ingested frames, also with the
    frames' specular highlights left out (``psnr_test_no_specular``, …; :func:`fov_scores`);
    side-by-side PNGs."""
    mask = ar_run.fov_mask
    out: dict[str, float] = {}
    for name, frames in (("train", split[0]), ("test", split[1])):
        scores = []
        for number, frame in enumerate(frames):
            # A model trained with the scope's light holds albedo: compare what the scope would have seen.
            pred = ar_run.render_frame(frame, "as seen by the scope")
            image = ar_run.frame_image(frame)
            scores.append(fov_scores(pred, image, mask))
            if name == "test" and number < conf.side_by_side:
                write_side_by_side(eval_dir / "renders" / f"{frame:06d}.png", image, pred, mask)
        if frames:
            keys = {
                "psnr": f"psnr_{name}",
                "ssim": f"ssim_{name}",
                "psnr_no_specular": f"psnr_{name}_no_specular",
                "ssim_no_specular": f"ssim_{name}_no_specular",
                "specular_share": f"specular_share_{name}",
            }
            for key, flat in keys.items():
                out[flat] = float(np.nanmean([s[key] for s in scores]))
            out[f"frames_{name}"] = len(frames)
    return out
