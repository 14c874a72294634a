"""3DGS PLY export: the standard layout, a lossless round trip, and clear errors on bad files."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData

from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat.ply import dense_points, read_gaussian_ply, write_gaussian_ply, write_point_ply


def _model(n: int, degree: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "scales": rng.normal(-3, 1, size=(n, 3)).astype(np.float32),
        "opacities": rng.normal(size=n).astype(np.float32),
        "sh0": rng.normal(size=(n, 1, 3)).astype(np.float32),
        "shN": rng.normal(size=(n, (degree + 1) ** 2 - 1, 3)).astype(np.float32),
    }


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_lossless(tmp_path, degree):
    model = _model(50, degree)
    write_gaussian_ply(tmp_path / "splat.ply", **model)
    back = read_gaussian_ply(tmp_path / "splat.ply")
    for name, value in model.items():
        np.testing.assert_array_equal(back[name], value, err_msg=name)


def test_layout_is_the_3dgs_one(tmp_path):
    model = _model(7, 1)
    write_gaussian_ply(tmp_path / "splat.ply", **model)
    ply = PlyData.read(str(tmp_path / "splat.ply"))
    assert ply.text is False and ply.byte_order == "<"
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(9)] + ["opacity", "scale_0", "scale_1", "scale_2",
                                                        "rot_0", "rot_1", "rot_2", "rot_3"])
    assert names == expected
    assert all(p.val_dtype in ("f4", "float32", "float") for p in vertex.properties)
    # f_rest is channel-major: red's three coefficients first, then green's, then blue's.
    np.testing.assert_array_equal(vertex["f_rest_0"], model["shN"][:, 0, 0])
    np.testing.assert_array_equal(vertex["f_rest_1"], model["shN"][:, 1, 0])
    np.testing.assert_array_equal(vertex["f_rest_3"], model["shN"][:, 0, 1])
    np.testing.assert_array_equal(vertex["opacity"], model["opacities"])
    np.testing.assert_array_equal(vertex["rot_0"], model["quats"][:, 0])  # w first


def test_dense_points_keep_opaque_centres(tmp_path):
    model = _model(40, 0)
    model["opacities"][:] = -5.0
    model["opacities"][:10] = 5.0
    model["sh0"][:] = 0.0  # grey 0.5
    points, colors, normals = dense_points(model)
    np.testing.assert_array_equal(points, model["means"][:10])
    assert (colors == 128).all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-6)
    write_point_ply(tmp_path / "points.ply", points, colors, normals)
    vertex = PlyData.read(str(tmp_path / "points.ply"))["vertex"]
    assert len(vertex) == 10 and vertex["red"].dtype == np.uint8
    np.testing.assert_array_equal(vertex["x"], points[:, 0])


def test_missing_torn_or_foreign_files_are_clear_errors(tmp_path):
    with pytest.raises(ArthrosplatError, match="not found"):
        read_gaussian_ply(tmp_path / "nope.ply")
    write_gaussian_ply(tmp_path / "splat.ply", **_model(100, 1))
    data = (tmp_path / "splat.ply").read_bytes()
    (tmp_path / "torn.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(ArthrosplatError, match="--force"):
        read_gaussian_ply(tmp_path / "torn.ply")
    write_point_ply(tmp_path / "points.ply", np.zeros((3, 3)), np.zeros((3, 3), dtype=np.uint8))
    with pytest.raises(ArthrosplatError, match="not a 3DGS PLY"):
        read_gaussian_ply(tmp_path / "points.ply")
