"""``--motion far``: the scope withdrawn to the portal views tissue 40-60 mm away for most of the pass."""

from __future__ import annotations

import numpy as np

from arthrosplat.phantom import motion


def test_far_motion_is_safe_and_views_far_tissue_for_most_of_the_pass():
    trajectory = motion.plan_trajectory("far", 100, 12.5, 6)
    assert trajectory.clearance_mm.min() >= 3.0
    distances = motion.viewing_distances(trajectory.T_world_cam, motion._view_rays(80.0))
    median = np.median(distances, axis=1)
    assert np.mean(median >= 40.0) >= 0.5  # the default motions never exceed a 40 mm median
    assert np.mean((distances >= 40.0) & (distances < 60.0)) >= 0.35
    assert median.max() <= motion.MAX_MEDIAN_VIEW_MM["far"]
    # it starts and ends nearer, on the ACL, so the map is initialised on near tissue
    assert median[0] < 40.0 and median[-1] < 40.0
    # smooth: no jump of the view between frames
    axes = trajectory.T_world_cam[:, :3, 2]
    turn = np.degrees(np.arccos(np.clip(np.sum(axes[1:] * axes[:-1], axis=1), -1, 1)))
    assert turn.max() < 5.0


def test_the_other_motions_keep_the_40_mm_limit():
    assert motion.MAX_MEDIAN_VIEW_MM.get("common", 40.0) == 40.0
    assert "far" in motion.MOTIONS and "far" in motion.SCRIPTED
