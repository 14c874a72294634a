"""``--auto-k1``: ingest + slam in two passes, so that the later stages see undistorted frames.

``frames/`` belongs to the ingest record and the slam stage may not rewrite it (the stage
protocol, docs/architecture.md), while with ``--camera auto`` ingest has no lens to undistort
with. So:

1. *pass 1*: ingest with the provisional pinhole (the input's own, distorted frames), then the
   slam stage self-calibrates the focal length and ``k1`` (``slam/autocalib.py``; its rounds run
   the SLAM on the frames re-undistorted with each candidate ``k1``);
2. *pass 2*: ingest again with that estimate carried as data (``IngestConfig.camera_estimate``,
   whose ``native_camera`` holds ``k1``), which undistorts the frames and writes the pinhole
   ``camera.json``; then slam with the camera held (its record repeats the estimate, ``held``).

A rerun whose second pass is finished with the same options and input keeps both stages (the
first pass is not redone). ``reconstruct`` and ``slam`` both call :func:`ingest_and_slam`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from arthrosplat.camera import AUTO_CAMERA
from arthrosplat.errors import ArthrosplatError

log = logging.getLogger(__name__)


def check_auto_k1(ingest_conf: Any, slam_conf: Any) -> None:
    """Refuse ``--auto-k1`` without ``--camera auto`` (``ArthrosplatError``, one line)."""
    if slam_conf.auto_k1 and ingest_conf.camera != AUTO_CAMERA:
        raise ArthrosplatError(
            f"--auto-k1 needs --camera auto (it self-calibrates k1 with the focal length); got --camera "
            f"{ingest_conf.camera}, whose own distortion ingest already removes"
        )


def ingest_and_slam(
    ingest_conf: Any, slam_conf: Any, paths: Any, *, force: bool = False, force_out: bool = False
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run ingest then slam on ``paths`` (``RunPaths``), in two passes with ``slam_conf.auto_k1``.

    Args:
        ingest_conf, slam_conf: ``IngestConfig`` (camera ``auto`` for ``--auto-k1``) and ``SlamConfig``.
        force, force_out: as the stages' ``main``.

    Returns:
        the (last) ingest and slam summaries.

    Raises:
        ArthrosplatError: ``--auto-k1`` without ``--camera auto``, and whatever the stages refuse
            (a motion that does not determine the focal length or ``k1``).
    """
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.ingest.stage import would_keep
    from arthrosplat.run import stage_problem
    from arthrosplat.slam.stage import main as slam_main
    from arthrosplat.slam.stage import record_config

    check_auto_k1(ingest_conf, slam_conf)
    if not slam_conf.auto_k1:
        first = ingest_main(ingest_conf, paths, force=force, force_out=force_out)
        return first, slam_main(slam_conf, paths, force=force)
    if not force:
        estimate = _recorded_estimate(paths)
        if estimate is not None:
            second = replace(ingest_conf, camera_estimate=estimate)
            if would_keep(second, paths) and stage_problem(paths, "slam", record_config(slam_conf)) is None:
                log.info("--auto-k1: the second pass in %s is finished with these options; kept", paths.root)
                return ingest_main(second, paths, force_out=force_out), slam_main(slam_conf, paths)
    log.info("--auto-k1 pass 1 of 2: ingest with a provisional pinhole, self-calibrate the focal length and k1")
    ingest_main(ingest_conf, paths, force=force, force_out=force_out)
    first = slam_main(slam_conf, paths, force=force)
    estimate = first["intrinsics"]
    log.info(
        "--auto-k1 pass 2 of 2: ingest undistorting with fx %.2f px, k1 %.4f; slam with the camera held",
        estimate["fx"],
        estimate["k1"],
    )
    second = replace(ingest_conf, camera_estimate=estimate)
    summary = ingest_main(second, paths, force=force, force_out=force_out)
    return summary, slam_main(slam_conf, paths, force=force)


def two_pass_mains(
    ingest_conf: Any, slam_conf: Any, paths: Any, *, force: bool = False, force_out: bool = False
) -> dict[str, Callable[[], dict[str, Any]]]:
    """``reconstruct``'s stage entries ``ingest`` and ``slam`` for ``--auto-k1``: the first runs
    :func:`ingest_and_slam` (both passes) and returns the ingest summary, the second its slam
    summary. Refuses ``--auto-k1`` without ``--camera auto`` here, before any stage runs."""
    check_auto_k1(ingest_conf, slam_conf)
    done: list[tuple[dict[str, Any], dict[str, Any]]] = []

    def ingest() -> dict[str, Any]:
        done.append(ingest_and_slam(ingest_conf, slam_conf, paths, force=force, force_out=force_out))
        return done[-1][0]

    return {"ingest": ingest, "slam": lambda: done[-1][1]}


def auto_camera_entry(slam_summary: dict[str, Any]) -> dict[str, Any]:
    """``reconstruct``'s summary entry ``camera`` for a self-calibrated run (``{}`` with a
    calibration file): ``fx``, ``sigma_f_total`` (px) and, with ``--auto-k1``, ``k1``,
    ``sigma_k1_total`` and ``k1_rim_px`` from the slam record's ``intrinsics``."""
    intrinsics = slam_summary.get("intrinsics", {})
    if intrinsics.get("source") != AUTO_CAMERA:
        return {}
    keys = ("fx", "sigma_f_total", "k1", "sigma_k1_total", "k1_rim_px")
    return {"camera": {"source": AUTO_CAMERA, **{key: intrinsics[key] for key in keys if key in intrinsics}}}


def _recorded_estimate(paths: Any) -> dict[str, Any] | None:
    """The estimate the finished ingest in ``paths`` undistorted with (its recorded
    ``camera_estimate``), or ``None`` (no record, or a first pass)."""
    from arthrosplat.io import read_json

    record = paths.stage_record("ingest")
    if not record.is_file():
        return None
    try:
        config = read_json(record, "ingest stage record").get("config", {})
    except (ArthrosplatError, AttributeError):
        return None
    estimate = config.get("camera_estimate") if isinstance(config, dict) else None
    return estimate if isinstance(estimate, dict) else None
