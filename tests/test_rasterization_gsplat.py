"""backend="gsplat" against the CPU backend (only where CUDA and gsplat are present)."""

from __future__ import annotations

import pytest
import torch

gsplat = pytest.importorskip("gsplat")
if not torch.cuda.is_available():
    pytest.skip("the gsplat backend needs CUDA", allow_module_level=True)

from arthrosplat.splat import rasterization  # noqa: E402

from helpers.raster_scenes import HEIGHT, PARAMS, WIDTH, make_scene, rel_err  # noqa: E402


@pytest.mark.parametrize("render_mode", ["RGB", "RGB+ED", "RGB+ED+N"])
def test_gsplat_backend_matches_cpu(render_mode):
    scene = {k: v.float() for k, v in make_scene(seed=4, sh_degree=3).items()}
    outs = []
    for backend, device in (("cpu", "cpu"), ("gsplat", "cuda")):
        params = {k: v.to(device).clone().requires_grad_(k in PARAMS) for k, v in scene.items()}
        render, alphas, meta = rasterization(**params, width=WIDTH, height=HEIGHT, sh_degree=3,
                                             render_mode=render_mode, backend=backend)
        assert meta["backend"] == backend
        meta["means2d"].retain_grad()
        (render.sum() + alphas.sum()).backward()
        outs.append({"render": render.detach().cpu(), "alphas": alphas.detach().cpu(),
                     "means2d": meta["means2d"].grad.cpu(),
                     **{k: params[k].grad.cpu() for k in PARAMS}})
    for key in outs[0]:
        assert rel_err(outs[1][key], outs[0][key]) < 2e-2, key
