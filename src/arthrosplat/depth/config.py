"""The depth stage's settings, each with the command-line flag that sets it (torch-free).

:class:`DepthConfig` and :class:`StereoConfig` validate themselves when built
(:class:`~arthrosplat.options.ConfigError`); ``depth/cli.py`` generates the ``depth`` command's
options and ``reconstruct``'s depth options (variant :data:`PIPELINE`) from the fields' metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from arthrosplat.options import ConfigError, flag

DEFAULT_MODEL = "depth-anything/Depth-Anything-V2-Small-hf"
ESTIMATORS = ("auto", "depth-anything", "stereo")
SCALE_MODELS = ("affine-disparity", "reciprocal")
SCALE_LOSSES = ("trimmed", "huber", "l2")
#: The flags' variant of the whole-pipeline commands (``reconstruct``, ``batch``): ``--depth-model``.
PIPELINE = "reconstruct"


@dataclass(frozen=True)
class StereoConfig:
    """Plane-sweep settings.

    ``planes``: depth hypotheses; ``window``: NCC box size (pixels, odd); ``sources``: neighbour
    keyframes per reference; ``best_k``: sources averaged per pixel (the best-matching ones);
    ``min_baseline_ratio``: smallest baseline / median depth for a source; ``range_margin``: the
    inverse-depth range of the SLAM points is widened by this share at each end;
    ``median``: median filter size (0, 3 or 5) applied to each depth map before the multi-view check;
    ``consistency_tolerance``: relative depth difference accepted by the multi-view check;
    ``min_ncc``, ``good_ncc``: NCC mapped linearly to a 0..1 matching confidence between these;
    ``guide_radius``, ``guide_eps``: each plane's cost is aggregated by a guided filter (He et al.)
    of this radius (pixels; 0 = none) with the reference grey image as guide and this
    regularisation (on 0..1 intensities), so that a window does not average across a depth step
    whose two sides look different (foreground fattening, see ``docs/depth.md``).
    """

    planes: int = field(default=64, metadata=flag("--planes", "stereo: depth planes swept (default: %(default)s)"))
    window: int = 5
    sources: int = field(
        default=6, metadata=flag("--sources", "stereo: neighbouring keyframes per keyframe (default: %(default)s)")
    )
    best_k: int = 2
    guide_radius: int = 4
    guide_eps: float = 1e-3
    min_baseline_ratio: float = 0.02
    range_margin: float = 0.3
    median: int = 5
    consistency_tolerance: float = 0.05
    min_ncc: float = 0.3
    good_ncc: float = 0.8

    def __post_init__(self) -> None:
        for name, value, low in (("planes", self.planes, 3), ("sources", self.sources, 1)):
            if value < low:
                raise ConfigError(f"{name} must be at least {low}, got {value}")


@dataclass(frozen=True)
class DepthConfig:
    """Settings of the depth stage.

    Attributes:
        estimator: ``"auto"`` (Depth Anything when its weights load, else stereo with a logged note),
            ``"depth-anything"`` or ``"stereo"``.
        model: Depth Anything weights — a ``save_pretrained`` folder or a hub id in the HF cache.
        device: torch device for Depth Anything (``"auto"``: CUDA when available).
        batch_size: images per Depth Anything forward pass.
        allow_download: let ``transformers`` download a hub id that is not cached.
        scale_model: ``"affine-disparity"`` (``1/D = A d + B``, default: exact for an affine-invariant
            disparity network, best measured) or ``"reciprocal"`` (the paper's ``D = A/d + B``).
        scale_loss: ``"trimmed"`` (default, best measured), ``"huber"`` or the paper's ``"l2"``
            (see :mod:`arthrosplat.depth.scale`).
        normalise_disparity: min–max normalise disparity to 0..1 in the field of view before the fit,
            as the paper does; off by default like the authors' fork (measured worse with the
            reciprocal model, no effect on the affine one). See ``docs/depth.md``.
        min_points: SLAM points a keyframe needs for its own fit; fewer → the nearest good keyframe's
            ``A, B`` are used and the keyframe is flagged.
        min_confidence: depth with lower confidence is not measured: 0 (invalid) unless filled.
        fill_radius: holes of the field of view are filled from measured depth up to this share
            of the image width away (joint-bilateral, ``depth/fill.py``); their confidence is
            written below ``min_confidence``. 0: no filling.
        normals_refine: D2NT's smallest-Laplacian refinement.
        normals_sharpness: soft-min sharpness of D2NT's discontinuity-aware gradients.
        normals_smoothing: Gaussian sigma (pixels) on inverse depth before the normals; ``None``: 3 for
            depth estimators (stereo depth is noisy per pixel), 0 for disparity networks (smooth).
        stereo: plane-sweep settings.
        refine: after the scale recovery, refine the keyframes jointly with their dense depth
            (``arthrosplat.depth.refine``, issue 26) and write each keyframe's depth through the
            per-keyframe correction it finds; SLAM's poses and map are not rewritten (they are the
            slam stage's). Off by default: measured neutral on the stereo depth of well-tracked
            trials (``docs/depth.md``, *Pose-and-depth refinement*). Recorded in the stage's
            configuration only when on.
    """

    estimator: str = field(
        default="auto",
        metadata=flag(
            "--estimator",
            "auto: Depth Anything when its weights load, else weight-free plane-sweep stereo; "
            "depth-anything: fail when the weights are missing; stereo: multi-view plane sweep on the SLAM poses "
            "(default: %(default)s)",
            choices=ESTIMATORS,
            variants={
                PIPELINE: {
                    "help": "pseudo-depth estimator: auto = Depth Anything when its weights load, else weight-free "
                    "plane-sweep stereo (default: %(default)s)"
                }
            },
        ),
    )
    model: str = field(
        default=DEFAULT_MODEL,
        metadata=flag(
            "--model",
            "Depth Anything weights: a folder saved with save_pretrained (model + image processor) or a hub id "
            "already in the Hugging Face cache (default: %(default)s)",
            metavar="PATH_OR_ID",
            variants={
                PIPELINE: {
                    "name": "--depth-model",
                    "dest": "depth_model",
                    "help": "Depth Anything weights: a save_pretrained folder or a cached hub id "
                    "(default: %(default)s)",
                }
            },
        ),
    )
    device: str = field(
        default="auto",
        metadata=flag(
            "--device", "torch device for Depth Anything: auto, cpu, cuda, cuda:1 ... (default: %(default)s)"
        ),
    )
    batch_size: int = field(
        default=4, metadata=flag("--batch-size", "images per Depth Anything forward pass (default: %(default)s)")
    )
    allow_download: bool = field(
        default=False,
        metadata=flag(
            "--allow-download", "let transformers download --model when it is not in the cache (needs internet)"
        ),
    )
    scale_model: str = field(
        default="affine-disparity",
        metadata=flag(
            "--scale-model",
            "affine-disparity: 1/D = A*d + B (exact for an affine-invariant disparity "
            "network); reciprocal: the paper's D = A/d + B (default: %(default)s)",
            choices=SCALE_MODELS,
        ),
    )
    scale_loss: str = field(
        default="trimmed",
        metadata=flag(
            "--scale-loss",
            "objective of the per-keyframe fit: trimmed (best 80%% of relative residuals), "
            "huber on relative residuals, or the paper's plain l2 (default: %(default)s)",
            choices=SCALE_LOSSES,
        ),
    )
    normalise_disparity: bool = field(
        default=False,
        metadata=flag(
            "--normalise",
            "normalise disparity to 0..1 before the fit, as the paper does (default off, as the "
            "authors' fork; measured worse with the reciprocal model)",
            dest="normalise",
        ),
    )
    min_points: int = field(
        default=20,
        metadata=flag("--min-points", "SLAM points a keyframe needs for its own scale fit (default: %(default)s)"),
    )
    min_confidence: float = field(
        default=0.5,
        metadata=flag(
            "--min-confidence",
            "depth below this confidence is not measured: written as 0 = invalid unless filled (default: %(default)s)",
            unit="share",
        ),
    )
    fill_radius: float = field(
        default=0.03,
        metadata=flag(
            "--fill-radius",
            "fill holes from measured depth up to this share of the image width away (image-guided "
            "plane fit; filled pixels get a confidence below --min-confidence); 0: no filling "
            "(default: %(default)s)",
            unit="share",
        ),
    )
    normals_refine: bool = field(
        default=False,
        metadata=flag("--refine-normals", "apply D2NT's smallest-Laplacian refinement", dest="refine_normals"),
    )
    normals_sharpness: float = 20.0
    normals_smoothing: float | None = None
    stereo: StereoConfig = field(default_factory=StereoConfig)
    refine: bool = False

    def __post_init__(self) -> None:
        self._check_values()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for options or a device that cannot work
        (before any file changes); construction checked the options already (the stereo ones in
        :class:`StereoConfig`), this adds the device."""
        self._check_values()
        if self.estimator != "stereo" and self.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise ConfigError(f"device {self.device!r} asked for but torch sees no CUDA device")

    def _check_values(self) -> None:
        choices = {"estimator": ESTIMATORS, "scale_model": SCALE_MODELS, "scale_loss": SCALE_LOSSES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name, value, low in (("batch_size", self.batch_size, 1), ("min_points", self.min_points, 3)):
            if value < low:
                raise ConfigError(f"{name} must be at least {low}, got {value}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ConfigError(f"min_confidence must be within 0..1, got {self.min_confidence}")
        if not 0.0 <= self.fill_radius <= 0.5:
            raise ConfigError(f"fill_radius must be within 0..0.5 of the image width, got {self.fill_radius}")
        if self.normals_smoothing is not None and not self.normals_smoothing >= 0:
            raise ConfigError(f"normals_smoothing must be ≥ 0, got {self.normals_smoothing}")
