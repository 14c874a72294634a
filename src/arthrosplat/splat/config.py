"""The splat stage's options: :class:`TrainConfig` and every configuration it holds, torch-free.

Each user-facing option is declared once, as :func:`arthrosplat.options.flag` metadata on the field
it sets; ``splat/cli.py`` builds the command line from it. Every class validates its values when it
is built (``__post_init__``, raising :class:`~arthrosplat.options.ConfigError`);
:meth:`TrainConfig.validate` checks them again together with what the machine must offer (memory,
a CUDA device), which ``arthrosplat.run.check_config`` calls before a stage changes anything.

Only the standard library and torch-free project modules are imported here (torch only inside
:func:`device_for`), so ``arthrosplat --help`` and a config file reader stay fast.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

from arthrosplat.errors import ArthrosplatError
from arthrosplat.options import ConfigError, flag

if TYPE_CHECKING:
    import torch

# Memory one Gaussian takes in training, bytes: 59 float32 parameters (SH degree 3) with their gradient
# and Adam's two moments (944), plus the densification statistics and the rasterizer's per-Gaussian
# buffers; rounded up to 1 KiB.
GAUSSIAN_TRAINING_BYTES = 1024


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms and their linear schedules over training progress ``p ∈ [0, 1]``.

    A weight of 0 switches a term off (and skips its computation). Defaults: the authors' code
    with two measured changes (``docs/training.md``): the depth term is 5× stronger at the start
    and 10× at the end (0.2 → 0.1 instead of 0.04 → 0.01; measurement error 1.79 → 1.39 mm on
    the phantom at the same RMSE), and the opacity regulariser is off (0 instead of 0.01; it
    pushed semi-transparent discs into floaters: without it RMSE 1.34 → 1.13 mm and measurement
    1.50 → 1.25 mm on the demo, 1.69 → 1.40 and 2.74 → 2.48 mm on ``pivot``).

    ``robust_percentile``: the percentile (0..1) of the per-pixel relative residual above which a
    pixel is an outlier for :class:`arthrosplat.splat.losses.RobustMask`; 0 (the default) switches
    the robust mask off: at 0.9 it helped on the phantom with instruments but collapsed training on
    the clean 80-frame phantom (held-out PSNR 33.8 → 22.6 dB, cause not found yet;
    ``docs/training.md``). ``robust_warmup``: the training progress before which every pixel counts.
    """

    ssim_lambda: float = 0.2
    depth_start: float = 0.2
    depth_end: float = 0.1
    consistency_start: float = 0.01
    consistency_ramp: float = 0.1
    normal_start: float = 0.04
    normal_end: float = 0.01
    smoothness: float = 0.005
    opacity: float = field(
        default=0.0,
        metadata=flag(
            "--opacity-weight",
            "weight of the opacity regulariser exp(-(o-0.5)^2/0.05) (default: %(default)s, measured "
            "better than the paper's 0.01)",
            metavar="W",
            dest="opacity_weight",
        ),
    )
    robust_percentile: float = field(
        default=0.0,
        metadata=flag(
            "--robust-percentile",
            "robust mask against transient content (instruments, debris): pixels whose residual "
            "exceeds a running P-th percentile (0..1, e.g. 0.9) get no weight after a warm-up "
            "(default: %(default)s = off, see docs/training.md for why)",
            metavar="P",
            unit="share",
        ),
    )
    robust_warmup: float = 0.1

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for values that cannot work."""
        if not self.opacity >= 0:
            raise ConfigError(f"losses.opacity (--opacity-weight) must be ≥ 0, got {self.opacity}")
        if not 0.0 <= self.robust_percentile < 1.0:
            raise ConfigError(
                f"losses.robust_percentile (--robust-percentile) must be in [0, 1), got {self.robust_percentile}"
            )

    def at(self, progress: float) -> dict[str, float]:
        """Weights ``{"depth", "consistency", "normal", "smoothness", "opacity"}`` at ``progress``."""
        p = min(max(progress, 0.0), 1.0)
        return {
            "depth": self.depth_start + (self.depth_end - self.depth_start) * p,
            "consistency": self.consistency_start + self.consistency_ramp * min(2.0 * p, 1.0)
            if (self.consistency_start or self.consistency_ramp)
            else 0.0,
            "normal": self.normal_start + (self.normal_end - self.normal_start) * p,
            "smoothness": self.smoothness,
            "opacity": self.opacity,
        }

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: The loss terms ``--losses`` keeps or drops (the photometric one always stays).
LOSS_TERMS = ("depth", "consistency", "normal", "smoothness", "opacity")


def losses_without(keep: set[str]) -> dict[str, float]:
    """The :class:`LossWeights` overrides that switch off every term not in ``keep``."""
    off: dict[str, float] = {}
    if "depth" not in keep:
        off.update(depth_start=0.0, depth_end=0.0)
    if "consistency" not in keep:
        off.update(consistency_start=0.0, consistency_ramp=0.0)
    if "normal" not in keep:
        off.update(normal_start=0.0, normal_end=0.0)
    if "smoothness" not in keep:
        off.update(smoothness=0.0)
    if "opacity" not in keep:
        off.update(opacity=0.0)
    return off


@dataclass(frozen=True)
class DenseInit:
    """Options of the dense initialisation (``splat/dense_init.py``).

    Attributes:
        stride: grid step in pixels of the full-resolution keyframes (one Gaussian per
            ``stride × stride`` pixels of newly seen surface).
        max_points: at most this many Gaussians; the stride grows by one pixel until the count fits.
        depth_tolerance: relative depth difference under which a projected Gaussian covers a
            cell (same surface) — the ray test that deduplicates keyframes.
        scale_factor: in-plane standard deviation of a Gaussian in units of its cell's footprint.
        use_sparse: keep the SLAM map points that agree with the pseudo depth first.
        average_colours: colour each Gaussian with the mean over the keyframes that see it
            (:func:`arthrosplat.splat.dense_init.seen_colours`) instead of its own keyframe's cell colour.
    """

    stride: int = 2
    max_points: int = 60_000
    depth_tolerance: float = 0.05
    scale_factor: float = 1.0
    use_sparse: bool = True
    average_colours: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for values that cannot work."""
        if self.stride < 1:
            raise ConfigError(f"dense_init.stride must be ≥ 1, got {self.stride}")
        if self.max_points < 1:
            raise ConfigError(f"dense_init.max_points must be ≥ 1, got {self.max_points}")
        if not self.depth_tolerance > 0:
            raise ConfigError(f"dense_init.depth_tolerance must be > 0, got {self.depth_tolerance}")
        if not self.scale_factor > 0:
            raise ConfigError(f"dense_init.scale_factor must be > 0, got {self.scale_factor}")


@dataclass(frozen=True)
class DensifyConfig:
    """Options of adaptive density control (the rule: :class:`arthrosplat.splat.strategy.DensifyStrategy`).

    Defaults follow the authors' code where it states them (start 200, prune opacity 0.1,
    reset every 1000), gsplat's ``DefaultStrategy`` elsewhere.
    """

    prune_opa: float = 0.1
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    refine_start_iter: int = 200
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 1000
    max_gaussians: int = field(
        default=100_000,
        metadata=flag(
            "--max-gaussians", "densification stops growing at this many Gaussians (default: %(default)s)", metavar="N"
        ),
    )
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BudgetConfig:
    """Options of the fixed-budget policy (the rule: :class:`arthrosplat.splat.budget.BudgetStrategy`).

    ``budget``: the exact Gaussian count reached at the last refinement step (``TrainConfig``
    resolves it for the scene with ``schedule == "scene"`` before training; see :class:`SceneSchedule`).
    """

    budget: int = field(
        default=40_000,
        metadata=flag(
            "--budget", "Gaussian count the budget strategy reaches exactly (default: %(default)s)", metavar="N"
        ),
    )
    dead_opa: float = 0.005
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    refine_start_iter: int = 200
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class SceneSchedule:
    """A step count and a Gaussian budget scaled to the scene (``TrainConfig.schedule == "scene"``).

    ``steps = steps_per_view × views × detail_factor`` and ``budget = gaussians_per_kpx ×
    fov kilo-pixels × views^(1/2) × detail_factor``, each clipped to its range, where
    ``detail_factor = clip(√(detail / reference_detail), 1, max_detail_factor)``. The budget grows
    with the square root of the views because consecutive keyframes overlap: the surface seen
    grows slower than their number. Constants measured in ``docs/training.md`` ("Budget").
    """

    steps_per_view: float = 25.0
    min_steps: int = 600
    max_steps: int = 4000
    gaussians_per_kpx: float = 70.0
    min_budget: int = 5_000
    max_budget: int = 100_000
    reference_detail: float = 1.4e-3
    max_detail_factor: float = 2.5

    def detail_factor(self, detail: float) -> float:
        return float(min(max(math.sqrt(max(detail, 0.0) / self.reference_detail), 1.0), self.max_detail_factor))

    def steps(self, views: int, detail: float) -> int:
        raw = self.steps_per_view * views * self.detail_factor(detail)
        return int(min(max(round(raw), self.min_steps), self.max_steps))

    def budget(self, views: int, fov_pixels: int, detail: float) -> int:
        raw = self.gaussians_per_kpx * fov_pixels / 1000.0 * math.sqrt(max(views, 1)) * self.detail_factor(detail)
        return int(min(max(round(raw), self.min_budget), self.max_budget))


@dataclass(frozen=True)
class PhotometricConfig:
    """Shape and training of the photometric model (``splat/photometric.py``).

    Attributes:
        gamma: display gamma of the frames (pixel = linear^(1/gamma)); not learned.
        per_channel_gain: one exposure gain per colour channel instead of one per frame.
        profile_order: number of coefficients of the angular light profile polynomial.
        vignetting_order: number of coefficients of the vignetting polynomial in ρ².
        ambient: initial ambient floor ``k`` (0 < k < 1).
        falloff_power: exponent of the distance fall-off (2: inverse square; not learned).
        lr_gain: Adam learning rate of the log gains. lr_light: of the profile, vignetting and
            ambient parameters.
        smoothness: weight of the exposure smoothness regulariser (mean squared change of
            ``log g`` per frame between consecutive learned frames).
        colour_bias: learn a per-frame display-space colour offset ``b_f [3]`` (affine colour).
        bias_weight: weight of its regulariser towards identity, ``mean(b²)``.
    """

    gamma: float = 2.2
    per_channel_gain: bool = False
    profile_order: int = 2
    vignetting_order: int = 3
    ambient: float = 0.05
    falloff_power: float = 2.0
    lr_gain: float = 0.01
    lr_light: float = 0.005
    smoothness: float = 0.01
    colour_bias: bool = False
    bias_weight: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for values that cannot work."""
        if not self.gamma > 0:
            raise ConfigError(f"photometric gamma must be > 0, got {self.gamma}")
        if self.profile_order < 0 or self.vignetting_order < 0:
            raise ConfigError("photometric profile_order and vignetting_order must be ≥ 0")
        if not 0.0 < self.ambient < 1.0:
            raise ConfigError(f"photometric ambient must be in (0, 1), got {self.ambient}")


def _densify_default() -> DensifyConfig:
    return DensifyConfig(max_gaussians=40_000)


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
            ``scene_schedule``, resolved when the scene is loaded:
            :func:`arthrosplat.splat.train.resolve_schedule`).
        prune_floaters: also remove (default strategy) or relocate (budget) the Gaussians that
            other keyframes' pseudo depth sees through (``splat/visibility.py``).
        prune_unsupported: when training ends, remove the Gaussians no training keyframe supports
            by its rendered and pseudo depth (``splat/support.py``).
        depth_render: depth the geometric losses compare: ``"expected"`` (Σ wᵢ zᵢ / Σ wᵢ, the
            default, as the authors) or ``"plane"`` (ray–surfel plane depth, flat Gaussians only;
            unbiased on tilted surfaces, see ``arthrosplat.splat.rasterization``; measured in
            ``docs/training.md``).
    """

    iterations: int = field(
        default=1000,
        metadata=flag("--iterations", "optimisation steps, one keyframe each (default: %(default)s)", metavar="N"),
    )
    init: str = field(
        default="depth",
        metadata=flag(
            "--init",
            "initial Gaussians: depth = back-projected pseudo-depth maps (converges faster), "
            "dense = one per 2x2 pixels of surface, deduplicated across keyframes (splat/dense_init.py), "
            "sparse = the SLAM map points (the paper) (default: %(default)s)",
            choices=("depth", "dense", "sparse"),
        ),
    )
    init_points: int = field(
        default=20_000,
        metadata=flag(
            "--init-points",
            "at most this many Gaussians from the depth or the dense initialisation (default: %(default)s; "
            "dense: dense_init.max_points of the preset)",
            metavar="N",
        ),
    )
    dense_init: DenseInit = field(default_factory=DenseInit)
    init_opacity: float = 0.5
    min_confidence: float = 0.3
    sh_degree: int = field(
        default=1,
        metadata=flag(
            "--sh-degree",
            "highest spherical-harmonic degree of the colours (default: %(default)s)",
            choices=(0, 1, 2, 3),
        ),
    )
    sh_every: int = 250
    flat: bool = field(
        default=True,
        metadata=flag(
            "--flat",
            "flat Gaussians (surfels; normal = rotation z axis) (default: %(default)s)",
            negative="--no-flat",
            negative_help="full 3D Gaussians instead of surfels",
        ),
    )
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
    densify: DensifyConfig = field(default_factory=_densify_default)
    densify_until: float = 0.7
    strategy: str = field(
        default="default",
        metadata=flag(
            "--strategy",
            "who changes the set of Gaussians: default = 3DGS clone/split/prune up to --max-gaussians, "
            "budget = exactly --budget Gaussians, grown where the gradient is, dead ones relocated "
            "(3DGS-MCMC / Taming 3DGS; docs/training.md, 'Budget') (default: %(default)s)",
            choices=("default", "budget"),
        ),
    )
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    schedule: str = field(
        default="fixed",
        metadata=flag(
            "--schedule",
            "fixed = --iterations and --max-gaussians/--budget as given; scene = both scaled with the "
            "training keyframes, FOV pixels and image detail (default: %(default)s)",
            choices=("fixed", "scene"),
        ),
    )
    scene_schedule: SceneSchedule = field(default_factory=SceneSchedule)
    prune_floaters: bool = field(
        default=True,
        metadata=flag(
            "--prune-floaters",
            "remove (or, with --strategy budget, relocate) Gaussians that other keyframes' pseudo depth "
            "sees through (default: %(default)s)",
            negative="--no-prune-floaters",
            negative_help="keep floaters (see above)",
        ),
    )
    prune_unsupported: bool = field(
        default=True,
        metadata=flag(
            "--no-prune-unsupported",
            "keep the Gaussians that no training keyframe's rendered and pseudo depth supports when "
            "training ends (default: they are removed; docs/training.md)",
        ),
    )
    hold_every: int = 8
    eval_frames: int = 16
    checkpoint_every: int = field(
        default=200,
        metadata=flag(
            "--checkpoint-every",
            "steps between training checkpoints in RUN/splat/checkpoints (default: %(default)s)",
            metavar="N",
        ),
    )
    seed: int = field(
        default=0, metadata=flag("--train-seed", "training seed (default: %(default)s)", metavar="S", dest="train_seed")
    )
    device: str = field(
        default="auto",
        metadata=flag(
            "--device",
            "where to train: auto = CUDA (with gsplat) when present, else CPU (default: %(default)s)",
            choices=("auto", "cpu", "cuda"),
            dest="train_device",
        ),
    )
    backend: str = "auto"
    photometric: bool = field(
        default=True,
        metadata=flag(
            "--photometric",
            "model the scope's light (fall-off, cosine, angular profile), vignetting and per-frame "
            "exposure; splat.ply then holds evenly lit albedo and RUN/photometric.json the camera's "
            "look (docs/photometric.md) (default: %(default)s)",
            negative="--no-photometric",
            negative_help="plain 3DGS colours: no light, vignetting or exposure model",
        ),
    )
    photometric_config: PhotometricConfig = field(default_factory=PhotometricConfig)
    depth_render: str = "expected"

    def __post_init__(self) -> None:
        # One seed for the run: the strategy's split noise follows the training seed, also in the record.
        if self.densify.seed != self.seed:
            object.__setattr__(self, "densify", replace(self.densify, seed=self.seed))
        if self.budget.seed != self.seed:
            object.__setattr__(self, "budget", replace(self.budget, seed=self.seed))
        self._check_values()

    def _check_values(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for values that cannot work."""
        if self.iterations < 1:
            raise ConfigError(f"iterations (--iterations) must be ≥ 1, got {self.iterations}")
        if self.init not in ("depth", "dense", "sparse"):
            raise ConfigError(f"init must be 'depth', 'dense' or 'sparse', got {self.init!r}")
        self.dense_init.validate()
        if not 0 <= self.sh_degree <= 3:
            raise ConfigError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if not 0.0 < self.init_opacity < 1.0:
            raise ConfigError(f"init_opacity must be in (0, 1), got {self.init_opacity}")
        if self.hold_every < 2:
            raise ConfigError(f"hold_every must be ≥ 2, got {self.hold_every}")
        if self.depth_render not in ("expected", "plane"):
            raise ConfigError(f"depth_render must be 'expected' or 'plane', got {self.depth_render!r}")
        if self.depth_render == "plane" and not self.flat:
            raise ConfigError("depth_render 'plane' needs flat Gaussians (their z axis is the plane normal)")
        if self.strategy not in ("default", "budget"):
            raise ConfigError(f"strategy (--strategy) must be 'default' or 'budget', got {self.strategy!r}")
        if self.schedule not in ("fixed", "scene"):
            raise ConfigError(f"schedule (--schedule) must be 'fixed' or 'scene', got {self.schedule!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
        for name, value in (
            ("init_points (--init-points)", self.init_points),
            ("densify.max_gaussians (--max-gaussians)", self.densify.max_gaussians),
            ("budget.budget (--budget)", self.budget.budget),
        ):
            if value < 1:
                raise ConfigError(f"{name} must be at least 1, got {value}")
        if self.checkpoint_every < 0:
            raise ConfigError(f"checkpoint_every (--checkpoint-every) must be ≥ 0, got {self.checkpoint_every}")
        self.losses.validate()

    def validate(self) -> None:
        """The value checks of construction again, then what the machine must offer: the memory
        for the most Gaussians training may hold, and the device (``ArthrosplatError``)."""
        from arthrosplat.resources import check_memory

        self._check_values()
        most = max(self.init_points, self.dense_init.max_points, self.densify.max_gaussians, self.budget.budget)
        check_memory(
            most * GAUSSIAN_TRAINING_BYTES,
            f"training up to {most:,} Gaussians",
            "lower --max-gaussians, --init-points or --budget",
        )
        device_for(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        data = dict(data)
        losses = LossWeights(**data.pop("losses", {}))
        densify = DensifyConfig(**data.pop("densify", {}))
        budget = BudgetConfig(**data.pop("budget", {}))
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


def device_for(conf: TrainConfig) -> torch.device:
    """The torch device training runs on (imports torch)."""
    import torch

    if conf.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if conf.device == "cuda" and not torch.cuda.is_available():
        raise ArthrosplatError("device 'cuda' asked for but torch sees no CUDA device")
    return torch.device(conf.device)
