"""``arthrosplat splat RUN``: train the 3D Gaussians of a run alone, and the training options
that ``reconstruct`` shares (:func:`add_train_arguments`, :func:`train_config_from_args`).

Only argparse is imported here; the trainer loads in :func:`run`.
"""

from __future__ import annotations

import argparse
from typing import Any


class TrainDefault:
    """An option left at :class:`~arthrosplat.splat.train.TrainConfig`'s default ``field`` (dotted).

    Shown by ``--help`` as that default, which is looked up only then: ``splat/train.py`` imports
    torch, which building the parser for ``arthrosplat --help`` must not.
    """

    def __init__(self, field: str) -> None:
        self.field = field

    def __str__(self) -> str:
        from arthrosplat.splat.train import TrainConfig

        value: Any = TrainConfig()
        for part in self.field.split("."):
            value = getattr(value, part)
        return str(value)


def given(value: Any) -> Any:
    """An option's value as the user gave it, or ``None`` when it was left at its default."""
    return None if isinstance(value, TrainDefault) else value


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the training options (``--iterations``, ``--init``, ``--flat/--no-flat`` …) to ``parser``."""
    D = TrainDefault
    group = parser.add_argument_group("training (splat stage)")
    group.add_argument(
        "--quality",
        choices=("fast", "default", "high", "gpu"),
        default=None,
        help="preset of steps and Gaussian counts (splat/presets.py; time and PSNR of each in "
        "docs/training.md); the options below override it; gpu = gsplat on CUDA, 30 000 steps (default: default)",
    )
    group.add_argument(
        "--iterations",
        type=int,
        default=D("iterations"),
        metavar="N",
        help="optimisation steps, one keyframe each (default: %(default)s)",
    )
    group.add_argument(
        "--init",
        choices=("depth", "dense", "sparse"),
        default=D("init"),
        help="initial Gaussians: depth = back-projected pseudo-depth maps (converges faster), "
        "dense = one per 2x2 pixels of surface, deduplicated across keyframes (splat/dense_init.py), "
        "sparse = the SLAM map points (the paper) (default: %(default)s)",
    )
    group.add_argument(
        "--init-points",
        type=int,
        default=D("init_points"),
        metavar="N",
        help="at most this many Gaussians from the depth or the dense initialisation (default: %(default)s; "
        "dense: dense_init.max_points of the preset)",
    )
    group.add_argument(
        "--max-gaussians",
        type=int,
        default=D("densify.max_gaussians"),
        metavar="N",
        help="densification stops growing at this many Gaussians (default: %(default)s)",
    )
    _add_strategy_arguments(group)
    group.add_argument(
        "--sh-degree",
        type=int,
        default=D("sh_degree"),
        choices=(0, 1, 2, 3),
        help="highest spherical-harmonic degree of the colours (default: %(default)s)",
    )
    group.add_argument(
        "--flat",
        dest="flat",
        action="store_true",
        default=D("flat"),
        help="flat Gaussians (surfels; normal = rotation z axis) (default: %(default)s)",
    )
    group.add_argument("--no-flat", dest="flat", action="store_false", help="full 3D Gaussians instead of surfels")
    group.add_argument(
        "--losses",
        default=None,
        metavar="TERMS",
        help="comma-separated loss terms to keep besides the photometric one, from depth, "
        "consistency, normal, smoothness, opacity; 'none' for photometric only "
        "(default: all, weights in docs/training.md; the opacity term's default weight is 0)",
    )
    group.add_argument(
        "--opacity-weight",
        type=float,
        default=D("losses.opacity"),
        metavar="W",
        help="weight of the opacity regulariser exp(-(o-0.5)^2/0.05) (default: %(default)s, measured "
        "better than the paper's 0.01)",
    )
    group.add_argument(
        "--robust-percentile",
        type=float,
        default=D("losses.robust_percentile"),
        metavar="P",
        help="robust mask against transient content (instruments, debris): pixels whose residual "
        "exceeds a running P-th percentile (0..1, e.g. 0.9) get no weight after a warm-up "
        "(default: %(default)s = off, see docs/training.md for why)",
    )
    group.add_argument(
        "--checkpoint-every",
        type=int,
        default=D("checkpoint_every"),
        metavar="N",
        help="steps between training checkpoints in RUN/splat/checkpoints (default: %(default)s)",
    )
    group.add_argument(
        "--train-seed", type=int, default=D("seed"), metavar="S", help="training seed (default: %(default)s)"
    )
    group.add_argument(
        "--device",
        dest="train_device",
        choices=("auto", "cpu", "cuda"),
        default=D("device"),
        help="where to train: auto = CUDA (with gsplat) when present, else CPU (default: %(default)s)",
    )
    group.add_argument(
        "--photometric",
        dest="photometric",
        action="store_true",
        default=D("photometric"),
        help="model the scope's light (fall-off, cosine, angular profile), vignetting and per-frame "
        "exposure; splat.ply then holds evenly lit albedo and RUN/photometric.json the camera's "
        "look (docs/photometric.md) (default: %(default)s)",
    )
    group.add_argument(
        "--no-photometric",
        dest="photometric",
        action="store_false",
        help="plain 3DGS colours: no light, vignetting or exposure model",
    )


def _add_strategy_arguments(group: argparse._ArgumentGroup) -> None:
    """The options of who changes the set of Gaussians and how many steps and Gaussians there are."""
    D = TrainDefault
    group.add_argument(
        "--strategy",
        choices=("default", "budget"),
        default=D("strategy"),
        help="who changes the set of Gaussians: default = 3DGS clone/split/prune up to --max-gaussians, "
        "budget = exactly --budget Gaussians, grown where the gradient is, dead ones relocated "
        "(3DGS-MCMC / Taming 3DGS; docs/training.md, 'Budget') (default: %(default)s)",
    )
    group.add_argument(
        "--budget",
        type=int,
        default=D("budget.budget"),
        metavar="N",
        help="Gaussian count the budget strategy reaches exactly (default: %(default)s)",
    )
    group.add_argument(
        "--schedule",
        choices=("fixed", "scene"),
        default=D("schedule"),
        help="fixed = --iterations and --max-gaussians/--budget as given; scene = both scaled with the "
        "training keyframes, FOV pixels and image detail (default: %(default)s)",
    )
    group.add_argument(
        "--prune-floaters",
        dest="prune_floaters",
        action="store_true",
        default=D("prune_floaters"),
        help="remove (or, with --strategy budget, relocate) Gaussians that other keyframes' pseudo depth "
        "sees through (default: %(default)s)",
    )
    group.add_argument(
        "--no-prune-floaters", dest="prune_floaters", action="store_false", help="keep floaters (see above)"
    )
    group.add_argument(
        "--no-prune-unsupported",
        dest="prune_unsupported",
        action="store_false",
        default=D("prune_unsupported"),
        help="keep the Gaussians that no training keyframe's rendered and pseudo depth supports when "
        "training ends (default: they are removed; docs/training.md)",
    )


LOSS_TERMS = ("depth", "consistency", "normal", "smoothness", "opacity")


def losses_without(keep: set[str]) -> dict[str, float]:
    """The ``LossWeights`` overrides that switch off every term not in ``keep``."""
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


def train_config_from_args(args: argparse.Namespace) -> Any:
    """A :class:`arthrosplat.splat.train.TrainConfig` from :func:`add_train_arguments`'s options."""
    from dataclasses import replace

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.splat.presets import preset_config

    conf = preset_config(getattr(args, "quality", None) or "default")
    changes: dict[str, Any] = {}
    for option, name in (
        ("iterations", "iterations"),
        ("init", "init"),
        ("init_points", "init_points"),
        ("sh_degree", "sh_degree"),
        ("flat", "flat"),
        ("checkpoint_every", "checkpoint_every"),
        ("train_seed", "seed"),
        ("train_device", "device"),
        ("photometric", "photometric"),
        ("strategy", "strategy"),
        ("schedule", "schedule"),
        ("prune_floaters", "prune_floaters"),
        ("prune_unsupported", "prune_unsupported"),
    ):
        value = given(getattr(args, option, None))
        if value is not None:
            changes[name] = value
    if args.losses is not None:
        keep = set() if args.losses.strip() == "none" else {t.strip() for t in args.losses.split(",") if t.strip()}
        unknown = keep - set(LOSS_TERMS)
        if unknown:
            raise ArthrosplatError(
                f"--losses: unknown term(s) {', '.join(sorted(unknown))}; choose from {', '.join(LOSS_TERMS)} or 'none'"
            )
        changes["losses"] = replace(conf.losses, **losses_without(keep))
    if given(getattr(args, "opacity_weight", None)) is not None:
        changes["losses"] = replace(changes.get("losses", conf.losses), opacity=args.opacity_weight)
    if given(getattr(args, "robust_percentile", None)) is not None:
        changes["losses"] = replace(changes.get("losses", conf.losses), robust_percentile=args.robust_percentile)
    if given(getattr(args, "init_points", None)) is not None:
        changes["dense_init"] = replace(conf.dense_init, max_points=args.init_points)
    if given(args.max_gaussians) is not None:
        changes["densify"] = replace(conf.densify, max_gaussians=args.max_gaussians)
    if given(getattr(args, "budget", None)) is not None:
        changes["budget"] = replace(conf.budget, budget=args.budget)
    conf = replace(conf, **changes)  # the strategy's seed follows ``seed`` (TrainConfig.__post_init__)
    conf.validate()
    return conf


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "splat",
        help="train the 3D Gaussian model of a run (after `depth`); export splat.ply and points.ply",
        description=(
            "Train 3D Gaussians on the run's keyframes with the paper's losses (photometric L1 + D-SSIM, "
            "pseudo-depth L1, depth-normal consistency, normal prior and smoothness, opacity regulariser), "
            "holding out every 8th keyframe and some non-keyframes for evaluation. Writes RUN/splat.ply "
            "(standard 3DGS PLY), RUN/points.ply (opaque Gaussian centres), RUN/splat/renders/ (held-out "
            "frames: input | render) and RUN/splat/train.json. An interrupted training continues from its "
            "last checkpoint; a finished one with the same options is kept unless --force."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder with finished ingest, slam and depth stages")
    add_train_arguments(parser)
    parser.add_argument(
        "--force", action="store_true", help="train from scratch even if the stage finished or has checkpoints"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.train import main

    root = Path(args.run)
    if not root.is_dir():
        raise ArthrosplatError(f"run folder {root} does not exist")
    summary = main(train_config_from_args(args), RunPaths(root), force=args.force)
    print(
        f"splat: {summary['gaussians']} Gaussians after {summary['iterations']} iterations; train PSNR "
        f"{summary['train_psnr']:.2f} SSIM {summary['train_ssim']:.3f}; held-out PSNR "
        f"{_fmt(summary['heldout_psnr'], 2)} SSIM {_fmt(summary['heldout_ssim'], 3)} -> {root / 'splat.ply'}"
    )
    return 0


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"
