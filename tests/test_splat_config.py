"""The splat stage's options (``splat/config.py``): torch-free, validated when built, one flag per field."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.options import ConfigError, flagged_fields
from arthrosplat.splat.config import (
    BudgetConfig,
    DenseInit,
    DensifyConfig,
    LossWeights,
    PhotometricConfig,
    TrainConfig,
)


def test_importing_the_config_and_the_cli_loads_no_torch() -> None:
    code = (
        "import sys, argparse\n"
        "import arthrosplat.splat.config as config, arthrosplat.splat.cli as cli\n"
        "config.TrainConfig().to_dict()\n"
        "cli.add_train_arguments(argparse.ArgumentParser())\n"
        "print('torch' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: TrainConfig(iterations=0), r"iterations \(--iterations\) must be ≥ 1, got 0"),
        (lambda: TrainConfig(init="grid"), "init must be 'depth', 'dense' or 'sparse'"),
        (lambda: TrainConfig(depth_render="plane", flat=False), "depth_render 'plane' needs flat Gaussians"),
        (lambda: TrainConfig(densify=DensifyConfig(max_gaussians=0)), r"densify.max_gaussians \(--max-gaussians\)"),
        (lambda: TrainConfig(budget=BudgetConfig(budget=0)), r"budget.budget \(--budget\) must be at least 1"),
        (lambda: TrainConfig(checkpoint_every=-1), r"checkpoint_every \(--checkpoint-every\) must be ≥ 0"),
        (lambda: LossWeights(opacity=-1.0), r"losses.opacity \(--opacity-weight\) must be ≥ 0"),
        (lambda: LossWeights(robust_percentile=1.0), r"losses.robust_percentile \(--robust-percentile\)"),
        (lambda: DenseInit(stride=0), "dense_init.stride must be ≥ 1, got 0"),
        (lambda: PhotometricConfig(ambient=1.0), r"photometric ambient must be in \(0, 1\)"),
    ],
)
def test_every_config_refuses_values_that_cannot_work_when_it_is_built(build, message) -> None:
    with pytest.raises(ConfigError, match=message) as caught:
        build()
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, ArthrosplatError)


def test_replace_validates_too_and_the_strategy_seeds_follow_the_training_seed() -> None:
    conf = replace(TrainConfig(), seed=7)
    assert conf.densify.seed == conf.budget.seed == 7
    with pytest.raises(ConfigError, match="sh_degree must be 0..3"):
        replace(conf, sh_degree=4)


def test_validate_checks_the_machine_after_the_values(monkeypatch) -> None:
    import arthrosplat.resources

    TrainConfig(device="cpu").validate()
    monkeypatch.setattr(arthrosplat.resources, "physical_memory_bytes", lambda: 1 << 20)
    with pytest.raises(ArthrosplatError, match="lower --max-gaussians, --init-points or --budget"):
        TrainConfig(device="cpu").validate()


def test_a_config_round_trips_through_its_dict() -> None:
    conf = TrainConfig(iterations=5, losses=LossWeights(opacity=0.01), densify=DensifyConfig(max_gaussians=9))
    assert TrainConfig.from_dict(conf.to_dict()) == conf


def test_the_strategies_take_their_options_from_the_configs() -> None:
    from arthrosplat.splat.budget import BudgetStrategy
    from arthrosplat.splat.strategy import DensifyStrategy
    from arthrosplat.splat.train import strategy_for

    conf = TrainConfig(iterations=100, densify_until=0.5)
    strategy = strategy_for(conf)
    assert isinstance(strategy, DensifyStrategy) and strategy.refine_stop_iter == 50
    assert strategy.max_gaussians == conf.densify.max_gaussians == 40_000
    budget = strategy_for(replace(conf, strategy="budget", budget=BudgetConfig(budget=123)))
    assert isinstance(budget, BudgetStrategy) and budget.budget == 123 and budget.refine_stop_iter == 50


def test_each_training_flag_is_declared_once_on_its_field() -> None:
    flags = [option.name for cls in (TrainConfig, LossWeights, DensifyConfig, BudgetConfig)
             for _, option in flagged_fields(cls)]
    assert len(flags) == len(set(flags))
    assert {"--iterations", "--max-gaussians", "--budget", "--opacity-weight", "--train-seed"} <= set(flags)
