"""``rasterization``: gsplat's differentiable 3D Gaussian rasterizer API, with a fast CPU backend.

Two backends behind one call:

- ``"cpu"``: projection and colours in PyTorch (autograd), per-pixel compositing and its
  backward in hand-written, cached numba kernels (``_cpu_kernels``): 16×16 tiles, depth-sorted
  lists, front-to-back with early stop; see ``docs/rasterizer.md`` for the design and timings.
- ``"gsplat"``: ``gsplat.rasterization`` on CUDA (optional extra ``gpu``), normals rendered as
  extra colour channels.

``"auto"`` takes gsplat when the tensors are on CUDA and gsplat imports, else the CPU backend.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat import _projection as proj
from arthrosplat.splat._projection import gaussian_colors
from arthrosplat.splat._raster_args import Channels, RasterInputs, RasterSettings

BACKENDS = ("auto", "cpu", "gsplat")


def rasterization(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    sh_degree: int | None = None,
    backgrounds: torch.Tensor | None = None,
    render_mode: str = "RGB",
    tile_size: int = 16,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Render N 3D Gaussians into C pinhole cameras, differentiably (gsplat's meanings).

    Inputs (float32 or float64 tensors on one device; gradients flow to the first five, to
    ``backgrounds``, and to ``viewmats``/``Ks`` when they require grad — the CPU backend then
    projects with PyTorch autograd instead of its fused kernel). The CPU backend composites
    in float32 (projection arithmetic in float64) and returns the inputs' dtype.

    - ``means`` ``[N, 3]``: centres in the world frame.
    - ``quats`` ``[N, 4]``: rotations, wxyz, need not be normalised.
    - ``scales`` ``[N, 3]``: standard deviations along the Gaussian's axes (after exp).
    - ``opacities`` ``[N]``: in 0..1 (after sigmoid).
    - ``colors``: with ``sh_degree=None`` plain features ``[N, D]`` or per camera
      ``[C, N, D]`` (any D ≥ 1); with ``sh_degree=d`` (0..3) SH coefficients ``[N, K, 3]`` or
      ``[C, N, K, 3]``, ``K ≥ (d+1)²``, evaluated for the direction camera centre → mean, then
      +0.5 and clamped at 0 (as gsplat).
    - ``viewmats`` ``[C, 4, 4]``: world→camera (``T_cam_world``, OpenCV axes).
    - ``Ks`` ``[C, 3, 3]``: pinhole intrinsics, pixel centres at +0.5 (``Camera.K``).
    - ``width``, ``height``: image size in pixels.
    - ``backgrounds`` ``[C, D]``: colour behind the Gaussians, per camera, for the colour
      channels only (depth and normal channels have a zero background).
    - ``render_mode``: which channels, in this order: colours (``RGB``: the D colour
      channels), depth (``D``: Σ wᵢ zᵢ, or ``ED``: Σ wᵢ zᵢ / Σ wᵢ, camera z, or ``PD``: plane
      depth, see below), normals (``N``:
      Σ wᵢ nᵢ, each nᵢ the Gaussian's rotation z axis in the camera frame flipped to face the
      camera; alpha-blended, not renormalised). One of ``_raster_args.RENDER_MODES``.
    - ``near_plane``, ``far_plane``: Gaussians whose centre z lies outside are culled.
    - ``eps2d``: added to the diagonal of every 2D covariance (px², gsplat "classic").
    - ``tile_size``: tile edge in pixels for binning, 1..256 (CPU backend; gsplat uses it too).
    - ``backend``: ``"cpu"``, ``"gsplat"`` or ``"auto"``.

    Returns ``(render_colors [C, H, W, X], render_alphas [C, H, W, 1], meta)`` where X is the
    channel count of ``render_mode`` (D, 1, D+1, D+3 or D+4) and alpha is 1 − final
    transmittance. ``meta`` (non-packed layout, like gsplat's ``packed=False``):

    - ``means2d`` ``[C, N, 2]``: projected centres in pixels; call ``.retain_grad()`` on it
      before ``backward`` to read the screen-space gradient a densification strategy uses.
    - ``radii`` ``[C, N, 2]`` int32: half-extent of each screen box in px (x, y); 0 = culled.
    - ``depths`` ``[C, N]``: camera z of the centres. ``conics`` ``[C, N, 3]``: inverse 2D
      covariance ``(a, b, c)`` (px⁻²). ``opacities`` ``[C, N]``.
    - ``gaussian_ids``, ``camera_ids``: ``None`` (non-packed: row n of every ``[C, N, ...]``
      tensor is Gaussian n). ``width``, ``height``, ``n_cameras``, ``tile_size``,
      ``render_mode``, ``backend`` (the one used); the CPU backend adds ``n_intersections``
      (tile-list length summed over cameras).

    Per pixel (centre at +0.5), the Gaussians whose screen box (±radius, 3.33σ tightened by
    opacity as gsplat) holds the pixel centre are composited in depth order:
    αᵢ = min(0.999, oᵢ·exp(−½ dᵀ Σ⁻¹ d)), skipped when below 1/255, stopping before the one
    that would bring the transmittance to ≤ 1e-4.

    ``PD`` (not in gsplat; for surfels): the camera z where the pixel's ray meets the blended
    plane of its Gaussians, ``z = Σ wᵢ dᵢ / (Σ wᵢ nᵢ · r)``, with nᵢ the camera-facing normal,
    dᵢ = nᵢ · centreᵢ and r = K⁻¹ (u, v, 1). Expected depth blends centre depths, and the
    nearer of overlapping tilted surfels dominate the blend: on a surface seen at an angle
    ``ED`` lies in front of the surfels themselves (by ~10 % at 60°, docs/rasterizer.md);
    plane depth is exact on any plane they share. Pixels whose blended normal is within ~6° of
    edge-on (``Σ wᵢ nᵢ · r > −0.1 α``) fall back to ``ED``. Meaningful for flat Gaussians only,
    whose rotation z axis is their thin axis.
    """
    inputs = RasterInputs(means, quats, scales, opacities, colors, viewmats, Ks, backgrounds)
    settings = RasterSettings(width, height, near_plane, far_plane, eps2d, sh_degree, render_mode, tile_size, backend)
    return _rasterize(inputs, settings)


def _rasterize(inputs: RasterInputs, settings: RasterSettings) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """:func:`rasterization` of packed arguments: checks, then the plane-depth pass or a backend."""
    channels = settings.channels()
    _check_inputs(inputs, settings, channels)
    if channels.depth == "PD":
        return _rasterize_plane_depth(inputs, settings, channels)
    chosen = _choose_backend(settings.backend, inputs.means)
    dtype = inputs.means.dtype
    inputs = inputs._replace(viewmats=inputs.viewmats.to(dtype), Ks=inputs.Ks.to(dtype))
    if chosen == "gsplat":
        from arthrosplat.splat._gsplat_backend import rasterize_with_gsplat

        return rasterize_with_gsplat(inputs, settings, channels)
    return _rasterize_cpu(inputs, settings, channels)


def _torch_single_threaded(fn):
    """Run fn with one PyTorch intra-op thread. Our few PyTorch ops are small, and PyTorch's
    OpenMP pool (a libgomp separate from numba's) keeps its threads spinning after each
    parallel op: on 2 cores they starved the numba kernels' threads and doubled the CPU time
    of a step (docs/rasterizer.md)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        n_threads = torch.get_num_threads()
        if n_threads == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(n_threads)

    return wrapper


@_torch_single_threaded
def _rasterize_cpu(
    inputs: RasterInputs, settings: RasterSettings, channels: Channels
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """The CPU backend: projection and colours (fused numba kernels, or PyTorch autograd when the
    cameras need a gradient), then the numba compositing."""
    means, quats, scales, opacities, colors, viewmats, Ks, backgrounds = inputs
    width, height, tile_size, sh_degree = settings.width, settings.height, settings.tile_size, settings.sh_degree
    cull = (settings.near_plane, settings.far_plane, settings.eps2d)
    has_rgb, depth_kind, has_normals = channels
    n_cams, n = viewmats.shape[0], means.shape[0]
    # The fused numba projection has no gradient for cameras; PyTorch's autograd one has.
    fused = not (viewmats.requires_grad or Ks.requires_grad)
    if fused:
        means2d, conics, depths, normals, radii = _ProjectCPU.apply(
            means, quats, scales, opacities, viewmats, Ks, width, height, *cull
        )
    else:
        projected = proj.project_gaussians(means, quats, scales, opacities, viewmats, Ks, width, height, *cull)
        means2d, conics, depths, radii = (projected.means2d, projected.conics, projected.depths, projected.radii)
    channel_parts = []
    n_color = 0
    if has_rgb:
        if fused and sh_degree is not None:
            rgb = _SHColorsCPU.apply(sh_degree, means, colors, viewmats)
        else:
            rgb = gaussian_colors(means, colors, viewmats, sh_degree)
        n_color = rgb.shape[-1]
        channel_parts.append(rgb)
    if depth_kind is not None:
        channel_parts.append(depths[..., None])
    if has_normals:
        if not fused:
            normals = proj.camera_normals(projected.rotmats, viewmats, projected.means_cam)
        channel_parts.append(normals)
    features = torch.cat(channel_parts, dim=-1)
    n_feat = features.shape[-1]
    full_backgrounds = None
    if backgrounds is not None:
        full_backgrounds = torch.zeros(n_cams, n_feat, dtype=features.dtype, device=features.device)
        full_backgrounds = torch.cat((backgrounds.to(features.dtype), full_backgrounds[:, n_color:]), dim=-1)
    opacities_cam = opacities[None, :].expand(n_cams, n)

    # Without a backward pass to come, the forward pass need not record its pixel visits.
    differentiable = (means2d, conics, opacities_cam, features, full_backgrounds)
    record = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in differentiable)
    render, alphas, n_isect = _RasterizeToPixelsCPU.apply(
        *differentiable, radii, depths.detach(), width, height, tile_size, record
    )
    if depth_kind == "ED":
        render = _expected_depth(render, alphas, n_color)

    meta = {
        "means2d": means2d,
        "radii": radii,
        "depths": depths,
        "conics": conics,
        "opacities": opacities_cam,
        "gaussian_ids": None,
        "camera_ids": None,
        "width": width,
        "height": height,
        "n_cameras": n_cams,
        "tile_size": tile_size,
        "render_mode": settings.render_mode,
        "backend": "cpu",
        "n_intersections": n_isect,
    }
    return render, alphas, meta


PLANE_DEPTH_MIN_FACING = 0.1
"""``PD`` falls back to ``ED`` where ``−Σ wᵢ nᵢ · r`` is below this times the pixel's alpha."""


def _rasterize_plane_depth(
    inputs: RasterInputs, settings: RasterSettings, channels: Channels
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """The ``PD`` render modes: one ``+ED+N`` pass with each Gaussian's plane offset as an extra
    colour channel, then the ray–plane depth per pixel (both backends share this)."""
    means, quats, scales, opacities, colors, viewmats, Ks, backgrounds = inputs
    width, height, sh_degree = settings.width, settings.height, settings.sh_degree
    has_rgb, has_normals = channels.rgb, channels.normals
    viewmats = viewmats.to(means.dtype)
    Ks = Ks.to(means.dtype)
    means_cam = torch.matmul(means[None], viewmats[:, :3, :3].transpose(1, 2)) + viewmats[:, None, :3, 3]
    normals = proj.camera_normals(proj.quats_to_rotmats(quats), viewmats, means_cam)
    offsets = (normals * means_cam).sum(-1, keepdim=True)  # [C, N, 1], ≤ 0
    colour_parts = [gaussian_colors(means, colors, viewmats, sh_degree)] if has_rgb else []
    features = torch.cat(colour_parts + [offsets.to(means.dtype)], dim=-1)
    n_color = features.shape[-1] - 1
    if backgrounds is not None:
        backgrounds = torch.cat((backgrounds.to(means.dtype), torch.zeros_like(backgrounds[:, :1])), dim=-1)
    render, alphas, meta = _rasterize(
        RasterInputs(means, quats, scales, opacities, features, viewmats, Ks, backgrounds),
        replace(settings, sh_degree=None, render_mode="RGB+ED+N"),
    )
    offset, centre_depth = render[..., n_color], render[..., n_color + 1]
    blended_normals = render[..., n_color + 2 : n_color + 5]
    x = (torch.arange(width, dtype=render.dtype, device=render.device) + 0.5)[None, None, :]
    y = (torch.arange(height, dtype=render.dtype, device=render.device) + 0.5)[None, :, None]
    K = Ks.to(render.dtype)
    rx = (x - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    ry = (y - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    facing = blended_normals[..., 0] * rx + blended_normals[..., 1] * ry + blended_normals[..., 2]
    valid = facing < -PLANE_DEPTH_MIN_FACING * alphas[..., 0]
    plane_depth = offset / torch.where(valid, facing, -torch.ones_like(facing))
    depth = torch.where(valid & (plane_depth > 0), plane_depth, centre_depth)
    parts = [render[..., :n_color]] if has_rgb else []
    parts.append(depth[..., None])
    if has_normals:
        parts.append(blended_normals)
    meta = dict(meta, render_mode=settings.render_mode)
    return torch.cat(parts, dim=-1), alphas, meta


def _expected_depth(render: torch.Tensor, alphas: torch.Tensor, depth_channel: int) -> torch.Tensor:
    depth = render[..., depth_channel : depth_channel + 1] / alphas.clamp_min(1e-10)
    return torch.cat((render[..., :depth_channel], depth, render[..., depth_channel + 1 :]), dim=-1)


def _check_inputs(inputs: RasterInputs, settings: RasterSettings, channels: Channels) -> tuple[int, int]:
    """``(C, N)`` of a call whose shapes, dtypes and settings fit; ``ValueError``/``TypeError`` (a
    programmer's mistake: the project's own callers pass checked data) naming what does not."""
    means, quats, scales, opacities, colors, viewmats, Ks, backgrounds = inputs
    width, height, sh_degree, tile_size = settings.width, settings.height, settings.sh_degree, settings.tile_size
    has_rgb = channels.rgb

    def fail(message: str, error: type[Exception] = ValueError) -> None:
        raise error(f"rasterization: {message}")

    if means.dim() != 2 or means.shape[-1] != 3:
        fail(f"means must be [N, 3], got {list(means.shape)}")
    n = means.shape[0]
    if not means.dtype.is_floating_point:
        fail(f"means must be a float tensor, got {means.dtype}", TypeError)
    if tuple(quats.shape) != (n, 4):
        fail(f"quats must be [N, 4] = [{n}, 4], got {list(quats.shape)}")
    if tuple(scales.shape) != (n, 3):
        fail(f"scales must be [N, 3] = [{n}, 3], got {list(scales.shape)}")
    if tuple(opacities.shape) != (n,):
        fail(f"opacities must be [N] = [{n}], got {list(opacities.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        fail(f"viewmats must be [C, 4, 4], got {list(viewmats.shape)}")
    n_cams = viewmats.shape[0]
    if tuple(Ks.shape) != (n_cams, 3, 3):
        fail(f"Ks must be [C, 3, 3] = [{n_cams}, 3, 3], got {list(Ks.shape)}")
    if int(width) <= 0 or int(height) <= 0:
        fail(f"width and height must be positive, got {width}×{height}")
    if not 0 < int(tile_size) <= 256:
        fail(f"tile_size must be 1..256, got {tile_size}")
    if sh_degree is None:
        if not (
            (colors.dim() == 2 and colors.shape[0] == n) or (colors.dim() == 3 and colors.shape[:2] == (n_cams, n))
        ):
            fail(f"colors must be [N, D] or [C, N, D] (N={n}, C={n_cams}) without sh_degree, got {list(colors.shape)}")
    else:
        if not 0 <= sh_degree <= 3:
            fail(f"sh_degree must be 0..3, got {sh_degree}")
        need = proj.sh_basis_count(sh_degree)
        ok_shape = (
            colors.shape[-1] == 3
            and colors.shape[-2] >= need
            and (
                (colors.dim() == 3 and colors.shape[0] == n) or (colors.dim() == 4 and colors.shape[:2] == (n_cams, n))
            )
        )
        if not ok_shape:
            fail(
                f"SH colors must be [N, K, 3] or [C, N, K, 3] with K ≥ {need} for degree "
                f"{sh_degree} (N={n}, C={n_cams}), got {list(colors.shape)}"
            )
    if backgrounds is not None:
        if not has_rgb:
            fail("backgrounds apply to colour channels; this render_mode has none")
        n_color = 3 if sh_degree is not None else colors.shape[-1]
        if tuple(backgrounds.shape) != (n_cams, n_color):
            fail(f"backgrounds must be [C, D] = [{n_cams}, {n_color}], got {list(backgrounds.shape)}")
    return n_cams, n


def _choose_backend(backend: str, means: torch.Tensor) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == "cpu":
        return "cpu"
    gsplat_ok = means.is_cuda and _gsplat_importable()
    if backend == "gsplat" and not gsplat_ok:
        raise ArthrosplatError(
            "backend 'gsplat' needs CUDA tensors and the gsplat package "
            "(pip install 'arthrosplat[gpu]'); use backend='cpu'"
        )
    return "gsplat" if gsplat_ok else "cpu"


def _gsplat_importable() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def _to_numpy_f32(tensor: torch.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    return tensor.detach().to(device="cpu", dtype=torch.float32).reshape(shape).contiguous().numpy()


def prepare_tiles(
    means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor, width: int, height: int, tile_size: int
) -> tuple:
    """Depth sort and tile binning of C×N projected Gaussians (CPU backend).

    means2d ``[C, N, 2]``, radii ``[C, N, 2]`` int32, depths ``[C, N]``. Returns
    ``(boxes [C·N, 4] int32, tile_offsets [C·T + 1] int64, tile_entries [n_isect] int32,
    visit_offsets [C·T + 1] int64, tile_order [C·T] int64, tiles_x, tiles_y)`` (see
    ``_cpu_kernels.bin_gaussians``); tile_order hands the tiles with the most box area to the
    threads first, so the two threads finish together.
    """
    from arthrosplat.splat import _cpu_kernels as kernels

    n_cams, n = means2d.shape[:2]
    tiles_x = math.ceil(width / tile_size)
    tiles_y = math.ceil(height / tile_size)
    boxes, tile_offsets, tile_entries, visit_offsets = kernels.bin_gaussians(
        _to_numpy_f32(means2d, (n_cams * n, 2)),
        radii.detach().cpu().reshape(n_cams * n, 2).to(torch.int32).contiguous().numpy(),
        _to_numpy_f32(depths, (n_cams * n,)),
        n_cams,
        width,
        height,
        tile_size,
        tiles_x,
        tiles_y,
    )
    tile_order = np.argsort(-np.diff(visit_offsets), kind="stable")
    return boxes, tile_offsets, tile_entries, visit_offsets, tile_order, tiles_x, tiles_y


def kernel_arrays(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    backgrounds: torch.Tensor | None,
) -> tuple:
    """float32 numpy views of the per-Gaussian inputs of the compositing kernels:
    ``(means2d [M, 2], conics [M, 3], opacities [M], max_powers [M], features [M, D],
    backgrounds [C, D])``; max_powers = log(255·opacity) + 1e-4, the power beyond which
    α < 1/255 surely (the margin dwarfs float32 rounding)."""
    n_cams, n = means2d.shape[:2]
    m = n_cams * n
    n_feat = features.shape[-1]
    if backgrounds is None:
        bg = np.zeros((n_cams, n_feat), dtype=np.float32)
    else:
        bg = _to_numpy_f32(backgrounds, (n_cams, n_feat))
    opac = _to_numpy_f32(opacities, (m,))
    with np.errstate(divide="ignore"):
        max_powers = (np.log(np.maximum(opac, 0) * np.float32(255.0)) + np.float32(1e-4)).astype(np.float32)
    return (
        _to_numpy_f32(means2d, (m, 2)),
        _to_numpy_f32(conics, (m, 3)),
        opac,
        max_powers,
        _to_numpy_f32(features, (m, n_feat)),
        bg,
    )


# Tiles handed to a thread at a time: the heaviest-first order with small chunks lets the
# thread that finishes early take the next tile, instead of a fixed half of the image each.
_TILE_CHUNK = 4


def composite(prepared: tuple, arrays: tuple, width: int, height: int, tile_size: int, record: bool = True) -> tuple:
    """Forward compositing: ``(render [C, H, W, D], transmittance [C, H, W], visits)`` numpy
    float32, visits the records the backward pass replays (``_cpu_kernels.rasterize_forward``;
    empty without ``record``, when no gradient is wanted)."""
    import numba

    from arthrosplat.splat import _cpu_kernels as kernels

    boxes, tile_offsets, tile_entries, visit_offsets, tile_order, tiles_x, tiles_y = prepared
    means2d, conics, opacities, max_powers, features, backgrounds = arrays
    n_cams, n_feat = backgrounds.shape
    out = np.empty((n_cams, height, width, n_feat), dtype=np.float32)
    trans = np.empty((n_cams, height, width), dtype=np.float32)
    n_visit_bound = int(visit_offsets[-1]) if record else 0
    visits = (
        np.empty(n_visit_bound, dtype=np.uint16),
        np.empty(n_visit_bound, dtype=np.float32),
        np.empty(tile_entries.shape[0] if record else 0, dtype=np.int64),
    )
    with numba.parallel_chunksize(_TILE_CHUNK):
        kernels.rasterize_forward(
            tile_order,
            tile_offsets,
            tile_entries,
            visit_offsets,
            boxes,
            means2d,
            conics,
            opacities,
            max_powers,
            features,
            backgrounds,
            width,
            height,
            tile_size,
            tiles_x,
            tiles_y,
            out,
            trans,
            record,
            *visits,
        )
    return out, trans, visits


def composite_backward(
    prepared: tuple,
    arrays: tuple,
    forward: tuple,
    grad_render: torch.Tensor,
    grad_alphas: torch.Tensor,
    width: int,
    height: int,
    tile_size: int,
) -> tuple:
    """Gradients of the compositing, per flattened Gaussian (M = C·N): ``(means2d [M, 2],
    conics [M, 3], opacities [M], features [M, D])`` numpy float32."""
    import numba

    from arthrosplat.splat import _cpu_kernels as kernels

    boxes, tile_offsets, tile_entries, visit_offsets, tile_order, tiles_x, tiles_y = prepared
    means2d, conics, opacities, max_powers, features, backgrounds = arrays
    _, trans, visits = forward
    n_cams, n_feat = backgrounds.shape
    entry_grads = np.zeros((tile_entries.shape[0], 6 + n_feat), dtype=np.float32)
    with numba.parallel_chunksize(_TILE_CHUNK):
        kernels.rasterize_backward(  # type: ignore[call-arg]  # (*visits: mypy cannot count a starred tuple)
            tile_order,
            tile_offsets,
            tile_entries,
            visit_offsets,
            means2d,
            conics,
            opacities,
            features,
            backgrounds,
            width,
            height,
            tile_size,
            tiles_x,
            tiles_y,
            trans,
            *visits,
            _to_numpy_f32(grad_render, (n_cams, height, width, n_feat)),
            _to_numpy_f32(grad_alphas, (n_cams, height, width)),
            entry_grads,
        )
    grads = kernels.sum_entry_grads(tile_entries, entry_grads, means2d.shape[0])
    return grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, 6:]


class _RasterizeToPixelsCPU(torch.autograd.Function):
    """Compositing of projected Gaussians with the numba kernels; gradients to means2d,
    conics, opacities, features and backgrounds."""

    @staticmethod
    def forward(
        ctx, means2d, conics, opacities, features, backgrounds, radii, depths, width, height, tile_size, record
    ):
        prepared = prepare_tiles(means2d, radii, depths, width, height, tile_size)
        arrays = kernel_arrays(means2d, conics, opacities, features, backgrounds)
        forward = composite(prepared, arrays, width, height, tile_size, record)
        ctx.state = (prepared, arrays, forward, width, height, tile_size)
        ctx.has_backgrounds = backgrounds is not None
        ctx.dtypes = (means2d.dtype, conics.dtype, opacities.dtype, features.dtype)
        device = means2d.device
        render = torch.from_numpy(forward[0]).to(device=device, dtype=features.dtype)
        alphas = (1.0 - torch.from_numpy(forward[1])).unsqueeze(-1).to(device=device, dtype=features.dtype)
        return render, alphas, int(prepared[2].shape[0])

    @staticmethod
    @_torch_single_threaded
    def backward(ctx, grad_render, grad_alphas, _grad_count):
        prepared, arrays, forward, width, height, tile_size = ctx.state
        n_cams = arrays[5].shape[0]
        grads = composite_backward(prepared, arrays, forward, grad_render, grad_alphas, width, height, tile_size)
        device = grad_render.device
        out = []
        for grad, dtype in zip(grads, ctx.dtypes):
            grad = torch.from_numpy(np.ascontiguousarray(grad))
            out.append(grad.reshape((n_cams, -1) + grad.shape[1:]).to(device=device, dtype=dtype))
        grad_bg = None
        if ctx.has_backgrounds:
            weight = torch.from_numpy(forward[1]).to(device=device, dtype=ctx.dtypes[3])[..., None]
            grad_bg = (weight * grad_render.to(ctx.dtypes[3])).sum(dim=(1, 2))
        return (*out, grad_bg, None, None, None, None, None, None)


class _ProjectCPU(torch.autograd.Function):
    """Fused numba projection (see ``_cpu_projection``): gradients to means, quats, scales."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, far_plane, eps2d):
        from arthrosplat.splat import _cpu_projection as kernels

        n = means.shape[0]
        n_cams = viewmats.shape[0]
        inputs = (_to_numpy_f32(means, (n, 3)), _to_numpy_f32(quats, (n, 4)), _to_numpy_f32(scales, (n, 3)))
        cams = (viewmats.detach().cpu().double().contiguous().numpy(), Ks.detach().cpu().double().contiguous().numpy())
        means2d = np.empty((n_cams, n, 2), dtype=np.float32)
        conics = np.empty((n_cams, n, 3), dtype=np.float32)
        depths = np.empty((n_cams, n), dtype=np.float32)
        normals = np.empty((n_cams, n, 3), dtype=np.float32)
        radii = np.empty((n_cams, n, 2), dtype=np.int32)
        kernels.project_forward(
            *inputs,
            _to_numpy_f32(opacities, (n,)),
            *cams,
            width,
            height,
            near_plane,
            far_plane,
            eps2d,
            means2d,
            conics,
            depths,
            normals,
            radii,
        )
        ctx.state = (inputs, cams, width, height, eps2d, radii)
        ctx.dtypes = (means.dtype, quats.dtype, scales.dtype)
        device = means.device
        radii_t = torch.from_numpy(radii).to(device)
        ctx.mark_non_differentiable(radii_t)
        return tuple(
            torch.from_numpy(a).to(device=device, dtype=means.dtype) for a in (means2d, conics, depths, normals)
        ) + (radii_t,)

    @staticmethod
    @_torch_single_threaded
    def backward(ctx, v_means2d, v_conics, v_depths, v_normals, _v_radii):
        from arthrosplat.splat import _cpu_projection as kernels

        inputs, cams, width, height, eps2d, radii = ctx.state
        n = inputs[0].shape[0]
        out = (
            np.empty((n, 3), dtype=np.float32),
            np.empty((n, 4), dtype=np.float32),
            np.empty((n, 3), dtype=np.float32),
        )
        n_cams = cams[0].shape[0]
        kernels.project_backward(
            *inputs,
            *cams,
            width,
            height,
            eps2d,
            radii,
            _to_numpy_f32(v_means2d, (n_cams, n, 2)),
            _to_numpy_f32(v_conics, (n_cams, n, 3)),
            _to_numpy_f32(v_depths, (n_cams, n)),
            _to_numpy_f32(v_normals, (n_cams, n, 3)),
            *out,
        )
        device = v_means2d.device
        grads = [torch.from_numpy(a).to(device=device, dtype=dt) for a, dt in zip(out, ctx.dtypes)]
        return (*grads, None, None, None, None, None, None, None, None)


class _SHColorsCPU(torch.autograd.Function):
    """Fused numba SH evaluation: colours ``[C, N, 3]``; gradients to means and coefficients."""

    @staticmethod
    def forward(ctx, degree, means, coeffs, viewmats):
        from arthrosplat.splat import _cpu_projection as kernels

        n = means.shape[0]
        coeffs_np = _to_numpy_f32(coeffs, (-1, n) + tuple(coeffs.shape[-2:]))
        means_np = _to_numpy_f32(means, (n, 3))
        centres = proj.camera_centres(viewmats.detach().cpu().double()).contiguous().numpy()
        colors = np.empty((centres.shape[0], n, 3), dtype=np.float32)
        kernels.sh_forward(degree, means_np, coeffs_np, centres, colors)
        ctx.state = (degree, means_np, coeffs_np, centres, tuple(coeffs.shape))
        ctx.dtypes = (means.dtype, coeffs.dtype)
        return torch.from_numpy(colors).to(device=means.device, dtype=means.dtype)

    @staticmethod
    @_torch_single_threaded
    def backward(ctx, v_colors):
        from arthrosplat.splat import _cpu_projection as kernels

        degree, means_np, coeffs_np, centres, coeffs_shape = ctx.state
        v_coeffs = np.zeros(coeffs_np.shape, dtype=np.float32)
        v_means = np.empty(means_np.shape, dtype=np.float32)
        kernels.sh_backward(
            degree,
            means_np,
            coeffs_np,
            centres,
            _to_numpy_f32(v_colors, (centres.shape[0],) + means_np.shape),
            v_coeffs,
            v_means,
        )
        device = v_colors.device
        return (
            None,
            torch.from_numpy(v_means).to(device=device, dtype=ctx.dtypes[0]),
            torch.from_numpy(v_coeffs).reshape(coeffs_shape).to(device=device, dtype=ctx.dtypes[1]),
            None,
        )
