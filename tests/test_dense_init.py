"""Dense initialisation (``splat/dense_init.py``) and the quality presets (``splat/presets.py``)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat.config import DenseInit
from arthrosplat.splat.dense_init import covered_cells, dense_points

W, H, F = 64, 48, 50.0
CAMERA = Camera(W, H, F, F, 32.0, 24.0)


def plane(z: float = 2.0):
    depth = np.full((H, W), z, dtype=np.float32)
    normals = np.zeros((H, W, 3), dtype=np.float32)
    normals[..., 2] = -1.0
    image = np.full((H, W, 3), 200, dtype=np.uint8)
    return depth, np.ones_like(depth), normals, image


def shifted(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


NO_SPARSE = DenseInit(use_sparse=False)


def run(depths, confidences, normals, images, poses, conf=NO_SPARSE, **kw):
    return dense_points(depths, confidences, normals, images, np.ones((H, W), bool), CAMERA.K, np.stack(poses),
                        conf, **kw)


def test_one_gaussian_per_stride_cell_on_the_surface_sized_to_the_pixel_footprint():
    depth, confidence, normals, image = plane(2.0)
    result = run([depth], [confidence], [normals], [image], [np.eye(4)], DenseInit(stride=2, use_sparse=False))
    assert len(result) == (W // 2) * (H // 2)
    np.testing.assert_allclose(result.points[:, 2], 2.0, rtol=1e-9)
    # Footprint of a 2-pixel cell at z = 2 with f = 50: 0.08; scale = scale_factor × footprint.
    np.testing.assert_allclose(result.scales, DenseInit().scale_factor * 2.0 * 2 / F, rtol=1e-9)
    # Neighbouring centres are one footprint apart (pixel-aligned grid).
    xs = np.unique(np.round(result.points[:, 0], 9))
    np.testing.assert_allclose(np.diff(xs), 2.0 * 2 / F, rtol=1e-6)
    # Twice as deep: twice the footprint.
    far = run([depth * 2], [confidence], [normals], [image], [np.eye(4)], DenseInit(stride=2, use_sparse=False))
    np.testing.assert_allclose(far.scales, 2 * result.scales[0], rtol=1e-9)
    np.testing.assert_allclose(result.colors, 200 / 255.0)
    np.testing.assert_allclose(result.normals, np.tile([0, 0, -1.0], (len(result), 1)), atol=1e-9)


def test_overlapping_keyframes_are_deduplicated_by_the_ray_test():
    depth, confidence, normals, image = plane(2.0)
    once = run([depth], [confidence], [normals], [image], [np.eye(4)])
    # The same view twice adds nothing; a view shifted by a quarter of the image adds only the new strip.
    twice = run([depth, depth], [confidence] * 2, [normals] * 2, [image] * 2, [np.eye(4), np.eye(4)])
    assert len(twice) == len(once)
    shift = 0.25 * W * 2.0 / F  # a quarter of the image width at z = 2
    pair = run([depth, depth], [confidence] * 2, [normals] * 2, [image] * 2, [np.eye(4), shifted(shift)])
    added = int((pair.source == 1).sum())
    assert 0.2 * len(once) <= added <= 0.3 * len(once)
    # A second keyframe seeing a different surface (nearer, e.g. an instrument) is not merged with it.
    near = run([depth, depth * 0.5], [confidence] * 2, [normals] * 2, [image] * 2, [np.eye(4), np.eye(4)])
    assert int((near.source == 1).sum()) == len(once)


def test_covered_cells_ignore_points_on_another_surface():
    depth, *_ = plane(2.0)
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.05]])
    cells = covered_cells(points[:1], np.eye(4), CAMERA.K, depth, 2, 0.05)
    assert cells.sum() == 1 and cells[24 // 2, 32 // 2]
    assert covered_cells(points[1:2], np.eye(4), CAMERA.K, depth, 2, 0.05).sum() == 0  # in front: a floater
    assert covered_cells(points[2:], np.eye(4), CAMERA.K, depth, 2, 0.05).sum() == 1  # within 5 %


def test_only_confident_pixels_inside_the_fov_get_gaussians():
    depth, confidence, normals, image = plane(2.0)
    confidence = confidence.copy()
    confidence[:, : W // 2] = 0.1  # left half not confident
    depth = depth.copy()
    depth[: H // 4] = 0.0  # top quarter without depth
    mask = np.ones((H, W), bool)
    mask[:, -8:] = False  # outside the field stop
    result = dense_points([depth], [confidence], [normals], [image], mask, CAMERA.K, np.eye(4)[None],
                          DenseInit(stride=2, use_sparse=False), min_confidence=0.3)
    u = result.points[:, 0] / result.points[:, 2] * F + 32.0
    v = result.points[:, 1] / result.points[:, 2] * F + 24.0
    assert len(result) > 0
    assert (u > W // 2).all() and (v > H // 4).all() and (u < W - 8).all()
    assert len(result) == ((W // 2 - 8) // 2) * ((H - H // 4) // 2)


def test_the_bound_is_met_by_a_coarser_grid_without_holes():
    depth, confidence, normals, image = plane(2.0)
    result = run([depth], [confidence], [normals], [image], [np.eye(4)], DenseInit(stride=1, max_points=400,
                                                                                    use_sparse=False))
    assert len(result) <= 400 and result.stride > 1
    assert len(result) == (W // result.stride + (W % result.stride > result.stride // 2)) * (
        H // result.stride + (H % result.stride > result.stride // 2))


def test_sparse_points_that_agree_with_the_depth_are_kept_and_cover_their_cells():
    depth, confidence, normals, image = plane(2.0)
    on_surface = np.array([[0.0, 0.0, 2.0], [0.2, 0.1, 2.0]])
    off_surface = np.array([[0.0, 0.1, 1.0]])  # disagrees with the pseudo depth: dropped
    colours = np.array([[10, 20, 30], [10, 20, 30], [0, 0, 0]], dtype=np.uint8)
    alone = run([depth], [confidence], [normals], [image], [np.eye(4)])
    sparse = {"sparse_points": np.concatenate([on_surface, off_surface]), "sparse_colors": colours}
    result = run([depth], [confidence], [normals], [image], [np.eye(4)], DenseInit(average_colours=False), **sparse)
    assert int((result.source == -1).sum()) == 2
    assert len(result) == len(alone)  # each kept map point replaces the pixel Gaussian of its cell
    np.testing.assert_allclose(result.colors[result.source == -1], [[10 / 255, 20 / 255, 30 / 255]] * 2)
    averaged = run([depth], [confidence], [normals], [image], [np.eye(4)], DenseInit(), **sparse)
    np.testing.assert_allclose(averaged.colors, 200 / 255.0)  # map points, too, take the keyframes' colour


def test_no_confident_depth_is_refused():
    depth, confidence, normals, image = plane(2.0)
    with pytest.raises(ArthrosplatError, match="no confident"):
        run([depth], [confidence * 0], [normals], [image], [np.eye(4)])
    with pytest.raises(ArthrosplatError, match="stride"):
        DenseInit(stride=0).validate()


# --- presets ------------------------------------------------------------------------------------
def parse(argv: list[str]):
    from arthrosplat.splat.cli import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    return train_config_from_args(parser.parse_args(argv))


def test_quality_presets_resolve_and_single_options_override_them():
    from arthrosplat.splat.config import TrainConfig

    default = parse([])
    assert default == parse(["--quality", "default"]) == TrainConfig()
    fast, high = parse(["--quality", "fast"]), parse(["--quality", "high"])
    assert fast.iterations < default.iterations < high.iterations
    assert (default.init, fast.init, high.init) == ("depth", "dense", "dense")
    assert fast.dense_init.stride > high.dense_init.stride
    assert high.dense_init.max_points > default.dense_init.max_points
    assert high.densify.max_gaussians > default.densify.max_gaussians
    # The individual flags win over the preset.
    mixed = parse(["--quality", "high", "--iterations", "77", "--max-gaussians", "5000", "--init-points", "3000"])
    assert (mixed.iterations, mixed.densify.max_gaussians, mixed.dense_init.max_points) == (77, 5000, 3000)
    assert mixed.dense_init.stride == high.dense_init.stride
    with pytest.raises(SystemExit):
        parse(["--quality", "best"])


def test_gpu_preset_asks_for_gsplat_on_cuda():
    import torch

    from arthrosplat.splat.presets import preset_config

    gpu = preset_config("gpu")
    assert (gpu.device, gpu.backend, gpu.iterations) == ("cuda", "gsplat", 30_000)
    if not torch.cuda.is_available():
        with pytest.raises(ArthrosplatError, match="cuda"):
            parse(["--quality", "gpu"])


def test_reconstruct_takes_the_quality_flag():
    from arthrosplat.cli import build_parser

    args = build_parser().parse_args(["reconstruct", "video.mp4", "--out", "RUN", "--quality", "fast"])
    from arthrosplat.splat.cli import train_config_from_args

    assert train_config_from_args(args).iterations == parse(["--quality", "fast"]).iterations


def test_colours_are_cell_means_averaged_over_the_keyframes_that_see_them():
    from arthrosplat.splat.dense_init import cell_colours

    checker = np.zeros((H, W, 3), dtype=np.uint8)
    checker[::2, ::2] = checker[1::2, 1::2] = 255  # 1-px texture: a 2-px cell's mean is mid grey
    np.testing.assert_allclose(cell_colours(checker, 2)[10:-10, 10:-10], 0.5, atol=1e-9)
    depth, confidence, normals, _ = plane(2.0)
    bright, dark = np.full((H, W, 3), 200, np.uint8), np.full((H, W, 3), 100, np.uint8)
    both = run([depth, depth], [confidence] * 2, [normals] * 2, [bright, dark], [np.eye(4), np.eye(4)])
    np.testing.assert_allclose(both.colors, 150 / 255.0, atol=1e-9)  # the scope's light differs per frame
    own = run([depth, depth], [confidence] * 2, [normals] * 2, [bright, dark], [np.eye(4), np.eye(4)],
              DenseInit(use_sparse=False, average_colours=False))
    np.testing.assert_allclose(own.colors, 200 / 255.0, atol=1e-9)


def test_dense_initialisation_trains_on_a_synthetic_scene():
    import torch

    from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.train import train

    from helpers.train_scenes import small_config, synthetic_scene

    scene = synthetic_scene()
    conf = small_config(init="dense", iterations=60, dense_init=DenseInit(stride=2, max_points=1500))
    start = initial_parameters(scene, conf)
    assert 0 < len(start["means"]) <= 1500
    # Scales follow the footprint at depth ≈ 3 (f = 45): stride × z / f, log-normal around it.
    np.testing.assert_allclose(np.exp(start["scales"][:, 0].detach().numpy()).mean(), 2 * 3.0 / 45.0, rtol=0.15)
    flat = flat_log_scale(scene, conf)
    before = evaluate_views(start, scene.held_keyframes, conf, flat)
    params, _ = train(scene, conf, torch.device("cpu"))
    after = evaluate_views(params, scene.held_keyframes, conf, flat)
    assert after["psnr"] > before["psnr"] + 2.0
