"""Depth Anything V2 (relative disparity) through ``transformers``.

Weights are never downloaded unless asked for (``allow_download``): a model is loaded from a local
folder written with ``save_pretrained`` (model and image processor) or from a hub id already in the
Hugging Face cache. When neither is there, :class:`DepthAnythingEstimator` raises an
``ArthrosplatError`` that says how to provide the weights.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from arthrosplat.depth.config import DEFAULT_MODEL
from arthrosplat.depth.estimator import DepthPrediction, KeyframeViews, Output
from arthrosplat.errors import ArthrosplatError
from arthrosplat.extras import optional_imports

log = logging.getLogger(__name__)


def weights_help(model: str, model_flag: str = "--model") -> str:
    """The instructions for providing Depth Anything weights (part of every loading error);
    ``model_flag`` is the option of the command that runs (``depth --model``, ``reconstruct
    --depth-model``)."""
    return (
        f"no Depth Anything weights at {model!r}. Provide them in one of two ways: "
        f"(1) a local folder holding the model and its image processor saved with `save_pretrained` "
        f"(on a machine with internet: `from transformers import AutoModelForDepthEstimation, "
        f"AutoImageProcessor; m = '{DEFAULT_MODEL}'; AutoModelForDepthEstimation.from_pretrained(m)"
        f".save_pretrained('DIR'); AutoImageProcessor.from_pretrained(m).save_pretrained('DIR')`, "
        f"then pass {model_flag} DIR), or (2) a hub id already in the Hugging Face cache "
        f"(`hf download {DEFAULT_MODEL}`, then {model_flag} {DEFAULT_MODEL}); "
        f"or run with --estimator stereo, which needs no weights"
    )


def resolve_device(device: str) -> str:
    """``"auto"`` → ``"cuda"`` when available, else ``"cpu"``; anything else is passed through."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class DepthAnythingEstimator:
    """Relative disparity from a Depth Anything (V1 or V2) checkpoint.

    Args:
        model: a local folder (``save_pretrained``) or a hub id in the HF cache.
        device: ``"auto"``, ``"cpu"``, ``"cuda"`` or any torch device string.
        batch_size: images per forward pass.
        allow_download: let ``transformers`` fetch a hub id that is not cached.
        model_flag: the option that gave ``model``, named in the errors.
    """

    name = "depth-anything"
    output: Output = "disparity"

    def __init__(
        self,
        model: str = DEFAULT_MODEL,
        *,
        device: str = "auto",
        batch_size: int = 4,
        allow_download: bool = False,
        model_flag: str = "--model",
    ) -> None:
        import torch

        with optional_imports("the Depth Anything estimator"):
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation

        self.model_id = str(model)
        self.device = resolve_device(device)
        self.batch_size = max(1, int(batch_size))
        local = Path(self.model_id).expanduser()
        source = str(local) if local.is_dir() else self.model_id
        if not local.is_dir() and (local.is_absolute() or self.model_id.startswith((".", "~"))):
            raise ArthrosplatError(
                f"model folder {self.model_id} does not exist; " + weights_help(self.model_id, model_flag)
            )
        try:
            self.processor = AutoImageProcessor.from_pretrained(source, local_files_only=not allow_download)
            self.model = AutoModelForDepthEstimation.from_pretrained(source, local_files_only=not allow_download)
        except (OSError, ValueError) as exc:
            raise ArthrosplatError(
                weights_help(self.model_id, model_flag) + f" (loading said: {str(exc).splitlines()[0]})"
            ) from None
        self.model.to(self.device).eval()
        self._torch = torch

    def predict(self, images: np.ndarray) -> np.ndarray:
        """Relative disparity ``[N, H, W]`` float32 for RGB uint8 ``images [N, H, W, 3]``.

        The network's output is resized (bilinear) back to the input resolution.
        """
        torch = self._torch
        images = np.asarray(images)
        N, H, W = images.shape[:3]
        out = np.empty((N, H, W), np.float32)
        for start in range(0, N, self.batch_size):
            batch = [image for image in images[start : start + self.batch_size]]
            inputs = self.processor(images=batch, return_tensors="pt")
            with torch.inference_mode():
                pixel_values = inputs["pixel_values"].to(self.device)
                predicted = self.model(pixel_values=pixel_values).predicted_depth
                resized = torch.nn.functional.interpolate(
                    predicted[:, None].float(), size=(H, W), mode="bilinear", align_corners=False
                )[:, 0]
            out[start : start + len(batch)] = resized.cpu().numpy()
        return out

    def estimate(self, views: KeyframeViews) -> list[DepthPrediction]:
        """Disparity for every keyframe; confidence is 1 inside the field of view (the network gives none)."""
        from arthrosplat.progress import progress_bar

        predictions = []
        confidence = views.mask.astype(np.float32)
        for start in progress_bar(range(0, len(views), self.batch_size), desc="depth-anything", unit="batch"):
            disparity = self.predict(views.images[start : start + self.batch_size])
            predictions += [DepthPrediction(values=d, confidence=confidence.copy()) for d in disparity]
        return predictions
