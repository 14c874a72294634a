"""Relocalisation by descriptors and the similarity that merges two maps."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from arthrosplat.geometry import make_pose
from arthrosplat.slam.multiview import project
from arthrosplat.slam.relocalise import (
    Similarity,
    describe,
    grid_points,
    keypoint_orientations,
    match_descriptors,
    relocalise_by_descriptors,
)
from arthrosplat.slam.tracking import sample_points

K = np.array([[150.0, 0, 96.0], [0, 150.0, 80.0], [0, 0, 1]])
W, H = 192, 160
DEPTH = 20.0  # mm, the textured plane z = DEPTH in the world
TEXTURE_PX_PER_MM = 10.0


def _texture(seed: int = 0) -> np.ndarray:
    """A 400×400 uint8 texture with blobs at several scales (covers x, y ∈ [−20, 20] mm)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((400, 400), np.float64)
    for sigma in (2.0, 4.0, 8.0):
        out += cv2.GaussianBlur(rng.normal(size=(400, 400)), (0, 0), sigma) * sigma
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def _render(texture: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """The plane seen by a camera: texture pixel (j, i) ↔ world ((j − 200)/10, (i − 200)/10, DEPTH) mm."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    to_plane = np.array([[1 / TEXTURE_PX_PER_MM, 0, -20.0], [0, 1 / TEXTURE_PX_PER_MM, -20.0], [0, 0, 1]])
    to_camera = np.column_stack([R[:, 0], R[:, 1], R[:, 2] * DEPTH + t])  # (x, y, 1) → camera
    # OpenCV's warp addresses pixel (0, 0) at its centre; ours is at +0.5.
    shift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
    return cv2.warpPerspective(texture, shift @ K @ to_camera @ to_plane, (W, H), borderValue=128)


def _disc() -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    return (xx - W / 2) ** 2 + (yy - H / 2) ** 2 < (0.45 * W) ** 2


def test_orientation_turns_with_the_image():
    image = _texture()[100:260, 100:292].copy()  # H × W
    uv = sample_points(image, np.ones_like(image, dtype=bool), np.zeros((0, 2)), 200, 6)
    uv = uv[(uv[:, 0] > 10) & (uv[:, 0] < W - 10) & (uv[:, 1] > 10) & (uv[:, 1] < H - 10)]
    rotated = np.ascontiguousarray(np.rot90(image))  # new[r, c] = old[c, W − 1 − r]
    # Pixel (col c, row r) moves to (col r, row W − 1 − c): a turn of −90° in image axes.
    c, r = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    uv_rot = np.column_stack([r, W - 1 - c]) + 0.5
    a = keypoint_orientations(image, uv)
    b = keypoint_orientations(rotated, uv_rot)
    diff = (b - (a - 90.0) + 180.0) % 360.0 - 180.0
    assert len(uv) > 50
    assert np.max(np.abs(diff)) < 1e-6


def test_relocalise_recovers_a_rolled_view_without_tracks():
    """A view turned by 120° about the optical axis (and moved): no track could follow it, the
    descriptors of the first view's points find its pose."""
    texture = _texture()
    T_a = np.eye(4)
    R_b = Rotation.from_euler("zx", [120.0, 6.0], degrees=True).as_matrix()
    T_b = make_pose(R_b, np.array([1.0, -0.6, 0.8]))
    view_a, view_b = _render(texture, T_a), _render(texture, T_b)
    mask = _disc()
    uv_a = sample_points(view_a, mask, np.zeros((0, 2)), 400, 6)
    # The first view's points on the plane: depth DEPTH along their rays (camera a = world).
    xyz = np.column_stack([(uv_a - K[:2, 2]) / K[0, 0], np.ones(len(uv_a))]) * DEPTH
    database = describe(view_a, uv_a, 8.0)
    match = relocalise_by_descriptors(
        K,
        view_b,
        grid_points(mask, 2),
        database,
        np.arange(len(uv_a)),
        xyz,
        size_px=8.0,
        ratio=0.8,
        threshold_px=2.0,
        min_inliers=30,
        iterations=1000,
        seed=0,
    )
    assert match is not None
    assert match.est.inliers.sum() >= 30
    dR = match.est.T_cam_world[:3, :3] @ T_b[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    # The grid quantises the matches to ±1 px (the next keyframe's bundle adjustment refines the
    # pose); on a plane 20 mm away that bounds the pose to about a degree and a few tenths of a mm.
    centre_error = np.linalg.norm(match.est.T_cam_world[:3, :3].T @ match.est.T_cam_world[:3, 3] - R_b.T @ T_b[:3, 3])
    print(f"rotation error {angle:.3f} deg, centre error {centre_error:.3f} mm, {match.est.inliers.sum()} inliers")
    assert angle < 1.5
    assert centre_error < 0.5
    # Every inlier is a true correspondence: its point projects within the threshold.
    proj, _ = project(K, T_b, xyz[match.points[match.est.inliers]])
    assert np.all(np.linalg.norm(proj - match.uv[match.est.inliers], axis=1) < 2.5)


def test_relocalise_refuses_an_unrelated_view():
    texture, other = _texture(0), _texture(1)
    view_a, view_b = _render(texture, np.eye(4)), _render(other, np.eye(4))
    mask = _disc()
    uv_a = sample_points(view_a, mask, np.zeros((0, 2)), 400, 6)
    xyz = np.column_stack([(uv_a - K[:2, 2]) / K[0, 0], np.ones(len(uv_a))]) * DEPTH
    match = relocalise_by_descriptors(
        K, view_b, grid_points(mask, 2), describe(view_a, uv_a, 8.0), np.arange(len(uv_a)), xyz,
        size_px=8.0, ratio=0.8, threshold_px=2.0, min_inliers=30, iterations=1000, seed=0,
    )
    assert match is None


def test_match_descriptors_ratio_and_uniqueness():
    rng = np.random.default_rng(0)
    database = rng.normal(size=(50, 128)).astype(np.float32)
    query = np.concatenate([database[:10] + 0.01, database[:1] + 0.02, rng.normal(size=(5, 128))]).astype(np.float32)
    qi, di = match_descriptors(query, database, 0.8)
    # The ten near copies match their originals; the second copy of row 0 loses to the closer one;
    # random queries fail the ratio test.
    assert sorted(zip(qi.tolist(), di.tolist())) == [(i, i) for i in range(10)]


def test_similarity_moves_poses_and_points_together():
    rng = np.random.default_rng(1)
    sim = Similarity(2.5, Rotation.random(random_state=2).as_matrix(), rng.normal(size=3), np.ones(1, bool))
    T = make_pose(Rotation.random(random_state=3).as_matrix(), rng.normal(size=3))
    x = rng.normal(size=(20, 3)) + T[:3, :3].T @ (np.array([0, 0, 10.0]) - T[:3, 3])  # in front of the camera
    uv, z = project(K, T, x)
    uv2, z2 = project(K, sim.apply_to_pose(T), sim.apply(x))
    assert np.all(z > 0)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, 2.5 * z, rtol=1e-9)


def test_merge_recovers_a_known_similarity():
    """Two maps of one plane, the second in a world scaled, turned and moved by a known Sim(3),
    its keyframe rolled by 120° from the first's: the merge's similarity is the known one."""
    from arthrosplat.camera import Camera
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.merge import similarity_between
    from arthrosplat.slam.segment import Segment

    conf = SlamConfig()
    camera = Camera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    texture, mask = _texture(), _disc()
    R_b = Rotation.from_euler("zx", [120.0, 6.0], degrees=True).as_matrix()
    T_a, T_b = np.eye(4), make_pose(R_b, np.array([1.0, -0.6, 0.8]))
    known = Similarity(0.4, Rotation.random(random_state=5).as_matrix(), np.array([3.0, -1.0, 2.0]), np.ones(1, bool))

    def segment(T_world: np.ndarray, view: np.ndarray, to_own_world) -> Segment:
        seg = Segment(conf, camera, {})
        uv = sample_points(view, mask, np.zeros((0, 2)), 400, 6)
        rays = np.column_stack([(uv - K[:2, 2]) / K[0, 0], np.ones(len(uv))])
        # On the plane z = DEPTH of the first map's world, seen from camera T_world.
        R, t = T_world[:3, :3], T_world[:3, 3]
        centre, dirs = -R.T @ t, rays @ R
        xyz = centre + dirs * ((DEPTH - centre[2]) / dirs[:, 2])[:, None]
        own = to_own_world(xyz)
        seg.points.extend(own)
        seg.point_alive.extend(np.ones(len(own), dtype=bool))
        seg.kf_frames.append(0)
        seg.kf_descriptors.append((np.arange(len(uv)), uv, describe(view, uv, conf.descriptor_size_px)))
        seg.kf_gray.append(view)
        return seg

    best = segment(T_a, _render(texture, T_a), lambda y: y)
    # x = Rᵀ (y − t) / s: the second map's own world; its camera pose there follows.
    other = segment(T_b, _render(texture, T_b), lambda y: (y - known.t) @ known.R / known.scale)
    other.kf_T.append(make_pose(R_b @ known.R, (R_b @ known.t + T_b[:3, 3]) / known.scale))
    sim, pairs = similarity_between(other, best, conf, mask)
    assert sim is not None
    assert abs(sim.scale / known.scale - 1) < 0.03
    dR = sim.R @ known.R.T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.5
    # Mapped through the estimate, the second map's points land on the plane where they belong.
    truth = known.apply(other.points.view)
    print(
        f"scale {sim.scale:.4f} (known {known.scale}), point error "
        f"{np.median(np.linalg.norm(sim.apply(other.points.view) - truth, axis=1)):.4f} mm, {len(pairs)} fused"
    )
    assert np.median(np.linalg.norm(sim.apply(other.points.view) - truth, axis=1)) < 0.3
    # Fused pairs are the same place on the plane in both maps.
    assert len(pairs) >= 10
    assert np.median(np.linalg.norm(truth[pairs[:, 0]] - best.points.view[pairs[:, 1]], axis=1)) < 0.3
    # Pairs whose depths agree with the scale fuse as well as those nearest in the image.
    import dataclasses

    _, nearest_only = similarity_between(other, best, dataclasses.replace(conf, merge_fuse_depth=1e-9), mask)
    assert len(pairs) > len(nearest_only)


def test_frames_before_the_first_keyframe_are_tracked_backwards():
    """A camera sliding over the plane; the map starts at frame 5 (what a late initial pair leaves):
    frames 0–4 are placed by tracking the first keyframe's points backwards, at their true poses."""
    from arthrosplat.camera import Camera
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.finish import track_backwards
    from arthrosplat.slam.sparse_map import SparseMap
    from arthrosplat.slam.state import SlamInputs
    from arthrosplat.slam.tracking import LKTracker

    texture, mask = _texture(3), _disc()
    poses = [make_pose(Rotation.from_euler("z", 2.0 * f, degrees=True).as_matrix(), np.array([0.4 * f, 0.1 * f, 0]))
             for f in range(8)]  # T_cam_world per frame
    gray = [_render(texture, T) for T in poses]
    images = np.stack([np.repeat(g[..., None], 3, axis=2) for g in gray])
    first = 5
    uv = sample_points(gray[first], mask, np.zeros((0, 2)), 300, 6)
    R, t = poses[first][:3, :3], poses[first][:3, 3]
    rays = np.column_stack([(uv - K[:2, 2]) / K[0, 0], np.ones(len(uv))])
    centre, dirs = -R.T @ t, rays @ R
    points = centre + dirs * ((DEPTH - centre[2]) / dirs[:, 2])[:, None]
    smap = SparseMap(
        keyframe_indices=np.array([first, 7]),
        T_world_cam=np.stack([np.linalg.inv(poses[first]), np.linalg.inv(poses[7])]),
        points=points,
        colors=np.zeros((len(points), 3)),
        obs_point=np.arange(len(points)),
        obs_keyframe=np.zeros(len(points), dtype=np.int64),
        obs_uv=uv,
    )
    ctx = SlamInputs(indices=np.arange(8), images=images, mask=mask, fov_track_mask=mask,
                  camera=Camera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2]), conf=SlamConfig(), tracker=LKTracker(),
                  bad_frames=frozenset(), ignore=None)
    lost = {f: "initialising" for f in range(first)} | {6: "tracking"}
    placed = track_backwards(ctx, smap, lost, {first: poses[first], 7: poses[7]})
    assert sorted(placed) == [0, 1, 2, 3, 4]  # frame 6 is not before the map: not this pass's
    for f, T in placed.items():
        centre_error = np.linalg.norm(-T[:3, :3].T @ T[:3, 3] + poses[f][:3, :3].T @ poses[f][:3, 3])
        # 1 % of the 20 mm depth (LK's ~0.1 px and a plane's PnP); half of one frame's 0.41 mm step
        assert centre_error < 0.2, (f, centre_error)

    # A frame that cannot be placed ends the pass: nothing earlier than it is placed either.
    images[2] = 0
    placed = track_backwards(ctx, smap, lost, {first: poses[first], 7: poses[7]})
    assert sorted(placed) == [3, 4]
