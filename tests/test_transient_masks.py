"""User masks (``ingest --masks DIR``): warped to the working frames, stored, read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.ingest import IngestConfig, main, read_frames_index
from arthrosplat.ingest.user_masks import load_ignore_masks
from arthrosplat.io import read_image, write_image
from arthrosplat.run import RunPaths

H, W = 120, 160


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    for i in range(6):
        write_image(images / f"shot_{i}.png", rng.integers(40, 200, size=(H, W, 3), dtype=np.uint8))
    Camera(W, H, 140.0, 140.0, W / 2, H / 2).save(tmp_path / "camera.json")
    return images


def test_masks_are_resized_stored_and_read_back(tmp_path: Path, folder: Path) -> None:
    masks = tmp_path / "masks"
    ignore = np.full((H, W), 255, np.uint8)
    ignore[20:60, 40:120] = 0           # an instrument, at native resolution
    write_image(masks / "shot_2.png", ignore)
    write_image(masks / "000004.png", 255 - ignore)   # by input index also accepted
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(tmp_path / "camera.json"), long_side=80, masks=str(masks)), paths)
    assert read_frames_index(paths)["user_masks"]["frames"] == [2, 4]
    assert sorted(p.name for p in (paths.root / "masks").iterdir()) == ["000002.png", "000004.png"]
    got = load_ignore_masks(paths, np.array([1, 2, 4]))
    assert got.shape == (3, 60, 80)
    expected = np.zeros((60, 80), bool)
    expected[10:30, 20:60] = True       # half the native size
    assert not got[0].any()
    np.testing.assert_array_equal(got[1], expected)
    np.testing.assert_array_equal(got[2], ~expected)
    assert read_image(paths.root / "masks" / "000002.png", grayscale=True).shape == (60, 80)


def test_no_masks_means_none(tmp_path: Path, folder: Path) -> None:
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(tmp_path / "camera.json"), long_side=80), paths)
    assert load_ignore_masks(paths, np.array([0, 1])) is None


def test_bad_mask_folders_are_refused(tmp_path: Path, folder: Path) -> None:
    camera = str(tmp_path / "camera.json")
    with pytest.raises(ArthrosplatError, match="not a folder"):
        main(IngestConfig(str(folder), camera, masks=str(tmp_path / "nowhere")), RunPaths(tmp_path / "r1"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArthrosplatError, match="no PNG named like"):
        main(IngestConfig(str(folder), camera, masks=str(tmp_path / "empty")), RunPaths(tmp_path / "r2"))
    write_image(tmp_path / "small" / "000001.png", np.zeros((10, 10), np.uint8))
    with pytest.raises(ArthrosplatError, match="native size"):
        main(IngestConfig(str(folder), camera, masks=str(tmp_path / "small")), RunPaths(tmp_path / "r3"))


def test_depth_stage_gives_ignored_pixels_no_depth() -> None:
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.estimator import DepthPrediction, KeyframeViews
    from arthrosplat.depth.stage import compute_depth

    h, w = 40, 48
    ignore = np.zeros((2, h, w), bool)
    ignore[1, 10:20, 5:30] = True

    class PlaneDepth:
        """A fixed plane at depth 10 with full confidence (what any estimator might claim)."""

        name = "plane"
        output = "depth"

        def estimate(self, views):
            return [DepthPrediction(np.full((h, w), 10.0, np.float32), np.ones((h, w), np.float32)) for _ in range(2)]

    views = KeyframeViews(np.array([0, 1]), np.zeros((2, h, w, 3), np.uint8), Camera(w, h, 40.0, 40.0, w / 2, h / 2),
                          np.ones((h, w), bool), np.stack([np.eye(4)] * 2), [np.zeros((0, 2))] * 2, [np.zeros(0)] * 2,
                          ignore=ignore)
    results = compute_depth(views, PlaneDepth(), DepthConfig())
    assert np.all(results[0].depth == 10.0)
    assert np.all(results[1].depth[ignore[1]] == 0) and np.all(results[1].confidence[ignore[1]] == 0)
    assert np.all(results[1].depth[~ignore[1]] == 10.0)
