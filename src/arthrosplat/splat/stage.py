"""The splat stage: train 3D Gaussians on the keyframes with the paper's losses, evaluate, export.

Reads the run folder (``splat/scene.py``), trains (``splat/train.py``, continuing from
``RUN/splat/checkpoints/`` when they were made with the same options from the same upstream
results), and writes ``RUN/splat.ply`` (3DGS PLY), ``RUN/points.ply`` (centres of the opaque
Gaussians), ``RUN/splat/renders/%06d.png`` (held-out frames: input | render),
``RUN/splat/train.json`` (metrics, loss curve), ``RUN/photometric.json`` and the stage record.
See ``docs/training.md``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import jsonable, read_json, remove_written, write_json
from arthrosplat.run import RunPaths, lineage, run_stage, upstream_of
from arthrosplat.splat.config import TrainConfig, device_for
from arthrosplat.splat.initialisation import flat_log_scale
from arthrosplat.splat.render import render_view
from arthrosplat.splat.results import evaluate_model, export_model
from arthrosplat.splat.scene import load_scene
from arthrosplat.splat.train import StepHook, resolve_schedule, train

log = logging.getLogger(__name__)
STAGE = "splat"


def main(conf: TrainConfig, paths: RunPaths, *, force: bool = False, on_step: StepHook | None = None) -> dict[str, Any]:
    """Run the splat stage; returns the summary stored in ``RUN/splat/train.json`` and the stage record.

    A finished stage with the same configuration (and the same upstream results) is kept unless
    ``force``. Without ``force`` an interrupted training continues from its newest checkpoint when
    the checkpoints were made with this configuration from the same ingest, slam and depth results
    (``checkpoints/config.json`` records both); otherwise, and with ``force``, it starts from scratch.
    ``on_step``: :func:`train`'s hook.
    """
    return run_stage(STAGE, conf, paths, force=force, execute=lambda _: _train_stage(conf, paths, force, on_step))


def _train_stage(
    conf: TrainConfig, paths: RunPaths, force: bool, on_step: StepHook | None = None
) -> tuple[dict[str, Any], list[Path]]:
    """Train (or continue), evaluate and export; returns the summary and the paths written."""
    device = device_for(conf)
    ckpt_dir = paths.checkpoints_dir
    ckpt_config = ckpt_dir / "config.json"
    expected = jsonable({"config": conf.to_dict(), "lineage": lineage(paths, upstream_of(STAGE))})
    if force or not ckpt_config.is_file() or _safe_read(ckpt_config) != expected:
        if ckpt_dir.exists():
            log.info("splat: discarding checkpoints made with other options or from other upstream results")
        remove_written(ckpt_dir)
        write_json(ckpt_config, expected)
    scene = load_scene(paths, conf, device)
    conf = resolve_schedule(conf, scene)
    log.info(
        "splat: %d training keyframes, %d held-out keyframes, %d held-out frames, scene scale %.4g",
        len(scene.train),
        len(scene.held_keyframes),
        len(scene.held_frames),
        scene.scene_scale,
    )
    train_started = time.time()
    from arthrosplat.splat.photometric import model_for_scene

    photometric = model_for_scene(scene, conf.photometric_config) if conf.photometric else None
    params, history = train(
        scene, conf, device, checkpoints=ckpt_dir, resume=True, photometric=photometric, on_step=on_step
    )
    train_seconds = time.time() - train_started
    flat_log = flat_log_scale(scene, conf)
    if conf.prune_unsupported:
        from arthrosplat.splat.support import prune_trained

        history["unsupported"] = prune_trained(params, scene.train, render_view, flat_log, conf.backend)
    render_dir = paths.renders_dir
    remove_written(render_dir)
    eval_started = time.time()
    metrics = evaluate_model(params, scene, conf, flat_log, render_dir, photometric)
    counts = export_model(paths, params, flat_log)
    # splat.ply holds the albedo (evenly lit); the scope's light and exposure go beside it.
    if photometric is not None:
        photometric.save(paths.photometric)
    else:
        remove_written(paths.photometric)
    summary = {
        "frames": scene.n_frames,
        "keyframes": scene.n_keyframes,
        "train_keyframes": len(scene.train),
        "gaussians": counts["gaussians"],
        "points": counts["points"],
        "scene_scale": scene.scene_scale,
        "iterations": conf.iterations,
        "device": str(device),
        "train_seconds": round(train_seconds, 2),
        "eval_seconds": round(time.time() - eval_started, 2),
        "train_psnr": metrics["train"]["psnr"],
        "train_ssim": metrics["train"]["ssim"],
        "heldout_psnr": metrics["heldout"]["psnr"],
        "heldout_ssim": metrics["heldout"]["ssim"],
        "metrics": metrics,
        "history": history,
    }
    write_json(paths.train_summary, summary)
    log.info(
        "splat: %d Gaussians, held-out PSNR %.2f SSIM %.3f",
        counts["gaussians"],
        summary["heldout_psnr"] or float("nan"),
        summary["heldout_ssim"] or float("nan"),
    )
    outputs = [
        paths.splat_ply,
        paths.points_ply,
        paths.train_summary,
        *([render_dir] if render_dir.exists() else []),
        *([paths.photometric] if photometric is not None else []),
    ]
    return summary, outputs


def _safe_read(path: Path) -> Any:
    try:
        return read_json(path)
    except ArthrosplatError:
        return None
