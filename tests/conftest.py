"""Test-session set-up and the helpers that several test files share.

Helpers are plain functions and constants (imported with ``from conftest import ...``); each
section names the test files that use it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import arthrosplat  # noqa: F401  - sets OMP_WAIT_POLICY before torch or numba start their OpenMP runtime
from arthrosplat.ar.model import GaussianModel, render
from arthrosplat.camera import Camera
from arthrosplat.evaluate.align import Similarity
from arthrosplat.geometry import look_at, read_tum, transform_points, unproject_depth, write_tum
from arthrosplat.ingest import FieldStop
from arthrosplat.io import load_npy, read_image, write_image, write_json
from arthrosplat.run import RunPaths

# ---------------------------------------------------------------------------------------------
# Random Gaussian scenes for the rasterizer (test_rasterization.py, test_rasterization_gsplat.py)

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


# ---------------------------------------------------------------------------------------------
# Textured planes for the stereo depth estimator (test_depth_stereo.py, test_depth_stage.py)

STEREO_CAMERA = Camera(192, 160, 150.0, 150.0, 96.0, 80.0)


def make_texture(seed: int = 0, size: int = 512) -> np.ndarray:
    """A multi-scale random texture, float32 0..1 ``[size, size]``."""
    rng = np.random.default_rng(seed)
    texture = np.zeros((size, size), np.float32)
    for cell in (4, 16, 64):
        noise = rng.random((size // cell + 2, size // cell + 2)).astype(np.float32)
        texture += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)[:size, :size] / 3
    return texture


def render_plane(camera, T_world_cam, point, normal, texture, extent=80.0):
    """Ray-cast a textured plane; light at the camera with inverse-square fall-off.

    Returns RGB uint8 ``[H, W, 3]`` and z-depth ``[H, W]`` float32.
    """
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    R, centre = T_world_cam[:3, :3], T_world_cam[:3, 3]
    directions = camera.pixel_rays() @ R.T
    t = ((point - centre) @ normal) / (directions @ normal)
    X = centre + directions * t[..., None]
    a = np.cross(normal, [0.0, 1.0, 0.1])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    size = texture.shape[0]
    map_x = (((X - point) @ a / extent + 0.5) * size - 0.5).astype(np.float32)
    map_y = (((X - point) @ b / extent + 0.5) * size - 0.5).astype(np.float32)
    albedo = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    shading = (30.0 / np.linalg.norm(X - centre, axis=-1)) ** 2
    image = np.clip(albedo * shading * 255, 0, 255).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=-1), (t * 1.0).astype(np.float32)


def plane_sequence(normal, count=5, point=(0.0, 0.0, 30.0), step=1.2):
    """Camera positions along x (small pivot), the rendered views and their GT depth."""
    texture = make_texture()
    poses = np.array(
        [
            look_at([step * (i - count // 2), 0.3 * step * (i - count // 2), 0.0], [0.0, 0.0, 30.0], [0.0, -1.0, 0.0])
            for i in range(count)
        ]
    )
    renders = [render_plane(STEREO_CAMERA, T, np.asarray(point), np.asarray(normal), texture) for T in poses]
    images = np.stack([r[0] for r in renders])
    depths = np.stack([r[1] for r in renders])
    return poses, images, depths


# ---------------------------------------------------------------------------------------------
# Analytic Gaussian scenes and run folders for the AR tools (test_ar.py, test_viewer.py,
# test_edges_viewer.py, test_photometric.py)


def plane_gaussians(
    z: float, extent: float, spacing: float, rgb, opacity: float = 0.95, centre=(0.0, 0.0)
) -> dict[str, np.ndarray]:
    """Flat Gaussians (surfels) on a regular grid of the plane ``z`` facing the z axis."""
    xs = np.arange(-extent, extent + 1e-9, spacing)
    gx, gy = np.meshgrid(xs + centre[0], xs + centre[1])
    n = gx.size
    return {
        "means": np.stack([gx.ravel(), gy.ravel(), np.full(n, z)], axis=1),
        "quats": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "scales": np.tile([0.7 * spacing, 0.7 * spacing, 0.02 * spacing], (n, 1)),
        "opacities": np.full(n, opacity),
        "rgb": np.tile(np.asarray(rgb, dtype=np.float64), (n, 1)),
    }


def combine(*parts: dict[str, np.ndarray]) -> GaussianModel:
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return GaussianModel.from_arrays(
        merged["means"], merged["quats"], merged["scales"], merged["opacities"], merged["rgb"]
    )


AR_CAMERA = Camera(96, 80, 80.0, 80.0, 48.0, 40.0)
NATIVE = Camera(192, 160, 160.0, 160.0, 96.0, 80.0)


def scene_poses(count: int = 5) -> np.ndarray:
    """Camera→world poses looking at the scene from slightly different places."""
    poses = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        eye = np.array([0.6 * np.cos(angle), 0.4 * np.sin(angle), 0.0])
        poses.append(look_at(eye, np.array([0.0, 0.0, 6.0]), np.array([0.0, -1.0, 0.0])))
    return np.stack(poses)


def ligament_scene() -> tuple[GaussianModel, np.ndarray]:
    """A grey floor (z = 6) with a red patch in front of it (z = 4.5): the structure to annotate.

    Returns the model and the membership ``[N]`` bool of the patch's Gaussians.
    """
    floor = plane_gaussians(6.0, 3.0, 0.1, (0.6, 0.6, 0.6))
    patch = plane_gaussians(4.5, 0.7, 0.05, (0.9, 0.1, 0.1), centre=(0.2, -0.1))
    member = np.concatenate([np.zeros(len(floor["means"]), bool), np.ones(len(patch["means"]), bool)])
    return combine(floor, patch), member


def save_model_ply(model: GaussianModel, path: Path) -> None:
    from arthrosplat.splat.gaussians import rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply

    opac = model.opacities.numpy().astype(np.float64)
    write_gaussian_ply(
        path,
        model.means.numpy(),
        model.quats.numpy(),
        np.log(model.scales.numpy()),
        np.log(opac / (1 - opac)),
        rgb_to_sh0(model.rgb())[:, None, :],
        np.zeros((len(model), 0, 3)),
    )


def make_run(
    root: Path,
    model: GaussianModel,
    poses: np.ndarray,
    indices=None,
    fps: float = 10.0,
    camera: Camera = AR_CAMERA,
    native: Camera = NATIVE,
) -> RunPaths:
    """A run folder as ingest, SLAM and splat leave it, for a known model and poses."""
    paths = RunPaths(root)
    indices = np.arange(0, 2 * len(poses), 2) if indices is None else np.asarray(indices)
    camera.save(paths.camera)
    write_json(
        paths.frames_index,
        {
            "indices": indices.tolist(),
            "timestamps": (indices / fps).tolist(),
            "fps": fps,
            "count": len(indices),
            "native_camera": native.to_dict(),
            "working": {
                "width": camera.width,
                "height": camera.height,
                "scale_x": camera.width / native.width,
                "scale_y": camera.height / native.height,
                "undistorted": False,
            },
        },
    )
    write_image(paths.mask, np.full((camera.height, camera.width), 255, np.uint8))
    write_tum(paths.trajectory, indices / fps, poses)
    save_model_ply(model, paths.splat_ply)
    out, _ = render(model, poses, camera.K, camera.width, camera.height, mode="RGB")
    for index, image in zip(indices, out.numpy()):
        write_image(paths.frame_png(int(index)), np.round(np.clip(image, 0, 1) * 255).astype(np.uint8))
    return paths


@pytest.fixture(scope="session")
def tiny_phantom_32(tmp_path_factory):
    """A 32-frame 192x160 phantom: about the smallest on which SLAM initialises with margin (at 160x128
    the frames hold only ~70 trackable corners against the 60 a two-view initialisation needs)."""
    from arthrosplat.phantom import PhantomConfig, generate

    out = tmp_path_factory.mktemp("phantom32")
    generate(out, PhantomConfig(frames=32, width=192, height=160))
    return out


# ---------------------------------------------------------------------------------------------
# Synthetic scope frames and ingest inputs (test_ingest.py, test_edges_exit.py, test_edges_camera.py)

SCOPE_WIDTH, SCOPE_HEIGHT = 160, 120
DISC = FieldStop(cx=81.3, cy=58.7, radius=54.2)


def scope_frames(n: int, width: int = SCOPE_WIDTH, height: int = SCOPE_HEIGHT, disc: FieldStop = DISC, *,
                 dark_fraction: float = 0.0, seed: int = 0) -> np.ndarray:
    """``[n, H, W, 3]`` uint8: moving red tissue texture inside ``disc``, vignetting, noise, black outside.

    A ``dark_fraction`` of the frames is black or nearly so (scope against tissue, light off).
    """
    rng = np.random.default_rng(seed)
    u = np.arange(width) + 0.5 - disc.cx
    v = np.arange(height) + 0.5 - disc.cy
    r = np.hypot(u[None, :], v[:, None])
    inside = r < disc.radius
    vignette = 1.0 - 0.55 * (r / disc.radius) ** 2
    frames = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        coarse = rng.uniform(0.25, 1.0, size=(height // 10 + 2, width // 10 + 2)).astype(np.float32)
        texture = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        gain = rng.uniform(0.6, 1.0)
        if rng.uniform() < dark_fraction:
            gain = float(rng.choice([0.0, 0.02, 0.06]))
        shade = (texture * vignette * inside * gain)[..., None] * np.array([235.0, 125.0, 95.0])
        frames[i] = np.clip(shade + rng.normal(0.0, 2.5, shade.shape), 0, 255).astype(np.uint8)
    return frames


def write_folder(folder: Path, frames: np.ndarray, suffix: str = ".png") -> Path:
    """Write ``frames [n, H, W, 3]`` uint8 as ``frame_<i><suffix>`` images in ``folder``; returns ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        write_image(folder / f"frame_{i}{suffix}", frame)  # unpadded: natural sort must order them
    return folder


def write_camera(path: Path, camera: Camera) -> Path:
    """Save ``camera`` as ``camera.json`` at ``path``; returns ``path``."""
    camera.save(path)
    return path


def default_camera(distortion: tuple[float, ...] = ()) -> Camera:
    """Intrinsics of the ``SCOPE_WIDTH`` × ``SCOPE_HEIGHT`` scope frames (px), optional OpenCV distortion."""
    return Camera(SCOPE_WIDTH, SCOPE_HEIGHT, 140.0, 141.0, 80.5, 60.25, distortion)


# ---------------------------------------------------------------------------------------------
# A run with a known answer for the evaluation (test_evaluate_command.py, test_edges_evaluate.py)

#: run frame → GT millimetres
TRUTH = Similarity(
    2.5, Rotation.from_euler("xyz", [30, -20, 110], degrees=True).as_matrix(), np.array([4.0, -7.0, 11.0])
)


def make_phantom(out, frames=16, width=96, height=80, fps=25.0):
    from arthrosplat.phantom import PhantomConfig, generate

    generate(out, PhantomConfig(frames=frames, width=width, height=height, fps=fps, voxel_mm=1.0, seed=1))
    return out


def synthetic_run(phantom, root, model_frames=(0, 5, 10, 15), gaussians=6000, seed=0) -> RunPaths:
    """A run whose trajectory and model are the GT's, seen through ``TRUTH.inverse()``."""
    from arthrosplat.camera import Camera
    from arthrosplat.ingest import IngestConfig
    from arthrosplat.ingest import main as ingest_main
    from arthrosplat.splat.gaussians import quats_from_normals, rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply, write_point_ply

    paths = RunPaths(root)
    fps = json.loads((phantom / "phantom.json").read_text())["config"]["fps"]
    ingest_main(IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), long_side=0,
                             fps=fps), paths)
    to_run = TRUTH.inverse()
    stamps, T_gt = read_tum(phantom / "gt" / "trajectory.tum")
    write_tum(paths.trajectory, stamps, to_run.apply_poses(T_gt))
    camera = Camera.load(phantom / "camera.json")
    points, normals, colors = [], [], []
    for frame in model_frames:
        depth = load_npy(phantom / "gt" / "depth" / f"{frame:06d}.npy")
        normal = load_npy(phantom / "gt" / "normals" / f"{frame:06d}.npy")
        image = read_image(phantom / "frames" / f"{frame:06d}.png")
        valid = depth > 0
        T = T_gt[frame]
        points.append(transform_points(T, unproject_depth(camera.K, depth)[valid]))
        normals.append(normal[valid] @ T[:3, :3].T)
        colors.append(image[valid])
    rng = np.random.default_rng(seed)
    pick = rng.choice(sum(len(p) for p in points), gaussians, replace=False)
    points, normals, colors = (np.concatenate(a)[pick] for a in (points, normals, colors))
    means = to_run.apply(points)
    normals_run = normals @ to_run.rotation.T
    sigma = 0.35 / TRUTH.scale                                    # 0.35 mm in run units
    scales = np.log(np.tile([sigma, sigma, sigma * 0.05], (gaussians, 1)))
    write_gaussian_ply(paths.splat_ply, means.astype(np.float32), quats_from_normals(normals_run).astype(np.float32),
                       scales.astype(np.float32), np.full(gaussians, 4.0, np.float32),
                       rgb_to_sh0(colors / 255.0)[:, None, :].astype(np.float32),
                       np.zeros((gaussians, 0, 3), np.float32))
    write_point_ply(paths.points_ply, means, colors, normals_run)
    held = [3, 11]
    write_json(paths.splat_dir / "train.json", {"metrics": {
        "train": {"frames": [{"frame": f} for f in model_frames]},
        "heldout_keyframes": {"frames": [{"frame": f} for f in held]},
        "heldout_frames": {"frames": []}}})
    return paths


# ---------------------------------------------------------------------------------------------
# A tiny random Depth Anything checkpoint (test_depth_anything.py, test_depth_stage.py)


def save_tiny_depth_anything(folder) -> None:
    """A randomly initialised Depth Anything (tiny DINOv2 backbone) + image processor, save_pretrained."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessorPil

    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2,
                            image_size=56, patch_size=14, reshape_hidden_states=False,
                            out_features=["stage1", "stage2", "stage3", "stage4"])
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                                 neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, head_hidden_size=8)
    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    DPTImageProcessorPil(size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14,
                         image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)


def record_stages(paths: RunPaths) -> None:
    """Stage records for a :func:`make_run` folder, as the pipeline writes them: ingest (frames,
    camera, mask), slam (trajectory), depth (no outputs) and splat (``splat.ply``), each with its
    lineage and output checksums, so the readers' verification has something to check."""
    import time

    from arthrosplat.run import write_stage_record

    outputs = {
        "ingest": [paths.frames_dir, paths.frames_index, paths.camera, paths.mask],
        "slam": [paths.trajectory],
        "depth": [],
        "splat": [paths.splat_ply],
    }
    for stage, files in outputs.items():
        write_stage_record(paths, stage, {"made_by": "tests"}, time.time(), outputs=files)


def labels_agree(paths: RunPaths) -> None:
    """Assert that ``labels.json`` and ``RUN/annotations/`` agree: every label listed has a mask for
    every registered frame, equal to its Gaussians rendered again (labels made with
    ``--no-refine-edges``), and every mask folder is a listed label."""
    from arthrosplat.ar.session import ArRun

    labels_path = paths.ar_dir / "labels.json"
    labels = json.loads(labels_path.read_text()) if labels_path.is_file() else []
    folders = {p.name for p in paths.annotations_dir.glob("*") if p.is_dir() and not p.name.startswith(".")}
    assert {r["name"] for r in labels} == folders
    session = ArRun(paths, refine_edges=False)
    for record in labels:
        indices, masks = session.render_label(np.asarray(record["gaussians"]))
        for index, mask in zip(indices, masks):
            png = paths.annotations_dir / record["name"] / f"{int(index):06d}.png"
            assert png.is_file(), png
            assert np.array_equal(read_image(png, grayscale=True) > 127, mask), png
