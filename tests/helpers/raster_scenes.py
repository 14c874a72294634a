"""Random Gaussian scenes for the rasterizer tests (test_rasterization*.py): cameras about 4 units away
looking at Gaussians in a box, and the relative error the comparisons use."""

from __future__ import annotations

import math

import torch

WIDTH, HEIGHT = 45, 37  # partial tiles on the right and bottom edges


def look_at_viewmat(eye, target, dtype=torch.float64) -> torch.Tensor:
    """world→camera [4, 4], OpenCV axes (y down), looking from eye to target."""
    eye = torch.tensor(eye, dtype=dtype)
    fwd = torch.tensor(target, dtype=dtype) - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.tensor([0.0, -1.0, 0.0], dtype=dtype))
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    R = torch.stack([right, down, fwd])
    view = torch.eye(4, dtype=dtype)
    view[:3, :3] = R
    view[:3, 3] = -R @ eye
    return view


def make_scene(
    n=60,
    n_cams=2,
    seed=0,
    dtype=torch.float64,
    sh_degree=None,
    color_dim=3,
    per_camera_colors=False,
    opacity_range=(0.05, 0.9),
    spread=1.0,
    scale_range=(0.04, 0.25),
):
    """Gaussians in a 2×2×1 box (times spread) around the origin, cameras about 4 units away."""
    gen = torch.Generator().manual_seed(seed)
    box = torch.tensor([2.0, 2.0, 1.0], dtype=dtype) * spread
    means = (torch.rand(n, 3, generator=gen, dtype=dtype) - 0.5) * box
    quats = torch.randn(n, 4, generator=gen, dtype=dtype) * 2.0  # unnormalised on purpose
    scales = torch.exp(
        torch.empty(n, 3, dtype=dtype).uniform_(math.log(scale_range[0]), math.log(scale_range[1]), generator=gen)
    )
    lo, hi = opacity_range
    opacities = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=dtype)
    if sh_degree is None:
        shape = (n_cams, n, color_dim) if per_camera_colors else (n, color_dim)
        colors = torch.rand(*shape, generator=gen, dtype=dtype)
    else:
        k = (sh_degree + 1) ** 2
        colors = 0.3 * torch.randn(n, k, 3, generator=gen, dtype=dtype)
    eyes = [(0.3, -0.2, -4.0), (-1.0, 0.5, -3.6), (1.2, 1.0, -3.8)]
    viewmats = torch.stack([look_at_viewmat(eyes[i], (0.0, 0.0, 0.0), dtype) for i in range(n_cams)])
    K = torch.tensor([[50.0, 0, WIDTH / 2], [0, 52.0, HEIGHT / 2], [0, 0, 1]], dtype=dtype)
    Ks = K.expand(n_cams, 3, 3).clone()
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats, Ks=Ks)


PARAMS = ("means", "quats", "scales", "opacities", "colors")


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp_min(1e-12))
