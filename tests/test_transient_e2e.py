"""Issue 13's done-when on a tiny phantom with an instrument and shaken frames, end to end:
the instrument leaves no opaque Gaussians behind and no blurred frame becomes a keyframe."""

from __future__ import annotations

import json

import pytest

from arthrosplat.run import RunPaths


@pytest.mark.slow
def test_instrument_leaves_no_gaussians_and_blurred_frames_are_no_keyframes(tmp_path):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.evaluate.transient import instrument_residue
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.phantom import PhantomConfig, generate
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.strategy import DensifyStrategy

    phantom = tmp_path / "phantom"
    # 80 frames: on 40-frame phantoms with the instrument (160×128, seeds 0–3, 10 and 25 fps) the
    # monocular initialisation finds no pair before the sequence ends, with or without this work.
    generate(phantom, PhantomConfig(frames=80, width=192, height=160, seed=0, instruments=True, speculars=True,
                                    debris=8, blurred_frames=0.1))
    train = TrainConfig(iterations=150, init_points=3000, eval_frames=4, checkpoint_every=0, device="cpu",
                        densify=DensifyStrategy(refine_start_iter=30, refine_every=30, max_gaussians=6000))
    paths = RunPaths(tmp_path / "run")
    reconstruct(IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), long_side=0),
                SlamConfig(exclude_speculars=True), DepthConfig(estimator="stereo"), train, paths)
    blurred = set(json.loads((phantom / "gt" / "blurred_frames.json").read_text())["frames"])
    assert blurred
    keyframes = set(json.loads(paths.keyframes.read_text())["keyframes"])
    assert not keyframes & blurred
    residue = instrument_residue(paths.root, phantom / "gt")
    assert residue["opaque"] > 1000
    assert residue["share"] <= 0.01
