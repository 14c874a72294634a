"""Standard 3DGS PLY (``splat.ply``) and the dense point cloud (``points.ply``).

``splat.ply`` is the layout of the original 3D Gaussian Splatting code, read by viser,
SuperSplat, gsplat's and nerfstudio's tools: one binary little-endian ``vertex`` element of
float32 properties

``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 … f_rest_{3(K−1)−1} opacity scale_0 scale_1
scale_2 rot_0 rot_1 rot_2 rot_3``

with raw values: ``opacity`` a logit, ``scale_*`` natural logs of standard deviations,
``rot_*`` a wxyz quaternion (not necessarily normalised), ``f_dc`` the degree-0 SH coefficient
and ``f_rest`` the higher bands stored channel-major (all of red's coefficients, then green's,
then blue's), as 3DGS writes them. Where 3DGS writes zero normals we write each Gaussian's
normal (its rotation's z axis); readers ignore them.

``points.ply``: the centres of the Gaussians whose opacity exceeds 0.5 (the opaque surface
layer; translucent floaters left out), with their normal and RGB colour (uchar), in the world
frame and SLAM units.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import atomic_path


def _rot_z_axis(quats: np.ndarray) -> np.ndarray:
    q = quats / np.clip(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12, None)
    w, x, y, z = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def write_gaussian_ply(
    path: str | os.PathLike[str],
    means: np.ndarray,
    quats: np.ndarray,
    scales: np.ndarray,
    opacities: np.ndarray,
    sh0: np.ndarray,
    shN: np.ndarray,
) -> None:
    """Write a standard 3DGS PLY atomically.

    Args:
        means: ``[N, 3]`` world centres.
        quats: ``[N, 4]`` wxyz.
        scales: ``[N, 3]`` log standard deviations.
        opacities: ``[N]`` logits.
        sh0: ``[N, 1, 3]`` DC SH coefficients.
        shN: ``[N, K − 1, 3]`` higher SH bands (``K − 1`` may be 0).
    """
    from plyfile import PlyData, PlyElement

    means = np.asarray(means, dtype=np.float32).reshape(-1, 3)
    n = len(means)
    quats = np.asarray(quats, dtype=np.float32).reshape(n, 4)
    scales = np.asarray(scales, dtype=np.float32).reshape(n, 3)
    opacities = np.asarray(opacities, dtype=np.float32).reshape(n)
    sh0 = np.asarray(sh0, dtype=np.float32).reshape(n, 3)
    shN = np.asarray(shN, dtype=np.float32).reshape(n, -1, 3)
    f_rest = shN.transpose(0, 2, 1).reshape(n, -1)  # channel-major, as 3DGS
    normals = _rot_z_axis(quats.astype(np.float64)).astype(np.float32)
    columns = (
        [
            ("x", means[:, 0]),
            ("y", means[:, 1]),
            ("z", means[:, 2]),
            ("nx", normals[:, 0]),
            ("ny", normals[:, 1]),
            ("nz", normals[:, 2]),
        ]
        + [(f"f_dc_{i}", sh0[:, i]) for i in range(3)]
        + [(f"f_rest_{i}", f_rest[:, i]) for i in range(f_rest.shape[1])]
        + [("opacity", opacities)]
        + [(f"scale_{i}", scales[:, i]) for i in range(3)]
        + [(f"rot_{i}", quats[:, i]) for i in range(4)]
    )
    vertex = np.empty(n, dtype=[(name, "f4") for name, _ in columns])
    for name, values in columns:
        vertex[name] = values
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))


def read_gaussian_ply(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY → ``{"means", "quats", "scales", "opacities", "sh0", "shN"}`` (raw, float32).

    Shapes as :func:`write_gaussian_ply`. A missing, torn or non-3DGS file is an ``ArthrosplatError``.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"Gaussian model not found: {path}")
    try:
        vertex = PlyData.read(str(path))["vertex"].data
    except Exception as exc:  # plyfile raises several types on torn files
        raise ArthrosplatError(f"{path} is not a readable PLY ({exc}); rerun `arthrosplat splat --force`") from None
    names = set(vertex.dtype.names or ())
    needed = [
        "x",
        "y",
        "z",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    missing = [name for name in needed if name not in names]
    if missing:
        raise ArthrosplatError(f"{path} is not a 3DGS PLY: missing properties {', '.join(missing)}")
    column = lambda keys: np.stack([np.asarray(vertex[k], dtype=np.float32) for k in keys], axis=1)
    n = len(vertex)
    rest_names = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: int(k.split("_")[-1]))
    if len(rest_names) % 3:
        raise ArthrosplatError(f"{path}: {len(rest_names)} f_rest properties is not a multiple of 3")
    f_rest = column(rest_names) if rest_names else np.zeros((n, 0), dtype=np.float32)
    return {
        "means": column(["x", "y", "z"]),
        "quats": column([f"rot_{i}" for i in range(4)]),
        "scales": column([f"scale_{i}" for i in range(3)]),
        "opacities": np.asarray(vertex["opacity"], dtype=np.float32),
        "sh0": column(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None, :],
        "shN": f_rest.reshape(n, 3, -1).transpose(0, 2, 1).copy(),
    }


def write_point_ply(
    path: str | os.PathLike[str], points: np.ndarray, colors: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """Write a coloured point cloud PLY atomically.

    ``points [M, 3]`` float (stored float32), ``colors [M, 3]`` uint8 RGB, ``normals [M, 3]`` optional.
    """
    from plyfile import PlyData, PlyElement

    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = points.T
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        vertex["nx"], vertex["ny"], vertex["nz"] = normals.T
    vertex["red"], vertex["green"], vertex["blue"] = colors.T
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))


def dense_points(model: dict[str, np.ndarray], min_opacity: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``points.ply``'s content from a raw model: centres, uint8 colours, normals of opaque Gaussians.

    ``model``: as :func:`read_gaussian_ply` returns. Colour is the DC term (the view-independent part).
    """
    from arthrosplat.splat.gaussians import sh0_to_rgb

    opacity = 1.0 / (1.0 + np.exp(-model["opacities"].astype(np.float64)))
    keep = opacity > min_opacity
    colors = np.round(sh0_to_rgb(model["sh0"][keep, 0]) * 255.0).astype(np.uint8)
    return model["means"][keep], colors, _rot_z_axis(model["quats"][keep].astype(np.float64))
