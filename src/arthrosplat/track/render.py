"""One low-resolution render of the model per frame: label masks, occlusion depth and the
render-and-compare pose refinement.

A single rasterizer call at ``scale`` × RUN's working size renders, at the frame's pose, the
model's (evenly lit, view-independent) colour, one indicator channel per label and the expected
depth. A label's mask is where most of a pixel's rendered weight is the label's (as
``ArRun.render_label``: a structure in front hides it), upsampled to the working size. The depth
tells whether a landmark is hidden.

Render-and-compare (:meth:`LowResRenderer.refine`): the normalised grey render and the normalised
frame are aligned by LK at a grid of rendered pixels; each pixel's rendered depth makes it a 3D
point of the model's surface, so the matches are 2D–3D correspondences to the *dense* model,
and Levenberg–Marquardt on them (robustly: the pixels that disagree are dropped) refines the pose
that the sparse map gave.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import torch

from arthrosplat.geometry import invert_pose, transform_points
from arthrosplat.slam.tracking import LKTracker, normalise_illumination, to_gray
from arthrosplat.track.model import TrackModel


class Render(NamedTuple):
    """A render at the low resolution: ``rgb [h, w, 3]`` float32 0..1, ``coverage [L, h, w]``
    float32 (the label's share of each pixel), ``depth [h, w]`` float32 (0 where nothing is
    rendered), ``alpha [h, w]`` float32."""

    rgb: np.ndarray
    coverage: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray


class LowResRenderer:
    """Renders ``model``'s Gaussians at ``scale`` × the working size (``scale`` in (0, 1])."""

    def __init__(self, model: TrackModel, scale: float = 0.5, grid_px: int = 6) -> None:
        from arthrosplat.ar.model import GaussianModel

        self.model = model
        cam = model.camera
        self.width = max(8, int(round(cam.width * scale)))
        self.height = max(8, int(round(cam.height * scale)))
        sx, sy = self.width / cam.width, self.height / cam.height
        self.K = np.diag([sx, sy, 1.0]) @ cam.K
        self.fov = (
            cv2.resize(model.fov.astype(np.float32), (self.width, self.height), interpolation=cv2.INTER_AREA) > 0.99
        )
        g: GaussianModel = model.gaussians
        rgb = torch.as_tensor(g.rgb(), dtype=torch.float32, device=g.device)
        labels = [torch.as_tensor(label.member, device=g.device)[:, None] for label in model.labels]
        self.features = torch.cat([rgb, *labels], dim=1).contiguous()
        self.n_labels = len(model.labels)
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        self.rays = np.stack(
            [(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], axis=-1
        )
        rows, cols = np.mgrid[grid_px // 2 : self.height : grid_px, grid_px // 2 : self.width : grid_px]
        self.grid_rc = (rows.ravel(), cols.ravel())
        self.lk = LKTracker(window=15, levels=2, fb_threshold_px=0.5, max_patch_error=30.0)

    def render(self, T_world_cam: np.ndarray) -> Render:
        """The model at pose ``T_world_cam [4, 4]``."""
        from arthrosplat.ar.model import render

        with torch.no_grad():
            out, alpha = render(
                self.model.gaussians,
                T_world_cam,
                self.K,
                self.width,
                self.height,
                mode="RGB+ED",
                features=self.features,
            )
        return self.finish(out[0].cpu().numpy(), alpha[0].cpu().numpy())

    def finish(self, out_np: np.ndarray, a: np.ndarray) -> Render:
        """:class:`Render` from the rasterizer's ``[h, w, 3 + L + 1]`` output and alpha ``[h, w]``."""
        safe = np.maximum(a, 1e-6)
        rgb = np.clip(out_np[..., :3] / safe[..., None], 0, 1)
        coverage = np.where(a > 1e-3, out_np[..., 3 : 3 + self.n_labels].transpose(2, 0, 1) / safe, 0.0)
        depth = np.where(a > 0.5, out_np[..., -1], 0.0)
        return Render(rgb.astype(np.float32), np.clip(coverage, 0, 1).astype(np.float32), depth.astype(np.float32), a)

    def label_masks(
        self, rendered: Render, T_render: np.ndarray | None = None, T_frame: np.ndarray | None = None
    ) -> np.ndarray:
        """Masks ``[L, H, W]`` bool at RUN's working size (coverage ≥ ½, inside the field of view).

        ``T_render``, ``T_frame`` (``T_world_cam [4, 4]``): the render was made at ``T_render`` for
        a frame at ``T_frame``; its coverage is first warped to the frame (:meth:`warp`).
        """
        coverage = rendered.coverage
        if T_render is not None and T_frame is not None and not np.allclose(T_render, T_frame):
            coverage = self.warp(rendered, T_render, T_frame)
        cam = self.model.camera
        out = np.zeros((self.n_labels, cam.height, cam.width), dtype=bool)
        for j in range(self.n_labels):
            up = cv2.resize(coverage[j], (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)
            out[j] = (up >= 0.5) & self.model.fov
        return out

    def warp(self, rendered: Render, T_render: np.ndarray, T_frame: np.ndarray) -> np.ndarray:
        """The render's label coverage ``[L, h, w]`` seen from ``T_frame`` instead of ``T_render``.

        Backward warp by the rendered depth: each pixel of the new view takes the depth the render
        has at the same pixel, refined once to the render's depth where that guess lands, is lifted
        to 3D with the new pose and projected into the render, where the coverage is sampled
        (bilinear). The render is at most a few frames old, so the guess is close.
        """
        depth = rendered.depth.astype(np.float64)
        fallback = float(np.median(depth[depth > 0])) if np.any(depth > 0) else 1.0
        rays = self.rays
        M = invert_pose(T_render) @ T_frame  # frame camera -> render camera
        a = rays @ M[2, :3]  # the render camera's z of a frame-camera point at depth d: a·d + b
        b = M[2, 3]
        d = np.where(depth > 0, depth, fallback)

        def landing(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            X = (rays * d[..., None]) @ M[:3, :3].T + M[:3, 3]
            z = np.maximum(X[..., 2], 1e-9)
            mx = (self.K[0, 0] * X[..., 0] / z + self.K[0, 2] - 0.5).astype(np.float32)
            my = (self.K[1, 1] * X[..., 1] / z + self.K[1, 2] - 0.5).astype(np.float32)
            return mx, my

        # One refinement: the depth the render has where the first guess lands.
        mx, my = landing(d)
        seen = cv2.remap(rendered.depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        update = (seen > 0) & (np.abs(a) > 1e-6)
        d = np.where(update, (seen - b) / np.where(update, a, 1.0), d)
        mx, my = landing(np.where(d > 0, d, fallback))
        out = np.empty_like(rendered.coverage)
        for j in range(self.n_labels):
            out[j] = cv2.remap(
                rendered.coverage[j], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
            )
        return out

    def landmarks(
        self, rendered: Render, T_world_cam: np.ndarray, T_render: np.ndarray | None = None, tolerance: float = 0.03
    ) -> tuple[np.ndarray, np.ndarray]:
        """RUN's landmarks in view ``T_world_cam``: working pixels ``[L, 2]`` and ``visible [L]`` (in the
        image, in front, and not behind the surface of the render — made at ``T_render``, default the
        same pose — by more than ``tolerance`` relative or 2σ of its pick)."""
        marks = self.model.landmarks
        if not marks:
            return np.zeros((0, 2)), np.zeros(0, bool)
        points = np.array([m["point"] for m in marks], dtype=np.float64).reshape(-1, 3)
        sigmas = np.nan_to_num(np.array([float(m.get("sigma") or 0.0) for m in marks]))
        cam = self.model.camera
        uv, z = _project(cam.K, invert_pose(T_world_cam), points)
        visible = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        uv_r, z_r = _project(self.K, invert_pose(T_world_cam if T_render is None else T_render), points)
        for j in np.nonzero(visible)[0]:
            c, r = int(np.floor(uv_r[j, 0])), int(np.floor(uv_r[j, 1]))
            if not (0 <= c < self.width and 0 <= r < self.height and z_r[j] > 0):
                continue
            surface = float(rendered.depth[r, c])
            if 0 < surface < z_r[j] - max(tolerance * z_r[j], 2.0 * sigmas[j]):
                visible[j] = False
        return uv, visible

    def refine(
        self,
        rendered: Render,
        gray_working: np.ndarray,
        T_world_cam: np.ndarray,
        T_render: np.ndarray | None = None,
        min_points: int = 30,
    ) -> tuple[np.ndarray, int]:
        """Render-and-compare: the frame's pose ``T_world_cam`` refined against the dense model, and
        the number of agreeing pixels (the pose comes back unchanged when fewer than ``min_points``).

        ``gray_working [H, W]`` uint8: the frame's normalised grey image at the working size;
        ``T_render``: the pose the render was made at (default ``T_world_cam``). Each grid pixel of
        the render is a surface point (its depth); LK finds it in the frame, starting where the
        frame's pose projects it.
        """
        T_render = T_world_cam if T_render is None else T_render
        frame = cv2.resize(gray_working, (self.width, self.height), interpolation=cv2.INTER_AREA)
        render_gray = normalise_illumination(to_gray((rendered.rgb * 255).astype(np.uint8)), self.fov)
        rows, cols = self.grid_rc
        ok = self.fov[rows, cols] & (rendered.depth[rows, cols] > 0) & (rendered.alpha[rows, cols] > 0.95)
        rows, cols = rows[ok], cols[ok]
        if len(rows) < min_points:
            return T_world_cam, 0
        uv_r = np.column_stack([cols, rows]).astype(np.float64) + 0.5
        d = rendered.depth[rows, cols].astype(np.float64)
        rays = np.column_stack(
            [(uv_r[:, 0] - self.K[0, 2]) / self.K[0, 0], (uv_r[:, 1] - self.K[1, 2]) / self.K[1, 1], np.ones(len(d))]
        )
        world = transform_points(T_render, rays * d[:, None])
        T_cw = invert_pose(T_world_cam)
        guess, z = _project(self.K, T_cw, world)
        usable = (z > 0) & np.isfinite(guess).all(axis=1)
        if usable.sum() < min_points:
            return T_world_cam, 0
        found, good = self.lk.track(render_gray, frame, uv_r[usable], guess[usable])
        if good.sum() < min_points:
            return T_world_cam, int(good.sum())
        return _robust_pose(self.K, world[usable][good], found[good], T_cw, min_points)


def _project(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[N, 2]`` (nan behind the camera) and z ``[N]`` of world ``points [N, 3]``."""
    X = transform_points(T_cam_world, points)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def _robust_pose(
    K: np.ndarray, world: np.ndarray, uv: np.ndarray, T_cw: np.ndarray, min_points: int, threshold_px: float = 1.0
) -> tuple[np.ndarray, int]:
    """LM on the 2D–3D matches from ``T_cw``, twice, dropping matches off by more than ``threshold_px``
    (render pixels) in between: ``(T_world_cam, inliers)``."""
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    tvec = T_cw[:3, 3].reshape(3, 1).copy()
    obj = np.ascontiguousarray(world, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    keep = np.linalg.norm(_project(K, T_cw, world)[0] - uv, axis=1) < 3 * threshold_px
    for _ in range(2):
        if keep.sum() < min_points:
            return invert_pose(T_cw), int(keep.sum())
        rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        keep = np.linalg.norm(_project(K, T, world)[0] - uv, axis=1) < threshold_px
    return invert_pose(T), int(keep.sum())
