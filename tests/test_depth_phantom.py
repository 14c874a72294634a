"""End to end on a tiny phantom: phantom → ingest → slam → depth (stereo), checked against GT depth."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def test_stereo_depth_on_a_tiny_phantom_matches_ground_truth(tmp_path):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.estimator import sample_bilinear
    from arthrosplat.depth.stage import load_depth, load_keyframe_views, main
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.ingest.stage import main as ingest
    from arthrosplat.io import load_npy
    from arthrosplat.phantom.config import PhantomConfig
    from arthrosplat.phantom.generator import generate
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main as slam

    phantom = tmp_path / "phantom"
    generate(phantom, PhantomConfig(frames=60, width=192, height=160, motion="common", seed=1))
    paths = RunPaths(tmp_path / "run")
    config = IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), fps=25.0, long_side=192)
    ingest(config, paths)
    slam(SlamConfig(), paths)
    summary = main(DepthConfig(estimator="stereo"), paths)
    assert summary["estimator"] == "stereo" and len(summary["keyframes"]) >= 2

    # Each keyframe's depth is compared at the scale of the SLAM map seen from it (GT / SLAM depth of
    # its points): a tiny clip's trajectory Sim(3) carries SLAM's own scale error, not the depth stage's.
    views, _ = load_keyframe_views(paths)
    frames, depth, confidence, normals = load_depth(paths)
    np.testing.assert_array_equal(frames, views.frame_indices)
    errors, biases, shares = [], [], []
    for k, (frame, d) in enumerate(zip(frames, depth)):
        gt = load_npy(phantom / "gt" / "depth" / f"{frame:06d}.npy")
        z_gt = sample_bilinear(gt, views.sparse_uv[k])
        good = np.isfinite(z_gt) & (z_gt > 0)
        scale = np.median(z_gt[good] / views.sparse_depth[k][good])
        ok = (d > 0) & (gt > 0)
        shares.append(ok.sum() / max((gt > 0).sum(), 1))
        rel = (d[ok] * scale - gt[ok]) / gt[ok]
        errors.append(np.mean(np.abs(rel)))
        biases.append(np.median(rel))
    # The tiny clip (192×160, small baselines, a noisy map) gives ~12 % mean error per pixel; a wrong
    # pose, baseline or unit would show as a bias, which must stay within a few per cent.
    assert np.median(errors) < 0.2  # measured 0.121
    assert np.max(np.abs(biases)) < 0.04  # measured 0.023
    assert np.median(shares) > 0.4  # measured 0.68
    assert normals.shape == (*depth.shape, 3)
