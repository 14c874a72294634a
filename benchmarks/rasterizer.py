"""Forward+backward time of ``arthrosplat.splat.rasterization`` at 384×320 (CPU backend).

Scene: a trained-scene-like set of Gaussians on a curved tissue-like surface in front of the
camera (flat surfels facing it, most a few pixels across, a tail of larger ones, opacities
mostly high with a low tail, SH degree 3 colours). Times the full step (median of ``--repeats``
after warm-up), a phase breakdown, the peak resident memory, the dense float64 reference where
it fits, and the cold-start numba compile time (in a subprocess with an empty cache).

    .venv/bin/python benchmarks/rasterizer.py --json benchmarks/results/rasterizer.json
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

WIDTH, HEIGHT = 384, 320
FOCAL = 300.0


def trained_like_scene(n: int, seed: int = 0, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """N Gaussians on the surface z = 30 + 4·sin(x/9)·cos(y/7) mm seen by one camera at the
    origin; projected σ lognormal around 1 px (3 % of them 3–10 px), surfel thickness 10 %."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-0.05, 1.05, n) * WIDTH
    v = rng.uniform(-0.05, 1.05, n) * HEIGHT
    ray = np.stack([(u - WIDTH / 2) / FOCAL, (v - HEIGHT / 2) / FOCAL, np.ones(n)], 1)
    # Intersect each ray with the surface by a few fixed-point steps (it is smooth).
    z = np.full(n, 30.0)
    for _ in range(8):
        x, y = ray[:, 0] * z, ray[:, 1] * z
        z = 30.0 + 4.0 * np.sin(x / 9.0) * np.cos(y / 7.0)
    points = ray * z[:, None]
    x, y = points[:, 0], points[:, 1]
    dz_dx = 4.0 / 9.0 * np.cos(x / 9.0) * np.cos(y / 7.0)
    dz_dy = -4.0 / 7.0 * np.sin(x / 9.0) * np.sin(y / 7.0)
    normal = np.stack([-dz_dx, -dz_dy, np.ones(n)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    points += normal * rng.normal(0.0, 0.15, (n, 1))  # a few layers, as trained scenes have

    sigma_px = np.exp(rng.normal(math.log(1.0), 0.5, n))
    large = rng.random(n) < 0.03
    sigma_px[large] = rng.uniform(3.0, 10.0, large.sum())
    sigma = sigma_px * points[:, 2] / FOCAL
    scales = np.stack([sigma, sigma * rng.uniform(0.4, 1.0, n), sigma * 0.1], 1)

    # Rotation whose z axis is the surface normal, random spin about it.
    tangent = np.cross(normal, [0.0, 1.0, 0.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    spin = rng.uniform(0, 2 * np.pi, n)
    bitangent = np.cross(normal, tangent)
    t1 = np.cos(spin)[:, None] * tangent + np.sin(spin)[:, None] * bitangent
    t2 = np.cross(normal, t1)
    rot = np.stack([t1, t2, normal], axis=2)
    quats = _rotmat_to_quat(rot)

    logits = np.where(rng.random(n) < 0.7, rng.normal(3.0, 1.5, n), rng.normal(-2.0, 1.5, n))
    opacities = 1.0 / (1.0 + np.exp(-logits))
    sh = np.zeros((n, 16, 3))
    sh[:, 0] = rng.normal(0.0, 0.8, (n, 3))
    sh[:, 1:] = rng.normal(0.0, 0.05, (n, 15, 3))
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])

    def t(a):
        return torch.as_tensor(np.asarray(a), dtype=dtype)

    return dict(means=t(points), quats=t(quats), scales=t(scales), opacities=t(opacities),
                colors=t(sh), viewmats=t(np.eye(4)[None]), Ks=t(K[None]))


def _rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """wxyz quaternions of rotation matrices [N, 3, 3] (Shepperd's method, vectorised)."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(rot).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def time_step(scene, render_fn, repeats: int, warmup: int, render_mode: str,
              cpu_times: list[float] | None = None) -> list[float]:
    """Wall-clock ms of forward + backward of a random linear loss, per repeat (and, into
    ``cpu_times`` when given, the process CPU ms of each: both threads, not others' load)."""
    params = {k: v.clone().requires_grad_(k in ("means", "quats", "scales", "opacities", "colors"))
              for k, v in scene.items()}
    weights = None
    times = []
    for i in range(warmup + repeats):
        for k in ("means", "quats", "scales", "opacities", "colors"):
            params[k].grad = None
        start = time.perf_counter()
        cpu_start = time.process_time()
        render, alphas, meta = render_fn(**params, width=WIDTH, height=HEIGHT, sh_degree=3,
                                         render_mode=render_mode)
        if weights is None:
            weights = torch.rand(render.shape, generator=torch.Generator().manual_seed(0)).to(render.dtype)
        loss = (render * weights).sum() + alphas.sum()
        loss.backward()
        elapsed = (time.perf_counter() - start) * 1000.0
        if i >= warmup:
            times.append(elapsed)
            if cpu_times is not None:
                cpu_times.append((time.process_time() - cpu_start) * 1000.0)
    return times


def phase_breakdown(scene, repeats: int, render_mode: str, clock_fn=time.perf_counter) -> dict[str, float]:
    """Median ms of each phase of the CPU backend, timed one by one with ``clock_fn``."""
    # The package exports the function under the module's name; fetch the module itself.
    rmod = importlib.import_module("arthrosplat.splat.rasterizer")

    phases: dict[str, list[float]] = {}

    def clock(name, fn):
        start = clock_fn()
        out = fn()
        phases.setdefault(name, []).append((clock_fn() - start) * 1000.0)
        return out

    for _ in range(repeats):
        params = {k: v.clone().requires_grad_(k in ("means", "quats", "scales", "opacities", "colors"))
                  for k, v in scene.items()}
        # The closures run at once inside clock(); binding this iteration's tensors as defaults says so.
        means2d, conics, depths, normals, radii = clock("project_forward", lambda p=params: rmod._ProjectCPU.apply(
            p["means"], p["quats"], p["scales"], p["opacities"],
            p["viewmats"], p["Ks"], WIDTH, HEIGHT, 0.01, 1e10, 0.3))
        features = clock("colors_sh_forward", lambda p=params: rmod._SHColorsCPU.apply(
            3, p["means"], p["colors"], p["viewmats"]))
        extra = []
        if "D" in render_mode:
            extra.append(depths[..., None])
        if "N" in render_mode:
            extra.append(normals)
        features = torch.cat([features] + extra, -1)
        opac = params["opacities"][None]
        prepared = clock("sort_and_bin", lambda m=means2d, r=radii, d=depths: rmod.prepare_tiles(
            m, r, d, WIDTH, HEIGHT, 16))
        inputs = clock("to_numpy", lambda m=means2d, c=conics, o=opac, f=features: rmod.kernel_arrays(
            m, c, o, f, None))
        out = clock("raster_forward", lambda pr=prepared, i=inputs: rmod.composite(pr, i, WIDTH, HEIGHT, 16))
        render = torch.from_numpy(out[0])
        grad = torch.rand(render.shape, generator=torch.Generator().manual_seed(0))
        grads = clock("raster_backward", lambda pr=prepared, i=inputs, o=out, g=grad: rmod.composite_backward(
            pr, i, o, g, torch.ones(o[1].shape), WIDTH, HEIGHT, 16))
        g_means2d, g_conics, g_opac, g_feat = (torch.from_numpy(np.ascontiguousarray(a)) for a in grads)
        tensors = [means2d, conics, opac, features]
        flat_grads = (g_means2d, g_conics, g_opac, g_feat)
        clock("project_and_sh_backward", lambda t=tensors, g=flat_grads: torch.autograd.backward(
            t, [gi.reshape(ti.shape) for gi, ti in zip(g, t)]))
    return {k: round(statistics.median(v), 2) for k, v in phases.items()}


_FIRST_CALL = (
    "import sys, time; sys.path.insert(0, '.'); t = time.perf_counter();"
    "from arthrosplat.splat import rasterization; import benchmarks.rasterizer as b;"
    "s = b.trained_like_scene(200);"
    "p = {k: v.requires_grad_(k not in ('viewmats', 'Ks')) for k, v in s.items()};"
    "r, a, m = rasterization(**p, width=64, height=48, sh_degree=3, render_mode='RGB+ED+N');"
    "(r.sum() + a.sum()).backward(); print(time.perf_counter() - t)"
)


def first_call_seconds(cache_dir: str | None) -> dict[str, float]:
    """Wall and CPU seconds of import + first render + backward in a fresh process; with
    ``cache_dir`` an empty directory, that is the cold numba compile of every kernel."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True,
                         text=True, check=True, cwd=Path(__file__).resolve().parents[1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": round(float(out.stdout.strip().splitlines()[-1]), 1), "cpu_s": round(cpu, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    parser.add_argument("--repeats", type=int, default=10, help="timed steps per size (median reported)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps before timing")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10000, 50000, 100000],
                        help="numbers of Gaussians")
    parser.add_argument("--render-mode", default="RGB", help="render mode of the main timing")
    parser.add_argument("--skip-compile", action="store_true", help="do not measure the cold compile")
    parser.add_argument("--no-passive-run", action="store_true",
                        help="skip the second run with OMP_WAIT_POLICY=PASSIVE (timed in a subprocess)")
    parser.add_argument("--main-only", action="store_true",
                        help="time only the main step (no phases, modes, reference)")
    args = parser.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import numba

    from arthrosplat.splat import rasterization

    threads = min(2, os.cpu_count() or 1)
    torch.set_num_threads(threads)
    numba.set_num_threads(threads)
    load_before = os.getloadavg()
    result: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
                   f"shared with other users",
        "threads": threads, "width": WIDTH, "height": HEIGHT, "sh_degree": 3,
        "render_mode": args.render_mode, "repeats": args.repeats,
        "cpu_ms": {}, "cpu_ms_min": {}, "process_cpu_ms": {}, "process_cpu_ms_min": {}, "cpu_ms_rgb_ed_n": {},
        "phases_ms": {},
        "n_intersections": {}, "reference_ms": {},
    }
    for n in args.sizes:
        scene = trained_like_scene(n)
        cpu_times: list[float] = []
        times = time_step(scene, lambda **kw: rasterization(**kw, backend="cpu"), args.repeats,
                          args.warmup, args.render_mode, cpu_times)
        result["cpu_ms"][str(n)] = round(statistics.median(times), 1)
        result["process_cpu_ms"][str(n)] = round(statistics.median(cpu_times), 1)
        result["process_cpu_ms_min"][str(n)] = round(min(cpu_times), 1)
        result["cpu_ms_min"][str(n)] = round(min(times), 1)
        if args.main_only:
            continue
        times = time_step(scene, lambda **kw: rasterization(**kw, backend="cpu"), args.repeats,
                          1, "RGB+ED+N")
        result["cpu_ms_rgb_ed_n"][str(n)] = round(statistics.median(times), 1)
        result["phases_ms"][str(n)] = phase_breakdown(scene, args.repeats, args.render_mode)
        _, _, meta = rasterization(**scene, width=WIDTH, height=HEIGHT, sh_degree=3, backend="cpu")
        result["n_intersections"][str(n)] = meta["n_intersections"]
        print(f"N={n}: {result['cpu_ms'][str(n)]} ms (min {result['cpu_ms_min'][str(n)]}, "
              f"process CPU {result['process_cpu_ms'][str(n)]} ms), "
              f"RGB+ED+N {result['cpu_ms_rgb_ed_n'][str(n)]} ms, phases {result['phases_ms'][str(n)]}",
              flush=True)
        # [pixels × Gaussians] float64 matrices, about a dozen kept for autograd.
        ref_bytes = WIDTH * HEIGHT * n * 8 * 12
        result["reference_ms"][str(n)] = None
        result.setdefault("reference_note", f"the dense reference needs ≈{ref_bytes / 2**30:.0f} GB "
                                            f"at N={n} and 384×320; timed at a small size instead")
    if not args.main_only:
        result["one_thread_cpu"] = one_thread_cpu(args)
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    result["omp_wait_policy"] = os.environ.get("OMP_WAIT_POLICY")
    if args.main_only:
        print(json.dumps(result))
        return

    result["small_scene"] = small_scene_comparison(args.repeats)
    if not args.skip_compile:
        with tempfile.TemporaryDirectory() as empty_cache:
            result["first_call_cold_cache"] = first_call_seconds(empty_cache)
        result["first_call_warm_cache"] = first_call_seconds(None)
    if not args.no_passive_run:
        result["omp_passive"] = passive_run(args)
    result["load_average_before"] = [round(x, 2) for x in load_before]
    result["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


def one_thread_cpu(args) -> dict:
    """Process CPU ms per step and per phase with one thread: the cost of the work itself,
    which other users' load barely changes (wall-clock times on a shared machine do)."""
    import numba

    from arthrosplat.splat import rasterization

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    out: dict = {"step_ms": {}, "step_ms_min": {}, "phases_ms": {}}
    try:
        for n in args.sizes:
            scene = trained_like_scene(n)
            cpu: list[float] = []
            time_step(scene, lambda **kw: rasterization(**kw, backend="cpu"), args.repeats,
                      1, args.render_mode, cpu)
            out["step_ms"][str(n)] = round(statistics.median(cpu), 1)
            out["step_ms_min"][str(n)] = round(min(cpu), 1)
            out["phases_ms"][str(n)] = phase_breakdown(scene, max(3, args.repeats // 2),
                                                       args.render_mode, time.process_time)
            print(f"N={n}: one thread, {out['step_ms'][str(n)]} ms CPU per step, "
                  f"phases {out['phases_ms'][str(n)]}", flush=True)
    finally:
        torch.set_num_threads(threads)
        numba.set_num_threads(threads)
    return out


def passive_run(args) -> dict:
    """The main timing again in a fresh process with OMP_WAIT_POLICY=PASSIVE: PyTorch's and
    numba's OpenMP pools (two libgomp copies) then stop spinning between parallel regions."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--main-only", "--repeats", str(args.repeats),
           "--warmup", str(args.warmup), "--render-mode", args.render_mode, "--sizes",
           *map(str, args.sizes)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    sub = json.loads(out.stdout.strip().splitlines()[-1])
    # (Not its peak RSS: Linux carries the parent's high-water mark across fork + exec.)
    return {k: sub[k] for k in ("cpu_ms", "cpu_ms_min", "process_cpu_ms", "process_cpu_ms_min")}


def small_scene_comparison(repeats: int) -> dict:
    """CPU backend vs the dense float64 reference where the reference fits: 2,000 Gaussians
    at 96×80 (the scene scaled down)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from arthrosplat.splat import rasterization

    from helpers.reference_rasterizer import render_reference

    global WIDTH, HEIGHT, FOCAL
    saved = (WIDTH, HEIGHT, FOCAL)
    WIDTH, HEIGHT, FOCAL = 96, 80, 75.0
    try:
        scene = trained_like_scene(2000, dtype=torch.float64)
        cpu = time_step(scene, lambda **kw: rasterization(**kw, backend="cpu"), repeats, 2, "RGB")
        ref = time_step(scene, render_reference, max(3, repeats // 3), 1, "RGB")
    finally:
        WIDTH, HEIGHT, FOCAL = saved
    return {"n": 2000, "width": 96, "height": 80, "cpu_ms": round(statistics.median(cpu), 1),
            "reference_ms": round(statistics.median(ref), 1)}


if __name__ == "__main__":
    main()
