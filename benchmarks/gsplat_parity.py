"""Our CPU rasterizer against gsplat's CUDA one on the same scene: outputs and gradients.

Needs a CUDA GPU and ``pip install 'arthrosplat[gpu]'`` (gsplat 1.5.3); without them it says
so and exits with status 2. Prints, per render mode, the relative L2 difference of the image,
alpha, radii agreement, and of the gradient of every input (and of means2d).

    .venv/bin/python benchmarks/gsplat_parity.py [--n 3000] [--json parity.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

PARAMS = ("means", "quats", "scales", "opacities", "colors")


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double().cpu(), b.double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def run(scene: dict, backend: str, device: str, render_mode: str, width: int, height: int,
        weights: tuple[torch.Tensor, torch.Tensor] | None):
    from arthrosplat.splat import rasterization

    params = {k: v.detach().to(device).clone().requires_grad_(k in PARAMS) for k, v in scene.items()}
    render, alphas, meta = rasterization(**params, width=width, height=height, sh_degree=3,
                                         render_mode=render_mode, backend=backend)
    meta["means2d"].retain_grad()
    if weights is None:
        gen = torch.Generator().manual_seed(0)
        weights = (torch.rand(render.shape, generator=gen), torch.rand(alphas.shape, generator=gen))
    loss = (render * weights[0].to(device)).sum() + (alphas * weights[1].to(device)).sum()
    loss.backward()
    out = {"render": render.detach().cpu(), "alphas": alphas.detach().cpu(),
           "radii": meta["radii"].cpu(), "means2d.grad": meta["means2d"].grad.cpu()}
    out.update({f"{k}.grad": params[k].grad.cpu() for k in PARAMS})
    return out, weights


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=3000, help="number of Gaussians")
    parser.add_argument("--scale", type=float, default=0.5, help="image size relative to 384×320")
    parser.add_argument("--json", type=Path, help="write the differences to this JSON file")
    args = parser.parse_args()

    if not torch.cuda.is_available():
        print("gsplat_parity: no CUDA device here; run this on a machine with a GPU and "
              "`pip install -e '.[gpu]'` (gsplat 1.5.3)", file=sys.stderr)
        return 2
    try:
        import gsplat  # noqa: F401
    except ImportError:
        print("gsplat_parity: gsplat is not installed; `pip install -e '.[gpu]'`", file=sys.stderr)
        return 2

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import benchmarks.rasterizer as bench

    bench.WIDTH = int(round(384 * args.scale))
    bench.HEIGHT = int(round(320 * args.scale))
    bench.FOCAL = 300.0 * args.scale
    scene = bench.trained_like_scene(args.n)
    results = {}
    for mode in ("RGB", "RGB+D", "RGB+ED", "RGB+ED+N"):
        ours, weights = run(scene, "cpu", "cpu", mode, bench.WIDTH, bench.HEIGHT, None)
        theirs, _ = run(scene, "gsplat", "cuda", mode, bench.WIDTH, bench.HEIGHT, weights)
        diffs = {key: rel(ours[key], theirs[key]) for key in ours if key != "radii"}
        vis_ours = (ours["radii"] > 0).all(-1)
        vis_theirs = (theirs["radii"] > 0).all(-1)
        diffs["visible_disagree"] = int((vis_ours != vis_theirs).sum())
        diffs["radii_max_abs_diff"] = int((ours["radii"] - theirs["radii"]).abs().max())
        results[mode] = diffs
        print(f"{mode}:")
        for key, value in diffs.items():
            print(f"  {key:>16}: {value:.3e}" if isinstance(value, float) else f"  {key:>16}: {value}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
