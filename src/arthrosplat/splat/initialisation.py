"""The Gaussians and optimisers training starts from: from pseudo depth, the dense grid or the SLAM points.

:func:`initial_parameters` builds the parameters (``PARAM_NAMES``), :func:`make_optimizers` one Adam
per parameter; :func:`flat_log_scale` is the fixed thin axis of flat Gaussians.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.gaussians import (
    estimate_point_normals,
    make_parameters,
    neighbour_scales,
    points_from_depth,
    quats_from_normals,
)
from arthrosplat.splat.scene import Scene

PARAM_NAMES = ("means", "quats", "scales", "opacities", "sh0", "shN")


def initial_parameters(scene: Scene, conf: TrainConfig) -> torch.nn.ParameterDict:
    """Initial Gaussians from pseudo depth (``conf.init == "depth"``) or SLAM points (``"sparse"``)."""
    flat_log = flat_log_scale(scene, conf)
    if conf.init == "dense":
        from arthrosplat.splat.dense_init import dense_parameters

        return dense_parameters(
            scene.train,
            scene.sparse_points,
            scene.sparse_colors,
            conf.dense_init,
            min_confidence=conf.min_confidence,
            sh_degree=conf.sh_degree,
            opacity=conf.init_opacity,
            flat_log_scale=flat_log,
        )
    if conf.init == "depth":
        K = scene.train[0].K.cpu().numpy().astype(np.float64)
        points, colors, normals = points_from_depth(
            [v.pseudo_depth()[0].cpu().numpy() for v in scene.train],
            [v.pseudo_depth()[1].cpu().numpy() for v in scene.train],
            [v.pseudo_depth()[2].cpu().numpy() for v in scene.train],
            [np.round(v.image.cpu().numpy() * 255).astype(np.uint8) for v in scene.train],
            scene.train[0].mask.cpu().numpy() > 0.5,
            K,
            np.stack([invert_pose(v.viewmat.cpu().numpy().astype(np.float64)) for v in scene.train]),
            target_points=conf.init_points,
            min_confidence=conf.min_confidence,
            seed=conf.seed,
        )
        if len(points) == 0:
            raise ArthrosplatError("no confident pseudo-depth pixel to initialise from; use --init sparse")
    else:
        points = scene.sparse_points
        if len(points) == 0:
            raise ArthrosplatError("the sparse map has no points to initialise from")
        colors = scene.sparse_colors.astype(np.float64) / 255.0
        centres = np.stack([invert_pose(v.viewmat.cpu().numpy().astype(np.float64))[:3, 3] for v in scene.train])
        normals = estimate_point_normals(points, centres)
    # 3DGS's rule for both: the mean distance to the 3 nearest neighbours, so the discs overlap
    # whatever the subset kept.
    scales = neighbour_scales(points)
    rng = np.random.default_rng(conf.seed)
    quats = quats_from_normals(normals)
    if not conf.flat and conf.init == "sparse":
        quats = rng.normal(size=quats.shape)  # isotropic blobs: orientation carries no information yet
    params = make_parameters(
        points, colors, scales, quats, sh_degree=conf.sh_degree, opacity=conf.init_opacity, flat_log_scale=flat_log
    )
    return params


def flat_log_scale(scene: Scene, conf: TrainConfig) -> float | None:
    """The constant log z scale of flat Gaussians (10⁻⁴ of the scene scale), or ``None``."""
    return math.log(scene.scene_scale * 1e-4) if conf.flat else None


def make_optimizers(
    params: torch.nn.ParameterDict, conf: TrainConfig, scene_scale: float
) -> dict[str, torch.optim.Adam]:
    """One Adam per parameter (the strategy swaps tensors in and out of them).

    PyTorch's fused Adam (one kernel per tensor instead of a dozen elementwise ops): 2.4 instead
    of 6.1 ms CPU per step for 40 k Gaussians, the same update (docs/training.md, "Profile")."""
    rates = {
        "means": conf.lr_means * scene_scale,
        "quats": conf.lr_quats,
        "scales": conf.lr_scales,
        "opacities": conf.lr_opacities,
        "sh0": conf.lr_sh0,
        "shN": conf.lr_shN,
    }
    return {name: torch.optim.Adam([params[name]], lr=rates[name], eps=1e-15, fused=True) for name in PARAM_NAMES}
