"""The Depth Anything adapter: real loading and inference code on a tiny random checkpoint."""

import logging

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.depth.estimator import KeyframeViews
from arthrosplat.errors import ArthrosplatError

from helpers.depth_anything import save_tiny_depth_anything


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny-depth-anything")
    save_tiny_depth_anything(folder)
    return folder


def test_adapter_loads_by_path_and_predicts_batched_disparity(tiny_model):
    from arthrosplat.depth.anything import DepthAnythingEstimator

    estimator = DepthAnythingEstimator(str(tiny_model), device="cpu", batch_size=2)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, 40, 48, 3), dtype=np.uint8)
    disparity = estimator.predict(images)
    assert disparity.shape == (3, 40, 48) and disparity.dtype == np.float32
    assert np.all(np.isfinite(disparity))
    # batching does not change the answer: the third image alone gives the same map
    np.testing.assert_allclose(estimator.predict(images[2:]), disparity[2:], rtol=1e-4, atol=1e-5)

    camera = Camera(48, 40, 40.0, 40.0, 24.0, 20.0)
    mask = np.zeros((40, 48), bool)
    mask[5:35, 5:43] = True
    views = KeyframeViews(np.arange(3), images, camera, mask, np.tile(np.eye(4), (3, 1, 1)),
                          [np.zeros((0, 2))] * 3, [np.zeros(0)] * 3)
    predictions = estimator.estimate(views)
    assert len(predictions) == 3
    np.testing.assert_array_equal(predictions[0].confidence, mask.astype(np.float32))
    np.testing.assert_allclose(predictions[1].values, disparity[1], rtol=1e-4, atol=1e-5)


def test_missing_weights_say_how_to_provide_them(tmp_path):
    from arthrosplat.depth.anything import DepthAnythingEstimator

    for model in (str(tmp_path / "no-such-folder"), "depth-anything/Depth-Anything-V2-Small-hf"):
        with pytest.raises(ArthrosplatError) as info:
            DepthAnythingEstimator(model)
        message = str(info.value)
        assert "save_pretrained" in message and "Hugging Face cache" in message
        assert "depth-anything/Depth-Anything-V2-Small-hf" in message and "--estimator stereo" in message


def test_auto_falls_back_to_stereo_with_a_note(tmp_path, caplog):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import make_estimator

    with caplog.at_level(logging.INFO, logger="arthrosplat.depth.stage"):
        estimator = make_estimator(DepthConfig(estimator="auto", model=str(tmp_path / "missing")))
    assert estimator.name == "stereo"
    assert "weight-free stereo" in caplog.text
    with pytest.raises(ArthrosplatError):
        make_estimator(DepthConfig(estimator="depth-anything", model=str(tmp_path / "missing")))


def test_auto_uses_depth_anything_when_it_loads(tiny_model):
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import make_estimator

    assert make_estimator(DepthConfig(estimator="auto", model=str(tiny_model), device="cpu")).name == "depth-anything"
