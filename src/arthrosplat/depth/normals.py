"""Surface normals from a z-depth map: D2NT (Feng et al. 2023) and plain finite differences.

D2NT writes the normal of the surface ``P(u, v) = Z(u, v) · K⁻¹ (u, v, 1)`` in closed form from the
depth gradients ``Gu = ∂Z/∂u``, ``Gv = ∂Z/∂v``:

    n ∝ (fx · Gu,  fy · Gv,  −(Z + (u − cx) · Gu + (v − cy) · Gv))

which always faces the camera (``n · P < 0``). Its *discontinuity-aware gradient* replaces central
differences by a soft-min blend of the forward and backward one-sided differences (taken on inverse
depth, which is linear in ``u, v`` on a plane, so planes come out exact), so that a pixel
next to a depth edge takes its gradient from the side it belongs to; the optional refinement then
replaces each normal by that of the 3×3 neighbour with the smallest depth Laplacian (the flattest
one). Everything is vectorised NumPy; pixels with depth 0 (invalid) get a zero normal and count as
discontinuities for their neighbours.
"""

from __future__ import annotations

import numpy as np

from arthrosplat.camera import Camera


def _one_sided(
    depth: np.ndarray, valid: np.ndarray, axis: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward and backward differences along ``axis`` and whether each exists (both ends valid)."""
    forward = np.zeros_like(depth)
    backward = np.zeros_like(depth)
    has_forward = np.zeros_like(valid)
    has_backward = np.zeros_like(valid)
    lead = [slice(None)] * 2
    trail = [slice(None)] * 2
    lead[axis] = slice(1, None)
    trail[axis] = slice(None, -1)
    lead_t, trail_t = tuple(lead), tuple(trail)
    diff = depth[lead_t] - depth[trail_t]
    pair_valid = valid[lead_t] & valid[trail_t]
    forward[trail_t] = diff
    has_forward[trail_t] = pair_valid
    backward[lead_t] = diff
    has_backward[lead_t] = pair_valid
    return forward, backward, has_forward, has_backward


def discontinuity_aware_gradients(depth: np.ndarray, *, sharpness: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """D2NT's discontinuity-aware depth gradients ``(Gu, Gv)``, each ``[H, W]`` float64 (depth/pixel).

    Differences are taken on inverse depth, which is exactly linear in the pixel coordinates on any
    plane (so a one-sided difference there is exact), and converted back with ``G = −Z² · ∂(1/Z)``.
    Each one-sided difference ``g`` gets weight ``exp(−sharpness · |g| · Z)`` (a soft-min of the two
    relative magnitudes, the same in any depth unit); a missing side (image border or invalid
    neighbour) gets weight 0.
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0
    safe_z = np.where(valid, depth, 1.0)
    inverse = np.where(valid, 1.0 / safe_z, 0.0)
    gradients = []
    for axis in (1, 0):
        forward, backward, has_f, has_b = _one_sided(inverse, valid, axis)
        # subtract the larger exponent before exp so that the weights never underflow to 0/0
        ef = np.where(has_f, -sharpness * np.abs(forward) * safe_z, -np.inf)
        eb = np.where(has_b, -sharpness * np.abs(backward) * safe_z, -np.inf)
        top = np.maximum(ef, eb)
        top = np.where(np.isfinite(top), top, 0.0)
        wf, wb = np.exp(ef - top), np.exp(eb - top)
        total = wf + wb
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(total > 0, (wf * forward + wb * backward) / total, 0.0)
        gradients.append(-(safe_z**2) * g)
    return gradients[0], gradients[1]


def central_gradients(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain central finite differences ``(Gu, Gv)`` (``np.gradient``), ``[H, W]`` float64 each."""
    gv, gu = np.gradient(np.asarray(depth, dtype=np.float64))
    # numpy's stub types the 2-D result's items as scalars; they are the [H, W] arrays (asarray: no copy).
    return np.asarray(gu), np.asarray(gv)


def normals_from_gradients(depth: np.ndarray, gu: np.ndarray, gv: np.ndarray, camera: Camera) -> np.ndarray:
    """The D2NT closed form: camera-frame unit normals ``[H, W, 3]`` float32 facing the camera.

    ``depth [H, W]`` z-depth (0 = invalid → zero normal); ``gu, gv [H, W]`` its pixel gradients;
    ``camera`` at the depth map's resolution (pixel centres at +0.5).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    u = np.arange(W, dtype=np.float64) + 0.5 - camera.cx
    v = np.arange(H, dtype=np.float64)[:, None] + 0.5 - camera.cy
    n = np.stack([camera.fx * gu, camera.fy * gv, -(depth + u[None, :] * gu + v * gv)], axis=-1)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    valid = (depth > 0)[..., None] & (norm > 0)
    return np.where(valid, n / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)


def _refine_by_laplacian(normals: np.ndarray, depth: np.ndarray, same_surface: float = 0.02) -> np.ndarray:
    """Replace each normal by that of its 3×3 neighbour (itself included) with the smallest |Laplacian|.

    Only neighbours on the same surface compete (relative depth difference below ``same_surface``):
    next to an occlusion edge the flattest neighbour is often across the edge, on the other surface.
    """
    import cv2

    valid = depth > 0
    laplacian = np.abs(cv2.Laplacian(depth.astype(np.float64), cv2.CV_64F, ksize=1))
    safe = np.where(valid, depth, 1.0)
    # relative curvature, so the choice does not depend on the depth unit; invalid pixels never win
    score = np.where(valid, laplacian / safe, np.inf)
    H, W = depth.shape
    padded_score = np.pad(score, 1, constant_values=np.inf)
    padded_depth = np.pad(depth, 1)
    padded_normals = np.pad(normals, ((1, 1), (1, 1), (0, 0)))
    best_score = np.full((H, W), np.inf)
    best = normals.copy()
    for dy in (0, -1, 1):
        for dx in (0, -1, 1):
            window = (slice(1 + dy, 1 + dy + H), slice(1 + dx, 1 + dx + W))
            near = np.abs(padded_depth[window] - depth) <= same_surface * safe
            s = np.where(near, padded_score[window], np.inf)
            better = s < best_score
            best_score = np.where(better, s, best_score)
            best = np.where(better[..., None], padded_normals[window], best)
    return np.where(valid[..., None], best, 0.0).astype(np.float32)


def d2nt_normals(depth: np.ndarray, camera: Camera, *, sharpness: float = 20.0, refine: bool = False) -> np.ndarray:
    """D2NT normals with discontinuity-aware gradients, optionally refined.

    Args:
        depth: ``[H, W]`` z-depth (any unit; 0 = invalid).
        camera: intrinsics at the depth map's resolution.
        sharpness: soft-min sharpness on relative one-sided gradients (larger → closer to a hard min).
        refine: apply the smallest-Laplacian neighbour refinement.

    Returns:
        ``[H, W, 3]`` float32 unit normals in the camera frame (OpenCV axes), facing the camera;
        zero where the depth is invalid.
    """
    gu, gv = discontinuity_aware_gradients(depth, sharpness=sharpness)
    normals = normals_from_gradients(depth, gu, gv, camera)
    if refine:
        normals = _refine_by_laplacian(normals, np.asarray(depth, dtype=np.float64))
    return normals


def finite_difference_normals(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Baseline: normals from back-projected points and central differences (cross product).

    ``[H, W]`` depth → ``[H, W, 3]`` float32 camera-frame unit normals facing the camera, zero where
    the depth or a neighbour is invalid.
    """
    from arthrosplat.geometry import unproject_depth

    depth = np.asarray(depth, dtype=np.float64)
    points = unproject_depth(camera.K, depth)
    dpu = np.gradient(points, axis=1)
    dpv = np.gradient(points, axis=0)
    n = np.cross(dpv, dpu)  # ∂P/∂v × ∂P/∂u points towards the camera for a z-forward camera
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    valid = depth > 0
    neighbours_valid = valid.copy()
    neighbours_valid[:, 1:] &= valid[:, :-1]
    neighbours_valid[:, :-1] &= valid[:, 1:]
    neighbours_valid[1:, :] &= valid[:-1, :]
    neighbours_valid[:-1, :] &= valid[1:, :]
    ok = neighbours_valid[..., None] & (norm > 0)
    return np.where(ok, n / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)


def smooth_inverse_depth(depth: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (``sigma`` pixels) of inverse depth over valid pixels only; 0 stays invalid.

    ``depth [H, W]`` float (0 = invalid) → float32 ``[H, W]``. Inverse depth is linear on planes, so
    smoothing it keeps planes planar; weighting by validity keeps holes from pulling the values.
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float32)
    if sigma <= 0:
        return depth
    valid = (depth > 0).astype(np.float32)
    inverse = np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), 0.0).astype(np.float32)
    numerator = cv2.GaussianBlur(inverse, (0, 0), sigma)
    denominator = cv2.GaussianBlur(valid, (0, 0), sigma)
    smoothed = np.where((depth > 0) & (denominator > 1e-3), numerator / np.maximum(denominator, 1e-6), 0.0)
    return np.where(smoothed > 0, 1.0 / np.where(smoothed > 0, smoothed, 1.0), 0.0).astype(np.float32)


def angular_error_degrees(estimate: np.ndarray, reference: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Angles between unit normals ``[H, W, 3]`` in degrees, over pixels where both are non-zero (∩ valid)."""
    ok = (np.linalg.norm(estimate, axis=-1) > 0) & (np.linalg.norm(reference, axis=-1) > 0)
    if valid is not None:
        ok &= valid
    cos = np.clip(np.sum(estimate[ok].astype(np.float64) * reference[ok], axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))
