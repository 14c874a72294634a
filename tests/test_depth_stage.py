"""The depth stage end to end on a tiny synthetic run folder (frames, camera, mask, SLAM map)."""

import json

import numpy as np
import pytest

from arthrosplat.io import load_npy

from helpers.depth_runs import build_run
from helpers.stereo_scenes import STEREO_CAMERA as CAMERA


def test_stereo_stage_writes_every_artefact_in_slam_units(tmp_path):
    from arthrosplat.depth.config import DepthConfig, StereoConfig
    from arthrosplat.depth.stage import load_depth, main

    paths, frames, truth, mask = build_run(tmp_path / "run")
    conf = DepthConfig(estimator="stereo", stereo=StereoConfig(planes=48, sources=3))
    summary = main(conf, paths)
    assert summary["estimator"] == "stereo" and summary["unit"] == "arbitrary"
    assert [entry["frame"] for entry in summary["keyframes"]] == frames.tolist()
    on_disk = json.loads((paths.depth_dir / "summary.json").read_text())
    assert on_disk["keyframes"][0]["frame"] == frames[0]
    record = json.loads(paths.stage_record("depth").read_text())
    assert record["stage"] == "depth" and record["config"]["estimator"] == "stereo"
    for k, frame in enumerate(frames):
        depth = load_npy(paths.depth_dir / "depth" / f"{frame:06d}.npy")
        confidence = load_npy(paths.depth_dir / "confidence" / f"{frame:06d}.npy")
        normals = load_npy(paths.depth_dir / "normals" / f"{frame:06d}.npy")
        assert depth.dtype == confidence.dtype == normals.dtype == np.float32
        assert normals.shape == (*depth.shape, 3)
        assert np.all(depth[~mask] == 0) and np.all(confidence[~mask] == 0)
        valid = depth > 0
        assert valid.sum() > 0.6 * mask.sum()
        rel = np.abs(depth[valid] - truth[k][valid]) / truth[k][valid]
        assert np.mean(rel) < 0.01  # SLAM units, not mm
        assert np.all(np.sum(normals[valid] * CAMERA.pixel_rays()[valid], axis=-1) < 0)  # facing the camera
        entry = summary["keyframes"][k]
        # stereo depth is already in SLAM scale: reported fit ~ identity, not applied
        assert entry["A"] == pytest.approx(1.0, rel=0.03) and abs(entry["B"]) < 0.05 * truth[k].max()
        assert entry["applied_A"] == 1.0 and entry["applied_B"] == 0.0
    frames_back, depth_back, confidence_back, normals_back = load_depth(paths)
    np.testing.assert_array_equal(frames_back, frames)
    assert depth_back.shape == (len(frames), CAMERA.height, CAMERA.width)
    # same configuration: kept, not recomputed
    stamp = paths.stage_record("depth").stat().st_mtime_ns
    main(conf, paths)
    assert paths.stage_record("depth").stat().st_mtime_ns == stamp


def test_depth_anything_stage_recovers_scale_on_tiny_model(tmp_path):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import main

    from helpers.depth_anything import save_tiny_depth_anything

    paths, frames, _, mask = build_run(tmp_path / "run", count=3)
    save_tiny_depth_anything(tmp_path / "model")
    summary = main(DepthConfig(estimator="depth-anything", model=str(tmp_path / "model"), device="cpu"), paths)
    assert summary["estimator"] == "depth-anything" and summary["scale_applied"]
    for entry in summary["keyframes"]:
        # a random network gives some non-positive disparities, which the fit skips
        assert 10 <= entry["points"] <= 40 and np.isfinite(entry["A"]) and np.isfinite(entry["B"])
        depth = load_npy(paths.depth_dir / "depth" / f"{entry['frame']:06d}.npy")
        assert np.all(depth[~mask] == 0)


def test_cli_runs_stereo_and_explains_missing_weights(tmp_path, capsys):
    from arthrosplat.cli import main as cli

    paths, frames, _, _ = build_run(tmp_path / "run", count=4)
    assert cli(["depth", str(paths.root), "--estimator", "stereo", "--planes", "32", "--sources", "2"]) == 0
    assert (paths.depth_dir / "depth" / f"{frames[0]:06d}.npy").is_file()
    capsys.readouterr()
    assert cli(["depth", str(paths.root), "--estimator", "depth-anything", "--model", str(tmp_path / "none")]) == 2
    error = capsys.readouterr().err
    assert "save_pretrained" in error and len(error.strip().splitlines()) == 1
    assert cli(["depth", str(tmp_path / "nowhere")]) == 2


def test_a_users_estimator_replaces_the_configured_one(tmp_path):
    """``main(..., estimator=...)``: a disparity estimator of one's own (here GT inverse depth
    times an unknown scale) goes through the stage's scale recovery into SLAM units, and its
    name is recorded."""
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.estimator import DepthPrediction
    from arthrosplat.depth.stage import main

    paths, frames, truth, mask = build_run(tmp_path / "run", count=3)

    class ScaledInverseDepth:
        name = "scaled-inverse-depth"
        output = "disparity"

        def estimate(self, views):
            return [DepthPrediction(values=np.where(mask, 7.0 / np.maximum(truth[k], 1e-6), 0.0).astype(np.float32),
                                    confidence=mask.astype(np.float32)) for k in range(len(views))]

    summary = main(DepthConfig(estimator="stereo"), paths, estimator=ScaledInverseDepth())
    assert summary["estimator"] == "scaled-inverse-depth" and summary["scale_applied"]
    assert json.loads(paths.stage_record("depth").read_text())["config"]["estimator"] == "scaled-inverse-depth"
    for k, frame in enumerate(frames):
        depth = load_npy(paths.depth_dir / "depth" / f"{frame:06d}.npy")
        valid = depth > 0
        assert valid.sum() > 0.6 * mask.sum()
        assert np.median(np.abs(depth[valid] / truth[k][valid] - 1.0)) < 0.01


def test_stage_fills_holes_and_marks_them_in_the_confidence(tmp_path):
    from dataclasses import replace

    from arthrosplat.depth.config import DepthConfig, StereoConfig
    from arthrosplat.depth.stage import compute_depth, load_keyframe_views, main

    paths, frames, truth, mask = build_run(tmp_path / "run")
    conf = DepthConfig(estimator="stereo", stereo=StereoConfig(planes=48, sources=3))
    views, _ = load_keyframe_views(paths)
    from arthrosplat.depth.stereo import StereoEstimator

    estimator = StereoEstimator(conf.stereo)
    predictions = estimator.estimate(views)

    class Replay:
        name, output = "stereo", "depth"

        def estimate(self, _views):
            return predictions

    filled = compute_depth(views, Replay(), conf)
    plain = compute_depth(views, Replay(), replace(conf, fill_radius=0.0))
    for k, (a, b) in enumerate(zip(filled, plain)):
        assert not b.filled.any()
        # measured pixels are untouched; holes gain depth, flagged by a confidence below the threshold
        measured = b.depth > 0
        np.testing.assert_array_equal(a.depth[measured], b.depth[measured])
        assert np.all(a.confidence[measured] >= conf.min_confidence)
        assert a.filled.any() and not (a.filled & measured).any()
        assert np.all(a.depth[a.filled] > 0) and np.all(a.confidence[a.filled] < conf.min_confidence)
        assert np.all(a.confidence[a.filled] > 0)
        assert (a.depth > 0).sum() > (b.depth > 0).sum()
        assert np.all(a.depth[~mask] == 0)
        rel = np.abs(a.depth[a.filled] / truth[k][a.filled] - 1.0)
        assert np.median(rel) < 0.03  # the plane fit extends the (noisy) measured plane
    summary = main(conf, paths)
    for entry in summary["keyframes"]:
        assert entry["filled_share"] > 0
        assert entry["measured_share"] + entry["filled_share"] == pytest.approx(entry["valid_share"])
    assert summary["fill_radius"] == conf.fill_radius and summary["min_confidence"] == conf.min_confidence


@pytest.mark.parametrize(("model_flag", "other_flag"), [("--model", "--depth-model"), ("--depth-model", "--model ")])
def test_the_fallback_to_stereo_is_one_short_warning_naming_the_commands_flag(tmp_path, caplog, model_flag,
                                                                              other_flag):
    """`auto` without weights: one WARNING line (not a 1 226-character INFO), naming the option of the command
    that runs (`depth --model`, `reconstruct --depth-model`) and the hub CLI that huggingface_hub installs."""
    import logging

    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import make_estimator
    from arthrosplat.depth.stereo import StereoEstimator

    with caplog.at_level(logging.INFO, logger="arthrosplat"):
        chosen = make_estimator(DepthConfig(estimator="auto", model=str(tmp_path / "none")), model_flag)
    assert isinstance(chosen, StereoEstimator)
    shown = [r for r in caplog.records if r.levelno >= logging.INFO]
    assert [r.levelname for r in shown] == ["WARNING"]
    line = shown[0].getMessage()
    assert "\n" not in line and len(line) < 300, line
    assert f"{model_flag} DIR" in line and other_flag not in line
    assert "`hf download " in line and "huggingface-cli" not in line


def test_reconstruct_names_its_own_depth_model_flag(tmp_path, monkeypatch, capsys):
    """`reconstruct` calls Depth Anything's weights `--depth-model`: its depth stage is told so."""
    import arthrosplat.depth.stage as depth_stage
    import arthrosplat.ingest.stage as ingest_stage
    import arthrosplat.slam.stage as slam_stage
    from arthrosplat.cli import main as cli
    from arthrosplat.errors import ArthrosplatError

    def depth_main(conf, paths, *, force=False, model_flag="--model"):
        raise ArthrosplatError(f"the depth stage was given {model_flag}")

    monkeypatch.setattr(ingest_stage, "main", lambda *args, **kwargs: {"skipped": True})
    monkeypatch.setattr(slam_stage, "main", lambda *args, **kwargs: {"skipped": True})
    monkeypatch.setattr(depth_stage, "main", depth_main)
    (tmp_path / "video.mp4").write_bytes(b"")
    (tmp_path / "camera.json").write_text("{}")
    code = cli(["reconstruct", str(tmp_path / "video.mp4"), "--camera", str(tmp_path / "camera.json"),
                "--out", str(tmp_path / "run")])
    assert code == 2
    assert "the depth stage was given --depth-model" in capsys.readouterr().err


def test_a_missing_model_error_names_the_hf_cli(tmp_path):
    from arthrosplat.depth.anything import weights_help

    text = weights_help(str(tmp_path / "none"), "--depth-model")
    assert "`hf download " in text and "huggingface-cli" not in text
    assert "--depth-model DIR" in text and "--model DIR" not in text.replace("--depth-model DIR", "")
