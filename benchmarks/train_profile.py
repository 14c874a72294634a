"""Where a training step's CPU time goes: the default trainer under cProfile, grouped by part.

Renders a small phantom (reused from ``--work``), runs ingest → slam → depth once, then trains
with the default ``TrainConfig`` (only ``iterations`` changed; the resolution, SH and densification
schedules are fractions of it, so a short run keeps the default's mix of coarse and full-resolution
steps) under ``cProfile`` with ``time.process_time`` as its clock: every part is charged the CPU time
of *all* threads (numba's kernels included) while it runs, so the shares are CPU-time shares,
independent of how busy the machine is. Threads as in ``reconstruct`` (PyTorch's default; the
rasterizer drops to one PyTorch thread around its numba kernels).

Parts (cumulative CPU time of these functions; nested parts are subtracted from their parent):
rasterizer forward (projection, SH, binning, compositing), rasterizer backward, photometric
model forward, SSIM forward, the numba backward passes of the fused SSIM and photometric
shading (on the PyTorch paths those backwards are inside ``backward other``), the other loss terms,
normal maps (depth → normals, normalisation), Adam, zero_grad, densification, and the rest of
the loop (Python overhead, view selection, logging). cProfile's own per-call overhead lands in
the parts with many small calls (mostly ``other``).

    python benchmarks/train_profile.py --json benchmarks/results/train_profile.json
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

# (part, [(module path suffix, function name)]) — the first matching entry charges the function.
PARTS: list[tuple[str, list[tuple[str, str]]]] = [
    ("rasterizer forward", [("splat/rasterizer.py", "rasterization")]),
    ("rasterizer backward", [("splat/rasterizer.py", "backward")]),
    ("photometric model", [("splat/photometric.py", "colors_from_sh")]),
    ("SSIM forward", [("splat/ssim.py", "ssim")]),
    ("SSIM backward (fused)", [("splat/ssim.py", "backward")]),
    ("photometric backward (fused)", [("splat/photometric.py", "backward")]),
    ("normal maps", [("splat/losses.py", "depth_to_normals"), ("splat/losses.py", "normalize_normals")]),
    ("geometric terms forward (fused)", [("splat/geometry_loss.py", "forward")]),
    ("geometric terms backward (fused)", [("splat/geometry_loss.py", "backward")]),
    ("other losses", [("splat/render.py", "training_loss"), ("splat/train.py", "training_loss")]),
    ("backward other (autograd of torch ops)", [("_tensor.py", "backward")]),
    ("Adam step", [("torch/optim/adam.py", "step")]),
    ("zero_grad", [("torch/optim/optimizer.py", "zero_grad")]),
    ("densification", [("splat/strategy.py", "step_post_backward"), ("splat/strategy.py", "step_pre_backward")]),
    ("view resize (once per level)", [("splat/scene.py", "resize_view"), ("splat/train.py", "resize_view")]),
    ("other (loop, Python overhead)", [("splat/train.py", "train")]),
]


def _cumulative(stats: pstats.Stats, suffix: str, name: str) -> float:
    """Cumulative seconds of every function ``name`` defined in a file ending in ``suffix``."""
    total = 0.0
    for (filename, _, function), (_, _, _, cumulative, _) in stats.stats.items():
        if function == name and filename.replace("\\", "/").endswith(suffix):
            total += cumulative
    return total


def breakdown(stats: pstats.Stats) -> dict[str, float]:
    """Exclusive CPU seconds per part: each part's cumulative time minus the parts nested in it.

    Nesting (by construction of the trainer): ``train`` ⊃ everything; ``backward`` (autograd)
    ⊃ the rasterizer's, SSIM's, the shading's and the geometric terms' backward; ``training_loss`` ⊃
    SSIM, normal maps and the fused geometric terms' forward.
    """
    raw = {part: sum(_cumulative(stats, s, n) for s, n in entries) for part, entries in PARTS}
    out = dict(raw)
    fused_backward = ("rasterizer backward", "SSIM backward (fused)", "photometric backward (fused)",
                      "geometric terms backward (fused)")
    out["backward other (autograd of torch ops)"] -= sum(raw[part] for part in fused_backward)
    out["other losses"] -= raw["SSIM forward"] + raw["normal maps"] + raw["geometric terms forward (fused)"]
    inner = (*fused_backward, "SSIM forward", "normal maps", "geometric terms forward (fused)",
             "other (loop, Python overhead)")
    out["other (loop, Python overhead)"] -= sum(value for part, value in raw.items() if part not in inner)
    return out


def full_resolution_step(width: int, height: int, gaussians: int, repeats: int = 5) -> dict[str, float]:
    """Median CPU ms (``time.process_time``) of one training step's render (``RGB+ED+N``) →
    photometric model → L1 + SSIM + the geometric terms (default weights at 30 % progress, the
    trainer's ``geometric_terms``) → backward at ``width × height`` with ``gaussians`` random
    Gaussians 3 units in front of the camera, in one process, alternating: ``fused`` (every numba
    path, the default), ``geometry_torch`` (the geometric terms by PyTorch, the default before
    issue 27's fused pass) and ``torch`` (``_fusable`` off in ``splat/ssim.py``,
    ``splat/photometric.py`` and ``splat/geometry_loss.py``)."""
    import torch

    from arthrosplat.splat import geometry_loss as geometry_module
    from arthrosplat.splat import photometric as photometric_module
    from arthrosplat.splat import ssim as ssim_module
    from arthrosplat.splat.config import LossWeights
    from arthrosplat.splat.geometry_loss import geometric_terms
    from arthrosplat.splat.losses import photometric_loss
    from arthrosplat.splat.photometric import PhotometricModel
    from arthrosplat.splat.rasterizer import rasterization

    g = torch.Generator().manual_seed(0)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    viewmat = torch.eye(4)
    spread = torch.tensor([1.5 * width / f, 1.5 * height / f, 0.3])
    means = (torch.rand(gaussians, 3, generator=g) - 0.5) * 2 * spread + torch.tensor([0.0, 0.0, 3.0])
    leaves = {
        "means": means,
        "quats": torch.randn(gaussians, 4, generator=g),
        "log_scales": torch.log(torch.full((gaussians, 3), 0.01)) + 0.3 * torch.randn(gaussians, 3, generator=g),
        "opacity_logits": torch.randn(gaussians, generator=g),
        "sh": 0.5 * torch.randn(gaussians, 4, 3, generator=g),
    }
    target = torch.rand(height, width, 3, generator=g)
    yy, xx = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    mask = (((xx - width / 2) ** 2 + (yy - height / 2) ** 2) < (0.48 * width) ** 2).float()
    model = PhotometricModel([0, 1], 3.0, (width / 2, height / 2, 0.48 * width), (width, height))
    weights = LossWeights().at(0.3)
    pseudo_depth = 3.0 + 0.1 * torch.rand(height, width, generator=g)
    pseudo_normals = torch.nn.functional.normalize(torch.randn(height, width, 3, generator=g) - 3 * torch.eye(3)[2],
                                                   dim=-1)
    confidence = torch.rand(height, width, generator=g)

    def step() -> float:
        params = {k: v.clone().requires_grad_() for k, v in leaves.items()}
        start = time.process_time()
        colours = model.colors_from_sh(params["means"], params["quats"], params["log_scales"].exp(), params["sh"], 1,
                                       viewmat[None], K[None], width, height, [0])
        render, alpha, _ = rasterization(params["means"], params["quats"], params["log_scales"].exp(),
                                         torch.sigmoid(params["opacity_logits"]), colours, viewmat[None], K[None],
                                         width, height, backgrounds=torch.zeros(1, 3), render_mode="RGB+ED+N")
        channels = render.squeeze(0)
        loss = photometric_loss(channels[..., :3], target, mask)
        maps = {"target_depth": pseudo_depth, "pseudo_normals": pseudo_normals, "geometric": mask * confidence,
                "consistency": mask * alpha[0, ..., 0].detach(), "smoothness": mask}
        for name, value in geometric_terms(channels, K, weights, maps).items():
            loss = loss + weights[name] * value
        loss.backward()
        return 1000 * (time.process_time() - start)

    times: dict[str, list[float]] = {"fused": [], "geometry_torch": [], "torch": []}
    modules = (ssim_module, photometric_module, geometry_module)
    originals = tuple(module._fusable for module in modules)
    off = {"fused": (), "geometry_torch": (geometry_module,), "torch": modules}
    try:
        step()  # compile / load the kernels
        for _ in range(repeats):
            for name in times:
                for module, original in zip(modules, originals, strict=True):
                    module._fusable = (lambda *_: False) if module in off[name] else original
                times[name].append(step())
    finally:
        for module, original in zip(modules, originals, strict=True):
            module._fusable = original
    return {f"{name}_cpu_ms": round(sorted(values)[len(values) // 2], 1) for name, values in times.items()}


def geometry_step(width: int, height: int, repeats: int = 41) -> dict[str, float]:
    """Median CPU ms of the geometric terms alone (forward + backward, default weights at 30 %
    progress) on a synthetic ``RGB+ED+N`` render at ``width × height``: the fused numba pass and
    ``losses.py``'s PyTorch compositions (the trainer's path before issue 27), alternating."""
    import torch

    from arthrosplat.splat.config import LossWeights
    from arthrosplat.splat.geometry_loss import geometric_terms

    g = torch.Generator().manual_seed(0)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    render = torch.rand(height, width, 7, generator=g)
    render[..., 3] = 3.0 + 0.1 * render[..., 3]
    render[..., 6] -= 2.0
    yy, xx = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    mask = (((xx - width / 2) ** 2 + (yy - height / 2) ** 2) < (0.48 * width) ** 2).float()
    maps = {"target_depth": (3.0 + 0.1 * torch.rand(height, width, generator=g)) * mask,
            "pseudo_normals": torch.nn.functional.normalize(torch.randn(height, width, 3, generator=g), dim=-1),
            "geometric": mask * torch.rand(height, width, generator=g),
            "consistency": mask * torch.rand(height, width, generator=g), "smoothness": mask}
    weights = LossWeights().at(0.3)

    def step(fused: bool) -> float:
        channels = render.clone().requires_grad_()
        start = time.process_time()
        terms = geometric_terms(channels, K, weights, maps, fused=fused)
        sum(weights[name] * value for name, value in terms.items()).backward()
        return 1000 * (time.process_time() - start)

    times: dict[str, list[float]] = {"fused": [], "torch": []}
    for _ in range(3):
        step(True), step(False)
    for _ in range(repeats):
        for name in times:
            times[name].append(step(name == "fused"))
    return {f"geometric_terms_only_{name}_cpu_ms": round(sorted(values)[len(values) // 2], 1)
            for name, values in times.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", default="-", help="output file ('-': stdout)")
    parser.add_argument("--work", default="bench-out/train_profile", help="folder for the phantom and the run")
    parser.add_argument("--motion", default="common")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--width", type=int, default=192)
    parser.add_argument("--height", type=int, default=160)
    parser.add_argument("--texture", default="fine", choices=("none", "fine"), help="phantom texture (default fine)")
    parser.add_argument("--iterations", type=int, default=200,
                        help="training steps profiled (the schedules scale with it; default 200)")
    parser.add_argument("--top", type=int, default=25, help="also list this many functions by own CPU time")
    parser.add_argument("--full-step", default="384x320",
                        help="also time one synthetic step at this WxH, fused vs PyTorch paths ('' to skip)")
    parser.add_argument("--full-step-gaussians", type=int, default=20000)
    parser.add_argument("--full-step-repeats", type=int, default=5, help="timed steps per variant (median)")
    parser.add_argument("--full-step-only", action="store_true", help="only the full-resolution step timing")
    args = parser.parse_args()
    full_step = None
    if args.full_step:
        w, h = (int(v) for v in args.full_step.lower().split("x"))
        full_step = {"resolution": [w, h], "gaussians": args.full_step_gaussians,
                     **full_resolution_step(w, h, args.full_step_gaussians, args.full_step_repeats),
                     **geometry_step(w, h)}
        print(f"one {w}x{h} step, {args.full_step_gaussians} Gaussians: {full_step}", file=sys.stderr)
        if args.full_step_only:
            print(json.dumps(full_step))
            return 0

    import torch

    from arthrosplat.phantom import PhantomConfig, generate_or_reuse
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.config import TrainConfig, device_for
    from arthrosplat.splat.initialisation import flat_log_scale
    from arthrosplat.splat.photometric import model_for_scene
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.scene import load_scene
    from arthrosplat.splat.train import train

    # benchmarks/photometric.py's ingest → slam → depth (each stage skips itself when finished).
    from photometric import prepare

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    source = work / f"phantom-{args.motion}-{args.frames}-{args.width}x{args.height}-{args.texture}"
    generate_or_reuse(source, PhantomConfig(frames=args.frames, width=args.width, height=args.height,
                                            motion=args.motion, texture=args.texture))
    run = work / f"run-{source.name}"
    prepare(source, run)

    conf = TrainConfig(iterations=args.iterations, device="cpu")
    device = device_for(conf)
    scene = load_scene(RunPaths(run), conf, device)
    # Two untimed steps first, so numba's JIT compilation (or its cache load) is not profiled.
    train(scene, replace(conf, iterations=2), device, photometric=model_for_scene(scene, conf.photometric_config))
    photometric = model_for_scene(scene, conf.photometric_config)
    load_start = os.getloadavg()
    profiler = cProfile.Profile(time.process_time)
    wall = time.perf_counter()
    cpu = time.process_time()
    profiler.enable()
    params, history = train(scene, conf, device, photometric=photometric)
    profiler.disable()
    cpu = time.process_time() - cpu
    wall = time.perf_counter() - wall
    stats = pstats.Stats(profiler)
    parts = breakdown(stats)
    total = sum(parts.values())
    held = evaluate_views(params, scene.held_keyframes + scene.held_frames, conf, flat_log_scale(scene, conf),
                          photometric=photometric)
    own = sorted(((v[2], f"{Path(k[0]).name}:{k[1]}:{k[2]}") for k, v in stats.stats.items()), reverse=True)
    result = {
        "command": " ".join(sys.argv),
        "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_average_start": load_start, "load_average_end": os.getloadavg(),
                    "note": "2 cores shared with other engineers: wall time is meaningless, CPU shares are not"},
        "phantom": {"motion": args.motion, "frames": args.frames, "resolution": [args.width, args.height],
                    "texture": args.texture},
        "iterations": args.iterations,
        "train_keyframes": len(scene.train),
        "gaussians_final": len(params["means"]),
        "heldout_psnr": held["psnr"], "heldout_ssim": held["ssim"],
        "cpu_seconds": round(cpu, 3), "wall_seconds": round(wall, 3),
        "cpu_ms_per_step": round(1000 * cpu / args.iterations, 2),
        "parts_cpu_seconds": {k: round(v, 4) for k, v in parts.items()},
        "parts_share": {k: round(v / total, 4) for k, v in parts.items()},
        "top_functions_own_cpu_s": [[name, round(t, 4)] for t, name in own[:args.top]],
        "densify": history["densify"],
        "full_resolution_step": full_step,
    }
    text = json.dumps(result, indent=2)
    if args.json == "-":
        print(text)
    else:
        from arthrosplat.io import write_json

        write_json(Path(args.json), result)
        for part, share in result["parts_share"].items():
            print(f"{share * 100:5.1f} %  {parts[part]:7.2f} s  {part}")
        print(f"{result['cpu_ms_per_step']} ms CPU per step, held-out PSNR {held['psnr']:.2f} SSIM {held['ssim']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
