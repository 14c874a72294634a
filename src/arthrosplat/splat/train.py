"""The splat stage: train 3D Gaussians on the keyframes with the paper's losses, evaluate, export.

Reads ``RUN/frames/``, ``RUN/mask.png``, ``RUN/camera.json`` (ingest), ``RUN/sparse/`` and
``RUN/trajectory.tum`` (slam), ``RUN/depth/`` (depth). Writes ``RUN/splat.ply`` (3DGS PLY),
``RUN/points.ply`` (centres of the opaque Gaussians), ``RUN/splat/checkpoints/``,
``RUN/splat/renders/%06d.png`` (held-out frames: input | render), ``RUN/splat/train.json``
(metrics, loss curve) and the stage record. See ``docs/training.md``.

Determinism: all randomness comes from generators seeded by ``(seed, step)`` — the training
camera of step ``s`` is ``permutation(seed, s // n)[s % n]``, split noise is seeded by the
step — so continuing from a checkpoint gives the same model as an uninterrupted run.
"""

from __future__ import annotations

import io
import logging
import math
import pickle
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.io import jsonable, load_npy, read_json, remove_written, write_bytes_atomic, write_image, write_json
from arthrosplat.run import RunPaths, lineage, run_stage, upstream_of
from arthrosplat.splat.budget import BudgetStrategy, SceneSchedule, image_detail
from arthrosplat.splat.dense_init import DenseInit
from arthrosplat.splat.gaussians import (
    activated,
    estimate_point_normals,
    make_parameters,
    neighbour_scales,
    points_from_depth,
    quats_from_normals,
)
from arthrosplat.splat.geometry_loss import geometric_terms
from arthrosplat.splat.losses import (
    LossWeights,
    RobustMask,
    normalize_normals,
    opacity_regulariser,
    photometric_loss,
)
from arthrosplat.splat.photometric import PhotometricConfig, PhotometricModel
from arthrosplat.splat.ssim import ssim
from arthrosplat.splat.strategy import DensifyStrategy

log = logging.getLogger(__name__)
STAGE = "splat"
PARAM_NAMES = ("means", "quats", "scales", "opacities", "sh0", "shN")
# Memory one Gaussian takes in training, bytes: 59 float32 parameters (SH degree 3) with their gradient
# and Adam's two moments (944), plus the densification statistics and the rasterizer's per-Gaussian
# buffers; rounded up to 1 KiB.
GAUSSIAN_TRAINING_BYTES = 1024


@dataclass(frozen=True)
class TrainConfig:
    """Options of the splat stage (defaults measured on the phantom, ``docs/training.md``).

    Attributes:
        iterations: optimisation steps (one keyframe per step).
        init: ``"depth"`` (back-projected pseudo-depth maps), ``"dense"`` (pixel-aligned, deduplicated
            by a ray test, ``dense_init``; ``splat/dense_init.py``) or ``"sparse"`` (SLAM points, the paper).
        dense_init: the options of ``init == "dense"``.
        init_points: at most this many Gaussians are created by the depth initialisation.
        init_opacity: opacity of every initial Gaussian.
        min_confidence: depth pixels below this confidence are not used for initialisation.
        sh_degree: highest SH degree; one more band is switched on every ``sh_every`` steps.
        sh_every: steps between SH band activations.
        flat: Gaussian surfels (z scale fixed near 0, normal = rotation z axis).
        coarse_until, medium_until: training progress (0..1) until which images are used at
            1/4 and at 1/2 resolution (coarse-to-fine); full resolution afterwards.
        lr_means, lr_means_final: position learning rate at the start and the end (exponential
            decay), times the scene scale. lr_sh0, lr_shN, lr_opacities, lr_scales, lr_quats: Adam
            learning rates of the other parameters (constant).
        losses: loss weights and schedules. densify: adaptive density control.
        densify_until: training progress (0..1) after which densification (and opacity reset)
            stops, whatever ``densify.refine_stop_iter`` says, so the last steps refine a fixed set.
        hold_every: every ``hold_every``-th keyframe (the 8th, 16th, …) is held out for evaluation.
        eval_frames: at most this many non-keyframes (evenly spread) are evaluated too.
        checkpoint_every: steps between checkpoints (0: only at the end).
        seed: seeds every random choice (``densify.seed`` always follows it).
        device: ``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA when available).
        backend: rasterizer backend, ``"auto"`` (gsplat on CUDA, else the CPU kernels), ``"cpu"``, ``"gsplat"``.
        photometric: model the scope's light, vignetting and exposure (``splat/photometric.py``,
            ``docs/photometric.md``; the default, measured better); off: colours are the SH colours
            (plain 3DGS).
        photometric_config: that model's options.
        strategy: who changes the set of Gaussians: ``"default"`` (3DGS adaptive density control,
            ``densify``) or ``"budget"`` (exact budget, score-guided growth, dead Gaussians
            relocated, ``budget``; ``splat/budget.py``). Measured in ``docs/training.md`` ("Budget").
        schedule: ``"fixed"`` (``iterations`` and the strategy's count as given) or ``"scene"``
            (both scaled with the training keyframes, the FOV pixels and the image detail by
            ``scene_schedule``, resolved when the scene is loaded: :func:`resolve_schedule`).
        prune_floaters: also remove (default strategy) or relocate (budget) the Gaussians that
            other keyframes' pseudo depth sees through (``splat/visibility.py``).
        prune_unsupported: when training ends, remove the Gaussians no training keyframe supports
            by its rendered and pseudo depth (``splat/support.py``).
        depth_render: depth the geometric losses compare: ``"expected"`` (Σ wᵢ zᵢ / Σ wᵢ, the
            default, as the authors) or ``"plane"`` (ray–surfel plane depth, flat Gaussians only;
            unbiased on tilted surfaces, see ``arthrosplat.splat.rasterization``; measured in
            ``docs/training.md``).
    """

    iterations: int = 1000
    init: str = "depth"
    init_points: int = 20_000
    dense_init: DenseInit = field(default_factory=DenseInit)
    init_opacity: float = 0.5
    min_confidence: float = 0.3
    sh_degree: int = 1
    sh_every: int = 250
    flat: bool = True
    coarse_until: float = 0.2
    medium_until: float = 0.5
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh0: float = 0.0025
    lr_shN: float = 0.0025 / 20
    lr_opacities: float = 0.05
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    losses: LossWeights = field(default_factory=LossWeights)
    densify: DensifyStrategy = field(default_factory=lambda: DensifyStrategy(max_gaussians=40_000))
    densify_until: float = 0.7
    strategy: str = "default"
    budget: BudgetStrategy = field(default_factory=BudgetStrategy)
    schedule: str = "fixed"
    scene_schedule: SceneSchedule = field(default_factory=SceneSchedule)
    prune_floaters: bool = True
    prune_unsupported: bool = True
    hold_every: int = 8
    eval_frames: int = 16
    checkpoint_every: int = 200
    seed: int = 0
    device: str = "auto"
    backend: str = "auto"
    photometric: bool = True
    photometric_config: PhotometricConfig = field(default_factory=PhotometricConfig)
    depth_render: str = "expected"

    def __post_init__(self) -> None:
        # One seed for the run: the strategy's split noise follows the training seed, also in the record.
        if self.densify.seed != self.seed:
            object.__setattr__(self, "densify", replace(self.densify, seed=self.seed))
        if self.budget.seed != self.seed:
            object.__setattr__(self, "budget", replace(self.budget, seed=self.seed))

    def validate(self) -> None:
        """Raise ``ArthrosplatError`` for values (or a device) that cannot work."""
        if self.iterations < 1:
            raise ArthrosplatError(f"iterations (--iterations) must be ≥ 1, got {self.iterations}")
        if self.init not in ("depth", "dense", "sparse"):
            raise ArthrosplatError(f"init must be 'depth', 'dense' or 'sparse', got {self.init!r}")
        self.dense_init.validate()
        if not 0 <= self.sh_degree <= 3:
            raise ArthrosplatError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if not 0.0 < self.init_opacity < 1.0:
            raise ArthrosplatError(f"init_opacity must be in (0, 1), got {self.init_opacity}")
        if self.hold_every < 2:
            raise ArthrosplatError(f"hold_every must be ≥ 2, got {self.hold_every}")
        if self.depth_render not in ("expected", "plane"):
            raise ArthrosplatError(f"depth_render must be 'expected' or 'plane', got {self.depth_render!r}")
        if self.depth_render == "plane" and not self.flat:
            raise ArthrosplatError("depth_render 'plane' needs flat Gaussians (their z axis is the plane normal)")
        if self.strategy not in ("default", "budget"):
            raise ArthrosplatError(f"strategy (--strategy) must be 'default' or 'budget', got {self.strategy!r}")
        if self.schedule not in ("fixed", "scene"):
            raise ArthrosplatError(f"schedule (--schedule) must be 'fixed' or 'scene', got {self.schedule!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ArthrosplatError(f"device must be auto, cpu or cuda, got {self.device!r}")
        for name, value in (
            ("init_points (--init-points)", self.init_points),
            ("densify.max_gaussians (--max-gaussians)", self.densify.max_gaussians),
            ("budget.budget (--budget)", self.budget.budget),
        ):
            if value < 1:
                raise ArthrosplatError(f"{name} must be at least 1, got {value}")
        from arthrosplat.resources import check_memory

        most = max(self.init_points, self.dense_init.max_points, self.densify.max_gaussians, self.budget.budget)
        check_memory(
            most * GAUSSIAN_TRAINING_BYTES,
            f"training up to {most:,} Gaussians",
            "lower --max-gaussians, --init-points or --budget",
        )
        if self.checkpoint_every < 0:
            raise ArthrosplatError(f"checkpoint_every (--checkpoint-every) must be ≥ 0, got {self.checkpoint_every}")
        if not self.losses.opacity >= 0:
            raise ArthrosplatError(f"losses.opacity (--opacity-weight) must be ≥ 0, got {self.losses.opacity}")
        if not 0.0 <= self.losses.robust_percentile < 1.0:
            raise ArthrosplatError(
                f"losses.robust_percentile (--robust-percentile) must be in [0, 1), got {self.losses.robust_percentile}"
            )
        device_for(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        data = dict(data)
        losses = LossWeights(**data.pop("losses", {}))
        densify = DensifyStrategy(**data.pop("densify", {}))
        budget = BudgetStrategy(**data.pop("budget", {}))
        scene_schedule = SceneSchedule(**data.pop("scene_schedule", {}))
        photometric_config = PhotometricConfig(**data.pop("photometric_config", {}))
        dense = DenseInit(**data.pop("dense_init", {}))
        return cls(
            **data,
            dense_init=dense,
            losses=losses,
            densify=densify,
            budget=budget,
            scene_schedule=scene_schedule,
            photometric_config=photometric_config,
        )


def resolve_schedule(conf: TrainConfig, scene: Scene) -> TrainConfig:
    """With ``schedule == "scene"``: the config with its step count and Gaussian count set for ``scene``.

    Views: the training keyframes; FOV pixels: of the first one's mask; detail: the mean squared
    luminance gradient of the training images (:func:`arthrosplat.splat.budget.image_detail`).
    The count is ``budget.budget`` with the budget strategy, ``densify.max_gaussians`` otherwise.
    """
    if conf.schedule != "scene":
        return conf
    views = len(scene.train)
    mask = scene.train[0].mask
    detail = image_detail([v.image for v in scene.train], mask)
    fov_pixels = int((mask > 0.5).sum())
    count = conf.scene_schedule.budget(views, fov_pixels, detail)
    log.info(
        "splat: %d views, %d FOV pixels, detail %.3g: %d steps, %d Gaussians",
        views,
        fov_pixels,
        detail,
        conf.scene_schedule.steps(views, detail),
        count,
    )
    return replace(
        conf,
        schedule="fixed",
        iterations=conf.scene_schedule.steps(views, detail),
        densify=replace(conf.densify, max_gaussians=count),
        budget=replace(conf.budget, budget=count),
    )


def device_for(conf: TrainConfig) -> torch.device:
    """The torch device training runs on."""
    if conf.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if conf.device == "cuda" and not torch.cuda.is_available():
        raise ArthrosplatError("device 'cuda' asked for but torch sees no CUDA device")
    return torch.device(conf.device)


# --- the training views ---------------------------------------------------------------------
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


# --- initialisation ---------------------------------------------------------------------------
def initial_parameters(scene: Scene, conf: TrainConfig) -> torch.nn.ParameterDict:
    """Initial Gaussians from pseudo depth (``conf.init == "depth"``) or SLAM points (``"sparse"``)."""
    flat_log = flat_log_scale(scene, conf)
    if conf.init == "dense":
        from arthrosplat.splat.dense_init import dense_parameters

        return dense_parameters(
            scene.train,
            scene.sparse_points,
            scene.sparse_colors,
            conf.dense_init,
            min_confidence=conf.min_confidence,
            sh_degree=conf.sh_degree,
            opacity=conf.init_opacity,
            flat_log_scale=flat_log,
        )
    if conf.init == "depth":
        K = scene.train[0].K.cpu().numpy().astype(np.float64)
        points, colors, normals = points_from_depth(
            [v.pseudo_depth()[0].cpu().numpy() for v in scene.train],
            [v.pseudo_depth()[1].cpu().numpy() for v in scene.train],
            [v.pseudo_depth()[2].cpu().numpy() for v in scene.train],
            [np.round(v.image.cpu().numpy() * 255).astype(np.uint8) for v in scene.train],
            scene.train[0].mask.cpu().numpy() > 0.5,
            K,
            np.stack([invert_pose(v.viewmat.cpu().numpy().astype(np.float64)) for v in scene.train]),
            target_points=conf.init_points,
            min_confidence=conf.min_confidence,
            seed=conf.seed,
        )
        if len(points) == 0:
            raise ArthrosplatError("no confident pseudo-depth pixel to initialise from; use --init sparse")
    else:
        points = scene.sparse_points
        if len(points) == 0:
            raise ArthrosplatError("the sparse map has no points to initialise from")
        colors = scene.sparse_colors.astype(np.float64) / 255.0
        centres = np.stack([invert_pose(v.viewmat.cpu().numpy().astype(np.float64))[:3, 3] for v in scene.train])
        normals = estimate_point_normals(points, centres)
    # 3DGS's rule for both: the mean distance to the 3 nearest neighbours, so the discs overlap
    # whatever the subset kept.
    scales = neighbour_scales(points)
    rng = np.random.default_rng(conf.seed)
    quats = quats_from_normals(normals)
    if not conf.flat and conf.init == "sparse":
        quats = rng.normal(size=quats.shape)  # isotropic blobs: orientation carries no information yet
    params = make_parameters(
        points, colors, scales, quats, sh_degree=conf.sh_degree, opacity=conf.init_opacity, flat_log_scale=flat_log
    )
    return params


def flat_log_scale(scene: Scene, conf: TrainConfig) -> float | None:
    """The constant log z scale of flat Gaussians (10⁻⁴ of the scene scale), or ``None``."""
    return math.log(scene.scene_scale * 1e-4) if conf.flat else None


def make_optimizers(
    params: torch.nn.ParameterDict, conf: TrainConfig, scene_scale: float
) -> dict[str, torch.optim.Adam]:
    """One Adam per parameter (the strategy swaps tensors in and out of them).

    PyTorch's fused Adam (one kernel per tensor instead of a dozen elementwise ops): 2.4 instead
    of 6.1 ms CPU per step for 40 k Gaussians, the same update (docs/training.md, "Profile")."""
    rates = {
        "means": conf.lr_means * scene_scale,
        "quats": conf.lr_quats,
        "scales": conf.lr_scales,
        "opacities": conf.lr_opacities,
        "sh0": conf.lr_sh0,
        "shN": conf.lr_shN,
    }
    return {name: torch.optim.Adam([params[name]], lr=rates[name], eps=1e-15, fused=True) for name in PARAM_NAMES}


def means_learning_rate(conf: TrainConfig, scene_scale: float, step: int) -> float:
    """Exponential decay from ``lr_means`` to ``lr_means_final`` over the iterations, times the scene scale."""
    t = min(max(step / max(conf.iterations, 1), 0.0), 1.0)
    return scene_scale * math.exp((1 - t) * math.log(conf.lr_means) + t * math.log(conf.lr_means_final))


def resolution_factor(conf: TrainConfig, step: int) -> int:
    """Coarse-to-fine: 4 until ``coarse_until``, 2 until ``medium_until``, then 1."""
    progress = step / max(conf.iterations, 1)
    if progress < conf.coarse_until:
        return 4
    if progress < conf.medium_until:
        return 2
    return 1


def camera_for_step(seed: int, step: int, n_views: int) -> int:
    """Index of the training view of ``step``: a seeded permutation per epoch, so it depends only on the step."""
    epoch, position = divmod(step, n_views)
    return int(np.random.default_rng([seed, epoch]).permutation(n_views)[position])


# --- rendering and losses ----------------------------------------------------------------------
def render_view(
    params: torch.nn.ParameterDict,
    view: View,
    *,
    sh_degree: int,
    flat_log: float | None,
    render_mode: str,
    backend: str,
    photometric: PhotometricModel | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Render one view: ``(channels [H, W, X], alpha [H, W], meta)`` (black background).

    With ``photometric`` the SH colour is the albedo, lit by the scope's light and exposed as
    frame ``view.frame`` per Gaussian before rasterization; without, the SH colour is rendered."""
    from arthrosplat.splat.rasterizer import rasterization

    means, quats, scales, opacities, sh = activated(params, flat_log)
    features = sh
    degree: int | None = sh_degree
    if photometric is not None:
        features = photometric.colors_from_sh(
            means, quats, scales, sh, sh_degree, view.viewmat[None], view.K[None], view.width, view.height, [view.frame]
        )
        degree = None
    colors, alphas, meta = rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        view.viewmat[None],
        view.K[None],
        view.width,
        view.height,
        sh_degree=degree,
        render_mode=render_mode,
        backend=backend,
        backgrounds=torch.zeros(1, 3, device=means.device, dtype=means.dtype),
    )
    meta["activated_opacities"] = opacities
    return colors.squeeze(0), alphas[0, ..., 0], meta  # squeeze: a view, no zero-filled buffer in backward


def training_loss(
    conf: TrainConfig,
    weights: dict[str, float],
    view: View,
    channels: torch.Tensor,
    alpha: torch.Tensor,
    meta: dict[str, Any],
    robust: RobustMask | None = None,
    progress: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The total loss of one rendered training view and its terms (for logging).

    ``robust`` (with the training ``progress``) weights out the pixels the static model cannot
    explain, in the photometric and the geometric terms; ``view.keep`` the photometric ones only.
    """
    rgb = channels[..., :3]
    photometric_weight = view.mask if view.keep is None else view.mask * view.keep
    inlier = torch.ones_like(view.mask)
    if robust is not None:
        inlier = robust((rgb.detach() - view.image).abs().mean(dim=-1), photometric_weight, progress)
    terms: dict[str, torch.Tensor] = {
        "photometric": photometric_loss(rgb, view.image, photometric_weight * inlier, conf.losses.ssim_lambda)
    }
    assert view.confidence is not None, f"training view {view.frame} has no depth confidence"
    geometric_weight = view.mask * view.confidence * inlier
    if weights["depth"] > 0:
        assert view.depth is not None, f"the depth term needs pseudo depth in view {view.frame}"
    if weights["normal"] > 0:
        assert view.normals is not None, f"the normal term needs pseudo normals in view {view.frame}"
    # One fused numba pass forward and backward on CPU (splat/geometry_loss.py), losses.py's terms elsewhere.
    maps = {
        "target_depth": view.depth,
        "pseudo_normals": view.normals,
        "geometric": geometric_weight,
        "consistency": view.mask * alpha.detach(),
        "smoothness": view.mask,
    }
    terms.update(geometric_terms(channels, view.K, weights, maps))
    if weights["opacity"] > 0:
        visible = (meta["radii"][0] > 0).any(dim=-1) if meta["radii"].dim() == 3 else meta["radii"][0] > 0
        terms["opacity"] = opacity_regulariser(meta["activated_opacities"][visible])
    total = terms["photometric"]
    for name, value in terms.items():
        if name != "photometric":
            total = total + weights[name] * value
    return total, {name: float(value.detach()) for name, value in terms.items()}


def render_mode_for(weights: dict[str, float], depth_render: str = "expected") -> str:
    """The cheapest render mode that gives every channel the active losses need.

    ``depth_render``: ``"expected"`` → ``ED``, ``"plane"`` → ``PD`` (``TrainConfig.depth_render``).
    """
    depth = "PD" if depth_render == "plane" else "ED"
    if weights["consistency"] > 0 or weights["normal"] > 0 or weights["smoothness"] > 0:
        return f"RGB+{depth}+N"
    if weights["depth"] > 0:
        return f"RGB+{depth}"
    return "RGB"


# --- checkpoints ---------------------------------------------------------------------------------
def save_checkpoint(
    path: Path,
    step: int,
    params: torch.nn.ParameterDict,
    optimizers: dict[str, torch.optim.Adam],
    strategy_state: dict[str, Any],
    photometric: PhotometricModel | None = None,
    photometric_optimizer: torch.optim.Adam | None = None,
) -> None:
    """Write a checkpoint atomically: a flat dict of tensors (loadable with ``weights_only=True``).

    The photometric model (state and Adam moments) goes into the same file, so a resumed run
    continues from one consistent step.
    """
    data: dict[str, torch.Tensor] = {"step": torch.tensor(step, dtype=torch.int64)}
    for name in PARAM_NAMES:
        param = params[name]
        data[f"param/{name}"] = param.detach().cpu().clone()
        data.update(_adam_moments(optimizers[name], param, f"adam/{name}"))
    if photometric is not None:
        for name, tensor in photometric.state_dict().items():
            data[f"photometric/state/{name}"] = tensor.detach().cpu().clone()
        if photometric_optimizer is not None:
            for name, param in photometric.named_parameters():
                data.update(_adam_moments(photometric_optimizer, param, f"photometric/adam/{name}"))
    for key in ("grad2d", "count"):
        if strategy_state.get(key) is not None:
            data[f"strategy/{key}"] = strategy_state[key].detach().cpu().clone()
    data["strategy/scene_scale"] = torch.tensor(strategy_state["scene_scale"], dtype=torch.float64)
    if strategy_state.get("robust_threshold") is not None:
        data["strategy/robust_threshold"] = torch.tensor(strategy_state["robust_threshold"], dtype=torch.float64)
    buffer = io.BytesIO()
    torch.save(data, buffer)
    write_bytes_atomic(path, buffer.getvalue())


def load_checkpoint(
    path: Path,
    conf: TrainConfig,
    device: torch.device,
    photometric: PhotometricModel | None = None,
    photometric_optimizer: torch.optim.Adam | None = None,
) -> tuple[int, torch.nn.ParameterDict, dict[str, torch.optim.Adam], dict[str, Any]]:
    """Restore ``(step, params, optimizers, strategy_state)`` from :func:`save_checkpoint`'s file.

    A ``photometric`` model and its optimizer, when given, are restored in place.
    """
    try:
        data = torch.load(path, map_location=device, weights_only=True)
        params = torch.nn.ParameterDict(
            {name: torch.nn.Parameter(data[f"param/{name}"].contiguous()) for name in PARAM_NAMES}
        )
        scene_scale = float(data["strategy/scene_scale"])
        step = int(data["step"])
    except (KeyError, RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise ArthrosplatError(
            f"checkpoint {path} is unreadable ({type(exc).__name__}: {exc}); rerun the splat stage with --force"
        ) from None
    optimizers = make_optimizers(params, conf, scene_scale)
    for name in PARAM_NAMES:
        _restore_adam_moments(optimizers[name], params[name], data, f"adam/{name}")
    if photometric is not None:
        prefix = "photometric/state/"
        saved = {key[len(prefix) :]: value for key, value in data.items() if key.startswith(prefix)}
        if not saved:
            raise ArthrosplatError(
                f"checkpoint {path} holds no photometric model but training asks for one; "
                f"rerun the splat stage with --force"
            )
        photometric.load_state_dict(saved)
        if photometric_optimizer is not None:
            for name, param in photometric.named_parameters():
                _restore_adam_moments(photometric_optimizer, param, data, f"photometric/adam/{name}")
    state = {"grad2d": data.get("strategy/grad2d"), "count": data.get("strategy/count"), "scene_scale": scene_scale}
    if "strategy/robust_threshold" in data:
        state["robust_threshold"] = float(data["strategy/robust_threshold"])
    return step, params, optimizers, state


def _adam_moments(optimizer: torch.optim.Adam, param: torch.Tensor, prefix: str) -> dict[str, torch.Tensor]:
    moments = optimizer.state.get(param, {})
    return {
        f"{prefix}/{key}": torch.as_tensor(moments[key]).detach().cpu().clone()
        for key in ("exp_avg", "exp_avg_sq", "step")
        if key in moments
    }


def _restore_adam_moments(
    optimizer: torch.optim.Adam, param: torch.Tensor, data: dict[str, torch.Tensor], prefix: str
) -> None:
    if f"{prefix}/exp_avg" in data:
        optimizer.state[param] = {
            "step": data[f"{prefix}/step"].cpu(),
            "exp_avg": data[f"{prefix}/exp_avg"],
            "exp_avg_sq": data[f"{prefix}/exp_avg_sq"],
        }


# --- evaluation ------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate_views(
    params: torch.nn.ParameterDict,
    views: list[View],
    conf: TrainConfig,
    flat_log: float | None,
    render_dir: Path | None = None,
    photometric: PhotometricModel | None = None,
) -> dict[str, Any]:
    """PSNR and SSIM inside the FOV mask for each view; optional side-by-side PNGs ``input | render``.

    PSNR uses the mean squared error over FOV pixels and channels (images in 0..1). SSIM is the
    mean of the SSIM map over FOV pixels, both images set to black outside the FOV first.
    """
    per_frame = []
    for view in views:
        channels, _, _ = render_view(
            params,
            view,
            sh_degree=conf.sh_degree,
            flat_log=flat_log,
            render_mode="RGB",
            backend=conf.backend,
            photometric=photometric,
        )
        render = channels[..., :3].clamp(0, 1) * view.mask[..., None]
        target = view.image * view.mask[..., None]
        inside = view.mask > 0.5
        mse = ((render - target) ** 2)[inside].mean().clamp_min(1e-12)
        psnr = float(-10.0 * torch.log10(mse))
        value = float(ssim(render.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], view.mask[None, None]))
        per_frame.append({"frame": view.frame, "psnr": psnr, "ssim": value})
        if render_dir is not None:
            side = torch.cat([view.image, render], dim=1)
            write_image(render_dir / f"{view.frame:06d}.png", (side.cpu().numpy() * 255).round().astype(np.uint8))
    return {
        "frames": per_frame,
        "psnr": float(np.mean([f["psnr"] for f in per_frame])) if per_frame else None,
        "ssim": float(np.mean([f["ssim"] for f in per_frame])) if per_frame else None,
    }


# --- export ------------------------------------------------------------------------------------------
def export_model(paths: RunPaths, params: torch.nn.ParameterDict, flat_log: float | None) -> dict[str, Any]:
    """Write ``splat.ply`` and ``points.ply``; returns their counts."""
    from arthrosplat.splat.ply import dense_points, write_gaussian_ply, write_point_ply

    model = {name: params[name].detach().cpu().numpy().copy() for name in PARAM_NAMES}
    if flat_log is not None:
        model["scales"][:, 2] = flat_log
    write_gaussian_ply(paths.splat_ply, **model)
    points, colors, normals = dense_points(model)
    write_point_ply(paths.points_ply, points, colors, normals)
    return {"gaussians": int(len(model["means"])), "points": int(len(points))}


# --- the stage -----------------------------------------------------------------------------------------
#: ``train``'s per-step hook: ``(steps_done, params, scene, photometric)``.
StepHook = Callable[[int, torch.nn.ParameterDict, Scene, PhotometricModel | None], None]


def _announce_cpu_kernels() -> None:
    """One line before the CPU rasterizer's kernels compile on a cold cache (``arthrosplat.kernels``)."""
    from arthrosplat.kernels import announce_compilation
    from arthrosplat.splat import _cpu_kernels, _cpu_projection, _geometry_kernels, _photometric_kernels, _ssim_kernels

    kernels = (_cpu_kernels, _cpu_projection, _geometry_kernels, _photometric_kernels, _ssim_kernels)
    announce_compilation("the rasterizer's CPU kernels", kernels, seconds=40)


def train(
    scene: Scene,
    conf: TrainConfig,
    device: torch.device,
    *,
    checkpoints: Path | None = None,
    resume: bool = True,
    stop_after: int | None = None,
    photometric: PhotometricModel | None = None,
    on_step: StepHook | None = None,
) -> tuple[torch.nn.ParameterDict, dict[str, Any]]:
    """Optimise the Gaussians on ``scene.train``.

    Args:
        checkpoints: folder for ``step_%06d.pt`` checkpoints (``None``: none are written or read).
        resume: continue from the newest checkpoint in ``checkpoints`` if there is one.
        stop_after: stop (after checkpointing) once this step count is reached — simulates an
            interrupted run in tests.
        photometric: the scope's photometric model, optimised in place with the Gaussians
            (``None``: plain SH colours); its state and Adam moments go into the same checkpoint file.
        on_step: called as ``on_step(steps_done, params, scene, photometric)`` once before the
            first step and after every step (benchmarks sample a quality curve with it). It must
            not change what it is given; the hook picks its own steps, so it should return at once
            on the others.

    Returns:
        The parameters and a history ``{"steps": [...], "densify": [...], "resumed_from": int}``.
    """
    from arthrosplat.progress import progress_bar

    if not scene.train:
        raise ArthrosplatError("no training keyframes (all held out?); lower --hold-every or add frames")
    conf = resolve_schedule(conf, scene)
    if device.type == "cpu":
        _announce_cpu_kernels()
    flat_log = flat_log_scale(scene, conf)
    policy: DensifyStrategy | BudgetStrategy = conf.budget if conf.strategy == "budget" else conf.densify
    strategy = replace(policy, refine_stop_iter=min(policy.refine_stop_iter, int(conf.densify_until * conf.iterations)))
    photometric_optimizer = photometric.optimizer() if photometric is not None else None
    latest = _latest_checkpoint(checkpoints) if resume else None
    if latest is not None:
        start, params, optimizers, state = load_checkpoint(latest, conf, device, photometric, photometric_optimizer)
        log.info("splat: resuming from %s (step %d)", latest, start)
    else:
        start = 0
        torch.manual_seed(conf.seed)
        params = initial_parameters(scene, conf).to(device)
        optimizers = make_optimizers(params, conf, scene.scene_scale)
        state = strategy.initialize_state(scene.scene_scale)
    strategy.check_sanity(params, optimizers)
    if conf.prune_floaters:
        state["floater_views"] = _floater_views(scene)
    levels: dict[int, list[View]] = {}
    history: dict[str, Any] = {
        "steps": [],
        "densify": [],
        "resumed_from": start,
        "initial_gaussians": len(params["means"]),
    }
    end = conf.iterations if stop_after is None else min(conf.iterations, stop_after)
    robust = _robust_mask(conf, state)
    progress = progress_bar(range(start, end), desc="splat", unit="it", initial=start, total=conf.iterations)
    if on_step is not None:
        on_step(start, params, scene, photometric)
    for step in progress:
        factor = resolution_factor(conf, step)
        if factor not in levels:
            levels[factor] = [resize_view(v, factor) for v in scene.train]
        view = levels[factor][camera_for_step(conf.seed, step, len(scene.train))]
        weights = conf.losses.at(step / conf.iterations)
        optimizers["means"].param_groups[0]["lr"] = means_learning_rate(conf, state["scene_scale"], step)
        sh_degree = min(conf.sh_degree, step // max(conf.sh_every, 1))
        channels, alpha, meta = render_view(
            params,
            view,
            sh_degree=sh_degree,
            flat_log=flat_log,
            render_mode=render_mode_for(weights, conf.depth_render),
            backend=conf.backend,
            photometric=photometric,
        )
        loss, terms = training_loss(conf, weights, view, channels, alpha, meta, robust, step / conf.iterations)
        if photometric is not None:
            loss = loss + photometric.regulariser()
        strategy.step_pre_backward(params, optimizers, state, step, meta)
        loss.backward()
        for optimizer in [
            *optimizers.values(),
            *([photometric_optimizer] if photometric_optimizer is not None else []),
        ]:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        report = strategy.step_post_backward(params, optimizers, state, step, meta)
        if any(report.values()):
            history["densify"].append({"step": step, **report, "gaussians": len(params["means"])})
        if step % 25 == 0 or step == end - 1:
            history["steps"].append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    **terms,
                    "gaussians": len(params["means"]),
                    "resolution": factor,
                }
            )
            progress.set_postfix(loss=f"{float(loss.detach()):.4f}", n=len(params["means"]))
        done = step + 1
        if on_step is not None:
            on_step(done, params, scene, photometric)
        if checkpoints is not None and ((conf.checkpoint_every and done % conf.checkpoint_every == 0) or done == end):
            if robust is not None:
                state["robust_threshold"] = robust.threshold
            _write_checkpoint(checkpoints, done, params, optimizers, state, photometric, photometric_optimizer)
    progress.close()
    if robust is not None and robust.outlier_share:
        history["robust_outlier_share"] = float(np.mean(robust.outlier_share))
    return params, history


def _robust_mask(conf: TrainConfig, state: dict[str, Any]) -> RobustMask | None:
    """The robust pixel mask when ``--robust-percentile`` is on, with a resumed run's threshold."""
    if conf.losses.robust_percentile <= 0:
        return None
    robust = RobustMask(conf.losses.robust_percentile, conf.losses.robust_warmup)
    robust.threshold = state.get("robust_threshold")
    return robust


def _floater_views(scene: Scene) -> list:
    """The training keyframes' pseudo depth, which floater pruning tests Gaussians against."""
    from arthrosplat.splat.visibility import DepthView

    return [DepthView(v.viewmat, v.K, v.pseudo_depth()[0], v.mask) for v in scene.train]


def _latest_checkpoint(folder: Path | None) -> Path | None:
    """The newest ``step_%06d.pt`` in ``folder``, or ``None``."""
    found = sorted(folder.glob("step_*.pt")) if folder is not None and folder.is_dir() else []
    return found[-1] if found else None


def _write_checkpoint(
    folder: Path, step: int, params, optimizers, state, photometric=None, photometric_optimizer=None
) -> None:
    path = folder / f"step_{step:06d}.pt"
    save_checkpoint(path, step, params, optimizers, state, photometric, photometric_optimizer)
    for older in folder.glob("step_*.pt"):
        if older != path:
            remove_written(older)


def main(conf: TrainConfig, paths: RunPaths, *, force: bool = False, on_step: StepHook | None = None) -> dict[str, Any]:
    """Run the splat stage; returns the summary stored in ``RUN/splat/train.json`` and the stage record.

    A finished stage with the same configuration (and the same upstream results) is kept unless
    ``force``. Without ``force`` an interrupted training continues from its newest checkpoint when
    the checkpoints were made with this configuration from the same ingest, slam and depth results
    (``checkpoints/config.json`` records both); otherwise, and with ``force``, it starts from scratch.
    ``on_step``: :func:`train`'s hook.
    """
    return run_stage(STAGE, conf, paths, force=force, execute=lambda _: _train_stage(conf, paths, force, on_step))


def _train_stage(
    conf: TrainConfig, paths: RunPaths, force: bool, on_step: StepHook | None = None
) -> tuple[dict[str, Any], list[Path]]:
    """Train (or continue), evaluate and export; returns the summary and the paths written."""
    device = device_for(conf)
    ckpt_dir = paths.checkpoints_dir
    ckpt_config = ckpt_dir / "config.json"
    expected = jsonable({"config": conf.to_dict(), "lineage": lineage(paths, upstream_of(STAGE))})
    if force or not ckpt_config.is_file() or _safe_read(ckpt_config) != expected:
        if ckpt_dir.exists():
            log.info("splat: discarding checkpoints made with other options or from other upstream results")
        remove_written(ckpt_dir)
        write_json(ckpt_config, expected)
    scene = load_scene(paths, conf, device)
    conf = resolve_schedule(conf, scene)
    log.info(
        "splat: %d training keyframes, %d held-out keyframes, %d held-out frames, scene scale %.4g",
        len(scene.train),
        len(scene.held_keyframes),
        len(scene.held_frames),
        scene.scene_scale,
    )
    train_started = time.time()
    from arthrosplat.splat.photometric import model_for_scene

    photometric = model_for_scene(scene, conf.photometric_config) if conf.photometric else None
    params, history = train(
        scene, conf, device, checkpoints=ckpt_dir, resume=True, photometric=photometric, on_step=on_step
    )
    train_seconds = time.time() - train_started
    flat_log = flat_log_scale(scene, conf)
    if conf.prune_unsupported:
        from arthrosplat.splat.support import prune_trained

        history["unsupported"] = prune_trained(params, scene.train, render_view, flat_log, conf.backend)
    render_dir = paths.renders_dir
    remove_written(render_dir)
    eval_started = time.time()
    metrics = {
        "train": evaluate_views(params, scene.train, conf, flat_log, photometric=photometric),
        "heldout_keyframes": evaluate_views(params, scene.held_keyframes, conf, flat_log, render_dir, photometric),
        "heldout_frames": evaluate_views(params, scene.held_frames, conf, flat_log, render_dir, photometric),
    }
    held = metrics["heldout_keyframes"]["frames"] + metrics["heldout_frames"]["frames"]
    metrics["heldout"] = {
        "psnr": float(np.mean([f["psnr"] for f in held])) if held else None,
        "ssim": float(np.mean([f["ssim"] for f in held])) if held else None,
        "count": len(held),
    }
    counts = export_model(paths, params, flat_log)
    # splat.ply holds the albedo (evenly lit); the scope's light and exposure go beside it.
    if photometric is not None:
        photometric.save(paths.photometric)
    else:
        remove_written(paths.photometric)
    summary = {
        "frames": scene.n_frames,
        "keyframes": scene.n_keyframes,
        "train_keyframes": len(scene.train),
        "gaussians": counts["gaussians"],
        "points": counts["points"],
        "scene_scale": scene.scene_scale,
        "iterations": conf.iterations,
        "device": str(device),
        "train_seconds": round(train_seconds, 2),
        "eval_seconds": round(time.time() - eval_started, 2),
        "train_psnr": metrics["train"]["psnr"],
        "train_ssim": metrics["train"]["ssim"],
        "heldout_psnr": metrics["heldout"]["psnr"],
        "heldout_ssim": metrics["heldout"]["ssim"],
        "metrics": metrics,
        "history": history,
    }
    write_json(paths.train_summary, summary)
    log.info(
        "splat: %d Gaussians, held-out PSNR %.2f SSIM %.3f",
        counts["gaussians"],
        summary["heldout_psnr"] or float("nan"),
        summary["heldout_ssim"] or float("nan"),
    )
    outputs = [
        paths.splat_ply,
        paths.points_ply,
        paths.train_summary,
        *([render_dir] if render_dir.exists() else []),
        *([paths.photometric] if photometric is not None else []),
    ]
    return summary, outputs


def _safe_read(path: Path) -> Any:
    try:
        return read_json(path)
    except ArthrosplatError:
        return None
