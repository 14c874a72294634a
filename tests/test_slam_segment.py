"""The map segment's storage (``slam/segment.py``) and the merge's append of one segment to another
(``slam/merge.py``'s ``absorb``), on hand-built maps: fast, no images."""

from __future__ import annotations

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.merge import absorb
from arthrosplat.slam.relocalise import Similarity
from arthrosplat.slam.segment import GrowingArray, Segment

CAMERA = Camera(64, 48, 50.0, 50.0, 32.0, 24.0)


def test_a_growing_array_keeps_its_rows_past_any_capacity():
    grow = GrowingArray((2,), np.float64, fill=-1.0)
    first = grow.extend(np.ones((50, 2)))
    second = grow.extend(np.arange(200.0).reshape(100, 2))
    np.testing.assert_array_equal(first, np.arange(50))
    np.testing.assert_array_equal(second, np.arange(50, 150))
    assert grow.view.shape == (150, 2) and len(grow.data) >= 150
    np.testing.assert_array_equal(grow.view[:50], 1.0)
    np.testing.assert_array_equal(grow.view[50:], np.arange(200.0).reshape(100, 2))
    assert np.all(grow.data[150:] == -1.0)


def _segment(frames: list[int], n_points: int, offset: float) -> Segment:
    """Keyframes at ``frames``, each observing every one of ``n_points`` points (one track each)."""
    seg = Segment(SlamConfig(), CAMERA, {})
    seg.initialised = True
    seg.points.extend(np.arange(3.0 * n_points).reshape(n_points, 3) + offset)
    seg.colors.extend(np.full((n_points, 3), 7, dtype=np.uint8))
    seg.point_alive.extend(np.ones(n_points, dtype=bool))
    ids = seg.new_tracks(n_points)
    seg.track_point.data[ids] = np.arange(n_points)
    for k, frame in enumerate(frames):
        uv = np.full((n_points, 2), float(frame))
        seg.kf_frames.append(frame)
        seg.kf_T.append(np.eye(4))
        seg.kf_reasons.append(f"kf{frame}")
        seg.kf_tracks.append((ids.copy(), uv))
        seg.kf_descriptors.append((np.arange(n_points), uv, np.zeros((n_points, 128), dtype=np.float32)))
        seg.kf_gray.append(None)
        seg._add_obs(np.arange(n_points), np.full(n_points, k), uv)
        seg.frame_tracks[frame] = (ids, uv)
        seg.poses[frame] = np.eye(4)
    return seg


def test_absorb_maps_the_other_segment_in_and_keeps_keyframes_in_frame_order():
    into, other = _segment([10, 20], 4, 0.0), _segment([15], 3, 100.0)
    sim = Similarity(2.0, np.eye(3), np.array([1.0, 0.0, 0.0]), np.ones(1, bool))
    absorb(into, other, sim, np.array([0]), np.array([2]))  # other's point 0 is into's point 2

    assert into.kf_frames == [10, 15, 20] and into.kf_reasons == ["kf10", "kf15", "kf20"]
    assert into.points.n == 7 and into.track_point.n == 7
    np.testing.assert_array_equal(into.points.view[4:], sim.apply(other.points.view))
    np.testing.assert_array_equal(into.point_alive.view, [True] * 4 + [False, True, True])
    # Every observation names the keyframe of its frame, and other's fused point is into's point 2.
    frames = np.array(into.kf_frames)[into.obs_kf.view]
    np.testing.assert_array_equal(frames, into.obs_uv.view[:, 0].astype(int))
    np.testing.assert_array_equal(into.obs_pt.view[8:], [2, 5, 6])
    # Other's tracks are renumbered after into's and keep their (remapped) points.
    np.testing.assert_array_equal(into.track_point.view[4:], [2, 5, 6])
    ids, _ = into.frame_tracks[15]
    np.testing.assert_array_equal(ids, [4, 5, 6])
    np.testing.assert_array_equal(into.poses[15], sim.apply_to_pose(np.eye(4)))
    assert not into.kf_images and not into.pending
