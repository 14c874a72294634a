"""``arthrosplat export``: PLY, SPZ (read back by an independent reader) and the COLMAP layout."""

from __future__ import annotations

import gzip
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.cli import main
from arthrosplat.export.spz import SH_FLIP
from arthrosplat.io import write_image
from arthrosplat.run import RunPaths
from arthrosplat.slam.sparse_map import SparseMap, save_sparse_map
from arthrosplat.splat.ply import read_gaussian_ply, write_gaussian_ply

# Pinned so the check reads files the way one known release of SuperSplat's converter does.
SPLAT_TRANSFORM = "@playcanvas/splat-transform@3.7.0"


def random_gaussians(count: int = 200, sh_rest: int = 15, seed: int = 0) -> dict[str, np.ndarray]:
    """A model with every attribute spread over the range SPZ stores (SH degree 3 by default)."""
    rng = np.random.default_rng(seed)
    return {
        "means": (rng.normal(size=(count, 3)) * 4.0).astype(np.float32),
        "quats": rng.normal(size=(count, 4)).astype(np.float32),
        "scales": rng.uniform(-6.0, 1.0, (count, 3)).astype(np.float32),
        "opacities": rng.uniform(-4.0, 4.0, count).astype(np.float32),
        "sh0": rng.uniform(-1.5, 1.5, (count, 1, 3)).astype(np.float32),
        "shN": rng.uniform(-0.9, 0.9, (count, sh_rest, 3)).astype(np.float32),
    }


def model_run(root: Path, gaussians: dict[str, np.ndarray]) -> RunPaths:
    """A run folder holding a ``splat.ply`` and a three-keyframe COLMAP map with its frames."""
    paths = RunPaths(root)
    write_gaussian_ply(paths.splat_ply, **gaussians)
    camera = Camera(width=32, height=24, fx=30.0, fy=30.0, cx=16.0, cy=12.0)
    frames = np.array([0, 4, 9])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (5, 3)) + [0, 0, 4]
    obs_point = np.repeat(np.arange(5), 3)
    obs_keyframe = np.tile(np.arange(3), 5)
    smap = SparseMap(
        keyframe_indices=frames,
        T_world_cam=poses,
        points=points,
        colors=np.full((5, 3), 200, np.uint8),
        obs_point=obs_point,
        obs_keyframe=obs_keyframe,
        obs_uv=rng.uniform(2, 20, (15, 2)),
        unit="arbitrary",
    )
    save_sparse_map(paths, smap, camera)
    for index in range(10):  # every frame ingested, three of them keyframes
        write_image(paths.frame_png(index), np.full((24, 32, 3), 10 * index, np.uint8))
    return paths


@pytest.fixture()
def run_folder(tmp_path: Path) -> RunPaths:
    return model_run(tmp_path / "run", random_gaussians())


def test_export_ply_is_the_runs_model(run_folder, tmp_path, capsys):
    out = tmp_path / "model.ply"
    assert main(["export", str(run_folder.root), "--format", "ply", "--out", str(out)]) == 0
    assert out.read_bytes() == run_folder.splat_ply.read_bytes()
    assert capsys.readouterr().out.strip().startswith("exported 200 Gaussians as ply to ")


def test_export_spz_header(run_folder, tmp_path):
    out = tmp_path / "model.spz"
    assert main(["export", str(run_folder.root), "--format", "spz", "--out", str(out)]) == 0
    raw = gzip.decompress(out.read_bytes())
    magic, version, count, degree, bits, flags, reserved = struct.unpack("<IIIBBBB", raw[:16])
    assert (magic, version, count, degree, flags, reserved) == (0x5053474E, 3, 200, 3, 0, 0)
    assert raw[:4] == b"NGSP"
    means = read_gaussian_ply(run_folder.splat_ply)["means"]
    assert np.abs(means).max() * 2**bits < 2**23 <= np.abs(means).max() * 2 ** (bits + 1)
    # header, positions 9 B, alpha 1, colour 3, scale 3, rotation 4, 15 SH × 3 colours
    assert len(raw) == 16 + 200 * (9 + 1 + 3 + 3 + 4 + 45)


def _splat_transform(spz: Path, ply: Path) -> None:
    if shutil.which("npx") is None:
        pytest.skip("node/npx is not installed: the independent SPZ reader (@playcanvas/splat-transform) runs on node")
    done = subprocess.run(
        ["npx", "--yes", SPLAT_TRANSFORM, "-w", str(spz), str(ply)], capture_output=True, text=True, timeout=300
    )
    offline = ("ENOTFOUND", "EAI_AGAIN", "ECONNREFUSED", "ETIMEDOUT", "ENETUNREACH")
    if done.returncode != 0 and any(code in done.stderr + done.stdout for code in offline):
        pytest.skip(f"npm could not fetch {SPLAT_TRANSFORM} (no network to the npm registry)")
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("sh_rest", [0, 15])
def test_spz_read_back_by_splat_transform(tmp_path, sh_rest):
    """PlayCanvas' converter (SuperSplat's) decodes our SPZ to the same Gaussians within SPZ's quanta.
    It copies SPZ's stored RUB values into its PLY unconverted, so the model is compared in RUB."""
    model = random_gaussians(sh_rest=sh_rest)
    paths = model_run(tmp_path / "run", model)
    spz, decoded_ply = tmp_path / "model.spz", tmp_path / "decoded.ply"
    assert main(["export", str(paths.root), "--format", "spz", "--out", str(spz)]) == 0
    _splat_transform(spz, decoded_ply)
    decoded = read_gaussian_ply(decoded_ply)
    bits = struct.unpack("<IIIBBBB", gzip.decompress(spz.read_bytes())[:16])[4]
    rdf_to_rub = np.array([1.0, -1.0, -1.0])

    assert len(decoded["means"]) == len(model["means"])
    assert np.abs(decoded["means"] - model["means"] * rdf_to_rub).max() <= 0.5 / 2**bits + 1e-6
    alpha = lambda logit: 1.0 / (1.0 + np.exp(-logit.astype(np.float64)))
    assert np.abs(alpha(decoded["opacities"]) - alpha(model["opacities"])).max() <= 0.5 / 255 + 1e-4
    # colour byte = dc · 0.15 · 255 + 127.5, so half a byte is 0.5 / (0.15 · 255) in dc
    assert np.abs(decoded["sh0"] - model["sh0"]).max() <= 0.5 / (0.15 * 255) + 1e-4
    assert np.abs(decoded["scales"] - model["scales"]).max() <= 0.5 / 16 + 1e-5
    q_model = model["quats"] / np.linalg.norm(model["quats"], axis=1, keepdims=True) * [1, 1, -1, -1]
    q_decoded = decoded["quats"] / np.linalg.norm(decoded["quats"], axis=1, keepdims=True)
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(q_model * q_decoded, axis=1)), 0, 1)))
    # 9 bits over [0, √½] per component: half a step moves the rotation by well under 0.25°
    assert angle.max() < 0.25
    assert decoded["shN"].shape == model["shN"].shape
    if sh_rest:
        error = np.abs(decoded["shN"] - model["shN"] * SH_FLIP[:, None])
        # rounding to 1/128, then to buckets of 8/128 (band 1) or 16/128 (bands 2, 3)
        assert error[:, :3].max() <= 4.5 / 128 + 1e-6
        assert error[:, 3:].max() <= 8.5 / 128 + 1e-6


def test_export_colmap_is_read_by_pycolmap(run_folder, tmp_path):
    import pycolmap

    out = tmp_path / "dataset"
    assert main(["export", str(run_folder.root), "--format", "colmap", "--out", str(out)]) == 0
    recon = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    names = sorted(image.name for image in recon.images.values())
    assert names == ["000000.png", "000004.png", "000009.png"]
    assert sorted(p.name for p in (out / "images").iterdir()) == names
    for name in names:
        assert (out / "images" / name).read_bytes() == (run_folder.frames_dir / name).read_bytes()
    assert {camera.model.name for camera in recon.cameras.values()} == {"PINHOLE"}
    assert len(recon.points3D) == 5
    # A second export replaces the first (it is ours), atomically and without leftovers.
    assert main(["export", str(run_folder.root), "--format", "colmap", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "run"]


@pytest.mark.parametrize(
    ("fmt", "target", "message"),
    [
        ("ply", "run/model.ply", "lies inside the run folder"),
        ("colmap", "run", "lies inside the run folder"),
        ("colmap", "user", "is a non-empty folder that is not an arthrosplat export"),
        ("ply", "user/notes.ply", "exists; choose another name (or --force"),
        ("spz", "model.ply", "a spz export is a .spz file"),
    ],
)
def test_export_refuses_unsafe_out(run_folder, tmp_path, capsys, fmt, target, message):
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.ply").write_text("the user's own file")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    code = main(["export", str(run_folder.root), "--format", fmt, "--out", str(tmp_path / target)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and message in err, err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before
    assert (user / "notes.ply").read_text() == "the user's own file"


def test_export_force_replaces_a_file(run_folder, tmp_path):
    out = tmp_path / "model.spz"
    out.write_bytes(b"old")
    assert main(["export", str(run_folder.root), "--format", "spz", "--out", str(out), "--force"]) == 0
    assert out.read_bytes()[:2] == b"\x1f\x8b"  # gzip


def test_a_format_from_code_outside_the_choices_is_a_value_error(tmp_path):
    """The command's --format choices rule out another format: from code it is the caller's bug."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.export.core import ExportRequest, export

    with pytest.raises(ValueError, match="--format 'obj' is not one of ply, spz, colmap") as info:
        export(ExportRequest(run=tmp_path, fmt="obj", out=tmp_path / "model.obj"))
    assert not isinstance(info.value, ArthrosplatError)
