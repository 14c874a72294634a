"""``arthrosplat splat RUN``: train the 3D Gaussians of a run alone, and the training options
that ``reconstruct`` and ``batch`` share (:func:`add_train_arguments`, :func:`train_config_from_args`).

Every option but ``--quality`` and ``--losses`` is the flag declared on its field in
``splat/config.py`` (torch-free, so ``arthrosplat --help`` stays instant); the trainer loads in :func:`run`.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

from arthrosplat.options import add_config_arguments, config_from_args


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the training options (``--iterations``, ``--init``, ``--flat/--no-flat`` …) to ``parser``.

    Their defaults are lazy (:class:`arthrosplat.options.Default`): ``--help`` shows
    ``TrainConfig()``'s, and a value left alone keeps the ``--quality`` preset's.
    """
    from arthrosplat.splat.config import BudgetConfig, DensifyConfig, LossWeights, TrainConfig

    base = TrainConfig()
    group = parser.add_argument_group("training (splat stage)")
    group.add_argument(
        "--quality",
        choices=("fast", "default", "high", "gpu"),
        default=None,
        help="preset of steps and Gaussian counts (splat/presets.py; time and PSNR of each in "
        "docs/training.md); the options below override it; gpu = gsplat on CUDA, 30 000 steps (default: default)",
    )
    add_config_arguments(group, TrainConfig, names=("iterations", "init", "init_points"), defaults=base, lazy=True)
    add_config_arguments(group, DensifyConfig, names=("max_gaussians",), defaults=base.densify, lazy=True)
    add_config_arguments(group, TrainConfig, names=("strategy",), defaults=base, lazy=True)
    add_config_arguments(group, BudgetConfig, names=("budget",), defaults=base.budget, lazy=True)
    shape_names = ("schedule", "prune_floaters", "prune_unsupported", "sh_degree", "flat")
    add_config_arguments(group, TrainConfig, names=shape_names, defaults=base, lazy=True)
    group.add_argument(
        "--losses",
        default=None,
        metavar="TERMS",
        help="comma-separated loss terms to keep besides the photometric one, from depth, "
        "consistency, normal, smoothness, opacity; 'none' for photometric only "
        "(default: all, weights in docs/training.md; the opacity term's default weight is 0)",
    )
    add_config_arguments(group, LossWeights, names=("opacity", "robust_percentile"), defaults=base.losses, lazy=True)
    run_names = ("checkpoint_every", "seed", "device", "photometric")
    add_config_arguments(group, TrainConfig, names=run_names, defaults=base, lazy=True)


def train_config_from_args(args: argparse.Namespace) -> Any:
    """A :class:`arthrosplat.splat.config.TrainConfig` from :func:`add_train_arguments`'s options:
    the ``--quality`` preset, with every option the user gave (``--init-points`` bounds the dense
    initialisation too), validated with the machine's memory and device."""
    from arthrosplat.options import given
    from arthrosplat.splat.config import BudgetConfig, DensifyConfig, LossWeights, TrainConfig
    from arthrosplat.splat.presets import preset_config

    conf = preset_config(getattr(args, "quality", None) or "default")
    losses = conf.losses if args.losses is None else replace(conf.losses, **losses_kept(args.losses))
    dense_init = conf.dense_init
    if given(getattr(args, "init_points", None)) is not None:
        dense_init = replace(conf.dense_init, max_points=args.init_points)
    conf = config_from_args(
        TrainConfig,
        args,
        base=conf,
        losses=config_from_args(LossWeights, args, base=losses),
        densify=config_from_args(DensifyConfig, args, base=conf.densify),
        budget=config_from_args(BudgetConfig, args, base=conf.budget),
        dense_init=dense_init,
    )  # the strategy's seed follows ``seed`` (TrainConfig.__post_init__)
    conf.validate()
    return conf


def losses_kept(terms: str) -> dict[str, float]:
    """The :class:`~arthrosplat.splat.config.LossWeights` overrides of ``--losses TERMS``."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.splat.config import LOSS_TERMS, losses_without

    keep = set() if terms.strip() == "none" else {t.strip() for t in terms.split(",") if t.strip()}
    unknown = keep - set(LOSS_TERMS)
    if unknown:
        raise ArthrosplatError(
            f"--losses: unknown term(s) {', '.join(sorted(unknown))}; choose from {', '.join(LOSS_TERMS)} or 'none'"
        )
    return losses_without(keep)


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
    from arthrosplat.splat.stage import main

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
