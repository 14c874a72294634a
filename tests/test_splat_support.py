"""The final pruning of unsupported Gaussians (``splat/support.py``): a planted floater goes, a thin
real structure and the surface stay; on hand-made depth maps and through the real rasterizer."""

from __future__ import annotations

import numpy as np
import torch

from arthrosplat.splat.render import render_view
from arthrosplat.splat.scene import View
from arthrosplat.splat.support import SupportView, prune_trained, support

SIZE = 48
FOCAL = 40.0
PLANE_Z = 10.0
ROD_X, ROD_Z = 0.4, 7.0  # a thin rod along y in front of the plane (ACL-like, 0.1 units thick)
FLOATER = (0.6, -1.2, 4.0)  # in front of the plane, in every view's field of view


def _K() -> torch.Tensor:
    return torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1]], dtype=torch.float32)


def _viewmat(x: float) -> torch.Tensor:
    """Camera at (x, 0, 0) looking down +z (OpenCV axes: identity rotation)."""
    viewmat = torch.eye(4)
    viewmat[0, 3] = -x
    return viewmat


CAMERAS = (-1.0, 0.0, 1.0)


def _depth_of_scene(x: float, rod: bool) -> torch.Tensor:
    """The true z-depth the camera at ``x`` sees: the plane, and the rod's columns when ``rod``."""
    depth = torch.full((SIZE, SIZE), PLANE_Z)
    if rod:
        u = FOCAL * (ROD_X - x) / ROD_Z + SIZE / 2
        depth[:, int(np.floor(u))] = ROD_Z
    return depth


def test_the_rule_on_hand_made_depth_maps():
    means = torch.tensor([
        [-2.0, 0.0, PLANE_Z],       # on the plane
        [0.5, 0.3, PLANE_Z + 0.3],  # on it within the tolerance
        [*FLOATER[:2], FLOATER[2]],  # a floater: in front where every pseudo depth sees the plane
        [0.2, 0.1, 14.0],           # behind the surface in every view: shows nowhere
        [ROD_X, 0.5, ROD_Z],        # on the rod, which only the middle view's pseudo depth has
        [40.0, 0.0, PLANE_Z],       # outside every view
        [-2.5, 0.5, 11.5],          # a little behind the surface (a second layer): may still show
    ])
    views = []
    for x in CAMERAS:
        rendered = _depth_of_scene(x, rod=True)
        # the floater is opaque in the left view's render (it fitted that image): that render vouches for it
        if x == CAMERAS[0]:
            u = int(FOCAL * (FLOATER[0] - x) / FLOATER[2] + SIZE / 2)
            v = int(FOCAL * FLOATER[1] / FLOATER[2] + SIZE / 2)
            rendered[v, u] = FLOATER[2]
        pseudo = _depth_of_scene(x, rod=x == 0.0)
        views.append(SupportView(_viewmat(x), _K(), rendered, torch.ones(SIZE, SIZE), pseudo, torch.ones(SIZE, SIZE)))
    found = support(means, views)
    np.testing.assert_array_equal(found.unsupported.numpy(), [False, False, True, True, False, True, False])
    np.testing.assert_array_equal(found.prunable.numpy(), [False, False, True, True, False, False, False])
    np.testing.assert_array_equal(found.through.numpy(), [0, 0, 3, 0, 2, 0, 0])
    np.testing.assert_array_equal(found.hidden.numpy(), [0, 0, 0, 3, 0, 0, 0])
    np.testing.assert_array_equal(found.observed.numpy(), [3, 3, 3, 3, 3, 0, 3])
    assert bool(support(means[6:], views, hidden_tol=0.1).unsupported[0])  # a tight margin takes the layer too
    # Without the pseudo depth's view of the rod, the rod is indistinguishable from a floater.
    no_rod = [SupportView(v.viewmat, v.K, v.rendered, v.alpha, _depth_of_scene(x, rod=False), v.mask)
              for v, x in zip(views, CAMERAS)]
    assert bool(support(means[4:5], no_rod).unsupported[0])
    # A pseudo depth that puts the rod one pixel off (stereo at an edge) still keeps it.
    shifted = [SupportView(v.viewmat, v.K, v.rendered, v.alpha, torch.roll(v.pseudo, 1, dims=1), v.mask)
               for v in views]
    assert not bool(support(means[4:5], shifted).unsupported[0])


def _gaussians() -> tuple[torch.nn.ParameterDict, slice, int]:
    """A plane of flat opaque Gaussians at z = 10, a rod of small ones at z = 7, one floater at z = 4."""
    xs, ys = np.meshgrid(np.linspace(-7, 7, 36), np.linspace(-7, 7, 36))
    plane = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, PLANE_Z)], axis=1)
    rod_y = np.linspace(-4, 4, 60)
    rod = np.stack([np.full(rod_y.size, ROD_X), rod_y, np.full(rod_y.size, ROD_Z)], axis=1)
    means = np.concatenate([plane, rod, [FLOATER]])
    n = len(means)
    scales = np.concatenate([np.full((len(plane), 3), np.log(0.3)), np.full((len(rod), 3), np.log(0.05)),
                             np.full((1, 3), np.log(0.25))])
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.tensor(means, dtype=torch.float32)),
        "quats": torch.nn.Parameter(torch.tensor([[1.0, 0, 0, 0]] * n)),
        "scales": torch.nn.Parameter(torch.tensor(scales, dtype=torch.float32)),
        "opacities": torch.nn.Parameter(torch.full((n,), 4.0)),
        "sh0": torch.nn.Parameter(torch.full((n, 1, 3), 0.5)),
        "shN": torch.nn.Parameter(torch.zeros(n, 3, 3)),
    })
    return params, slice(len(plane), len(plane) + len(rod)), n - 1


def test_a_planted_floater_is_removed_and_a_thin_structure_kept_by_the_trained_model_prune():
    params, rod, floater = _gaussians()
    before = params["means"].detach().clone()
    views = [View(frame=i, image=torch.zeros(SIZE, SIZE, 3), mask=torch.ones(SIZE, SIZE), viewmat=_viewmat(x),
                  K=_K(), depth=_depth_of_scene(x, rod=True), confidence=torch.ones(SIZE, SIZE),
                  normals=torch.zeros(SIZE, SIZE, 3)) for i, x in enumerate(CAMERAS)]
    report = prune_trained(params, views, render_view, None, "auto")
    after = params["means"].detach()
    kept = {tuple(np.round(p, 4)) for p in after.numpy()}
    assert tuple(np.round(before[floater].numpy(), 4)) not in kept
    assert all(tuple(np.round(p, 4)) in kept for p in before[rod].numpy())  # every rod Gaussian
    plane_in_view = (before[:, 2] == PLANE_Z) & (before[:, 0].abs() < 3.0) & (before[:, 1].abs() < 3.0)
    assert all(tuple(np.round(p, 4)) in kept for p in before[plane_in_view].numpy())
    assert report["before"] == len(before) and report["pruned"] == len(before) - len(after) >= 1
    assert report["seen_through"] >= 1
    assert all(len(params[name]) == len(after) for name in params)


def test_cli_turns_the_final_prune_off():
    import argparse

    from arthrosplat.splat.cli import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    assert train_config_from_args(parser.parse_args([])).prune_unsupported is True
    assert train_config_from_args(parser.parse_args(["--no-prune-unsupported"])).prune_unsupported is False
