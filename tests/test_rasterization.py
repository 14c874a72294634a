"""The CPU rasterizer against the dense float64 reference: values, every gradient, edge cases."""

from __future__ import annotations

import math

import pytest
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat import rasterization
from arthrosplat.splat._raster_args import RasterInputs, RasterSettings

from helpers.raster_scenes import HEIGHT, PARAMS, WIDTH, make_scene, rel_err
from helpers.reference_rasterizer import box_margin, render_reference


def run_both(scene, ref_dtype=torch.float64, **kwargs):
    """Render with the CPU backend and the reference; a random linear loss on the outputs.
    Returns (ours, reference) as dicts of outputs and gradients."""
    results = []
    gen = torch.Generator().manual_seed(123)
    weights = None
    for which in ("cpu", "ref"):
        inputs = {k: v.detach().clone().requires_grad_(k in PARAMS) for k, v in scene.items()}
        bg = kwargs.get("backgrounds")
        if bg is not None:
            bg = bg.detach().clone().requires_grad_(True)
        call_kwargs = dict(kwargs, backgrounds=bg)
        if which == "cpu":
            render, alphas, meta = rasterization(**inputs, width=WIDTH, height=HEIGHT,
                                                 backend="cpu", **call_kwargs)
        else:
            render, alphas, meta = render_reference(
                **{k: (v.to(ref_dtype) if v.dtype.is_floating_point else v) for k, v in inputs.items()},
                width=WIDTH, height=HEIGHT, **call_kwargs)
        meta["means2d"].retain_grad()
        if weights is None:
            weights = (torch.randn(render.shape, generator=gen, dtype=torch.float64),
                       torch.randn(alphas.shape, generator=gen, dtype=torch.float64))
        loss = (render.double() * weights[0]).sum() + (alphas.double() * weights[1]).sum()
        loss.backward()
        out = {"render": render.detach(), "alphas": alphas.detach(), "radii": meta["radii"],
               "means2d_grad": meta["means2d"].grad}
        for k in PARAMS:
            out[f"grad_{k}"] = inputs[k].grad
        if bg is not None:
            out["grad_backgrounds"] = bg.grad
        results.append(out)
    return results


def assert_match(ours, ref, tol=1e-3):
    assert torch.equal(ours["radii"], ref["radii"]), "radii differ"
    for key in ref:
        if key == "radii" or ref[key] is None:
            continue
        assert ours[key] is not None, key
        err = rel_err(ours[key], ref[key])
        assert err <= tol, f"{key}: relative error {err:.2e} > {tol}"


def test_scene_avoids_cutoff_boundaries():
    scene = make_scene()
    _, _, meta = render_reference(**scene, width=WIDTH, height=HEIGHT)
    assert box_margin(meta["means2d"], meta["radii"]) > 1e-4
    assert int((meta["radii"] > 0).all(-1).sum()) > 50  # most Gaussians are on screen


@pytest.mark.parametrize("render_mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED", "RGB+N", "RGB+ED+N"])
def test_matches_reference_each_render_mode(render_mode):
    ours, ref = run_both(make_scene(), render_mode=render_mode)
    assert_match(ours, ref)
    assert float(ref["alphas"].max()) > 0.9  # the scene is dense enough to test compositing


def test_matches_reference_float32_inputs():
    ours, ref = run_both(make_scene(dtype=torch.float32, seed=3), render_mode="RGB+ED+N")
    assert ours["render"].dtype == torch.float32
    assert_match(ours, ref)


def test_early_stop_and_alpha_cap():
    # Opaque, many layers: most pixels stop early and many alphas hit the 0.999 cap.
    scene = make_scene(n=200, seed=5, opacity_range=(0.9, 1.0), spread=0.7, scale_range=(0.15, 0.5))
    ours, ref = run_both(scene, render_mode="RGB+D")
    assert float((ref["alphas"] > 0.9998).double().mean()) > 0.2  # stopped at T ≤ 1e-4
    assert_match(ours, ref)


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_matches_reference_sh(sh_degree):
    ours, ref = run_both(make_scene(seed=7, sh_degree=sh_degree), sh_degree=sh_degree)
    assert_match(ours, ref)


def test_per_camera_sh_coefficients():
    scene = make_scene(seed=8, sh_degree=2)
    scene["colors"] = torch.stack([scene["colors"], scene["colors"].flip(0)])  # [C, N, K, 3]
    ours, ref = run_both(scene, sh_degree=2, render_mode="RGB+D")
    assert_match(ours, ref)


def test_camera_gradients_take_the_autograd_projection():
    """With viewmats requiring grad, the PyTorch projection runs instead of the fused kernel;
    it must give the same image and parameter gradients, and a camera gradient."""
    scene = make_scene(seed=9, sh_degree=1)
    fused, ref = run_both(scene, sh_degree=1, render_mode="RGB+ED+N")
    inputs = {k: v.detach().clone().requires_grad_(k in PARAMS or k == "viewmats") for k, v in scene.items()}
    render, alphas, _ = rasterization(**inputs, width=WIDTH, height=HEIGHT, sh_degree=1,
                                      render_mode="RGB+ED+N", backend="cpu")
    gen = torch.Generator().manual_seed(123)
    weights = (torch.randn(render.shape, generator=gen, dtype=torch.float64),
               torch.randn(alphas.shape, generator=gen, dtype=torch.float64))
    ((render * weights[0]).sum() + (alphas * weights[1]).sum()).backward()
    assert rel_err(render.detach(), ref["render"]) < 1e-3
    for k in PARAMS:
        assert rel_err(inputs[k].grad, ref[f"grad_{k}"]) < 1e-3, k
    assert torch.isfinite(inputs["viewmats"].grad).all() and inputs["viewmats"].grad.abs().sum() > 0


def test_backgrounds_and_per_camera_features():
    scene = make_scene(seed=11, n_cams=3, color_dim=5, per_camera_colors=True)
    bg = torch.rand(3, 5, dtype=torch.float64)
    ours, ref = run_both(scene, render_mode="RGB+ED", backgrounds=bg)
    assert ours["render"].shape == (3, HEIGHT, WIDTH, 6)
    assert_match(ours, ref)


def test_tile_size_does_not_change_the_image():
    scene = make_scene(seed=2)
    a, _, _ = rasterization(**scene, width=WIDTH, height=HEIGHT, tile_size=16, backend="cpu")
    b, _, _ = rasterization(**scene, width=WIDTH, height=HEIGHT, tile_size=8, backend="cpu")
    assert torch.allclose(a, b, atol=1e-6)


def test_meta_contents():
    scene = make_scene(n_cams=2)
    render, alphas, meta = rasterization(**scene, width=WIDTH, height=HEIGHT, backend="auto")
    assert meta["backend"] == "cpu"
    assert meta["means2d"].shape == (2, 60, 2) and meta["radii"].shape == (2, 60, 2)
    assert meta["radii"].dtype == torch.int32
    assert meta["depths"].shape == (2, 60) and meta["conics"].shape == (2, 60, 3)
    assert (meta["width"], meta["height"], meta["n_cameras"], meta["tile_size"]) == (WIDTH, HEIGHT, 2, 16)
    # Projected centres agree with a pinhole projection of the means.
    cam = scene["means"] @ scene["viewmats"][0, :3, :3].T + scene["viewmats"][0, :3, 3]
    uv = cam[:, :2] / cam[:, 2:] * torch.tensor([50.0, 52.0], dtype=torch.float64) + torch.tensor(
        [WIDTH / 2, HEIGHT / 2], dtype=torch.float64)
    assert torch.allclose(meta["means2d"][0], uv)
    assert torch.allclose(meta["depths"][0], cam[:, 2])


def _finite_everything(scene, **kwargs):
    inputs = {k: v.detach().clone().requires_grad_(k in PARAMS) for k, v in scene.items()}
    render, alphas, meta = rasterization(**inputs, width=WIDTH, height=HEIGHT, backend="cpu", **kwargs)
    meta["means2d"].retain_grad()
    (render.sum() + alphas.sum()).backward()
    assert torch.isfinite(render).all() and torch.isfinite(alphas).all()
    for k in PARAMS:
        assert torch.isfinite(inputs[k].grad).all(), k
    assert torch.isfinite(meta["means2d"].grad).all()
    return render, alphas, meta


def test_degenerate_gaussians_do_not_crash_or_nan():
    scene = make_scene(n=12, n_cams=1, dtype=torch.float32)
    means, quats, scales, opac = scene["means"], scene["quats"], scene["scales"], scene["opacities"]
    view = scene["viewmats"][0]
    cam_centre = -view[:3, :3].T @ view[:3, 3]
    forward = view[2, :3]
    means[0] = cam_centre - forward  # behind the camera
    means[1] = cam_centre + 0.005 * forward + 0.001  # in front of the camera, before the near plane
    means[2] = cam_centre  # at the camera centre
    scales[3] = 0.0  # zero scales: eps2d keeps it a pixel-sized splat
    scales[4] = 1e9  # huge
    scales[5, 2] = 0.0  # flat surfel
    quats[6] = 0.0  # zero quaternion
    opac[7] = 0.0
    opac[8] = 1.0
    means[9] = torch.tensor([50.0, 0.0, 0.0])  # far off-screen
    scales[10] = 30.0  # crosses the near plane
    for mode in ("RGB", "RGB+ED+N"):
        _, _, meta = _finite_everything(scene, render_mode=mode)
        assert (meta["radii"][0, [0, 1, 2, 7, 9]] == 0).all()
        assert (meta["radii"][0, [3, 5, 6, 8]] > 0).all()


def test_empty_and_offscreen_scenes():
    scene = make_scene(n=5, n_cams=2)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], dtype=torch.float64)
    empty = {k: (v[:0] if k in PARAMS else v) for k, v in scene.items()}
    render, alphas, meta = rasterization(**empty, width=WIDTH, height=HEIGHT, backgrounds=bg,
                                         render_mode="RGB+ED+N", backend="cpu")
    assert render.shape == (2, HEIGHT, WIDTH, 7) and (alphas == 0).all()
    assert torch.allclose(render[..., :3], bg[:, None, None, :].expand(2, HEIGHT, WIDTH, 3))
    assert (render[..., 3:] == 0).all()
    off = dict(scene, means=scene["means"] + torch.tensor([0.0, 100.0, 0.0], dtype=torch.float64))
    render, alphas, meta = _finite_everything(off, backgrounds=bg)
    assert (meta["radii"] == 0).all() and (alphas == 0).all()


def test_bad_input_is_a_clear_error():
    """Misuse by code is a ValueError/TypeError; a backend the machine lacks is the user's error."""
    scene = make_scene(n=5, n_cams=1)
    with pytest.raises(ValueError, match="quats"):
        rasterization(**dict(scene, quats=scene["quats"][:, :3]), width=WIDTH, height=HEIGHT)
    with pytest.raises(TypeError, match="means must be a float tensor"):
        rasterization(**dict(scene, means=scene["means"].long()), width=WIDTH, height=HEIGHT)
    with pytest.raises(ValueError, match="render_mode"):
        rasterization(**scene, width=WIDTH, height=HEIGHT, render_mode="RGBD")
    with pytest.raises(ValueError, match="SH colors"):
        rasterization(**scene, width=WIDTH, height=HEIGHT, sh_degree=1)
    with pytest.raises(ValueError, match="backend 'metal' is not one of"):
        rasterization(**scene, width=WIDTH, height=HEIGHT, backend="metal")
    with pytest.raises(ArthrosplatError, match="gsplat"):
        rasterization(**scene, width=WIDTH, height=HEIGHT, backend="gsplat")


def test_fits_a_random_target_image():
    """A few hundred Gaussians learn a smooth random image: the loss falls ≥ 10× in seconds."""
    torch.manual_seed(0)
    w, h, n = 48, 36, 300
    gen = torch.Generator().manual_seed(1)
    coarse = torch.rand(1, 3, 4, 6, generator=gen)
    target = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear",
                                             align_corners=False)[0].permute(1, 2, 0)
    K = torch.tensor([[[45.0, 0, w / 2], [0, 45.0, h / 2], [0, 0, 1]]])
    view = torch.eye(4)[None]
    means = torch.cat([(torch.rand(n, 2, generator=gen) - 0.5) * torch.tensor([w / 45, h / 45]) * 1.1,
                       torch.ones(n, 1)], dim=1).requires_grad_(True)
    quats = torch.tensor([1.0, 0, 0, 0]).repeat(n, 1).requires_grad_(True)
    log_scales = torch.full((n, 3), math.log(0.03)).requires_grad_(True)
    logit_opac = torch.zeros(n).requires_grad_(True)
    colors = torch.full((n, 3), 0.5).requires_grad_(True)
    optim = torch.optim.Adam([
        {"params": [means], "lr": 2e-3}, {"params": [quats], "lr": 1e-2},
        {"params": [log_scales], "lr": 2e-2}, {"params": [logit_opac], "lr": 5e-2},
        {"params": [colors], "lr": 2e-2},
    ])
    losses = []
    for _ in range(60):
        render, _, _ = rasterization(means, quats, log_scales.exp(), torch.sigmoid(logit_opac),
                                     colors, view, K, w, h, backend="cpu")
        loss = ((render[0] - target) ** 2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


@pytest.mark.skipif(torch.cuda.is_available(), reason="on a CUDA machine the script really runs")
def test_parity_script_explains_missing_cuda():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "gsplat_parity.py"
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "CUDA" in out.stderr or "gsplat" in out.stderr


def test_package_export_is_the_function_whichever_import_came_first():
    import importlib

    import arthrosplat.splat as splat

    module = importlib.import_module("arthrosplat.splat.rasterizer")
    assert splat.rasterization is module.rasterization
    scene = make_scene(n=5, n_cams=1)
    render, _, _ = splat.rasterization(**scene, width=WIDTH, height=HEIGHT, backend="cpu")
    assert render.shape == (1, HEIGHT, WIDTH, 3)


@pytest.mark.parametrize("render_mode", ["RGB+ED", "RGB+ED+N"])
def test_gsplat_glue_calls_gsplats_real_signature(monkeypatch, render_mode):
    """Every call the glue makes binds to ``gsplat.rasterization`` as the installed gsplat defines it
    (the CPU wheel imports without CUDA), so a renamed or removed argument fails here."""
    import inspect
    import sys
    import types
    import typing

    gsplat = pytest.importorskip("gsplat", reason="gsplat (the gpu extra) is not installed")
    from arthrosplat.splat._gsplat_backend import rasterize_with_gsplat

    signature = inspect.signature(gsplat.rasterization)
    bound = []

    def recording_rasterization(*args, **kwargs):
        bound.append(signature.bind(*args, **kwargs))  # TypeError on an unknown or missing argument
        n_cams, n_channels = args[5].shape[0], args[4].shape[-1]
        if bound[-1].arguments.get("render_mode", "RGB").endswith("ED"):
            n_channels += 1
        height, width = args[8], args[7]
        return torch.zeros(n_cams, height, width, n_channels), torch.zeros(n_cams, height, width, 1), {}

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=recording_rasterization))
    scene = make_scene(seed=3, sh_degree=1)
    has_normals = render_mode.endswith("+N")
    settings = RasterSettings(WIDTH, HEIGHT, sh_degree=1, render_mode=render_mode)
    rasterize_with_gsplat(RasterInputs(**scene, backgrounds=None), settings, settings.channels())
    assert len(bound) == 1
    args = bound[0].arguments
    assert args["packed"] is False and args["rasterize_mode"] == "classic"
    # gsplat has no "+N" mode: the normals ride as colour channels.
    assert args["render_mode"] in typing.get_args(signature.parameters["render_mode"].annotation)
    assert args["sh_degree"] == (None if has_normals else 1)


def test_gsplat_glue_orders_channels_like_the_cpu_backend(monkeypatch):
    """The gsplat backend's normal-channel glue, run against a stand-in for gsplat that
    composites with our CPU backend (gsplat's channel order: colours, then depth)."""
    import sys
    import types

    from arthrosplat.splat._gsplat_backend import rasterize_with_gsplat

    calls = []

    def fake_gsplat_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width,
                                  height, *, sh_degree, backgrounds, render_mode, packed,
                                  rasterize_mode, **kwargs):
        calls.append((tuple(colors.shape), render_mode, packed, rasterize_mode))
        return rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                             sh_degree=sh_degree, backgrounds=backgrounds, render_mode=render_mode,
                             backend="cpu", **kwargs)

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=fake_gsplat_rasterization))
    scene = make_scene(seed=12, sh_degree=2)
    bg = torch.tensor([[0.2, 0.4, 0.6], [0.1, 0.1, 0.1]], dtype=torch.float64)
    want, want_alpha, _ = rasterization(**scene, width=WIDTH, height=HEIGHT, sh_degree=2,
                                        backgrounds=bg, render_mode="RGB+ED+N", backend="cpu")
    settings = RasterSettings(WIDTH, HEIGHT, sh_degree=2, render_mode="RGB+ED+N")
    got, got_alpha, meta = rasterize_with_gsplat(RasterInputs(**scene, backgrounds=bg), settings, settings.channels())
    assert calls == [((2, 60, 6), "RGB+ED", False, "classic")]
    assert meta["backend"] == "gsplat" and meta["render_mode"] == "RGB+ED+N"
    assert torch.allclose(got, want, atol=1e-5) and torch.allclose(got_alpha, want_alpha)
