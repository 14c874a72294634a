"""The arthroscope's photometric camera: a light at the scope tip, vignetting and auto exposure.

3D Gaussian splatting assumes fixed radiance, but the only light of an arthroscope moves with the
camera and the auto exposure rescales every frame. With this model each Gaussian carries an
**albedo** (its SH colour, which keeps what stays view dependent) and the colour the scope sees,
per Gaussian per camera (``[C, N, 3]``, computed before rasterization), is

```
colour = albedo · s^(1/γ)          (display space, like the frames; albedo = SH colour ≥ 0)
s      = g_f · V(ρ) · P(cos θ) · (k + (1 − k)·|n · l|) · (d_ref / d)²
```

- ``d``: distance from the camera centre (the point light, co-located with the lens) to the
  Gaussian's centre; ``d_ref``: a reference distance (the trainer's scene scale), so ``albedo`` is
  the colour at that distance.
- ``n``: the Gaussian's normal, the axis of its smallest scale; ``l``: the unit direction to the
  light. ``k`` (learnable, ``sigmoid`` of a logit) is an ambient floor: light that reaches a
  surface after inter-reflection, and slack for imperfect normals.
- ``P(cos θ) = exp(Σ_j a_j (1 − cos θ)^j)``: the learnable angular profile of the light, ``θ`` the
  angle between the optical axis and the direction to the Gaussian (``P = 1`` on the axis).
- ``V(ρ) = exp(Σ_j v_j ρ^(2j))``: the learnable radial vignetting of the optics, evaluated at the
  Gaussian's projected centre, ``ρ`` its distance from the field-stop centre over the field-stop
  radius (``V = 1`` at the centre).
- ``g_f``: the exposure gain of frame ``f`` (one value, or one per channel), learned for the
  training frames and interpolated linearly in ``log g`` over the frame index for any other frame
  (held-out frames); a smoothness regulariser keeps ``log g`` changing slowly over time.
- ``γ``: the display gamma of the frames (fixed; 2.2 for sRGB-like video, 1 for linear frames).
- optional per-frame **affine colour** (``colour_bias``): ``colour + b_f`` with ``b_f`` ``[3]`` a
  display-space offset (black level / white balance offset of the scope's processing), learned
  and interpolated like ``log g`` and pulled towards 0 by ``bias_weight · mean(b²)``. With
  ``per_channel_gain`` the per-frame colour transform is then a diagonal 3×3 gain plus a bias.

**Gauge.** ``albedo · g^(1/γ)`` only appears as a product, so the scale is fixed by convention:
the first learned frame has ``g = 1`` exactly (its log gain is subtracted from all), and
``P(1) = V(0) = 1``. The albedo is thus the display colour of a surface facing the scope on its
axis at ``d_ref`` under the first frame's exposure: the evenly lit tissue the PLY stores.

The result of ``to_json`` is ``RUN/photometric.json`` (``docs/photometric.md``);
``arthrosplat.ar.model.render_as_seen`` renders a ``splat.ply`` as the scope saw a frame from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat.config import PhotometricConfig

FORMAT = "arthrosplat-photometric-1"


class PhotometricModel(torch.nn.Module):
    """Learnable light, vignetting and exposure of one scope (see the module docstring).

    Args:
        frames: the input frame indices whose gain is learned (the training frames), any order.
        reference_distance: ``d_ref`` (scene units), where the albedo is defined.
        field_stop: ``(cx, cy, radius)`` of the optics' field stop in pixels of an image of
            ``image_size``; vignetting is radial about ``(cx, cy)`` with ρ = 1 at ``radius``.
        image_size: ``(width, height)`` in pixels the field stop refers to; renders at another
            resolution scale it.
        config: :class:`PhotometricConfig`.
    """

    def __init__(
        self,
        frames: Sequence[int],
        reference_distance: float,
        field_stop: tuple[float, float, float],
        image_size: tuple[int, int],
        config: PhotometricConfig | None = None,
    ) -> None:
        super().__init__()
        self.config = config or PhotometricConfig()
        self.config.validate()
        frames = sorted({int(f) for f in frames})
        if not frames:
            raise ArthrosplatError("the photometric model needs at least one frame")
        if not reference_distance > 0:
            raise ArthrosplatError(f"reference distance must be > 0, got {reference_distance}")
        if not field_stop[2] > 0:
            raise ArthrosplatError(f"field-stop radius must be > 0, got {field_stop[2]}")
        self.frames = frames
        self._row_of_frame = {f: i for i, f in enumerate(frames)}
        self.reference_distance = float(reference_distance)
        self.field_stop = tuple(float(v) for v in field_stop)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        channels = 3 if self.config.per_channel_gain else 1
        self.log_gain = torch.nn.Parameter(torch.zeros(len(frames), channels, dtype=torch.float64))
        self.profile = torch.nn.Parameter(torch.zeros(self.config.profile_order, dtype=torch.float64))
        self.vignetting = torch.nn.Parameter(torch.zeros(self.config.vignetting_order, dtype=torch.float64))
        k = self.config.ambient
        self.ambient_logit = torch.nn.Parameter(torch.tensor(math.log(k / (1.0 - k)), dtype=torch.float64))
        # Only with the option, so checkpoints and state dicts of gain-only models keep their keys.
        if self.config.colour_bias:
            self.bias = torch.nn.Parameter(torch.zeros(len(frames), 3, dtype=torch.float64))

    # --- the parts of the model ------------------------------------------------------------
    def gains(self) -> torch.Tensor:
        """Gauge-fixed log gains ``[F, G]`` of the learned frames (first frame 0)."""
        return self.log_gain - self.log_gain[:1]

    def log_gain_of(self, frame: int) -> torch.Tensor:
        """``log g`` ``[G]`` of one input frame: learned, or linearly interpolated over the frame
        index between the nearest learned frames (held at the ends)."""
        return self._per_frame(self.gains(), frame)

    def bias_of(self, frame: int) -> torch.Tensor:
        """Colour offset ``b_f`` ``[3]`` of one input frame (zeros without ``colour_bias``),
        interpolated like :meth:`log_gain_of`."""
        if not self.config.colour_bias:
            return torch.zeros(3, dtype=self.log_gain.dtype, device=self.log_gain.device)
        return self._per_frame(self.bias, frame)

    def _per_frame(self, logs: torch.Tensor, frame: int) -> torch.Tensor:
        """Row of per-learned-frame values ``logs [F, X]`` for ``frame``: its own, or linear in
        the frame index between the nearest learned frames (held at the ends)."""
        row = self._row_of_frame.get(int(frame))
        if row is not None:
            return logs[row]
        position = int(np.searchsorted(self.frames, int(frame)))
        if position == 0:
            return logs[0]
        if position == len(self.frames):
            return logs[-1]
        f0, f1 = self.frames[position - 1], self.frames[position]
        t = (int(frame) - f0) / (f1 - f0)
        return (1.0 - t) * logs[position - 1] + t * logs[position]

    def light_profile_log(self, cos_axis: torch.Tensor) -> torch.Tensor:
        """``log P`` of the cosine of the angle off the optical axis (any shape)."""
        u = 1.0 - cos_axis
        out = torch.zeros_like(u)
        for j, a in enumerate(self.profile, start=1):
            out = out + a.to(u.dtype) * u**j
        return out

    def vignetting_log(self, rho2: torch.Tensor) -> torch.Tensor:
        """``log V`` of the squared normalised radius ρ² (any shape)."""
        out = torch.zeros_like(rho2)
        for j, v in enumerate(self.vignetting, start=1):
            out = out + v.to(rho2.dtype) * rho2**j
        return out

    def ambient(self) -> torch.Tensor:
        return torch.sigmoid(self.ambient_logit)

    def smoothness_loss(self) -> torch.Tensor:
        """Mean over consecutive learned frames of ``(Δ log g)² / Δframe`` (0 with one frame)."""
        if len(self.frames) < 2:
            return self.log_gain.sum() * 0.0
        steps = torch.tensor(np.diff(self.frames), dtype=self.log_gain.dtype, device=self.log_gain.device)
        return ((self.log_gain[1:] - self.log_gain[:-1]) ** 2 / steps[:, None]).mean()

    def regulariser(self) -> torch.Tensor:
        """The weighted regularisers to add to the training loss."""
        total = self.config.smoothness * self.smoothness_loss()
        if self.config.colour_bias:
            total = total + self.config.bias_weight * (self.bias**2).mean()
        return total

    # --- per Gaussian per camera ------------------------------------------------------------
    def log_shading(
        self,
        means: torch.Tensor,
        quats: torch.Tensor,
        scales: torch.Tensor,
        viewmats: torch.Tensor,
        Ks: torch.Tensor,
        width: int,
        height: int,
        frames: Sequence[int],
    ) -> torch.Tensor:
        """``log s`` ``[C, N, G]``: the light, vignetting and exposure each Gaussian receives.

        Args:
            means ``[N, 3]`` world centres; quats ``[N, 4]`` wxyz (any norm); scales ``[N, 3]``
                standard deviations (after exp; the smallest one names the normal axis).
            viewmats ``[C, 4, 4]`` world→camera; Ks ``[C, 3, 3]`` intrinsics of a
                ``width × height`` image (pixel centres at +0.5).
            frames: the input frame index of each camera (``C`` ints).
        """
        from arthrosplat.splat._projection import quats_to_rotmats

        if len(frames) != viewmats.shape[0]:
            raise ArthrosplatError(f"{len(frames)} frame indices for {viewmats.shape[0]} cameras")
        dtype = means.dtype
        viewmats = viewmats.to(dtype)
        Ks = Ks.to(dtype)
        R = viewmats[:, :3, :3]
        means_cam = torch.einsum("cij,nj->cni", R, means) + viewmats[:, None, :3, 3]  # [C, N, 3]
        distance = means_cam.norm(dim=-1).clamp_min(1e-12)  # [C, N]
        to_light = -means_cam / distance[..., None]
        # Normal: the axis of the smallest scale, in the camera frame.
        rotmats = quats_to_rotmats(quats)  # [N, 3, 3]
        axis = scales.argmin(dim=-1)
        normals = torch.gather(rotmats, 2, axis[:, None, None].expand(-1, 3, 1))[..., 0]  # [N, 3]
        normals_cam = torch.einsum("cij,nj->cni", R, normals)
        cos_in = (normals_cam * to_light).sum(-1).abs()
        k = self.ambient().to(dtype)
        log_cos = torch.log(k + (1.0 - k) * cos_in)
        cos_axis = means_cam[..., 2] / distance
        log_profile = self.light_profile_log(cos_axis)
        z = means_cam[..., 2].clamp_min(1e-9)
        u = Ks[:, None, 0, 0] * means_cam[..., 0] / z + Ks[:, None, 0, 2]
        v = Ks[:, None, 1, 1] * means_cam[..., 1] / z + Ks[:, None, 1, 2]
        sx = width / self.image_size[0]
        sy = height / self.image_size[1]
        cx, cy, radius = self.field_stop
        rho2 = ((u - cx * sx) / (radius * sx)) ** 2 + ((v - cy * sy) / (radius * sy)) ** 2
        # ρ² is clamped at 4 (twice the field-stop radius): Gaussians far off the image are culled
        # by the rasterizer anyway and must not overflow the polynomial.
        log_vignetting = self.vignetting_log(rho2.clamp_max(4.0))
        log_falloff = self.config.falloff_power * (math.log(self.reference_distance) - torch.log(distance))
        log_gain = torch.stack([self.log_gain_of(f) for f in frames]).to(dtype)  # [C, G]
        geometric = log_cos + log_profile + log_vignetting + log_falloff  # [C, N]
        return geometric[..., None] + log_gain[:, None, :]

    def forward(
        self,
        means: torch.Tensor,
        quats: torch.Tensor,
        scales: torch.Tensor,
        albedo: torch.Tensor,
        viewmats: torch.Tensor,
        Ks: torch.Tensor,
        width: int,
        height: int,
        frames: Sequence[int],
    ) -> torch.Tensor:
        """Colours as the scope sees them ``[C, N, 3]`` from per-camera albedo ``[C, N, 3]``
        (or ``[N, 3]``; display space, ≥ 0): ``albedo · s^(1/γ)``. Other arguments as
        :meth:`log_shading`."""
        if _fusable(means, albedo, viewmats, Ks):
            colours = self._fused_colours(means, quats, scales, albedo, viewmats, Ks, width, height, frames)
        else:
            log_s = self.log_shading(means, quats, scales, viewmats, Ks, width, height, frames)
            colours = albedo * torch.exp(log_s / self.config.gamma)
        if self.config.colour_bias:
            bias = torch.stack([self.bias_of(f) for f in frames]).to(colours.dtype)  # [C, 3]
            colours = colours + bias[:, None, :]
        return colours

    def _fused_colours(
        self,
        means: torch.Tensor,
        quats: torch.Tensor,
        scales: torch.Tensor,
        albedo: torch.Tensor,
        viewmats: torch.Tensor,
        Ks: torch.Tensor,
        width: int,
        height: int,
        frames: Sequence[int],
    ) -> torch.Tensor:
        """:meth:`forward`'s ``albedo · s^(1/γ)`` (no bias) by ``_photometric_kernels`` on CPU:
        one numba pass each way instead of ~60 small autograd ops (``docs/training.md``)."""
        from arthrosplat.splat import _photometric_kernels as kernels

        if len(frames) != viewmats.shape[0]:
            raise ArthrosplatError(f"{len(frames)} frame indices for {viewmats.shape[0]} cameras")
        n_cams = viewmats.shape[0]
        dtype = means.dtype
        viewmats = viewmats.detach().to(torch.float64)
        log_gain = torch.stack([self.log_gain_of(f) for f in frames])  # [C, G]
        consts = kernels.pack_consts(
            float(self.ambient().detach()),
            self.config.gamma,
            self.config.falloff_power,
            math.log(self.reference_distance),
            self.field_stop,
            (width / self.image_size[0], height / self.image_size[1]),
        )
        cameras = (
            viewmats[:, :3, :3].contiguous().numpy(),
            viewmats[:, :3, 3].contiguous().numpy(),
            Ks.detach().to(torch.float64).contiguous().numpy(),
            scales.detach().argmin(dim=-1).numpy().astype(np.int64),
            consts,
        )
        albedo = albedo.to(dtype).expand(n_cams, means.shape[0], 3)
        return _FusedShading.apply(
            means, quats, albedo, log_gain, self.profile, self.vignetting, self.ambient(), cameras
        )

    def colors_from_sh(
        self,
        means: torch.Tensor,
        quats: torch.Tensor,
        scales: torch.Tensor,
        sh: torch.Tensor,
        sh_degree: int,
        viewmats: torch.Tensor,
        Ks: torch.Tensor,
        width: int,
        height: int,
        frames: Sequence[int],
    ) -> torch.Tensor:
        """:meth:`forward` with the albedo given as SH coefficients ``sh [N, K, 3]`` evaluated at
        ``sh_degree`` for the direction camera → Gaussian (gsplat's convention: +0.5, clamp at 0)."""
        from arthrosplat.splat.rasterizer import gaussian_colors

        albedo = gaussian_colors(means, sh, viewmats.to(means.dtype), sh_degree)
        return self(means, quats, scales, albedo, viewmats, Ks, width, height, frames)

    # --- training helpers --------------------------------------------------------------------
    def optimizer(self) -> torch.optim.Adam:
        """Adam over the model's parameters with the configured learning rates."""
        per_frame = [self.log_gain] + ([self.bias] if self.config.colour_bias else [])
        return torch.optim.Adam(
            [
                {"params": per_frame, "lr": self.config.lr_gain},
                {"params": [self.profile, self.vignetting, self.ambient_logit], "lr": self.config.lr_light},
            ],
            eps=1e-15,
        )

    # --- persistence ------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """Everything needed to rebuild the model (``RUN/photometric.json``)."""
        logs = self.gains().detach().cpu().numpy()
        return {
            "format": FORMAT,
            "description": "colour = albedo * s^(1/gamma); s = gain(frame) * V(rho) * P(cos_axis) * "
            "(ambient + (1 - ambient) * |n.l|) * (reference_distance / d)^falloff_power; "
            "V = exp(sum_j vignetting[j-1] * rho^(2j)), P = exp(sum_j profile[j-1] * "
            "(1 - cos_axis)^j); gains of other frames: linear in log gain over the frame "
            "index. First learned frame has gain 1 (gauge). See docs/photometric.md.",
            "config": asdict(self.config),
            "reference_distance": self.reference_distance,
            "field_stop": {"cx": self.field_stop[0], "cy": self.field_stop[1], "radius": self.field_stop[2]},
            "image_size": {"width": self.image_size[0], "height": self.image_size[1]},
            "profile": self.profile.detach().cpu().tolist(),
            "vignetting": self.vignetting.detach().cpu().tolist(),
            "ambient": float(self.ambient().detach()),
            "frames": [
                {
                    "index": f,
                    "gain": [float(math.exp(x)) for x in row],
                    **({"bias": [float(b) for b in self.bias[i].detach().cpu()]} if self.config.colour_bias else {}),
                }
                for i, (f, row) in enumerate(zip(self.frames, logs))
            ],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> PhotometricModel:
        """Rebuild a model written by :meth:`to_json` (bad content → ``ArthrosplatError``)."""
        try:
            if data.get("format") != FORMAT:
                raise ArthrosplatError(f"photometric model has format {data.get('format')!r}, expected {FORMAT!r}")
            config = PhotometricConfig(**data["config"])
            stop = data["field_stop"]
            size = data["image_size"]
            model = cls(
                [row["index"] for row in data["frames"]],
                data["reference_distance"],
                (stop["cx"], stop["cy"], stop["radius"]),
                (size["width"], size["height"]),
                config,
            )
            gains = np.array(
                [row["gain"] for row in sorted(data["frames"], key=lambda r: r["index"])], dtype=np.float64
            )
            if gains.shape != tuple(model.log_gain.shape) or not (gains > 0).all():
                raise ArthrosplatError(
                    f"photometric gains have shape {gains.shape}, expected {tuple(model.log_gain.shape)}, all > 0"
                )
            profile = np.asarray(data["profile"], dtype=np.float64)
            vignetting = np.asarray(data["vignetting"], dtype=np.float64)
            if profile.shape != (config.profile_order,) or vignetting.shape != (config.vignetting_order,):
                raise ArthrosplatError("photometric profile/vignetting coefficients do not match their orders")
            rows = sorted(data["frames"], key=lambda r: r["index"])
            bias = np.array([row["bias"] for row in rows], dtype=np.float64) if config.colour_bias else None
            if bias is not None and (bias.shape != (len(rows), 3) or not np.isfinite(bias).all()):
                raise ArthrosplatError(f"photometric colour biases have shape {bias.shape}, expected ({len(rows)}, 3)")
            ambient = float(data["ambient"])
            if not 0.0 < ambient < 1.0:
                raise ArthrosplatError(f"photometric ambient must be in (0, 1), got {ambient}")
        except ArthrosplatError:
            raise  # a refusal of ours (a ConfigError is also a ValueError), its own message
        except (KeyError, TypeError, ValueError) as exc:
            raise ArthrosplatError(f"photometric model is malformed ({type(exc).__name__}: {exc})") from None
        with torch.no_grad():
            model.log_gain.copy_(torch.from_numpy(np.log(gains)))
            model.profile.copy_(torch.from_numpy(profile))
            model.vignetting.copy_(torch.from_numpy(vignetting))
            model.ambient_logit.fill_(math.log(ambient / (1.0 - ambient)))
            if bias is not None:
                model.bias.copy_(torch.from_numpy(bias))
        return model

    @classmethod
    def load(cls, path: str | Path) -> PhotometricModel:
        """Read ``photometric.json``."""
        from arthrosplat.io import read_json

        return cls.from_json(read_json(path, "photometric model"))

    def save(self, path: str | Path) -> None:
        """Write ``photometric.json`` atomically."""
        from arthrosplat.io import write_json

        write_json(path, self.to_json())


def _fusable(means: torch.Tensor, albedo: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor) -> bool:
    """The numba shading's domain: CPU float32/float64 tensors, no gradient to the cameras."""
    return (
        means.device.type == "cpu"
        and albedo.device.type == "cpu"
        and means.dtype in (torch.float32, torch.float64)
        and not viewmats.requires_grad
        and not Ks.requires_grad
    )


class _FusedShading(torch.autograd.Function):
    """``albedo · exp((log s + log g) / γ)`` ``[C, N, 3]`` by ``_photometric_kernels``; gradients
    to the means, quaternions, albedo, log gains ``[C, G]``, profile, vignetting and ambient ``k``.
    ``cameras``: (R ``[C, 3, 3]``, t ``[C, 3]``, Ks ``[C, 3, 3]``, normal axis ``[N]``, consts)."""

    @staticmethod
    def forward(ctx, means, quats, albedo, log_gain, profile, vignetting, k, cameras):  # noqa: PLR0913 - autograd's signature
        from arthrosplat.splat import _photometric_kernels as kernels

        R, t, Ks, axis, consts = cameras
        inputs = [x.detach().contiguous() for x in (means, quats, albedo)]
        small = [x.detach().to(torch.float64).contiguous().numpy() for x in (log_gain, profile, vignetting)]
        out = torch.empty(albedo.shape, dtype=albedo.dtype)
        kernels.shade_forward(
            inputs[0].numpy(), inputs[1].numpy(), axis, inputs[2].numpy(), R, t, Ks, *small, consts, out.numpy()
        )
        ctx.save_for_backward(*inputs)
        ctx.state = (small, cameras, [(x.dtype, x.shape) for x in (log_gain, profile, vignetting, k)])
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        from arthrosplat.splat import _photometric_kernels as kernels

        means, quats, albedo = ctx.saved_tensors
        small, (R, t, Ks, axis, consts), specs = ctx.state
        log_gain, profile, vignetting = small
        grad_means = torch.empty_like(means)
        grad_quats = torch.empty_like(quats)
        grad_albedo = torch.empty_like(albedo)
        partial = np.zeros((kernels.CHUNKS, log_gain.size + profile.size + vignetting.size + 1))
        kernels.shade_backward(
            grad_out.contiguous().numpy(),
            means.numpy(),
            quats.numpy(),
            axis,
            albedo.numpy(),
            R,
            t,
            Ks,
            log_gain,
            profile,
            vignetting,
            consts,
            grad_means.numpy(),
            grad_quats.numpy(),
            grad_albedo.numpy(),
            partial,
        )
        totals = torch.from_numpy(partial.sum(axis=0))
        pieces = torch.split(totals, [log_gain.size, profile.size, vignetting.size, 1])
        small_grads = [piece.reshape(shape).to(dtype) for piece, (dtype, shape) in zip(pieces, specs)]
        return (grad_means, grad_quats, grad_albedo, *small_grads, None)


def field_stop_from_mask(mask: np.ndarray) -> tuple[float, float, float]:
    """``(cx, cy, radius)`` (px, continuous pixel frame) of the circle with the FOV mask's
    centroid and area, from a ``[H, W]`` mask (bool or 0..1); the whole image gives its
    centre and half its diagonal."""
    mask = np.asarray(mask) > 0.5
    height, width = mask.shape
    if not mask.any() or mask.all():
        return width / 2.0, height / 2.0, 0.5 * math.hypot(width, height)
    rows, cols = np.nonzero(mask)
    return float(cols.mean() + 0.5), float(rows.mean() + 0.5), float(math.sqrt(mask.sum() / math.pi))


def model_for_scene(scene: Any, config: PhotometricConfig | None = None) -> PhotometricModel:
    """A fresh model for the trainer's ``Scene``: gains for its training keyframes, ``d_ref`` its
    scene scale, the field stop from its FOV mask (full-resolution training views)."""
    if not scene.train:
        raise ArthrosplatError("the photometric model needs training views")
    first = scene.train[0]
    model = PhotometricModel(
        [view.frame for view in scene.train],
        scene.scene_scale,
        field_stop_from_mask(first.mask.detach().cpu().numpy()),
        (first.width, first.height),
        config,
    )
    return model.to(first.image.device)
