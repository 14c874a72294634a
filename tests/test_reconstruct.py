"""``reconstruct`` end to end on a tiny phantom: artefacts, quality above the untrained model,
resume, and clear errors on corrupt artefacts that ``--force`` recomputes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from arthrosplat.cli import main as cli_main
from arthrosplat.run import RunPaths

ITERATIONS = 80


def _configs(phantom_dir):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.strategy import DensifyStrategy

    train = TrainConfig(iterations=ITERATIONS, init_points=2000, eval_frames=6, checkpoint_every=40,
                        densify=DensifyStrategy(refine_start_iter=20, refine_every=20, max_gaussians=4000))
    return (IngestConfig(input=str(phantom_dir / "video.mp4"), camera=str(phantom_dir / "camera.json"), long_side=0),
            SlamConfig(), DepthConfig(estimator="stereo"), train)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    from arthrosplat.phantom import PhantomConfig, generate
    from arthrosplat.pipeline import reconstruct

    root = tmp_path_factory.mktemp("reconstruct")
    generate(root / "phantom", PhantomConfig(frames=32, width=192, height=160))
    paths = RunPaths(root / "run")
    summary = reconstruct(*_configs(root / "phantom"), paths)
    return root, paths, summary


@pytest.mark.slow
def test_reconstruct_writes_every_artefact_and_beats_the_untrained_model(finished_run):
    from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters
    from arthrosplat.splat.ply import read_gaussian_ply
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.scene import load_scene

    root, paths, summary = finished_run
    on_disk = json.loads(paths.summary.read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in ("frames", "keyframes", "gaussians", "seconds", "train_psnr", "train_ssim", "heldout_psnr",
                "heldout_ssim"):
        assert on_disk[key] is not None, key
    assert on_disk["frames"] == 32 and set(on_disk["seconds"]) >= {"ingest", "slam", "depth", "splat", "total"}
    model = read_gaussian_ply(paths.splat_ply)
    assert len(model["means"]) == on_disk["gaussians"] and np.isfinite(model["means"]).all()
    assert paths.points_ply.is_file()
    renders = sorted((paths.splat_dir / "renders").glob("*.png"))
    assert len(renders) == on_disk["heldout_frames"] > 0
    # The untrained model on the same held-out frames, rendered as the trainer renders step 0
    # (the initial Gaussians through the initial light model, which is on by default).
    from arthrosplat.splat.photometric import model_for_scene

    conf = _configs(root / "phantom")[3]
    assert conf.photometric and paths.photometric.is_file()
    scene = load_scene(paths, conf, torch.device("cpu"))
    held = scene.held_keyframes + scene.held_frames
    untrained = evaluate_views(initial_parameters(scene, conf), held, conf, flat_log_scale(scene, conf),
                               photometric=model_for_scene(scene, conf.photometric_config))
    # Measured: 22.6 dB against 17.6 dB untrained, SSIM 0.79 against 0.57; half either gain fails.
    assert on_disk["heldout_psnr"] > untrained["psnr"] + 3.0
    assert on_disk["heldout_ssim"] > untrained["ssim"] + 0.12


@pytest.mark.slow
def test_rerun_keeps_finished_stages_and_missing_export_comes_from_the_checkpoint(finished_run):
    from arthrosplat.pipeline import reconstruct

    root, paths, _ = finished_run
    records = {s: paths.stage_record(s).read_text() for s in ("ingest", "slam", "depth", "splat")}
    ply_bytes = paths.splat_ply.read_bytes()
    reconstruct(*_configs(root / "phantom"), paths)
    assert {s: paths.stage_record(s).read_text() for s in records} == records
    paths.splat_ply.unlink()
    summary = reconstruct(*_configs(root / "phantom"), paths)
    train_record = json.loads((paths.splat_dir / "train.json").read_text())
    assert train_record["history"]["resumed_from"] == ITERATIONS  # nothing retrained
    assert paths.splat_ply.read_bytes() == ply_bytes
    assert summary["gaussians"] == train_record["gaussians"]


@pytest.mark.slow
def test_corrupt_artefacts_are_detected_and_recomputed(finished_run):
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.run import stage_problem

    root, paths, _ = finished_run
    data = paths.splat_ply.read_bytes()
    paths.splat_ply.write_bytes(data[: len(data) // 3])
    assert "splat.ply changed size" in stage_problem(paths, "splat")
    reconstruct(*_configs(root / "phantom"), paths)
    assert paths.splat_ply.read_bytes() == data  # exported again from the final checkpoint
    depth_file = sorted((paths.depth_dir / "depth").glob("*.npy"))[0]
    depth_file.write_bytes(b"garbage")
    assert depth_file.name in stage_problem(paths, "depth")
    summary = reconstruct(*_configs(root / "phantom"), paths)
    assert np.load(depth_file).dtype == np.float32
    assert summary["heldout_psnr"] is not None and paths.splat_ply.stat().st_size == len(data)
    summary = reconstruct(*_configs(root / "phantom"), paths, force=True)
    assert all(stage_problem(paths, stage) is None for stage in ("ingest", "slam", "depth", "splat"))


def test_splat_command_errors_are_one_line(tmp_path, capsys):
    assert cli_main(["splat", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["splat", str(tmp_path), "--losses", "depth,colour"]) == 2
    assert "unknown term" in capsys.readouterr().err
    os.makedirs(tmp_path / "empty", exist_ok=True)
    assert cli_main(["splat", str(tmp_path / "empty")]) == 2
    assert "no finished ingest" in capsys.readouterr().err
