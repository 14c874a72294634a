"""The trained Gaussian model as the AR tools use it, and the renders they need.

Every AR question is answered with the rasterizer itself (``arthrosplat.splat.rasterization``),
so the tools see exactly the surface the model shows: expected depth for "where is the surface
at this pixel", and *blending weights* for "which Gaussians make up this pixel". A Gaussian's
weight at a pixel, wᵢ = αᵢ·Tᵢ (its alpha times the transmittance in front of it), is the
derivative of the rendered colour with respect to its colour; so one backward pass through a
render of constant colours gives, for every Gaussian, its weight summed over any weighted set of
pixels. That is a depth test by construction: a Gaussian hidden behind an opaque surface has
Tᵢ ≈ 0 and weight ≈ 0 — unlike picking by projected centre, which selects it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError


@dataclass
class GaussianModel:
    """Activated Gaussians on one device (float32 tensors).

    ``means [N, 3]`` world frame (run units); ``quats [N, 4]`` wxyz; ``scales [N, 3]`` standard
    deviations; ``opacities [N]`` in 0..1; ``sh [N, K, 3]`` SH coefficients of degree
    ``sh_degree`` (``K = (sh_degree + 1)²``).
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    sh: torch.Tensor
    sh_degree: int

    @classmethod
    def from_ply(cls, path: str | Path, device: str | torch.device = "cpu") -> GaussianModel:
        """Read a 3DGS PLY (``RUN/splat.ply``) with the trainer's reader and activate it."""
        from arthrosplat.splat.ply import read_gaussian_ply

        raw = read_gaussian_ply(path)
        sh = np.concatenate([raw["sh0"], raw["shN"]], axis=1)
        degree = int(round(math.sqrt(sh.shape[1]))) - 1
        if (degree + 1) ** 2 != sh.shape[1]:
            raise ArthrosplatError(f"{path}: {sh.shape[1]} SH coefficients per channel is not a square number")
        if len(raw["means"]) == 0:
            raise ArthrosplatError(f"{path} holds no Gaussians")
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)
        return cls(
            means=t(raw["means"]),
            quats=t(raw["quats"]),
            scales=t(np.exp(raw["scales"])),
            opacities=t(1.0 / (1.0 + np.exp(-raw["opacities"].astype(np.float64)))),
            sh=t(sh),
            sh_degree=degree,
        )

    @classmethod
    def from_arrays(
        cls,
        means: np.ndarray,
        quats: np.ndarray,
        scales: np.ndarray,
        opacities: np.ndarray,
        rgb: np.ndarray,
        device: str | torch.device = "cpu",
    ) -> GaussianModel:
        """Build from activated arrays; ``rgb [N, 3]`` in 0..1 becomes the degree-0 SH term."""
        from arthrosplat.splat.gaussians import rgb_to_sh0

        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)
        return cls(t(means), t(quats), t(scales), t(opacities), t(rgb_to_sh0(rgb)[:, None, :]), 0)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self) -> torch.device:
        return self.means.device

    def rgb(self) -> np.ndarray:
        """View-independent (DC) colour ``[N, 3]`` float64 in 0..1."""
        from arthrosplat.splat.gaussians import sh0_to_rgb

        return sh0_to_rgb(self.sh[:, 0, :].detach().cpu().numpy())

    def rotations(self) -> np.ndarray:
        """Rotation matrices ``[N, 3, 3]`` float64 (columns: the Gaussian's axes in the world)."""
        from arthrosplat.geometry import quat_wxyz_to_rotmat

        return quat_wxyz_to_rotmat(self.quats.detach().cpu().numpy().astype(np.float64))

    def covariances(self) -> np.ndarray:
        """World covariances ``[N, 3, 3]`` float64 (R diag(s²) Rᵀ)."""
        R = self.rotations()
        s2 = self.scales.detach().cpu().numpy().astype(np.float64) ** 2
        return np.einsum("nij,nj,nkj->nik", R, s2, R)

    def normals(self) -> tuple[np.ndarray, np.ndarray]:
        """Each Gaussian's shortest axis ``[N, 3]`` (its surface normal when flat) and flatness ``[N]``.

        Flatness is shortest / middle scale: ≈ 0 for a surfel, 1 for an isotropic blob.
        """
        R = self.rotations()
        s = self.scales.detach().cpu().numpy().astype(np.float64)
        order = np.argsort(s, axis=1)
        rows = np.arange(len(s))
        shortest = R[rows, :, order[:, 0]]
        flatness = s[rows, order[:, 0]] / np.maximum(s[rows, order[:, 1]], 1e-12)
        return shortest, flatness


def _tensor(array: np.ndarray, model: GaussianModel) -> torch.Tensor:
    return torch.as_tensor(np.array(array, dtype=np.float32), device=model.device)


def render(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    mode: str = "RGB+ED",
    features: torch.Tensor | None = None,
    backgrounds: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render the model into C cameras (no gradients unless ``features`` requires them).

    Args:
        T_world_cam: ``[C, 4, 4]`` (or ``[4, 4]``) camera→world poses.
        K: ``[C, 3, 3]`` (or ``[3, 3]``) intrinsics of a ``width``×``height`` image.
        mode: a rasterizer render mode; colour channels are the SH colour unless ``features``
            (``[N, D]`` or ``[C, N, D]``) replaces them.

    Returns:
        ``(render [C, H, W, X], alpha [C, H, W])`` on the model's device.
    """
    from arthrosplat.geometry import invert_pose
    from arthrosplat.splat.rasterizer import rasterization

    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    Ks = np.broadcast_to(np.asarray(K, dtype=np.float64).reshape(-1, 3, 3), (len(T), 3, 3))
    colors, sh_degree = (model.sh, model.sh_degree) if features is None else (features, None)
    out, alpha, _ = rasterization(
        model.means,
        model.quats,
        model.scales,
        model.opacities,
        colors,
        _tensor(invert_pose(T), model),
        _tensor(Ks, model),
        int(width),
        int(height),
        sh_degree=sh_degree,
        render_mode=mode,
        backgrounds=backgrounds,
    )
    return out, alpha[..., 0]


def scope_colors(
    model: GaussianModel,
    photometric: Any,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    frame: int | None = None,
) -> torch.Tensor:
    """Per-Gaussian colours ``[1, N, 3]`` as the scope saw input frame ``frame``.

    ``splat.ply`` of a run trained with ``--photometric`` holds evenly lit albedo; the scope's
    light, vignetting and exposure (``RUN/photometric.json``, a
    :class:`~arthrosplat.splat.photometric.PhotometricModel`) turn it back into what the camera
    recorded. ``frame``: any input frame (learned gains, interpolated between them); ``None``:
    the first learned frame's exposure. Pass the result to :func:`render` as ``features``.
    """
    from arthrosplat.geometry import invert_pose

    viewmats = _tensor(invert_pose(np.asarray(T_world_cam, dtype=np.float64).reshape(1, 4, 4)), model)
    Ks = _tensor(np.asarray(K, dtype=np.float64).reshape(1, 3, 3), model)
    lookup = photometric.frames[0] if frame is None else int(frame)
    with torch.no_grad():
        colors = photometric.to(model.device).colors_from_sh(
            model.means,
            model.quats,
            model.scales,
            model.sh,
            model.sh_degree,
            viewmats,
            Ks,
            int(width),
            int(height),
            [lookup],
        )
    return colors.to(model.means.dtype)


def render_as_seen(
    model: GaussianModel,
    photometric: Any,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    frame: int | None = None,
) -> np.ndarray:
    """One RGB render ``[H, W, 3]`` float32 in 0..1 (black background) as the scope saw ``frame``.

    ``photometric``: the run's scope model (``PhotometricModel.load(RUN/photometric.json)``), or
    ``None`` for the model's own colours — the evenly lit albedo of a photometric run, the
    plain SH colours otherwise. The evaluation, the AR overlay and the viewer all render so.
    """
    features = None if photometric is None else scope_colors(model, photometric, T_world_cam, K, width, height, frame)
    with torch.no_grad():
        out, _ = render(model, T_world_cam, K, width, height, mode="RGB", features=features)
    return out[0].clamp(0, 1).cpu().numpy()


def render_depth(
    model: GaussianModel, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int, min_alpha: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Expected z-depth ``[H, W]`` float64 (run units) of one camera and its alpha ``[H, W]``.

    Pixels whose accumulated alpha is below ``min_alpha`` show no surface: their depth is ``nan``.
    """
    with torch.no_grad():
        ones = torch.ones(len(model), 1, dtype=torch.float32, device=model.device)
        out, alpha = render(model, T_world_cam, K, width, height, mode="RGB+ED", features=ones)
    depth = out[0, ..., 1].cpu().numpy().astype(np.float64)
    alpha_np = alpha[0].cpu().numpy().astype(np.float64)
    depth[(alpha_np < min_alpha) | ~(depth > 0)] = np.nan
    return depth, alpha_np


def blending_weights(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    pixel_weights: np.ndarray,
    *,
    with_depth: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Each Gaussian's blending weight summed over weighted pixels, per camera and weight map.

    ``out[c, n, j] = Σ_p pixel_weights[c, j, p] · w_n(p)`` in camera ``c``, where w_n(p) = αₙTₙ is
    Gaussian n's share of pixel p's colour (0 when hidden: the occlusion test).

    Args:
        T_world_cam: ``[C, 4, 4]``; ``K``: ``[C, 3, 3]`` or ``[3, 3]``.
        pixel_weights: ``[C, J, H, W]`` non-negative weight maps (J of them per camera).
        with_depth: also return the expected depth of every pixel.

    Returns:
        ``weights [C, N, J]`` float64, expected depth ``[C, H, W]`` (or ``None``) and alpha ``[C, H, W]``.
    """
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    maps = _tensor(pixel_weights, model)
    n_cams, n_maps = maps.shape[:2]
    features = torch.ones(n_cams, len(model), n_maps, dtype=torch.float32, device=model.device, requires_grad=True)
    out, alpha = render(model, T, K, width, height, mode="RGB+ED" if with_depth else "RGB", features=features)
    colour = out[..., :n_maps].permute(0, 3, 1, 2)
    (colour * maps).sum().backward()
    assert features.grad is not None  # a leaf that requires grad, reached by backward() just above
    weights = features.grad.detach().cpu().numpy().astype(np.float64)
    depth = out[..., n_maps].detach().cpu().numpy().astype(np.float64) if with_depth else None
    return weights, depth, alpha.detach().cpu().numpy().astype(np.float64)


def render_coverage(
    model: GaussianModel,
    member: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    batch: int = 8,
) -> np.ndarray:
    """The fraction of each pixel's rendered weight that belongs to the Gaussians in ``member``.

    Args:
        member: ``[N]`` bool (or float 0..1) indicator per Gaussian.
        T_world_cam: ``[F, 4, 4]`` camera→world poses; ``K``: ``[3, 3]``.

    Returns:
        ``[F, H, W]`` float32 in 0..1 (0 where nothing is rendered).
    """
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    indicator = _tensor(np.asarray(member, dtype=np.float32)[:, None], model)
    out = np.zeros((len(T), height, width), dtype=np.float32)
    with torch.no_grad():
        for start in range(0, len(T), batch):
            chunk = T[start : start + batch]
            colour, alpha = render(model, chunk, K, width, height, mode="RGB", features=indicator)
            share = colour[..., 0] / alpha.clamp_min(1e-6)
            out[start : start + len(chunk)] = torch.where(alpha > 1e-3, share, 0.0).clamp(0, 1).cpu().numpy()
    return out
