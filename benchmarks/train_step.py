"""CPU time of one default full-resolution training step, through the trainer's own functions.

``render_view`` (photometric model, ``RGB+ED+N``) → ``training_loss`` (the default weights at
``--progress``) → backward, on ``--gaussians`` random flat-ish Gaussians 3 units in front of a
``--size`` camera with a circular FOV, synthetic pseudo depth / normals / confidence. Only the
functions every version of the trainer has are used, so the same file times an older tree
(``PYTHONPATH=<old>/src``): run old and new alternately from outside (the machine is shared) and
compare the medians. Prints one JSON line: the median and all per-step CPU ms
(``time.process_time``, all threads) after ``--warmup`` untimed steps.

    PYTHONPATH=src python benchmarks/train_step.py --steps 9
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="384x320", help="WxH (default the demo's 384x320)")
    parser.add_argument("--gaussians", type=int, default=20000)
    parser.add_argument("--steps", type=int, default=9)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--progress", type=float, default=0.3, help="training progress of the loss weights")
    args = parser.parse_args()

    from arthrosplat.splat.photometric import PhotometricModel

    try:
        from arthrosplat.splat.config import TrainConfig
        from arthrosplat.splat.render import render_mode_for, render_view, training_loss
        from arthrosplat.splat.scene import View
    except ImportError:  # a tree from before issue 31, whose splat/train.py held them all
        from arthrosplat.splat.train import TrainConfig, View, render_mode_for, render_view, training_loss

    width, height = (int(v) for v in args.size.lower().split("x"))
    g = torch.Generator().manual_seed(0)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    n = args.gaussians
    spread = torch.tensor([1.5 * width / f, 1.5 * height / f, 0.3])
    leaves = {
        "means": (torch.rand(n, 3, generator=g) - 0.5) * 2 * spread + torch.tensor([0.0, 0.0, 3.0]),
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.log(torch.full((n, 3), 0.01)) + 0.3 * torch.randn(n, 3, generator=g),
        "opacities": torch.randn(n, generator=g),
        "sh0": 0.5 * torch.randn(n, 1, 3, generator=g),
        "shN": 0.1 * torch.randn(n, 3, 3, generator=g),
    }
    yy, xx = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    mask = (((xx - width / 2) ** 2 + (yy - height / 2) ** 2) < (0.48 * width) ** 2).float()
    view = View(
        frame=0,
        image=torch.rand(height, width, 3, generator=g),
        mask=mask,
        viewmat=torch.eye(4),
        K=K,
        depth=(3.0 + 0.1 * torch.rand(height, width, generator=g)) * mask,
        confidence=torch.rand(height, width, generator=g),
        normals=torch.nn.functional.normalize(torch.randn(height, width, 3, generator=g) - 3 * torch.eye(3)[2], dim=-1),
    )
    photometric = PhotometricModel([0], 3.0, (width / 2, height / 2, 0.48 * width), (width, height))
    conf = TrainConfig(device="cpu")
    weights = conf.losses.at(args.progress)
    mode = render_mode_for(weights, conf.depth_render)
    flat_log = math.log(3.0 * 1e-4)

    def step() -> float:
        params = torch.nn.ParameterDict({k: torch.nn.Parameter(v.clone()) for k, v in leaves.items()})
        start = time.process_time()
        channels, alpha, meta = render_view(params, view, sh_degree=1, flat_log=flat_log, render_mode=mode,
                                            backend=conf.backend, photometric=photometric)
        loss, _ = training_loss(conf, weights, view, channels, alpha, meta)
        loss.backward()
        return 1000 * (time.process_time() - start)

    for _ in range(args.warmup):
        step()
    times = [step() for _ in range(args.steps)]
    print(json.dumps({"size": [width, height], "gaussians": n, "render_mode": mode,
                      "median_cpu_ms": round(sorted(times)[len(times) // 2], 1),
                      "cpu_ms": [round(t, 1) for t in times]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
