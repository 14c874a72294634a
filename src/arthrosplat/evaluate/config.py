"""Settings of the evaluation stage, each user-facing one declared once with its flag.

Free of heavy imports (no numpy, no torch): ``arthrosplat evaluate --help`` builds its parser from
the field metadata here (:mod:`arthrosplat.options`), and ``evaluate/command.py`` turns the parsed
flags back into an :class:`EvaluateConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from arthrosplat.options import ConfigError, flag

#: The optional parts of ``arthrosplat evaluate``, in report order (``--skip-PART`` each).
PARTS = ("geometry", "images", "trajectory", "measurement", "annotation", "baseline")

#: Optical flows of the annotation baseline (``evaluate.annotation.propagate_by_flow``).
FLOWS = ("dis", "farneback")


@dataclass(frozen=True)
class EvaluateConfig:
    """What to evaluate and how (recorded in ``eval/evaluation.json`` and the stage record).

    Frozen: derive a variant with ``dataclasses.replace(conf, field=value)``. Construction
    validates (:meth:`validate`), raising :class:`~arthrosplat.options.ConfigError`.

    Attributes:
        gt_dir: the ground-truth folder (``OUT/gt`` of the phantom).
        pairs: random pixel pairs of the measurement protocol.
        structure: structure name (``labels.json``) for the annotation protocol.
        seed: seeds surface sampling, pixel pairs and subsampling.
        skip: parts not to compute (``geometry``, ``images``, ``trajectory``, ``measurement``,
            ``annotation``, ``baseline``).
        icp: refine the alignment by ICP (else the trajectory Sim(3) alone).
        icp_scale: let ICP change the trajectory's scale too (symmetric, needs GT depth).
        anchor_weight: weight of the camera-centre pairs in the ICP relative to the cloud's pairs.
        trim_fraction: share of closest pairs ICP keeps each iteration.
        gt_samples: points sampled on the GT mesh for ICP.
        icp_points: reconstructed points used by ICP (subsampled).
        max_points: reconstructed points whose surface distance is computed (subsampled).
        seen_samples: GT-surface samples in view (from GT depth) for completeness / symmetric Hausdorff.
        completeness_mm: distance under which a seen GT sample counts as reconstructed.
        min_structure_pixels: a frame shows the structure when its GT mask has this many pixels.
        seed_pixels: the annotation's seed frame is the first registered one where the structure
            covers this many pixels (``None``: ``min_structure_pixels``).
        flow: optical flow of the annotation baseline (``dis`` or ``farneback``).
        side_by_side: how many held-out frames get a GT | render | error image.
        accept_flagged_alignment: let ``measure`` take its mm from an alignment that the checks
            flagged (recorded in ``alignment.json``; without it such an alignment gives no scale).
    """

    # The field order is the order of ``config`` in eval/evaluation.json and the stage record;
    # the command line lists the flags in its own order (``evaluate/command.py``).
    gt_dir: str
    pairs: int = field(
        default=500,
        metadata=flag(
            "--pairs", "random pixel pairs for the measurement protocol (default 500, as the paper)", metavar="N"
        ),
    )
    structure: str = field(
        default="acl",
        metadata=flag(
            "--structure",
            "structure annotated from one seed mask, a name from GT_DIR/labels.json (default acl)",
            metavar="NAME",
        ),
    )
    seed: int = field(default=0, metadata=flag("--seed", "seed of every random choice (default 0)"))
    skip: tuple[str, ...] = ()
    icp: bool = field(
        default=True,
        metadata=flag(
            "--no-icp", "align with the trajectories' Sim(3) only (needs a GT trajectory)", dest="no_icp", inverse=True
        ),
    )
    icp_scale: bool = field(
        default=False,
        metadata=flag(
            "--icp-scale",
            "let ICP also change the trajectory's scale (symmetric ICP with the seen GT surface; "
            "biased for incomplete or noisy clouds, see docs/evaluation.md); default: rigid ICP",
        ),
    )
    accept_flagged_alignment: bool = field(
        default=False,
        metadata=flag(
            "--accept-flagged-alignment",
            "let measure report mm from this alignment even when its checks flag it (recorded in "
            "RUN/eval/alignment.json); default: a flagged alignment gives no scale",
        ),
    )
    anchor_weight: float = 1.0
    trim_fraction: float = field(
        default=0.9,
        metadata=flag(
            "--trim",
            "share of closest correspondences ICP keeps each iteration (default 0.9)",
            metavar="F",
            dest="trim",
            unit="share",
        ),
    )
    gt_samples: int = 300_000
    icp_points: int = 20_000
    max_points: int = 200_000
    seen_samples: int = 100_000
    completeness_mm: float = 2.0
    min_structure_pixels: int = 50
    seed_pixels: int | None = field(
        default=None,
        metadata=flag(
            "--seed-pixels",
            "seed the annotation on the first registered frame where the structure covers at least N px "
            "(default: the least a frame must show to be scored, 50)",
            metavar="N",
            unit="px",
        ),
    )
    flow: str = field(
        default="dis", metadata=flag("--flow", "optical flow of the annotation baseline (default dis)", choices=FLOWS)
    )
    side_by_side: int = 4

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for a setting that cannot work."""
        unknown = [part for part in self.skip if part not in PARTS]
        if unknown:
            raise ConfigError(f"unknown part(s) to skip: {', '.join(unknown)}; parts are {', '.join(PARTS)}")
        if self.pairs < 1:
            raise ConfigError(f"--pairs must be at least 1, got {self.pairs}")
        if not 0.1 <= self.trim_fraction <= 1.0:
            raise ConfigError(f"--trim must be within 0.1..1, got {self.trim_fraction}")
        if self.flow not in FLOWS:
            raise ConfigError(f"unknown optical flow {self.flow!r}; use dis or farneback")
        if self.seed_pixels is not None and self.seed_pixels < 1:
            raise ConfigError(f"--seed-pixels must be at least 1, got {self.seed_pixels}")


@dataclass(frozen=True)
class TrajectoryEvalConfig:
    """Settings of ``arthrosplat evaluate-trajectory`` (``trajectory.evaluate_trajectory``'s keywords).

    Attributes:
        unit: length unit of the ground truth, reported with every length.
        max_time_diff: largest timestamp difference (s) for two poses to be associated.
    """

    unit: str = field(
        default="mm",
        metadata=flag(
            "--unit",
            "length unit of the ground truth, reported with every length (default: %(default)s, the phantom's)",
        ),
    )
    max_time_diff: float = field(
        default=1e-3,
        metadata=flag(
            "--max-time-diff",
            "largest timestamp difference in seconds for two poses to be associated (default: %(default)s)",
            metavar="S",
            unit="s",
        ),
    )
