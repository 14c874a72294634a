"""The evaluation's settings (``evaluate/config.py``) and records (``evaluate/run_alignment.py``): validated on
construction, flags from the fields, JSON keys in one order whichever way the alignment went."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.config import PARTS, EvaluateConfig, TrajectoryEvalConfig
from arthrosplat.options import ConfigError


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"skip": ("geometry", "colour")}, "unknown part"),
        ({"pairs": 0}, "--pairs"),
        ({"trim_fraction": 0.05}, "--trim"),
        ({"flow": "lk"}, "optical flow"),
        ({"seed_pixels": 0}, "--seed-pixels"),
    ],
)
def test_a_setting_that_cannot_work_fails_when_the_config_is_built(change, message) -> None:
    with pytest.raises(ConfigError, match=message) as caught:
        EvaluateConfig(gt_dir="gt", **change)
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, ArthrosplatError)
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(EvaluateConfig(gt_dir="gt"), **change)


def test_the_stage_protocol_still_checks_a_config() -> None:
    from arthrosplat.run import check_config

    EvaluateConfig(gt_dir="gt", skip=PARTS).validate()
    check_config(EvaluateConfig(gt_dir="gt", skip=PARTS))  # seed_pixels=None: a count, not a seed
    with pytest.raises(ArthrosplatError, match="seed"):
        check_config(EvaluateConfig(gt_dir="gt", seed=-1))


def _parse(argv: list[str], monkeypatch) -> EvaluateConfig:
    """The config ``arthrosplat evaluate RUN --gt GT ARGV`` hands to the stage."""
    import arthrosplat.evaluate.stage as stage
    from arthrosplat.evaluate import command

    parser = argparse.ArgumentParser()
    command.register(parser.add_subparsers(dest="command"))
    captured: list[EvaluateConfig] = []
    monkeypatch.setattr(stage, "main", lambda conf, paths: captured.append(conf) or {})
    assert command.run(parser.parse_args(["evaluate", "RUN", "--gt", "GT", *argv])) == 0
    return captured[0]


def test_the_flags_build_the_config_the_command_always_built(monkeypatch, capsys) -> None:
    assert _parse([], monkeypatch) == EvaluateConfig(gt_dir="GT")
    argv = ["--pairs", "7", "--structure", "pcl", "--seed-pixels", "9", "--seed", "3", "--flow", "farneback",
            "--trim", "0.5", "--no-icp", "--icp-scale", "--accept-flagged-alignment", "--skip-images",
            "--skip-baseline"]
    assert _parse(argv, monkeypatch) == EvaluateConfig(
        gt_dir="GT", pairs=7, structure="pcl", seed_pixels=9, seed=3, flow="farneback", trim_fraction=0.5,
        icp=False, icp_scale=True, accept_flagged_alignment=True, skip=("images", "baseline"),
    )
    capsys.readouterr()


def test_evaluate_trajectory_flags_are_the_evaluation_keywords() -> None:
    from arthrosplat.evaluate import cli
    from arthrosplat.options import config_from_args

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    cli.register(sub)
    args = parser.parse_args(["evaluate-trajectory", "RUN", "--gt", "t.tum", "--unit", "m", "--max-time-diff", "0.5"])
    assert config_from_args(TrajectoryEvalConfig, args) == TrajectoryEvalConfig(unit="m", max_time_diff=0.5)
    assert dataclasses.asdict(TrajectoryEvalConfig()) == {"unit": "mm", "max_time_diff": 1e-3}


def test_alignment_records_write_only_what_applied_in_one_key_order() -> None:
    from arthrosplat.evaluate.align import Similarity
    from arthrosplat.evaluate.run_alignment import AlignmentChecks, AlignmentInfo, RunAlignment

    info = AlignmentInfo(method="trajectory", initialisation="trajectory", alignment_frames=5, scale_trajectory=2.0)
    assert list(info.to_dict()) == ["initialisation", "alignment_frames", "scale_trajectory", "method"]
    failed = AlignmentInfo(global_starts=72, method="global-search+icp-sim3", trajectory_alignment_failed="why",
                           initialisation="global-pca-search", icp_iterations=4)
    assert list(failed.to_dict()) == ["trajectory_alignment_failed", "initialisation", "global_starts", "method",
                                      "icp_iterations"]
    checks = AlignmentChecks(scale_expected_depth=1.9, alignment_camera_residual_mm=0.1)
    assert checks.to_dict() == {"alignment_camera_residual_mm": 0.1, "scale_expected_depth": 1.9, "flags": []}
    aligned = RunAlignment(Similarity(2.0, np.eye(3), np.zeros(3)), info, checks, {})
    assert aligned.metrics() == {"scale": 2.0, "scale_trajectory": 2.0, "alignment_frames": 5,
                                 "scale_expected_depth": 1.9, "alignment_camera_residual_mm": 0.1,
                                 "alignment_flags": 0}
    assert list(aligned.metrics()) == ["scale", "scale_trajectory", "alignment_frames", "scale_expected_depth",
                                       "alignment_camera_residual_mm", "alignment_flags"]
