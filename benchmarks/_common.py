"""Helpers the benchmark scripts share: phantom folders, the geometry of trained parameters, the real
sequences, held-out scores of a run's saved renders and the quality-versus-CPU-time curve of training."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: Real sequences ``reconstruct`` cannot run on, and why.
NO_SLAM = {"endonerf-cutting": "static camera", "endonerf-pulling": "static camera",
           "endovis17-short": "frames not in time order, no intrinsics", "open-cas-liver": "a single frame",
           "kalia-colonoscopy": "no intrinsics, cuts between shots"}
MIN_FRAMES_FOR_SLAM = 5


def phantom(work: Path, motion: str, frames: int, width: int, height: int, texture: str = "none") -> Path:
    """Render (or reuse) the phantom of one motion and tissue texture in ``work``; returns its folder.

    The folder's name carries the texture (except ``none``, whose folders predate the option), so
    phantoms of either texture are cached side by side.
    """
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    tag = "" if texture == "none" else f"-{texture}"
    out = work / f"phantom-{motion}-{frames}-{width}x{height}{tag}"
    generate_or_reuse(out, PhantomConfig(frames=frames, width=width, height=height, motion=motion, texture=texture))
    return out


def geometry_of(params, flat_log: float | None, run: Path, gt, work: Path) -> dict:
    """Surface errors (mm) of trained ``params``' opaque centres after ``arthrosplat evaluate``'s alignment.

    ``gt``: ``arthrosplat.evaluate.ground_truth.GroundTruth``; ``work``: folder for the evaluation's files.
    """
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.stage import evaluate_cloud
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_trajectory
    from arthrosplat.splat.ply import dense_points

    model = {name: params[name].detach().cpu().numpy().copy() for name in params.keys()}
    if flat_log is not None:
        model["scales"][:, 2] = flat_log
    cloud = dense_points(model)[0].astype(np.float64)
    _, metrics, _ = evaluate_cloud(cloud, load_trajectory(RunPaths(run)), gt, EvaluateConfig(gt_dir=str(gt.root)), work)
    return {k: metrics[k] for k in ("rmse_mm", "median_mm", "p90_mm", "scale") if k in metrics}


# --- real sequences (benchmarks/real_data.py's layout) ---------------------------------------------

def real_sequences(data: Path | None, work: Path) -> dict[str, Path]:
    """Folders of the converted real sequences by name: those in ``data`` (``real_data.py``'s output,
    one folder per name), and the committed ones not found there, converted into ``work/converted``."""
    import real_data

    folders: dict[str, Path] = {}
    for name, seq in real_data.SEQUENCES.items():
        if data and (data / name / "sequence.json").is_file():
            folders[name] = data / name
        elif seq.committed:
            folders[name] = work / "converted" / name
            real_data.convert(name, real_data.COMMITTED / name, folders[name])
    return folders


def why_not_reconstructable(name: str, sequence: Path) -> str | None:
    """Why ``reconstruct`` cannot run on a converted sequence (no camera motion, too few frames, no
    intrinsics), or ``None`` when it can."""
    info = json.loads((sequence / "sequence.json").read_text())
    if name in NO_SLAM:
        return NO_SLAM[name]
    if info["frames"] < MIN_FRAMES_FOR_SLAM or not (sequence / "camera.json").is_file():
        return "too few frames or no intrinsics"
    return None


def score_saved_renders(run: Path, reference_mask: Path | None = None) -> dict[str, Any]:
    """Held-out scores of a run's saved renders (``splat/renders/*.png``: ``input | render``, uint8).

    Inside the run's field of view (``RUN/mask.png``, working resolution), and also inside a
    hand-made ``reference_mask`` (native resolution, brought to working size by area averaging, a
    pixel inside where all of it is) when given. Scores are ``evaluate.images.fov_scores``' (as
    ``arthrosplat evaluate`` computes them: scikit-image's SSIM on 8-bit images), with and without the
    frame's specular highlights; means over the renders. Empty without renders.
    """
    import cv2

    from arthrosplat.evaluate.images import fov_scores
    from arthrosplat.io import read_image

    renders = sorted((run / "splat" / "renders").glob("*.png"))
    if not renders:
        return {}
    fov = read_image(run / "mask.png", grayscale=True) > 127
    if reference_mask is not None:
        reference = read_image(reference_mask, grayscale=True).astype(np.float32) / 255
        fov = fov & (cv2.resize(reference, (fov.shape[1], fov.shape[0]), interpolation=cv2.INTER_AREA) > 0.999)
    scores = []
    for path in renders:
        pair = read_image(path)
        width = pair.shape[1] // 2
        scores.append(fov_scores(pair[:, width:], pair[:, :width], fov))
    out: dict[str, Any] = {key: round(float(np.nanmean([s[key] for s in scores])), 4) for key in scores[0]}
    out["renders"] = len(renders)
    return out


# --- quality versus CPU seconds during training ------------------------------------------------------

class TrainingCurve:
    """``splat.train.train``'s ``on_step`` hook: held-out quality at ``points`` evenly spaced steps.

    Each entry is ``{"step", "cpu_s", "heldout_psnr", "heldout_ssim", "gaussians"}``; ``cpu_s`` is
    the process's CPU seconds (``clock``) since training started (the hook's first call) less the CPU
    seconds this hook spent evaluating, so it is the training's own time. ``evaluate(params, scene,
    photometric) -> (psnr, ssim)`` scores the held-out views (:func:`heldout_scores` for a
    ``TrainConfig``). Steps are counted as done; step 0 is the initial model.
    """

    def __init__(self, iterations: int, evaluate: Callable[[Any, Any, Any], tuple[float | None, float | None]],
                 points: int = 8, clock: Callable[[], float] = time.process_time) -> None:
        self.steps = {int(s) for s in np.linspace(0, iterations, points + 1).round()}
        self.evaluate = evaluate
        self.clock = clock
        self.entries: list[dict[str, Any]] = []
        self._origin: float | None = None
        self.evaluating_cpu_s = 0.0

    def __call__(self, done: int, params, scene, photometric) -> None:
        if self._origin is None:
            self._origin = self.clock()
        if done not in self.steps:
            return
        now = self.clock()
        psnr, ssim = self.evaluate(params, scene, photometric)
        self.entries.append({"step": done, "cpu_s": round(now - self._origin - self.evaluating_cpu_s, 3),
                             "heldout_psnr": psnr, "heldout_ssim": ssim, "gaussians": len(params["means"])})
        self.evaluating_cpu_s += self.clock() - now


def heldout_scores(conf) -> Callable[[Any, Any, Any], tuple[float | None, float | None]]:
    """Mean held-out PSNR and SSIM (``splat.results.evaluate_views``, as the trainer's summary reports
    them) of the model being trained with ``conf`` (``TrainConfig``), ``None`` for a scene without
    held-out views; for :class:`TrainingCurve`."""
    from arthrosplat.splat.initialisation import flat_log_scale
    from arthrosplat.splat.results import evaluate_views

    def evaluate(params, scene, photometric) -> tuple[float | None, float | None]:
        frames = evaluate_views(params, scene.held_keyframes + scene.held_frames, conf, flat_log_scale(scene, conf),
                                photometric=photometric)["frames"]
        if not frames:
            return None, None
        return float(np.mean([f["psnr"] for f in frames])), float(np.mean([f["ssim"] for f in frames]))

    return evaluate


def plot_curves(path: Path, curves: dict[str, list[dict[str, Any]]]) -> None:
    """A PNG of held-out PSNR (and SSIM) against training CPU seconds, one line per named curve
    (points without a held-out score left out)."""
    import matplotlib

    from arthrosplat.io import write_bytes_atomic

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for name, curve in curves.items():
        curve = [c for c in curve if c["heldout_psnr"] is not None]
        cpu = [c["cpu_s"] for c in curve]
        left.plot(cpu, [c["heldout_psnr"] for c in curve], marker="o", label=name)
        right.plot(cpu, [c["heldout_ssim"] for c in curve], marker="o", label=name)
    for axis, label in ((left, "held-out PSNR (dB)"), (right, "held-out SSIM")):
        axis.set_xlabel("training CPU seconds (evaluation excluded)")
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
    left.legend(fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    write_bytes_atomic(path, buffer.getvalue())
