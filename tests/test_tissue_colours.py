"""``--tissue-colours similar``: ligaments, synovium and fat pad a few ΔE apart, the rest unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_image
from arthrosplat.phantom import PhantomConfig, generate
from arthrosplat.phantom.tissue_colours import _srgb_to_lab, albedo_delta_e, delta_e2000


def test_delta_e2000_matches_sharmas_reference_pairs():
    # Sharma, Wu & Dalal (2005), table 1: pairs 1, 7 and 17.
    lab1 = np.array([[50.0, 2.6772, -79.7751], [50.0, 0.0, 0.0], [50.0, 2.5, 0.0]])
    lab2 = np.array([[50.0, 0.0, -82.7485], [50.0, -1.0, 2.0], [50.0, 0.0, -2.5]])
    assert np.allclose(delta_e2000(lab1, lab2), [2.0425, 2.3669, 4.3065], atol=1e-3)
    assert np.allclose(_srgb_to_lab(np.array([[1.0, 1.0, 1.0]])), [[100.0, 0.0, 0.0]], atol=1e-2)


def test_similar_colours_put_the_neighbours_a_few_delta_e_from_the_acl():
    similar = albedo_delta_e("similar", samples=1500)
    distinct = albedo_delta_e("distinct", samples=1500)
    for other in ("synovium", "fat_pad"):
        assert 1.0 <= similar[f"acl_{other}"] <= 5.0, similar
        assert distinct[f"acl_{other}"] > 10.0, distinct  # the default tells them apart by colour


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = {}
    for colours in ("distinct", "similar"):
        folder = tmp_path_factory.mktemp(colours) / "knee"
        generate(folder, PhantomConfig(frames=2, width=128, height=112, fps=5.0, motion="orbit", seed=0,
                                       tissue_colours=colours))
        out[colours] = folder
    return out


def _hue_gap(folder, frame: int = 1) -> float:
    """Chromaticity distance between the mean ACL pixel and the mean synovium/fat-pad pixel."""
    image = read_image(folder / "frames" / f"{frame:06d}.png").astype(np.float64)
    labels = read_image(folder / "gt" / "labels" / f"{frame:06d}.png", grayscale=True)
    chroma = image / np.maximum(image.sum(axis=2, keepdims=True), 1.0)
    acl = chroma[labels == 7].mean(axis=0)
    soft = chroma[np.isin(labels, (9, 11))].mean(axis=0)
    return float(np.linalg.norm(acl - soft))


def test_rendered_ligament_and_synovium_are_close_in_hue_only_with_similar_colours(pair):
    assert _hue_gap(pair["similar"]) < 0.35 * _hue_gap(pair["distinct"])
    # cartilage keeps its own colour: its mean chromaticity barely moves
    chroma = {}
    for colours, folder in pair.items():
        image = read_image(folder / "frames" / "000001.png").astype(np.float64)
        labels = read_image(folder / "gt" / "labels" / "000001.png", grayscale=True)
        cart = np.isin(labels, (1, 2, 3, 4, 10))
        chroma[colours] = (image / np.maximum(image.sum(axis=2, keepdims=True), 1.0))[cart].mean(axis=0)
    assert np.linalg.norm(chroma["similar"] - chroma["distinct"]) < 0.01


def test_unknown_tissue_colours_are_refused():
    with pytest.raises(ArthrosplatError, match="tissue colours"):
        PhantomConfig(tissue_colours="grey").validate()
