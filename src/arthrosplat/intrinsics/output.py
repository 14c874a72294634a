"""What ``calibrate-camera`` writes: ``CAMERA.json`` (our camera file plus the figures) and its residual plot."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.intrinsics.board import Board
from arthrosplat.intrinsics.core import Calibration

log = logging.getLogger(__name__)


def residual_plot_path(out: Path) -> Path:
    """``CAMERA.residuals.png`` beside ``CAMERA.json``."""
    return out.with_name(f"{out.stem}.residuals.png")


def camera_document(calibration: Calibration, board: Board, source: Path) -> dict[str, Any]:
    """``camera.json``'s keys (``distortion_model`` always written) and a ``calibration`` key with the
    figures, the board and the input; ``Camera.load`` reads the camera keys and ignores the rest."""
    camera = calibration.camera
    return {
        **camera.to_dict(),
        "distortion_model": camera.distortion_model,
        "distortion": list(camera.distortion),
        "calibration": {
            "tool": "arthrosplat calibrate-camera",
            "source": str(source.resolve()),
            "board": {
                "kind": board.kind,
                "squares": f"{board.cols}x{board.rows}",
                "square_mm": board.square_mm,
                **({"marker_mm": board.marker_mm, "dictionary": board.dictionary} if board.kind == "charuco" else {}),
            },
            "field_of_view": calibration.field_of_view.to_dict(),
            **{k: v for k, v in calibration.summary.items() if k != "camera"},
        },
    }


def write_calibration(calibration: Calibration, board: Board, out: Path, source: Path) -> None:
    """Write ``out`` atomically, then its residual plot (skipped with a warning without matplotlib)."""
    from arthrosplat.io import write_json

    write_json(out, camera_document(calibration, board, source))
    try:
        write_residual_plot(calibration, residual_plot_path(out))
    except ArthrosplatError as exc:  # matplotlib (extra "eval") missing: the camera file is what matters
        log.warning("no residual plot: %s", exc)


def write_residual_plot(calibration: Calibration, path: Path) -> None:
    """Residual vectors (× a stated gain) at the corners over the image, and the residuals' histogram."""
    from arthrosplat.evaluate.plots import new_figure, save_figure

    fit = calibration.fit
    pixels = np.concatenate([v.pixels for v in calibration.views]) + 0.5  # continuous pixel frame
    residuals = np.concatenate(fit.residuals)
    lengths = np.hypot(residuals[:, 0], residuals[:, 1])
    width, height = calibration.camera.width, calibration.camera.height
    gain = 0.04 * max(width, height) / max(float(np.percentile(lengths, 95)), 1e-6)
    fig, (image_ax, hist_ax) = new_figure(ncols=2, width=6.0, height=4.6)
    image_ax.contour(
        calibration.field_of_view.mask(),
        levels=[0.5],
        colors="0.5",
        linewidths=1.0,
        extent=(0, width, 0, height),
        origin="upper",
    )
    image_ax.quiver(
        pixels[:, 0],
        pixels[:, 1],
        residuals[:, 0] * gain,
        residuals[:, 1] * gain,
        lengths,
        angles="xy",
        scale_units="xy",
        scale=1.0,
        cmap="viridis",
        width=0.003,
    )
    image_ax.set(
        xlim=(0, width),
        ylim=(height, 0),
        aspect="equal",
        xlabel="x (px)",
        ylabel="y (px)",
        title=f"reprojection residuals x{gain:.0f} ({fit.model}, {len(calibration.views)} views)",
    )
    hist_ax.hist(lengths, bins=40, color="tab:blue")
    hist_ax.axvline(fit.rms_px, color="tab:red", label=f"RMS {fit.rms_px:.3f} px")
    hist_ax.set(xlabel="residual (px)", ylabel="corners", title=f"{len(lengths)} corners")
    hist_ax.legend()
    save_figure(fig, path)
