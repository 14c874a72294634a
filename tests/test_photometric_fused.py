"""The photometric model's fused numba shading (``splat/_photometric_kernels.py``) against its
PyTorch formulation (``log_shading``) and finite differences, float64."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import functional_call

from arthrosplat.splat import photometric as photometric_module
from arthrosplat.splat.config import PhotometricConfig
from arthrosplat.splat.photometric import PhotometricModel


def _setup(per_channel: bool, colour_bias: bool, n: int = 40, cams: int = 2):
    g = torch.Generator().manual_seed(n + 2 * per_channel + colour_bias)
    config = PhotometricConfig(per_channel_gain=per_channel, colour_bias=colour_bias)
    model = PhotometricModel([3, 7, 9], 2.0, (50.0, 40.0, 45.0), (100, 80), config)
    with torch.no_grad():
        for param in model.parameters():
            param.copy_(0.3 * torch.randn(param.shape, generator=g, dtype=torch.float64))
        model.ambient_logit.fill_(-1.0)
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.8
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64)
    albedo = torch.rand(cams, n, 3, generator=g, dtype=torch.float64)
    viewmats = torch.eye(4).repeat(cams, 1, 1)
    a = 0.3
    viewmats[1, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    viewmats[1, :3, 3] = torch.tensor([0.2, -0.1, 0.3])
    Ks = torch.tensor([[80.0, 0, 50], [0, 80, 40], [0, 0, 1]]).repeat(cams, 1, 1)
    # Frames 3 (learned) and 8 (interpolated between 7 and 9).
    return model, (means, quats, scales, albedo, viewmats, Ks, 100, 80, [3, 8])


@pytest.mark.parametrize("per_channel,colour_bias", [(False, False), (True, True)])
def test_fused_shading_equals_the_torch_formulation(monkeypatch, per_channel, colour_bias):
    model, args = _setup(per_channel, colour_bias)
    means, quats, scales, albedo = (x.clone().requires_grad_() if i != 2 else x for i, x in enumerate(args[:4]))
    weights = torch.randn(2, 40, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)

    def run():
        for x in (means, quats, albedo):
            x.grad = None
        model.zero_grad()
        out = model(means, quats, scales, albedo, *args[4:])
        (out * weights).sum().backward()
        grads = [x.grad.clone() for x in (means, quats, albedo)] + [p.grad.clone() for p in model.parameters()]
        return out.detach(), grads, out.grad_fn

    fused, fused_grads, fused_fn = run()
    monkeypatch.setattr(photometric_module, "_fusable", lambda *_: False)
    reference, reference_grads, _ = run()
    assert "_FusedShading" in repr(fused_fn) or "_FusedShading" in repr(fused_fn.next_functions)
    assert torch.allclose(fused, reference, rtol=1e-12, atol=1e-12)
    for got, want in zip(fused_grads, reference_grads):
        assert float(want.abs().max()) > 0
        assert torch.allclose(got, want, rtol=1e-9, atol=1e-12)


def test_fused_shading_gradcheck():
    model, (means, quats, scales, albedo, viewmats, Ks, w, h, frames) = _setup(True, False, n=12)
    names = [name for name, _ in model.named_parameters()]
    params = [p.detach().clone().requires_grad_() for p in model.parameters()]

    def fn(m, q, a, *values):
        return functional_call(model, dict(zip(names, values)), (m, q, scales, a, viewmats, Ks, w, h, frames))

    inputs = (means.requires_grad_(), quats.requires_grad_(), albedo.requires_grad_(), *params)
    assert torch.autograd.gradcheck(fn, inputs)


def test_fused_shading_in_float32_matches_float64():
    model, args = _setup(False, False, n=500, cams=2)
    want = model(*args)
    got = model(*(x.float() if isinstance(x, torch.Tensor) and i < 4 else x for i, x in enumerate(args)))
    assert got.dtype == torch.float32
    assert float(((got.double() - want) / want.abs().clamp_min(1e-3)).abs().max().detach()) < 1e-5
