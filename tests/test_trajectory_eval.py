"""evaluate-trajectory: Sim(3)-aligned ATE and RPE against an independent computation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.cli import main as cli_main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.trajectory import evaluate_trajectory
from arthrosplat.geometry import make_pose, write_tum
from arthrosplat.run import RunPaths


def _gt(n: int = 80) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / 30.0
    T = np.stack([
        make_pose(Rotation.from_rotvec([0.1 * np.sin(s), 0.2 * np.cos(s), 0.05 * s]).as_matrix(),
                  [20 * np.sin(s), 5 * np.cos(2 * s), 3 * s])
        for s in np.linspace(0, 3, n)
    ])
    return t, T


def _similarity(T: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    S = make_pose(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), [4.0, -2.0, 7.0])
    out = np.einsum("ij,njk->nik", S, T)
    out[:, :3, 3] = (S[:3, :3] @ T[:, :3, 3].T).T * scale + S[:3, 3]
    return out


def test_exact_similarity_gives_zero_error():
    t, T = _gt()
    result = evaluate_trajectory(t, _similarity(T, 0.037), t, T)
    assert result["ate_rmse"] < 1e-9
    assert result["rpe_trans_rmse"] < 1e-9
    assert result["scale"] == pytest.approx(1 / 0.037, rel=1e-9)
    assert result["frames_matched"] == len(t)
    assert result["unit"] == "mm"


def test_ate_matches_the_injected_noise():
    t, T = _gt(200)
    rng = np.random.default_rng(0)
    noise = rng.normal(scale=0.2, size=(len(t), 3))
    noisy = T.copy()
    noisy[:, :3, 3] += noise
    result = evaluate_trajectory(t, _similarity(noisy, 0.5), t, T)
    # With small noise the alignment barely absorbs any of it: ATE ≈ RMS of the noise vectors.
    expected = np.sqrt(np.mean(np.sum(noise ** 2, axis=1)))
    assert result["ate_rmse"] == pytest.approx(expected, rel=0.05)
    # Consecutive differences of independent noise: RPE ≈ √2 · ATE.
    assert result["rpe_trans_rmse"] == pytest.approx(np.sqrt(2) * expected, rel=0.1)


def test_association_by_timestamp_and_missing_frames():
    t, T = _gt()
    keep = np.setdiff1d(np.arange(len(t)), [5, 6, 40])
    result = evaluate_trajectory(t[keep], T[keep], t, T)
    assert result["frames_matched"] == len(keep)
    assert result["gt_frames_missing"] == 3
    with pytest.raises(ArthrosplatError, match="match"):
        evaluate_trajectory(t[:2], T[:2], t, T)


def test_the_same_frames_timed_at_another_frame_rate_are_refused():
    """A run timed at 25 fps against a ground truth at 30: association by timestamp would pair
    the wrong frames (every 6th run pose meets a GT stamp) and report a meaningless ATE."""
    t, T = _gt(120)
    with pytest.raises(ArthrosplatError, match="different frame rates"):
        evaluate_trajectory(np.arange(119) / 25.0, T[:119], t, T)
    # A run that covers only part of the ground truth is fine.
    result = evaluate_trajectory(t[:50], T[:50], t, T)
    assert result["frames_matched"] == 50 and result["ate_rmse"] < 1e-9


def test_cli_writes_json(tmp_path, capsys):
    t, T = _gt()
    run = RunPaths(tmp_path / "run")
    write_tum(run.trajectory, t, _similarity(T, 2.0))
    gt = tmp_path / "gt.tum"
    write_tum(gt, t, T)
    assert cli_main(["evaluate-trajectory", str(run.root), "--gt", str(gt)]) == 0
    assert "ATE" in capsys.readouterr().out
    data = json.loads((run.eval_dir / "trajectory.json").read_text())
    assert data["ate_rmse"] < 1e-6 and data["unit"] == "mm"
    out = tmp_path / "elsewhere.json"
    assert cli_main(["evaluate-trajectory", str(run.root), "--gt", str(gt), "--json", str(out)]) == 0
    assert out.is_file()
    assert cli_main(["evaluate-trajectory", str(tmp_path / "missing"), "--gt", str(gt)]) == 2
