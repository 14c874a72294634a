"""SAM prompt → mask through ``transformers`` (kept apart: importing SAM's modules takes ~20 s here)."""

from __future__ import annotations

import numpy as np
import pytest


def test_sam_loading_with_a_tiny_random_model(tmp_path):
    """The real transformers loading and inference path, on a tiny random SAM saved to tmp_path."""
    transformers = pytest.importorskip("transformers")
    from arthrosplat.ar.annotate import sam_mask

    config = transformers.SamConfig(
        vision_config=dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=64,
                           patch_size=16, output_channels=16, window_size=2, global_attn_indexes=[1],
                           mlp_dim=64, num_pos_feats=8),
        prompt_encoder_config=dict(hidden_size=16, image_size=64, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, mlp_dim=32, num_hidden_layers=1, num_attention_heads=2,
                                 iou_head_hidden_dim=16),
    )
    import torch

    torch.manual_seed(0)
    transformers.SamModel(config).save_pretrained(tmp_path / "sam")
    image_processor = transformers.SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
    transformers.SamProcessor(image_processor=image_processor).save_pretrained(tmp_path / "sam")
    image = np.random.default_rng(0).integers(0, 255, (40, 56, 3), dtype=np.uint8)
    mask = sam_mask(image, tmp_path / "sam", box=(10, 8, 40, 30))
    assert mask.shape == (40, 56) and mask.dtype == bool
    mask = sam_mask(image, tmp_path / "sam", points=np.array([[20.0, 20.0], [25.0, 15.0]]))
    assert mask.shape == (40, 56)
