"""Calibration of the measurement σ, and what the refusals remove from the error tail, on phantoms.

Each trial is a folder with ``phantom/`` (``arthrosplat phantom``) and ``run/`` (``arthrosplat
reconstruct`` then ``arthrosplat evaluate``, whose ``run/eval/alignment.json`` maps the run into
the GT's millimetres). On each, the evaluation's random-pairs protocol (``--pairs`` random pixel
pairs of registered frames, GT points by ray casting) is run through ``ArRun.pick_checked``: the
same checks, snaps and refusals as ``arthrosplat measure``. Reported per trial: the error of every
pair as the tool answered it before the checks (the raw picks), and of the answered pairs after
them, with their tail (p95, share over 2 / 3 mm, by depth band) and the refusal share by reason.

The σ model's coefficients (``arthrosplat.ar.uncertainty``) are fitted by maximum likelihood of the
answered distance errors of the ``--fit`` trials only, and its coverage (share of errors within
k·σ against the Gaussian 2Φ(k) − 1) is reported on the other trials — never tuned on a test
scene. The reliability plot shows expected against observed coverage at several multiples.
Usage::

    python benchmarks/measure_calibration.py --trials DIR... (--fit NAME... | --model EARLIER.json)
        --json OUT.json [--plot OUT.png] [--pairs 500] [--seed 0]

(a trial's name is its folder's name).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("measure_calibration")

MULTIPLES = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])


def expected_coverage(k: np.ndarray) -> np.ndarray:
    """Share of a zero-mean Gaussian within ±k σ: 2Φ(k) − 1."""
    return np.array([math.erf(v / math.sqrt(2.0)) for v in np.asarray(k, dtype=float)])


def trial_pairs(folder: Path, pairs: int, seed: int) -> dict[str, Any]:
    """The protocol on one trial: per pair the GT points, raw and judged picks, σ design and codes."""
    from arthrosplat.ar.session import ArRun
    from arthrosplat.ar.uncertainty import FEATURES, alignment_scale_variance, pair_design
    from arthrosplat.evaluate.align import Similarity
    from arthrosplat.evaluate.ground_truth import load_ground_truth
    from arthrosplat.evaluate.measurement import (
        gt_pair_points,
        pair_far_depth,
        sample_pixel_pairs,
    )
    from arthrosplat.io import read_json
    from arthrosplat.run import RunPaths

    paths = RunPaths(folder / "run")
    session = ArRun(paths)
    fps = float(read_json(paths.frames_index, "frames index")["fps"])
    gt = load_ground_truth(folder / "phantom" / "gt", fps)
    alignment = Similarity.from_dict(read_json(paths.eval_dir / "alignment.json", "alignment"))
    registered, _ = session.trajectory
    frames = np.array([int(f) for f in registered if int(f) in gt.poses])
    fov = gt.fov_mask if gt.fov_mask is not None else np.ones((gt.camera.height, gt.camera.width), bool)
    sample = sample_pixel_pairs(frames, fov, pairs, seed=seed)
    g1, g2 = gt_pair_points(gt.mesh, gt.camera.K, gt.poses, sample)
    P = len(sample)
    out = {name: np.full((P, 3), np.nan) for name in ("raw1", "raw2", "p1", "p2", "r1", "r2")}
    width = len(FEATURES)
    out.update(t1=np.full(P, np.nan), t2=np.full(P, np.nan), f1=np.zeros((P, width)), f2=np.zeros((P, width)))
    codes: list[list[str | None]] = [[None, None] for _ in range(P)]
    snapped = np.zeros((P, 2), dtype=bool)
    relayered = np.zeros((P, 2), dtype=bool)
    from tqdm import tqdm

    for frame in tqdm(np.unique(sample.frame), desc=folder.name, leave=False):
        rows = np.nonzero(sample.frame == frame)[0]
        picks = session.pick_checked(int(frame), np.concatenate([sample.uv1[rows], sample.uv2[rows]]))
        n = len(rows)
        for end, sl in ((1, slice(0, n)), (2, slice(n, 2 * n))):
            out[f"raw{end}"][rows] = picks.raw_points[sl]
            out[f"p{end}"][rows] = picks.points[sl]
            out[f"r{end}"][rows] = picks.directions[sl]
            out[f"t{end}"][rows] = picks.distance[sl] * alignment.scale
            out[f"f{end}"][rows] = picks.features[sl]
            snapped[rows, end - 1] = np.isfinite(picks.snapped[sl]).all(axis=1)
            relayered[rows, end - 1] = picks.relayered[sl]
            for i, r in enumerate(rows):
                codes[r][end - 1] = picks.code[sl][i]
    chord = out["p2"] - out["p1"]
    u = chord / np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-300)
    length = np.linalg.norm(chord, axis=1) * alignment.scale
    design = pair_design(u, u, out["r1"], out["r2"], out["t1"], out["t2"], out["f1"], out["f2"], length)
    # The run's own scale variance, as `arthrosplat measure` adds it to c_scale for the evaluation's scale.
    own = alignment_scale_variance(read_json(paths.eval_dir / "alignment.json", "alignment")) or 0.0
    q1, q2 = alignment.apply(out["p1"]), alignment.apply(out["p2"])
    signed = np.linalg.norm(q2 - q1, axis=1) - np.linalg.norm(g2 - g1, axis=1)
    return {"g1": g1, "g2": g2, "alignment": alignment, "design": design, "signed": signed, "codes": codes,
            "offset": own * np.square(length), "own_scale_variance": own,
            "snapped": snapped, "relayered": relayered, "far_depth": pair_far_depth(gt.poses, sample, g1, g2), **out}


def summarise(data: dict[str, Any]) -> dict[str, Any]:
    """Before (raw picks) and after (judged) figures of one trial, and the tail the refusals took."""
    from arthrosplat.evaluate.measurement import compare_pairs

    before = compare_pairs(data["g1"], data["g2"], data["raw1"], data["raw2"], data["alignment"], data["far_depth"])
    after = compare_pairs(data["g1"], data["g2"], data["p1"], data["p2"], data["alignment"], data["far_depth"])
    gt_ok = np.isfinite(data["g1"]).all(axis=1) & np.isfinite(data["g2"]).all(axis=1)
    raw_ok = gt_ok & np.isfinite(data["raw1"]).all(axis=1) & np.isfinite(data["raw2"]).all(axis=1)
    q = data["alignment"]
    raw_error = np.abs(np.linalg.norm(q.apply(data["raw2"]) - q.apply(data["raw1"]), axis=1)
                       - np.linalg.norm(data["g2"] - data["g1"], axis=1))
    answered = gt_ok & np.isfinite(data["p1"]).all(axis=1) & np.isfinite(data["p2"]).all(axis=1)
    big = raw_ok & (raw_error > 3.0)
    reasons: dict[str, int] = {}
    # The raw error of the pairs each check refused: does refusing them take the tail?
    refused_errors: dict[str, list[float]] = {}
    for ok, pair, raw, good in zip(gt_ok, data["codes"], raw_error, raw_ok):
        if ok:
            for code in {c for c in pair if c is not None}:
                reasons[code] = reasons.get(code, 0) + 1
                if good:
                    refused_errors.setdefault(code, []).append(float(raw))
    return {
        "before": before.summary(), "after": after.summary(),
        "refusals_by_reason": reasons,
        "refused_raw_error_mm_mean_by_reason": {k: float(np.mean(v)) for k, v in refused_errors.items()},
        "refused_raw_share_over_3mm_by_reason": {
            k: float(np.mean(np.array(v) > 3.0)) for k, v in refused_errors.items()
        },
        "snapped_pairs": int(np.sum(gt_ok & answered & data["snapped"].any(axis=1))),
        "relayered_pairs": int(np.sum(gt_ok & answered & data["relayered"].any(axis=1))),
        "tail_pairs_before": int(big.sum()),
        "tail_pairs_refused": int(np.sum(big & ~answered)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    from arthrosplat.ar.uncertainty import SigmaModel, coverage, fit_sigma_model

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", nargs="+", type=Path, required=True, help="trial folders (phantom/ and run/)")
    fit = parser.add_mutually_exclusive_group(required=True)
    fit.add_argument("--fit", nargs="+", help="names of the trials the σ model is fitted on")
    fit.add_argument("--model", type=Path,
                     help="take the coefficients of an earlier result JSON instead of fitting: every trial is a test")
    parser.add_argument("--pairs", type=int, default=500, help="random pixel pairs per trial (default 500)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pairs (default 0)")
    parser.add_argument("--json", type=Path, required=True, help="write the results here")
    parser.add_argument("--plot", type=Path, help="reliability plot PNG (default: beside --json)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    names = [t.name for t in args.trials]
    if args.fit is not None:
        unknown = set(args.fit) - set(names)
        if unknown or set(args.fit) == set(names):
            parser.error(f"--fit must name some, not all, of the trials {names} (unknown: {sorted(unknown)})")
    data = {t.name: trial_pairs(t, args.pairs, args.seed) for t in args.trials}

    def answered_rows(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = data[name]
        ok = np.isfinite(d["signed"]) & np.isfinite(d["design"]).all(axis=1)
        return d["design"][ok], d["signed"][ok], d["offset"][ok]

    if args.fit is not None:
        fit_design, fit_errors, fit_offset = (np.concatenate([answered_rows(n)[i] for n in args.fit]) for i in range(3))
        model = fit_sigma_model(fit_design, fit_errors, source=f"fitted on {', '.join(args.fit)}", offset=fit_offset)
    else:
        earlier = json.loads(args.model.read_text())["coefficients"]
        model = SigmaModel(tuple(earlier["along"]), earlier["lateral"], earlier["scale"], source=str(args.model))
    fitted = args.fit or []
    c = model.coefficients
    result: dict[str, Any] = {
        "fit_trials": fitted, "test_trials": [n for n in names if n not in fitted], "pairs": args.pairs,
        "model_source": model.source,
        "seed": args.seed, "coefficients": {"along": list(model.along), "lateral": model.lateral, "scale": model.scale},
        "multiples": MULTIPLES.tolist(), "expected_coverage": expected_coverage(MULTIPLES).tolist(), "trials": {},
    }
    curves: dict[str, np.ndarray] = {}
    for group in ("fit", "test"):
        members = [n for n in names if (n in fitted) == (group == "fit")]
        if not members:
            continue
        design, errors, offset = (np.concatenate([answered_rows(n)[i] for n in members]) for i in range(3))
        sigma = np.sqrt(design @ c + offset)
        curves[group] = coverage(errors, sigma, MULTIPLES)
        result[f"coverage_{group}"] = curves[group].tolist()
        result[f"sigma_mm_median_{group}"] = float(np.median(sigma))
        result[f"pairs_{group}"] = int(len(errors))
    for name in names:
        design, errors, offset = answered_rows(name)
        # coverage: σ as `measure` gives it (the run's own scale variance added to c_scale);
        # coverage_without_own_scale: the same coefficients with c_scale alone (the earlier σ).
        result["trials"][name] = {**summarise(data[name]), "own_scale_variance": data[name]["own_scale_variance"],
                                  "coverage": coverage(errors, np.sqrt(design @ c + offset), MULTIPLES).tolist(),
                                  "coverage_without_own_scale": coverage(errors, np.sqrt(design @ c),
                                                                         MULTIPLES).tolist()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2, default=float))
    plot = args.plot or args.json.with_suffix(".png")
    reliability_plot(plot, curves)
    print(json.dumps({k: v for k, v in result.items() if k != "trials"}, indent=2, default=float))
    return 0


def reliability_plot(path: Path, curves: dict[str, np.ndarray]) -> None:
    """Expected (Gaussian) against observed coverage at ``MULTIPLES`` of σ, one line per group."""
    from arthrosplat.evaluate.plots import new_figure, save_figure

    fig, ax = new_figure(ncols=1, width=4.5, height=4.5)
    expected = expected_coverage(MULTIPLES)
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", label="ideal")
    for group, observed in curves.items():
        ax.plot(expected, observed, marker="o", label=f"{group} trials")
        for k, x, y in zip(MULTIPLES, expected, observed):
            ax.annotate(f"{k:g}σ", (x, y), textcoords="offset points", xytext=(4, -10), fontsize="small")
    ax.set_xlabel("expected coverage (Gaussian)")
    ax.set_ylabel("observed share of |error| ≤ kσ")
    ax.set_title("measurement σ reliability")
    ax.legend()
    save_figure(fig, path)


if __name__ == "__main__":
    sys.exit(main())
