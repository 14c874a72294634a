"""What the splat stage reads of a run folder: the posed keyframes and frames as :class:`View` s in a :class:`Scene`.

Reads ``RUN/frames/``, ``RUN/mask.png``, ``RUN/camera.json`` (ingest), ``RUN/sparse/`` and
``RUN/trajectory.tum`` (slam), ``RUN/depth/`` (depth); splits the keyframes into training and held-out
ones, picks the held-out non-keyframes, and measures the scene scale. :func:`resize_view` gives a
view at a coarser resolution (coarse-to-fine training).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.io import load_npy
from arthrosplat.run import RunPaths
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.losses import normalize_normals


@dataclass
class View:
    """One posed frame at one resolution (tensors on the training device).

    image ``[H, W, 3]`` float 0..1; mask ``[H, W]`` float (1 inside the FOV); depth ``[H, W]``
    (0 = invalid), confidence ``[H, W]``, normals ``[H, W, 3]`` (camera frame) or ``None`` for
    frames without pseudo depth; viewmat ``[4, 4]`` world→camera; K ``[3, 3]``; keep ``[H, W]``
    float, 0 where the pixel may not teach the photometric loss (specular highlights, the user's
    ignored pixels; training views only) or ``None``.
    """

    frame: int
    image: torch.Tensor
    mask: torch.Tensor
    viewmat: torch.Tensor
    K: torch.Tensor
    depth: torch.Tensor | None = None
    confidence: torch.Tensor | None = None
    normals: torch.Tensor | None = None
    keep: torch.Tensor | None = None

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def pseudo_depth(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(depth, confidence, normals)`` of a view loaded with pseudo depth (every training view is)."""
        assert self.depth is not None and self.confidence is not None and self.normals is not None, (
            f"frame {self.frame} has no pseudo depth"
        )
        return self.depth, self.confidence, self.normals

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


def resize_view(view: View, factor: int) -> View:
    """The view at ``1/factor`` resolution (area averaging; depth averaged over valid pixels only)."""
    if factor == 1:
        return view
    import torch.nn.functional as F

    H, W = view.height, view.width
    h, w = max(1, round(H / factor)), max(1, round(W / factor))

    def area(x: torch.Tensor) -> torch.Tensor:
        chw = x.permute(2, 0, 1)[None] if x.dim() == 3 else x[None, None]
        out = F.interpolate(chw, size=(h, w), mode="area")[0]
        return out.permute(1, 2, 0) if x.dim() == 3 else out[0]

    K = view.K.clone()
    K[0] *= w / W
    K[1] *= h / H
    out = View(view.frame, area(view.image), (area(view.mask) > 0.999).to(view.mask.dtype), view.viewmat, K)
    if view.keep is not None:
        out.keep = (area(view.keep) > 0.999).to(view.keep.dtype)
    if view.depth is not None:
        depth, confidence, normals = view.pseudo_depth()
        valid = (depth > 0).to(depth.dtype)
        valid_share = area(valid)
        out.depth = torch.where(
            valid_share > 0.5, area(depth * valid) / valid_share.clamp_min(1e-12), torch.zeros_like(valid_share)
        )
        out.confidence = area(confidence * valid) / valid_share.clamp_min(1e-12)
        out.normals = normalize_normals(area(normals))
    return out


@dataclass
class Scene:
    """Everything training and evaluation read from the run folder."""

    camera: Camera
    train: list[View]
    held_keyframes: list[View]
    held_frames: list[View]
    sparse_points: np.ndarray
    sparse_colors: np.ndarray
    scene_scale: float
    n_frames: int
    n_keyframes: int


def split_keyframes(keyframes: np.ndarray, hold_every: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the training and held-out keyframes: the ``hold_every``-th, 2·``hold_every``-th … are held out."""
    positions = np.arange(len(keyframes))
    held = (positions % hold_every) == hold_every - 1
    return positions[~held], positions[held]


def load_scene(paths: RunPaths, conf: TrainConfig, device: torch.device) -> Scene:
    """Read frames, mask, camera, keyframe poses, trajectory and pseudo depth into ``Scene``."""
    from arthrosplat.ingest import load_frames, load_mask
    from arthrosplat.ingest.specular import unreliable_pixels
    from arthrosplat.ingest.user_masks import load_ignore_masks
    from arthrosplat.slam import load_sparse_map, load_trajectory

    camera = Camera.load(paths.camera)
    mask = load_mask(paths)
    smap = load_sparse_map(paths)
    traj_indices, traj_T = load_trajectory(paths)
    indices, images = load_frames(paths)
    if len(smap.keyframe_indices) < 2:
        raise ArthrosplatError(f"{paths.sparse_dir} has {len(smap.keyframe_indices)} keyframe(s); training needs ≥ 2")
    row_of_frame = {int(f): r for r, f in enumerate(indices)}
    missing = [int(k) for k in smap.keyframe_indices if int(k) not in row_of_frame]
    if missing:
        raise ArthrosplatError(
            f"keyframes {missing[:5]} have no ingested frame in {paths.frames_dir}; rerun with --force"
        )
    K = torch.tensor(camera.K, dtype=torch.float32, device=device)
    mask_t = torch.tensor(mask, dtype=torch.float32, device=device)

    def make_view(frame: int, T_world_cam: np.ndarray, with_depth: bool) -> View:
        image = torch.tensor(images[row_of_frame[frame]], device=device).float() / 255.0
        viewmat = torch.tensor(invert_pose(T_world_cam), dtype=torch.float32, device=device)
        view = View(frame, image, mask_t, viewmat, K)
        if with_depth:
            depth = load_npy(paths.depth_array("depth", frame), "pseudo depth")
            confidence = load_npy(paths.depth_array("confidence", frame), "depth confidence")
            normals = load_npy(paths.depth_array("normals", frame), "pseudo normals")
            shape = (camera.height, camera.width)
            if depth.shape != shape or confidence.shape != shape or normals.shape != shape + (3,):
                raise ArthrosplatError(
                    f"pseudo depth of frame {frame} in {paths.depth_dir} does not match the "
                    f"{camera.width}x{camera.height} frames; rerun depth with --force"
                )
            if not (np.isfinite(depth).all() and np.isfinite(normals).all()):
                raise ArthrosplatError(
                    f"pseudo depth of frame {frame} in {paths.depth_dir} has NaN/inf; rerun depth with --force"
                )
            view.depth = torch.tensor(depth, dtype=torch.float32, device=device)
            view.confidence = torch.tensor(confidence, dtype=torch.float32, device=device).clamp(0, 1)
            view.normals = torch.tensor(normals, dtype=torch.float32, device=device)
        return view

    train_pos, held_pos = split_keyframes(smap.keyframe_indices, conf.hold_every)
    train = [make_view(int(smap.keyframe_indices[p]), smap.T_world_cam[p], True) for p in train_pos]
    ignore = load_ignore_masks(paths, np.array([v.frame for v in train]))
    for row, view in enumerate(train):
        excluded = unreliable_pixels(images[row_of_frame[view.frame]], mask, None if ignore is None else ignore[row])
        view.keep = torch.tensor(~excluded, dtype=torch.float32, device=device)
    held_keyframes = [make_view(int(smap.keyframe_indices[p]), smap.T_world_cam[p], False) for p in held_pos]
    keyframe_set = {int(k) for k in smap.keyframe_indices}
    others = [r for r, f in enumerate(traj_indices) if int(f) not in keyframe_set and int(f) in row_of_frame]
    if conf.eval_frames > 0 and others:
        chosen = np.unique(np.linspace(0, len(others) - 1, min(conf.eval_frames, len(others))).round().astype(int))
        held_frames = [make_view(int(traj_indices[others[c]]), traj_T[others[c]], False) for c in chosen]
    else:
        held_frames = []
    # Scene scale: the median z-depth of the map points in the keyframes that see them.
    T_cam_world = invert_pose(smap.T_world_cam)
    cam_points = (
        np.einsum("oij,oj->oi", T_cam_world[smap.obs_keyframe, :3, :3], smap.points[smap.obs_point])
        + T_cam_world[smap.obs_keyframe, :3, 3]
    )
    z = cam_points[:, 2][cam_points[:, 2] > 0]
    if z.size == 0:
        z = (
            np.concatenate([d[d > 0].cpu().numpy() for d in (v.pseudo_depth()[0] for v in train)])
            if train
            else np.ones(1)
        )
    scene_scale = float(np.median(z)) if z.size else 1.0
    return Scene(
        camera,
        train,
        held_keyframes,
        held_frames,
        smap.points,
        smap.colors,
        scene_scale,
        n_frames=len(indices),
        n_keyframes=len(smap.keyframe_indices),
    )
