"""ar.plateaus: the walker's plateau tied to the seed joins as a whole, on small synthetic graphs.

Two plateaus joined by weak edges are split (a per-Gaussian threshold would take the second one
in); a smooth falloff along strong edges stays one plateau (a threshold would cut its tail)."""

from __future__ import annotations

import numpy as np
import pytest


def chain(first: int, count: int, weight: float) -> list[tuple[int, int, float]]:
    return [(a, a + 1, weight) for a in range(first, first + count - 1)]


def solve(edges, n, positive_ids, negative_ids):
    from arthrosplat.ar.segment3d import Graph, reach_probability

    e = np.array(edges, dtype=np.float64)
    i, j, w = e[:, 0].astype(np.int64), e[:, 1].astype(np.int64), e[:, 2]
    graph = Graph(np.minimum(i, j), np.maximum(i, j), w, 1.0)
    positive = np.zeros(n, bool)
    positive[positive_ids] = True
    negative = np.zeros(n, bool)
    negative[negative_ids] = True
    return graph, positive, negative, reach_probability(graph, positive, negative, tolerance=1e-10)


def background(first: int, count: int) -> list[tuple[int, int, float]]:
    """A seen background: a strongly joined chain of negatives (the seed frame outside the mask)."""
    return chain(first, count, 1.0)


def test_two_plateaus_joined_by_weak_edges_are_split():
    from arthrosplat.ar.plateaus import plateau_reach, plateau_threshold

    # structure A: 0..19 (seed at 0), neighbour B: 20..39, one weak bridge 19-20; B touches the
    # seen background 40..79 by faint edges, A does not
    edges = chain(0, 20, 1.0) + chain(20, 20, 1.0) + [(19, 20, 0.02)]
    edges += [(20 + k, 40 + k, 0.003) for k in range(20)] + background(40, 40)
    graph, positive, negative, p = solve(edges, 80, [0], list(range(40, 80)))
    a, b = np.arange(1, 20), np.arange(20, 40)
    assert p[a].min() > 0.6 and 0.15 < p[b].min() < p[b].max() < 0.5, "B must sit on a lower plateau, above 0.15"
    reach = plateau_reach(graph.i, graph.j, graph.w, positive, negative, p)
    assert reach[a].all(), "the seed's plateau must join whole"
    assert not reach[b].any(), "the plateau across the weak bridge must stay out"
    assert (p[b] >= 0.15).all(), "the fixed threshold would have taken it in (the test would show no difference)"
    assert p[b].max() < plateau_threshold(graph.i, graph.j, graph.w, positive, negative, p) <= p[a].min()


def test_a_smooth_falloff_along_strong_edges_stays_one_plateau():
    from arthrosplat.ar.plateaus import plateau_reach

    # a ligament 0..39 held by strong edges, every Gaussian faintly tied to the background 40..119:
    # p falls smoothly from the seed to its far end, well below 0.15 there
    edges = chain(0, 40, 1.0) + [(k, 40 + k, 0.02) for k in range(40)] + background(40, 80)
    graph, positive, negative, p = solve(edges, 120, [0], list(range(40, 120)))
    ligament = np.arange(1, 40)
    assert p[ligament].min() < 0.05 and np.all(np.diff(p[ligament]) < 0), "p must fall off smoothly"
    reach = plateau_reach(graph.i, graph.j, graph.w, positive, negative, p)
    assert reach[ligament].all(), f"the falloff was cut: {reach[ligament].sum()} of {len(ligament)} joined"
    assert not reach[40:].any()


def test_normalised_cuts_of_a_prefix_match_a_direct_count():
    from arthrosplat.ar.plateaus import normalised_cuts

    rng = np.random.default_rng(0)
    n = 12
    i, j = np.triu_indices(n, 1)
    w = rng.uniform(0.0, 1.0, len(i))
    order = rng.permutation(n)
    counted = rng.uniform(size=n) < 0.7
    counted[order[0]] = counted[order[-1]] = True
    degree = np.bincount(i, w, n) + np.bincount(j, w, n)
    for volume_of in (None, counted):
        ncut = normalised_cuts(i, j, w, order, volume_of)
        held = np.ones(n, bool) if volume_of is None else volume_of
        for k in range(n - 1):
            inside = np.isin(np.arange(n), order[: k + 1])
            cut = w[inside[i] != inside[j]].sum()
            expected = cut / degree[inside & held].sum() + cut / degree[~inside & held].sum()
            assert ncut[k] == pytest.approx(expected, rel=1e-9)


def test_nothing_reachable_means_nothing_joins():
    from arthrosplat.ar.plateaus import plateau_reach, plateau_threshold

    edges = chain(0, 5, 1.0) + chain(5, 5, 1.0)  # two separate pieces: the seed's and a loose one
    graph, positive, negative, p = solve(edges, 10, [0, 1, 2, 3, 4], [5])
    assert plateau_threshold(graph.i, graph.j, graph.w, positive, negative, p) == float("inf")
    assert not plateau_reach(graph.i, graph.j, graph.w, positive, negative, p).any()
    with pytest.raises(ValueError):
        plateau_threshold(graph.i, graph.j, graph.w[:-1], positive, negative, p)


def test_segment_uses_the_plateaus_by_default_and_labels_the_ligament_whole(monkeypatch):
    """``SegmentSettings()`` (``plateaus=True``, the default) gates the colour pull by the plateau (spied),
    ``plateaus=False`` by the threshold, and on the test ligament an 8-column seed from the front still
    labels the ligament, not the table, block or cylinder."""
    import arthrosplat.ar.segment3d as segment3d

    from helpers.segment_scenes import SEGMENT_CAMERA as CAMERA
    from helpers.segment_scenes import front_pose, ligament_scene, truth_masks, views

    model, part = ligament_scene()
    seen, eye = segment3d.visibility(model, views(), CAMERA.K, CAMERA.width, CAMERA.height)
    graph = segment3d.neighbour_graph(model, eye=eye)
    ligament = truth_masks(model, part, [0], front_pose()[None])[0]
    seed = ligament.copy()
    seed[:, np.nonzero(ligament.any(axis=0))[0][0] + 8 :] = False
    fg, bg = segment3d.view_evidence(
        model, front_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height, seed[None], ~ligament[None]
    )
    evidence = segment3d.Evidence(fg, bg, np.zeros(len(model), bool), np.zeros(len(model), bool))
    calls: list[int] = []

    def spy(*args):
        calls.append(1)
        return plateau_reach(*args)

    from arthrosplat.ar.plateaus import plateau_reach

    monkeypatch.setattr(segment3d, "plateau_reach", spy)
    segment3d.segment(model, evidence, seen, graph=graph, settings=segment3d.SegmentSettings(plateaus=False))
    assert not calls, "plateaus=False gates by p >= reach"
    assert segment3d.SegmentSettings().plateaus
    label = segment3d.segment(model, evidence, seen, graph=graph)
    assert calls
    assert label[part == 0].mean() > 0.9, f"{label[part == 0].mean():.2f} of the ligament"
    assert label[part == 1].mean() < 0.01 and label[part == 2].mean() < 0.02 and not label[part == 3].any()
