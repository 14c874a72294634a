"""Which unseen Gaussians the prompt's surface reaches: the walker's plateau tied to the seed, by a normalised cut.

The random walker (:func:`arthrosplat.ar.segment3d.reach_probability`) gives every Gaussian no
prompt sees a probability p of meeting the prompt's foreground before its background. Its level
depends on the seed's size (a 70 px seed leaves the whole far side of a ligament near 0.35, a
whole-ligament seed near 0.97), so no fixed threshold on p keeps a ligament's far side and drops
its neighbour (``docs/ar.md``). Its *shape* does not: p is nearly constant over one surface
(a plateau) and jumps where the surface meets another one across weak edges (a crease, a gap, a
colour edge), while along a surface held by strong edges it falls off smoothly.

So the threshold is put where the graph itself is cut most cheaply: the spectral sweep cut, with
the walker's harmonic potential as the embedding. The Gaussians are ordered by p (the prompt's
foreground first, then the unseen ones from high p to low); every prefix of that order is a
candidate "structure" side, and the prefix with the smallest normalised cut wins (Shi and Malik:
cut/vol(S) + cut/vol(rest) over the neighbour graph's weights). A smooth falloff along strong
edges is never a cheap place to cut, so a plateau joins or stays out as a whole; the jump across
the weak edges between two plateaus is. The unseen Gaussians above the cut may then be pulled
into the label by their colour (the gate in ``segment3d.segment``).

The cut counts every edge; the volumes leave out the prompt's foreground Gaussians, so that the
seed's own size does not move the cut (with them, a 1 600-Gaussian seed put it at p 0.46, inside
the structure's falloff towards the seen background; without them at 0.35, while the 44-Gaussian
seed of the orbit keeps its cut at 0.24).

Only prefixes down to the reachable unseen Gaussians are tried (p above :data:`REACHABLE`):
below it p is the Laplacian's 10⁻⁶ leak, not a tie to the prompt.
"""

from __future__ import annotations

import numpy as np

REACHABLE = 1e-3
"""Walker probability below which a Gaussian counts as not reached by the prompt at all."""


def sweep_order(positive: np.ndarray, negative: np.ndarray, probability: np.ndarray) -> np.ndarray:
    """Gaussian ids ``[N]``: the ``positive`` ones, the unseen ones by ``probability`` (high first), the rest."""
    free = ~(positive | negative)
    key = np.where(positive, 2.0, np.where(free, probability, -1.0))
    return np.argsort(-key, kind="stable")


def normalised_cuts(
    i: np.ndarray, j: np.ndarray, w: np.ndarray, order: np.ndarray, counted: np.ndarray | None = None
) -> np.ndarray:
    """``[N]``: the normalised cut of every prefix of ``order`` (entry k: the first k + 1 ids) in the
    undirected graph of edges ``i``, ``j`` with weights ``w``; O(E + N) by a difference array.

    Every edge counts in the cut; the volumes (sums of degrees) count only the ``counted`` ids
    (``[N]`` bool, default all)."""
    n = len(order)
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    lo, hi = np.minimum(rank[i], rank[j]), np.maximum(rank[i], rank[j])
    # an edge is cut by the prefixes that hold exactly its lower-ranked end
    cut = np.cumsum(np.bincount(lo + 1, w, n + 1) - np.bincount(hi + 1, w, n + 1))[1:]
    degree = np.bincount(i, w, n) + np.bincount(j, w, n)
    if counted is not None:
        degree = np.where(counted, degree, 0.0)
    volume = np.cumsum(degree[order])
    rest = volume[-1] - volume
    return cut / np.maximum(volume, 1e-12) + cut / np.maximum(rest, 1e-12)


def plateau_threshold(
    i: np.ndarray, j: np.ndarray, w: np.ndarray, positive: np.ndarray, negative: np.ndarray, probability: np.ndarray
) -> float:
    """The walker probability at the cheapest normalised cut of the sweep (``inf``: no unseen Gaussian joins).

    Args:
        i, j, w: the neighbour graph's edges and weights (:class:`arthrosplat.ar.segment3d.Graph`).
        positive, negative: ``[N]`` bool, the prompt's evidence for and against the structure.
        probability: ``[N]`` the walker's probability (1 on ``positive``, 0 on ``negative``).
    """
    positive = np.asarray(positive, bool)
    negative = np.asarray(negative, bool) & ~positive
    probability = np.asarray(probability, np.float64)
    if len(i) != len(j) or len(i) != len(w):
        raise ValueError(f"edge arrays differ in length: {len(i)}, {len(j)}, {len(w)}")
    if not (len(positive) == len(negative) == len(probability)):
        raise ValueError("positive, negative and probability must have one entry per Gaussian")
    free = ~(positive | negative)
    reachable = int((free & (probability > REACHABLE)).sum())
    first = int(positive.sum())
    if first == 0 or reachable == 0 or not len(i):
        return float("inf")
    order = sweep_order(positive, negative, probability)
    ncut = normalised_cuts(np.asarray(i), np.asarray(j), np.asarray(w, np.float64), order, ~positive)
    best = first - 1 + int(np.argmin(ncut[first - 1 : first + reachable]))
    return float("inf") if best < first else float(probability[order[best]])


def plateau_reach(
    i: np.ndarray, j: np.ndarray, w: np.ndarray, positive: np.ndarray, negative: np.ndarray, probability: np.ndarray
) -> np.ndarray:
    """``[N]`` bool: the unseen Gaussians on the seed's side of the cheapest cut (:func:`plateau_threshold`)."""
    threshold = plateau_threshold(i, j, w, positive, negative, probability)
    free = ~(np.asarray(positive, bool) | np.asarray(negative, bool))
    return free & (np.asarray(probability, np.float64) >= threshold)
