"""Ray casting the knee mesh (embree through trimesh) and forming the arthroscope's image.

Per frame: one ray per pixel centre inside the field stop, first hit by embree; the hit is then
recomputed in float64 on the hit triangle's plane (embree works in float32), so depth, normals and
labels are exact for the mesh. Image formation, in order: scope-tip light and textures
(``shading.py``) → optional motion blur (mean of sub-exposure renders) → vignetting → auto-exposure
gain → Poisson–Gaussian sensor noise → sRGB gamma → 8 bits; black outside the field stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from arthrosplat.camera import Camera
from arthrosplat.phantom.anatomy import PART_NAMES, KneeMesh
from arthrosplat.phantom.config import Optics
from arthrosplat.phantom.shading import SPECULAR, fibre_frames, material_table, shade, specular_radiance
from arthrosplat.phantom.texture import fine_detail


def field_stop(width: int, height: int, optics: Optics) -> tuple[float, float, float]:
    """Centre ``(cx, cy)`` and radius (px, continuous pixel frame) of the circular field stop."""
    return width / 2.0, height / 2.0, optics.field_stop_fraction * min(width, height)


def scope_camera(width: int, height: int, optics: Optics, distortion: tuple[float, ...] = ()) -> Camera:
    """Intrinsics whose field stop spans ``optics.fov_deg`` across its diameter (for the pinhole
    part; barrel ``distortion`` (OpenCV ``k1 k2 p1 p2 [k3]``) widens the view beyond that)."""
    cx, cy, radius = field_stop(width, height, optics)
    f = radius / math.tan(math.radians(optics.fov_deg) / 2.0)
    return Camera(width, height, f, f, cx, cy, tuple(float(c) for c in distortion))


def camera_rays(camera: Camera) -> np.ndarray:
    """Camera-frame rays ``[H, W, 3]`` (z = 1) through every pixel centre, through the lens
    distortion when the camera has one (iterative inversion of OpenCV's model to 1e-12)."""
    import cv2

    if not camera.has_distortion:
        return camera.pixel_rays()
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]  # OpenCV: centres at integers
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    normalised = cv2.undistortPoints(pixels, camera.K_opencv, np.asarray(camera.distortion), criteria=criteria).reshape(
        -1, 2
    )
    rays = np.concatenate([normalised, np.ones((len(normalised), 1))], axis=1)
    return rays.reshape(camera.height, camera.width, 3)


def field_stop_mask(width: int, height: int, optics: Optics) -> np.ndarray:
    """``[H, W]`` bool, True where the pixel centre lies inside the field stop."""
    cx, cy, radius = field_stop(width, height, optics)
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    return (u[None, :] - cx) ** 2 + (v[:, None] - cy) ** 2 < radius**2


def vignetting(width: int, height: int, optics: Optics) -> np.ndarray:
    """``[H, W]`` float64 multiplicative vignetting (1 at the centre)."""
    cx, cy, radius = field_stop(width, height, optics)
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    rho2 = ((u[None, :] - cx) ** 2 + (v[:, None] - cy) ** 2) / radius**2
    return np.clip(1.0 - optics.vignetting_r2 * rho2 - optics.vignetting_r4 * rho2**2, 0.0, 1.0)


@dataclass
class Hits:
    """Per field-stop pixel (``[N]`` rows, in the order of ``Renderer.pixel_index``): hit face
    (−1: none), world point ``[N, 3]``, unit shading normal ``[N, 3]`` (world, facing the camera),
    part id and z-depth (mm, 0 where no hit)."""

    face: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    parts: np.ndarray
    depth: np.ndarray


class Renderer:
    """Renders one camera (intrinsics, field stop) against one knee mesh."""

    def __init__(
        self,
        knee: KneeMesh,
        camera: Camera,
        optics: Optics,
        specular_scale: float = 1.0,
        *,
        texture: str = "none",
        tissue_colours: str = "distinct",
    ) -> None:
        """``specular_scale`` multiplies every material's specular strength (a wetter film);
        ``texture`` ``"fine"`` adds the 1–3 px tissue detail of ``phantom/texture.py``;
        ``tissue_colours`` ``"similar"`` gives ligaments, synovium and fat pad one albedo
        (``phantom/tissue_colours.py``)."""
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.knee = knee
        self.camera = camera
        self.optics = optics
        self.texture = texture  # "none" or "fine" (texture.fine_detail on top of the base albedo)
        self.tissue_colours = tissue_colours  # "distinct" or "similar" (tissue_colours.similar_detail)
        self.mask = field_stop_mask(camera.width, camera.height, optics)
        self.pixel_index = np.flatnonzero(self.mask.ravel())
        self.rays_cam = camera_rays(camera).reshape(-1, 3)[self.pixel_index]  # z = 1
        mesh = trimesh.Trimesh(knee.vertices, knee.faces, process=False)
        self.intersector = RayMeshIntersector(mesh)
        tri = knee.vertices[knee.faces]
        self._v0 = np.ascontiguousarray(tri[:, 0])
        self._e1 = tri[:, 1] - tri[:, 0]
        self._e2 = tri[:, 2] - tri[:, 0]
        self._face_normal = np.cross(self._e1, self._e2)  # unnormalised, along the winding
        self._vignetting = vignetting(camera.width, camera.height, optics)
        self._materials = material_table(max(PART_NAMES))
        self._frames = fibre_frames()
        self._specular = SPECULAR * np.array([specular_scale, 1.0])

    def trace(self, T_world_cam: np.ndarray) -> Hits:
        """First hits of every field-stop pixel's ray from camera pose ``T_world_cam [4, 4]``."""
        R = T_world_cam[:3, :3]
        eye = np.ascontiguousarray(T_world_cam[:3, 3])
        dirs = self.rays_cam @ R.T  # world, camera-z component 1
        origins = np.broadcast_to(eye, dirs.shape)
        face = np.asarray(self.intersector.intersects_first(origins, dirs), dtype=np.int64)
        points, normals, parts, depth = _hit_geometry(
            face,
            dirs,
            eye,
            self._v0,
            self._e1,
            self._e2,
            self._face_normal,
            self.knee.faces,
            self.knee.vertex_normals,
            self.knee.face_labels,
        )
        return Hits(face, points, normals, parts, depth)

    def radiance(self, hits: Hits, T_world_cam: np.ndarray) -> np.ndarray:
        """Linear RGB radiance ``[H, W, 3]`` (before vignetting and exposure), 0 outside the stop."""
        o = self.optics
        R = T_world_cam[:3, :3]
        eye = T_world_cam[:3, 3]
        light = eye + R[:, 1] * o.light_offset_mm
        detail = (
            fine_detail(hits.points, hits.parts, hits.depth / self.camera.fx)
            if self.texture == "fine"
            else np.ones((len(hits.parts), 3))
        )
        if self.tissue_colours == "similar":
            from arthrosplat.phantom.tissue_colours import similar_detail

            detail = similar_detail(detail, hits.points, hits.parts, hits.depth / self.camera.fx, self.texture)
        values = shade(
            hits.points,
            hits.normals,
            hits.parts,
            light,
            eye,
            np.ascontiguousarray(R[:, 2]),
            o.light_power,
            o.spot_exponent,
            o.ambient,
            self._materials,
            self._specular,
            self._frames,
            hits.depth,
            1.0 / self.camera.fx,
            detail,
        )
        image = np.zeros((self.camera.height * self.camera.width, 3))
        image[self.pixel_index] = values
        return image.reshape(self.camera.height, self.camera.width, 3)

    def specular(self, hits: Hits, T_world_cam: np.ndarray) -> np.ndarray:
        """The specular part of ``radiance`` per field-stop pixel ``[N]`` (linear, before exposure)."""
        o = self.optics
        R = T_world_cam[:3, :3]
        eye = T_world_cam[:3, 3]
        light = eye + R[:, 1] * o.light_offset_mm
        return specular_radiance(
            hits.points,
            hits.normals,
            hits.parts,
            light,
            eye,
            np.ascontiguousarray(R[:, 2]),
            o.light_power,
            o.spot_exponent,
            self._materials,
            self._specular,
        )

    def vignette(self) -> np.ndarray:
        """Vignetting per field-stop pixel ``[N]``."""
        return self._vignetting.ravel()[self.pixel_index]

    def to_image_plane(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Scatter per-field-stop-pixel ``values [N, ...]`` into an ``[H, W, ...]`` image."""
        out = np.full((self.camera.height * self.camera.width,) + values.shape[1:], fill, dtype=values.dtype)
        out[self.pixel_index] = values
        return out.reshape((self.camera.height, self.camera.width) + values.shape[1:])

    def expose(self, radiance: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
        """Vignetting, gain, sensor noise, gamma and quantisation → RGB uint8 ``[H, W, 3]``."""
        o = self.optics
        flat = radiance.reshape(-1, 3)[self.pixel_index]
        noise = rng.standard_normal(flat.shape, dtype=np.float32)
        encoded = _expose(
            flat, self._vignetting.ravel()[self.pixel_index], gain, noise, o.shot_noise, o.read_noise, 1.0 / o.gamma
        )
        return self.to_image_plane(encoded)

    def brightness(self, radiance: np.ndarray) -> float:
        """Centre-weighted mean linear luminance after vignetting (what auto exposure meters)."""
        luminance = radiance @ np.array([0.2126, 0.7152, 0.0722])
        weights = self._vignetting * self.mask
        return float((luminance * weights).sum() / weights.sum())


@njit(cache=True, parallel=True)
def _hit_geometry(
    face: np.ndarray,
    dirs: np.ndarray,
    eye: np.ndarray,
    v0: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    face_normal: np.ndarray,
    faces: np.ndarray,
    vertex_normals: np.ndarray,
    face_labels: np.ndarray,
):
    """Exact float64 hit geometry of rays ``eye + t · dirs [N, 3]`` (camera z-component 1, so
    ``t`` is the z-depth) on their embree-reported faces ``[N]`` (−1: miss).

    Returns world points ``[N, 3]``, unit shading normals ``[N, 3]`` facing the eye (barycentric
    blend of the vertex normals; the face normal where that blend turns away, at grazing views),
    part ids ``[N]`` int32 and depths ``[N]`` (0 where missed).
    """
    n_rays = face.shape[0]
    points = np.zeros((n_rays, 3))
    normals = np.zeros((n_rays, 3))
    parts = np.zeros(n_rays, dtype=np.int32)
    depth = np.zeros(n_rays)
    for i in prange(n_rays):
        f = face[i]
        if f < 0:
            continue
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        nx, ny, nz = face_normal[f, 0], face_normal[f, 1], face_normal[f, 2]
        denom = nx * dx + ny * dy + nz * dz
        if denom == 0.0:
            continue
        t = (nx * (v0[f, 0] - eye[0]) + ny * (v0[f, 1] - eye[1]) + nz * (v0[f, 2] - eye[2])) / denom
        px = eye[0] + t * dx
        py = eye[1] + t * dy
        pz = eye[2] + t * dz
        wx, wy, wz = px - v0[f, 0], py - v0[f, 1], pz - v0[f, 2]
        d11 = e1[f, 0] * e1[f, 0] + e1[f, 1] * e1[f, 1] + e1[f, 2] * e1[f, 2]
        d12 = e1[f, 0] * e2[f, 0] + e1[f, 1] * e2[f, 1] + e1[f, 2] * e2[f, 2]
        d22 = e2[f, 0] * e2[f, 0] + e2[f, 1] * e2[f, 1] + e2[f, 2] * e2[f, 2]
        w1 = wx * e1[f, 0] + wy * e1[f, 1] + wz * e1[f, 2]
        w2 = wx * e2[f, 0] + wy * e2[f, 1] + wz * e2[f, 2]
        det = d11 * d22 - d12 * d12
        b1 = min(max((d22 * w1 - d12 * w2) / det, 0.0), 1.0)
        b2 = min(max((d11 * w2 - d12 * w1) / det, 0.0), 1.0)
        b0 = max(1.0 - b1 - b2, 0.0)
        total = b0 + b1 + b2
        b0 /= total
        b1 /= total
        b2 /= total
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        sx = b0 * vertex_normals[a, 0] + b1 * vertex_normals[b, 0] + b2 * vertex_normals[c, 0]
        sy = b0 * vertex_normals[a, 1] + b1 * vertex_normals[b, 1] + b2 * vertex_normals[c, 1]
        sz = b0 * vertex_normals[a, 2] + b1 * vertex_normals[b, 2] + b2 * vertex_normals[c, 2]
        if sx * dx + sy * dy + sz * dz >= 0.0:
            flip = -1.0 if denom > 0.0 else 1.0
            sx, sy, sz = flip * nx, flip * ny, flip * nz
        norm = math.sqrt(sx * sx + sy * sy + sz * sz)
        points[i, 0] = px
        points[i, 1] = py
        points[i, 2] = pz
        normals[i, 0] = sx / norm
        normals[i, 1] = sy / norm
        normals[i, 2] = sz / norm
        parts[i] = face_labels[f]
        depth[i] = t
    return points, normals, parts, depth


@njit(cache=True, parallel=True)
def _expose(
    radiance: np.ndarray,
    vignette: np.ndarray,
    gain: float,
    noise: np.ndarray,
    shot_noise: float,
    read_noise: float,
    inv_gamma: float,
) -> np.ndarray:
    """Per field-stop pixel ``[N, 3]``: x = clip(gain·V·L), x + σ(x)·noise, gamma, 8 bits."""
    out = np.zeros(radiance.shape, dtype=np.uint8)
    read2 = read_noise * read_noise
    for i in prange(radiance.shape[0]):
        scale = gain * vignette[i]
        for c in range(3):
            x = min(max(radiance[i, c] * scale, 0.0), 1.0)
            x = min(max(x + math.sqrt(shot_noise * x + read2) * noise[i, c], 0.0), 1.0)
            out[i, c] = np.uint8(math.floor(255.0 * x**inv_gamma + 0.5))
    return out
