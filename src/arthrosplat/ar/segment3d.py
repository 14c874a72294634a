"""3D segmentation over the Gaussians: a prompt on a few views → the whole structure, by min-cut.

A mask on one frame labels only the Gaussians that frame sees; the far side of a ligament, seen
later from the other side, carries no mark. Here the label is a binary labelling of *every*
Gaussian that minimises

    E(l) = Σᵢ Uᵢ(lᵢ) + λ Σ₍ᵢ,ⱼ₎ wᵢⱼ [lᵢ ≠ lⱼ]

over a graph of the Gaussians (their ``k`` nearest spatial neighbours), solved exactly by a
min-cut (PyMaxflow, Boykov–Kolmogorov):

- **Prompt evidence** (the optimal 2D→3D assignment, as in FlashSplat): in every constraint view,
  each Gaussian's blending weight inside the foreground mask and inside the background region
  (``blending_weights``: hidden Gaussians have none). Labelling it foreground costs its background
  weight and vice versa, so a Gaussian hidden in all constraint views is no evidence either way.
- **Hard seeds**: Gaussians under an ``--add`` / ``--remove`` click are fixed to the label or
  out of it (infinite terminal capacity). A remove click also weighs in the background colour
  model as much as all the evidence, except a removal of the structure's own colour: that says
  nothing about colour, and with a small seed it would outweigh the seed's colour and take the
  structure out with the neighbour. An add click may only add: its Gaussians are foreground
  colour samples like the prompt's and are never the walk's negatives, and the prompt's
  Gaussians it covers stay the walk's sources.
- **Appearance** (as GrabCut does, on the Gaussians instead of pixels): colour histograms of the
  evidence's foreground and background Gaussians in chromaticity (brightness falls off with the
  scope's light, hue does not), refitted once from the first cut. Scaled by each Gaussian's
  visibility from the keyframes: a Gaussian no view shows has no trained colour to trust.
- **Smoothness** (GaussianCut's graph): wᵢⱼ = exp(−β|Δchroma|²) · |nᵢ·nⱼ|² · exp(−(d/h)²), β
  from the mean colour contrast over the edges (GrabCut's rule), ``h`` the typical neighbour
  spacing, normals the flat Gaussians' shortest axes (1 for round ones).

A Gaussian no prompt sees leans slightly (``prior``) to the background, so the label reaches into
unseen surface only as far as the graph holds it. Of the cut's foreground only the connected
parts (over the graph) that hold prompt evidence or a hard seed are kept: a structure that is one
connected surface comes out whole, a separate object of the same colour does not join.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from arthrosplat.ar.model import GaussianModel, blending_weights
from arthrosplat.ar.plateaus import plateau_reach
from arthrosplat.errors import ArthrosplatError

log = logging.getLogger(__name__)

HARD = 1e9
"""Terminal capacity of a hard seed (larger than any cut of the graph)."""


@dataclass(frozen=True)
class SegmentSettings:
    """Weights of the min-cut energy (the defaults were tuned on the phantom trials, ``docs/ar.md``).

    ``k``: neighbours per Gaussian; ``smoothness``: λ; ``prior``: the lean to the background of a
    Gaussian no prompt sees; ``evidence``: weight of the prompt term
    (a fully seen Gaussian's evidence is ±``evidence``); ``appearance``: weight of the colour term;
    ``evidence_px``: prompt weight (pixels' worth) at which a Gaussian's evidence is trusted fully;
    ``visible_px``: keyframe visibility (pixels' worth) at which its colour is trusted fully;
    ``bins``: chromaticity histogram bins per axis; ``crease_spacings``: how sharply concave
    creases cut the graph (:func:`neighbour_graph`); ``max_gap``: edges longer than this many
    spacings are dropped; ``reach``: the least :func:`reach_probability` at which a Gaussian no
    prompt sees may be pulled into the label by its colour (0: everywhere, the rule before issue 25);
    ``plateaus``: instead of ``reach``, the unseen Gaussians on the seed's side of the cheapest
    normalised cut along that probability may be (:mod:`arthrosplat.ar.plateaus`; the default
    since issue 25's fifth round, ``docs/ar.md``; ``False``: the ``reach`` threshold).
    """

    k: int = 10
    crease_spacings: float = 4.0
    smoothness: float = 0.5
    prior: float = 0.1
    evidence: float = 4.0
    appearance: float = 0.6
    evidence_px: float = 0.5
    visible_px: float = 1.0
    bins: int = 24
    max_gap: float = 3.0
    reach: float = 0.15
    plateaus: bool = True


@dataclass
class Evidence:
    """What the prompts say about each Gaussian (``[N]`` arrays).

    ``fg``, ``bg``: blending weight (pixels' worth) inside the foreground / background region of
    all constraint views, each view scaled by its weight; ``hard_fg``, ``hard_bg``: bool seeds.
    """

    fg: np.ndarray
    bg: np.ndarray
    hard_fg: np.ndarray
    hard_bg: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Evidence:
        return cls(np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))


@dataclass
class Graph:
    """The Gaussians' neighbour graph: undirected edges ``i [E]``, ``j [E]`` (i < j), weights ``w [E]`` in 0..1."""

    i: np.ndarray
    j: np.ndarray
    w: np.ndarray
    spacing: float


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """``[N, 2]`` (r, g) / (r + g + b) of colours ``rgb [N, 3]`` in 0..1 (⅓, ⅓ for black)."""
    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    total = rgb.sum(axis=1, keepdims=True)
    return np.where(total > 1e-6, rgb[:, :2] / np.maximum(total, 1e-6), 1.0 / 3.0)


def oriented_normals(model: GaussianModel, eye: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Surface normals ``[N, 3]`` turned towards the camera that sees each Gaussian (``eye [N, 3]``,
    from :func:`visibility`; an unseen Gaussian faces the mean of the cameras), and flatness ``[N]``."""
    normals, flatness = model.normals()
    if eye is None:
        return normals, flatness
    means = model.means.detach().cpu().numpy().astype(np.float64)
    seen = np.isfinite(eye).all(axis=1)
    towards = np.where(seen[:, None], eye, np.nanmean(eye, axis=0) if seen.any() else means.mean(axis=0)) - means
    flip = (normals * towards).sum(axis=1) < 0
    normals[flip] *= -1.0
    return normals, flatness


def neighbour_graph(
    model: GaussianModel, settings: SegmentSettings = SegmentSettings(), eye: np.ndarray | None = None
) -> Graph:
    """The ``k``-nearest-neighbour graph of the Gaussians' centres with GaussianCut-style weights.

    ``eye [N, 3]`` (:func:`visibility`) orients the normals so that creases tell convex from
    concave: an edge across a concave crease (where a ligament meets the bone, or two structures
    touch) is weakened by exp(−(κ·r)²), κ = −Δp·Δn / |Δp|² its curvature and r =
    ``crease_spacings`` × spacing, while convex bends (around a ligament) keep full weight — so
    the cut runs along the creases between parts (the minima rule of part segmentation), not
    around the bend where the seed view's evidence ends. Without ``eye`` the unoriented
    alignment |nᵢ·nⱼ|² is used.
    """
    from scipy.spatial import cKDTree

    means = model.means.detach().cpu().numpy().astype(np.float64)
    n = len(means)
    k = min(settings.k, n - 1)
    if k < 1:
        return Graph(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 1.0)
    dist, nbr = cKDTree(means).query(means, k=k + 1)
    dist, nbr = dist[:, 1:], nbr[:, 1:]
    spacing = float(np.median(dist[:, 0])) or 1.0
    rows = np.repeat(np.arange(n), k)
    cols = nbr.ravel()
    d = dist.ravel()
    keep = (d <= settings.max_gap * spacing * 2.0) & (cols < n)
    i, j = np.minimum(rows, cols)[keep], np.maximum(rows, cols)[keep]
    d = d[keep]
    pair = np.unique(i * n + j, return_index=True)[1]
    i, j, d = i[pair], j[pair], d[pair]
    chroma = chromaticity(model.rgb())
    contrast = ((chroma[i] - chroma[j]) ** 2).sum(axis=1)
    beta = 1.0 / (2.0 * max(float(contrast.mean()), 1e-12)) if len(contrast) else 0.0
    normals, flatness = oriented_normals(model, eye)
    flat = flatness < 0.5
    if eye is None:
        align = np.abs((normals[i] * normals[j]).sum(axis=1)) ** 2
    else:
        step = means[j] - means[i]
        kappa = (step * (normals[j] - normals[i])).sum(axis=1) / np.maximum((step**2).sum(axis=1), 1e-12)
        align = np.exp(-((np.maximum(-kappa, 0.0) * settings.crease_spacings * spacing) ** 2))
    align = np.where(flat[i] & flat[j], align, 1.0)
    h = 2.0 * spacing
    w = np.exp(-beta * contrast) * align * np.exp(-((d / h) ** 2))
    return Graph(i.astype(np.int64), j.astype(np.int64), w, spacing)


def view_evidence(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    fg_masks: np.ndarray,
    bg_masks: np.ndarray,
    weights: np.ndarray | None = None,
    batch: int = 4,
    facing: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Blending weight of every Gaussian inside foreground and background regions of C views.

    With ``facing`` a flat Gaussian's weight is scaled by cos² of the angle between its normal and
    its line of sight: seen edge-on, a surfel on the structure's rim straddles the silhouette and
    spills onto the background; its word is taken from the views that face it (and the graph).

    Args:
        T_world_cam: ``[C, 4, 4]``; ``K``: ``[3, 3]``.
        fg_masks, bg_masks: ``[C, H, W]`` bool (a pixel in neither is no evidence).
        weights: ``[C]`` per-view weight (default 1).

    Returns:
        ``fg [N]``, ``bg [N]`` float64: Σ over views of weight · Σ over region pixels of wᵢ(p).
    """
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    fg_masks = np.asarray(fg_masks, dtype=bool).reshape(len(T), height, width)
    bg_masks = np.asarray(bg_masks, dtype=bool).reshape(len(T), height, width)
    weights = np.ones(len(T)) if weights is None else np.asarray(weights, dtype=np.float64)
    fg = np.zeros(len(model))
    bg = np.zeros(len(model))
    for start in range(0, len(T), batch):
        s = slice(start, start + batch)
        maps = np.stack([fg_masks[s], bg_masks[s]], axis=1).astype(np.float32)
        w, _, _ = blending_weights(model, T[s], K, width, height, maps)
        scale = weights[s, None] * (_facing(model, T[s]) if facing else 1.0)
        fg += (w[:, :, 0] * scale).sum(axis=0)
        bg += (w[:, :, 1] * scale).sum(axis=0)
    return fg, bg


def _facing(model: GaussianModel, T_world_cam: np.ndarray) -> np.ndarray:
    """``[C, N]`` cos² of each flat Gaussian's normal to its line of sight from each camera (1 for round ones)."""
    normals, flatness = model.normals()
    means = model.means.detach().cpu().numpy().astype(np.float64)
    sight = T_world_cam[:, None, :3, 3] - means[None]
    cos = np.abs((sight * normals[None]).sum(axis=2)) / np.maximum(np.linalg.norm(sight, axis=2), 1e-12)
    return np.where(flatness[None] < 0.5, cos**2, 1.0)


def visibility(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    valid: np.ndarray | None = None,
    batch: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """How much views ``T_world_cam [C, 4, 4]`` see each Gaussian, and from where.

    Returns:
        ``seen [N]`` float64: blending weight summed over every pixel (inside ``valid``) of every
        view; ``eye [N, 3]``: the centre of the camera that sees the Gaussian most (world frame;
        nan for a Gaussian no view shows) — the side its surface faces.
    """
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    ones = np.ones((height, width), np.float32) if valid is None else np.asarray(valid, np.float32)
    total = np.zeros(len(model))
    best = np.zeros(len(model))
    eye = np.full((len(model), 3), np.nan)
    for start in range(0, len(T), batch):
        chunk = T[start : start + batch]
        w, _, _ = blending_weights(
            model, chunk, K, width, height, np.broadcast_to(ones, (len(chunk), 1, height, width))
        )
        w = w[:, :, 0]
        total += w.sum(axis=0)
        top = w.argmax(axis=0)
        better = w[top, np.arange(len(model))] > np.maximum(best, 1e-6)
        best[better] = w[top[better], np.nonzero(better)[0]]
        eye[better] = chunk[top[better], :3, 3]
    return total, eye


def click_gaussians(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    uv: np.ndarray,
    radius_px: float = 2.5,
    min_share: float = 0.1,
) -> np.ndarray:
    """Ids of the visible Gaussians under clicked pixels ``uv [P, 2]`` (working pixels) of one view.

    Each click is a disc of ``radius_px``; a Gaussian is taken when its weight in the disc is at
    least ``min_share`` of the strongest Gaussian's there (the surface the user sees, not the
    faint tails of its neighbours).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    picked: list[np.ndarray] = []
    for pu, pv in uv:
        disc = ((u - pu) ** 2 + (v - pv) ** 2 <= radius_px**2).astype(np.float32)
        if not disc.any():
            raise ArthrosplatError(f"click {pu:.1f},{pv:.1f} lies outside the {width}x{height} view")
        w, _, _ = blending_weights(model, T_world_cam, K, width, height, disc[None, None])
        w = w[0, :, 0]
        if w.max() <= 1e-6:
            raise ArthrosplatError(f"no surface under the click at {pu:.1f},{pv:.1f}")
        picked.append(np.nonzero(w >= min_share * w.max())[0])
    return np.unique(np.concatenate(picked)).astype(np.int64)


def _histogram(chroma: np.ndarray, weights: np.ndarray, bins: int) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    hist, _, _ = np.histogram2d(chroma[:, 0], chroma[:, 1], bins=bins, range=((0, 1), (0, 1)), weights=weights)
    hist = gaussian_filter(hist, 1.0) + 1e-3 * max(float(weights.sum()), 1.0) / bins**2
    return hist / hist.sum()


def _appearance(chroma: np.ndarray, fg_w: np.ndarray, bg_w: np.ndarray, bins: int) -> np.ndarray:
    """Log-likelihood ratio ``[N]`` of foreground over background colour, clipped to ±1 after /3."""
    if fg_w.sum() <= 0 or bg_w.sum() <= 0:
        return np.zeros(len(chroma))
    pf, pb = _histogram(chroma, fg_w, bins), _histogram(chroma, bg_w, bins)
    idx = np.clip((chroma * bins).astype(int), 0, bins - 1)
    ratio = np.log(pf[idx[:, 0], idx[:, 1]]) - np.log(pb[idx[:, 0], idx[:, 1]])
    return np.clip(ratio / 3.0, -1.0, 1.0)


def _removal_weights(
    evidence: Evidence, fg_w: np.ndarray, bg_w: np.ndarray, removal_has_own_colour: bool
) -> np.ndarray:
    """``[N]`` background colour weight of the remove clicks' Gaussians: as much as all the evidence."""
    total = float(fg_w.sum() + bg_w.sum())
    return np.where(evidence.hard_bg & removal_has_own_colour, total / max(int(evidence.hard_bg.sum()), 1), 0.0)


def _removed_colour(evidence: Evidence, chroma: np.ndarray, bins: int) -> np.ndarray | None:
    """``[N]`` bool: the Gaussians whose colour is likelier under the removal clicks' colour model
    than under the prompts' foreground; ``None`` without a removal, or when the removal has the
    structure's own colour (it would take most of the foreground): then colour says nothing about it.
    """
    if not evidence.hard_bg.any():
        return None
    positive = (evidence.fg > evidence.bg) & ~evidence.hard_bg
    if not positive.any():
        return None
    removed = _histogram(chroma, evidence.hard_bg.astype(np.float64), bins)
    kept = _histogram(chroma, np.where(positive, evidence.fg, 0.0), bins)
    idx = np.clip((chroma * bins).astype(int), 0, bins - 1)
    overruled = (removed[idx[:, 0], idx[:, 1]] > kept[idx[:, 0], idx[:, 1]]) & ~evidence.hard_fg
    if (overruled & positive).sum() > 0.5 * positive.sum():
        return None
    return overruled


def _cut(graph: Graph, unary: np.ndarray, evidence: Evidence, smoothness: float) -> np.ndarray:
    import maxflow

    n = len(unary)
    g = maxflow.Graph[float](n, len(graph.i))
    nodes = g.add_nodes(n)
    if len(graph.i):
        caps = smoothness * graph.w
        g.add_edges(nodes[graph.i], nodes[graph.j], caps, caps)
    source = np.where(unary > 0, unary, 0.0)  # cost of putting i in the background
    sink = np.where(unary < 0, -unary, 0.0)  # cost of putting i in the foreground
    source[evidence.hard_fg] = HARD
    sink[evidence.hard_fg] = 0.0
    sink[evidence.hard_bg] = HARD
    source[evidence.hard_bg] = 0.0
    g.add_grid_tedges(nodes, source, sink)
    g.maxflow()
    return ~np.asarray(g.get_grid_segments(nodes), dtype=bool)


def reach_probability(graph: Graph, positive: np.ndarray, negative: np.ndarray, tolerance: float = 1e-5) -> np.ndarray:
    """How much the surface, not colour, ties each Gaussian to the prompt: ``[N]`` in 0..1.

    The random walker's probability (Grady 2006) over the graph's weights (colour contrast,
    creases, gaps: :func:`neighbour_graph`) that a walk from the Gaussian meets a ``positive``
    Gaussian (``[N]`` bool: prompt evidence for the structure) before a ``negative`` one (evidence
    against it); 1 and 0 on those. A part joined to the structure by a few weak edges across a
    crease or a gap, and to the seen background by many, scores low even when it has the
    structure's colour; a Gaussian in no component with a positive one scores 0. Solved by
    conjugate gradients on the graph Laplacian (a 10⁻⁶ leak to 0 keeps unreachable parts defined).
    """
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import cg

    n = len(positive)
    p = np.where(positive, 1.0, 0.0)
    free = ~(positive | negative)
    if not positive.any() or not free.any() or not len(graph.i):
        return p
    w = graph.w
    W = coo_matrix((np.r_[w, w], (np.r_[graph.i, graph.j], np.r_[graph.j, graph.i])), shape=(n, n)).tocsr()
    degree = np.asarray(W.sum(axis=1)).ravel()
    index = np.nonzero(free)[0]
    A = (diags(degree[index] + 1e-6) - W[index][:, index]).tocsr()
    b = np.asarray(W[index][:, np.nonzero(positive)[0]].sum(axis=1)).ravel()
    jacobi = diags(1.0 / np.maximum(degree[index] + 1e-6, 1e-12))
    x, _ = cg(A, b, M=jacobi, rtol=tolerance, maxiter=2000)
    p[index] = np.clip(x, 0.0, 1.0)
    return p


def _connected_to_evidence(graph: Graph, label: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    keep = label[graph.i] & label[graph.j]
    n = len(label)
    adj = coo_matrix((np.ones(int(keep.sum())), (graph.i[keep], graph.j[keep])), shape=(n, n))
    _, comp = connected_components(adj, directed=False)
    good = np.unique(comp[label & anchors])
    return label & np.isin(comp, good)


def segment(
    model: GaussianModel,
    evidence: Evidence,
    visible: np.ndarray,
    *,
    graph: Graph | None = None,
    settings: SegmentSettings = SegmentSettings(),
) -> np.ndarray:
    """The 3D label: ``[N]`` bool over the Gaussians from the prompts' ``evidence``.

    Args:
        evidence: prompt weights and hard seeds per Gaussian (:func:`view_evidence`, :func:`click_gaussians`).
        visible: ``[N]`` keyframe visibility (:func:`visibility`'s ``seen``), pixels' worth.
        graph: a precomputed :func:`neighbour_graph` (built when ``None``).
    """
    n = len(model)
    if graph is None:
        graph = neighbour_graph(model, settings)
    chroma = chromaticity(model.rgb())
    # A mask that spilled onto a neighbour gives the neighbour's seen side foreground evidence that
    # a click on its other side cannot outweigh: where the removal has a colour of its own, the
    # prompts' evidence on Gaussians of that colour is dropped (left to the cut).
    overruled = _removed_colour(evidence, chroma, settings.bins)
    fg_soft = evidence.fg if overruled is None else np.where(overruled, 0.0, evidence.fg)
    seen = fg_soft + evidence.bg
    data = np.where(seen > 0, (fg_soft - evidence.bg) / np.maximum(seen, 1e-12), 0.0)
    data *= np.minimum(1.0, seen / settings.evidence_px) * settings.evidence
    prompted = (fg_soft > evidence.bg) & (fg_soft >= 0.05)
    positive = prompted | evidence.hard_fg
    if not positive.any():
        raise ArthrosplatError("the prompts select no visible Gaussian")
    # An add click's Gaussians are the structure, whatever a mask's edge said about them.
    negative = (((evidence.bg > evidence.fg) & (evidence.bg >= 0.05)) & ~evidence.hard_fg) | evidence.hard_bg
    trust = np.minimum(1.0, np.asarray(visible, np.float64) / settings.visible_px)
    # Where no prompt saw a Gaussian, a slight lean to "not it": the label reaches into unseen
    # surface only as far as the graph holds it (the far side of a ligament, not a loose tail).
    prior = np.where(seen > 0.05 * settings.evidence_px, 0.0, settings.prior)
    # A remove click is the user's word: its Gaussians weigh as much in the background colour
    # model as all the mask evidence together (so a removed neighbour's colour stops pulling its
    # rest in), unless it has the structure's own colour. An add click may only add: its Gaussians
    # are foreground samples like the prompt's, one each. Weighed as all the evidence, they took
    # the share of the structure's own colour in the normalised histogram and turned it to
    # background (the full-size F trial: one add click, recall 0.96 -> 0.02; docs/ar.md).
    fg_w = np.where(positive, np.maximum(evidence.fg, 1.0), 0.0)
    bg_w = np.where(negative, np.maximum(evidence.bg, 1.0), 0.0)
    bg_w = bg_w + _removal_weights(evidence, fg_w, bg_w, overruled is not None)
    # Growth needs evidence: a Gaussian no prompt sees may be pushed out by its colour but pulled in
    # only where the surface ties it to the prompt (a neighbour of the structure's colour, across a
    # crease or a gap from it, is not the structure).
    # The walk starts from the prompts' own evidence: an add click fixes its Gaussians in the label
    # (and the graph carries it), but does not widen where colour may pull (measured on the orbit F:
    # with the click's Gaussians as walk sources its one add click let the PCL back in, 0.81 → 0.72);
    # nor does it narrow it: the prompt's Gaussians it also covers stay sources.
    anchors = prompted if prompted.any() else positive
    probability = reach_probability(graph, anchors, negative)
    if settings.plateaus:
        # The walker's probability forms plateaus joined by jumps across weak edges; the unseen
        # Gaussians on the seed's side of the cheapest normalised cut along it join as a whole.
        tied = plateau_reach(graph.i, graph.j, graph.w, anchors, negative, probability)
    else:
        tied = probability >= settings.reach
    reach = (seen > 0.05 * settings.evidence_px) | tied
    for _ in range(2):
        colour = _appearance(chroma, fg_w, bg_w, settings.bins)
        unary = data + settings.appearance * trust * np.where(reach, colour, np.minimum(colour, 0.0)) - prior
        label = _connected_to_evidence(graph, _cut(graph, unary, evidence, settings.smoothness), positive)
        # GrabCut's second round: the colour models from the first labelling (weighted by how
        # much of each Gaussian is seen), the prompts' background kept.
        fg_w = np.where(label, trust, 0.0)
        bg_w = np.where(~label, trust, 0.0) + np.where(negative, 1.0, 0.0)
        bg_w = bg_w + _removal_weights(evidence, fg_w, bg_w, overruled is not None)
    log.info(
        "3D label: %d of %d Gaussians (%d with prompt evidence, %d hard seeds)",
        int(label.sum()),
        n,
        int(positive.sum()),
        int(evidence.hard_fg.sum() + evidence.hard_bg.sum()),
    )
    return label
