"""Arthroscope motion through a portal: pivoting, rolling, in/out and their clinical mix.

The scope is a rigid shaft through a fixed **portal** (the skin/capsule incision, anterolateral
here). Its pose is given by four smooth functions of time: the shaft's deviation from its
nominal direction (``yaw``, ``pitch`` about the portal), the ``roll`` about the shaft and the
insertion ``depth`` (portal → tip). The lens looks ``view_angle_deg`` off the shaft axis (a 30°
arthroscope), so rolling sweeps the view over a cone as it does in surgery, rather than only
spinning the image. Each function is a sum of three sinusoids with seeded frequencies
(0.06–0.3 Hz) and phases, hence smooth at any frame rate.

A draw is accepted only when, at every frame, the tip keeps ``margin_mm`` from all tissue, the
shaft from 3 mm inside the portal to the tip keeps 1 mm, and the median viewing distance over
the field of view lies within 5–40 mm (5–60 mm for ``far``, ``MAX_MEDIAN_VIEW_MM``); otherwise
the next draw from the same seed sequence is tried with amplitudes shrunk by 10 %. The result is
therefore deterministic for a seed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import make_pose
from arthrosplat.phantom.anatomy import free_space_distance
from arthrosplat.phantom.config import MOTIONS

log = logging.getLogger(__name__)

#: Scripted motions: the scope aims at a structure (the ACL's midpoint) instead of drawing sinusoids.
SCRIPTED = ("approach", "orbit", "far")
SCRIPT_SECONDS = 8.0  # one pass of a scripted motion (200 frames at 25 fps)

#: Peak amplitudes per motion: yaw (deg), pitch (deg), roll (deg), depth (mm).
AMPLITUDES: dict[str, tuple[float, float, float, float]] = {
    "pivot": (25.0, 15.0, 4.0, 0.8),
    "roll": (4.0, 3.0, 80.0, 1.0),
    "inout": (5.0, 4.0, 5.0, 7.0),
    "common": (18.0, 11.0, 50.0, 5.0),
    # scripted: orbit angle about the line of sight (deg), look-away roll (deg), wobble (deg), depth travel (mm)
    "approach": (0.0, 0.0, 1.0, 14.0),
    "orbit": (90.0, 150.0, 1.0, 6.0),
    # far: spin about the line of sight (deg), unused, wobble (deg), in/out travel while far (mm)
    "far": (35.0, 0.0, 1.0, 1.5),
}

#: Largest median viewing distance (mm) a frame may have, per motion (default 40 mm). ``far``
#: withdraws the scope to the portal and looks across the joint at tissue 40-60 mm away.
MAX_MEDIAN_VIEW_MM = {"far": 60.0}

#: ``far``'s aim points (mm): the medial gutter and the posterior capsule, seen from the portal
#: across the notch, in the order the view sweeps them.
FAR_TARGETS = np.array(
    [[-10.0, 5.0, 12.0], [-20.0, -5.0, 12.0], [-30.0, -15.0, 12.0], [-20.0, -15.0, 12.0], [-10.0, -25.0, 12.0]]
)
FAR_DEPTH_MM = 5.5  # insertion while the scope is withdrawn (the tip keeps > 3 mm from the capsule)

PORTAL_XZ = (15.0, 4.0)  # anterolateral, just above the joint line


def _portal() -> np.ndarray:
    """The portal: where the capsule's ellipsoid meets the line ``x, z = PORTAL_XZ`` anteriorly."""
    from arthrosplat.phantom.anatomy import CAPSULE_CENTRE, CAPSULE_RADII

    x, z = PORTAL_XZ
    c, r = CAPSULE_CENTRE, CAPSULE_RADII
    y = c[1] + r[1] * np.sqrt(1.0 - ((x - c[0]) / r[0]) ** 2 - ((z - c[2]) / r[2]) ** 2)
    return np.array([x, y, z])


PORTAL = _portal()
NOMINAL_TARGET = np.array([0.0, -6.0, 20.0])  # above the notch: the 30° oblique then sees it
NOMINAL_DEPTH_MM = 13.0
VIEW_DOWN = np.array([0.0, 0.0, -1.0])  # roll 0: the 30° oblique looks down at the plateau


@dataclass(frozen=True)
class ScopeTrajectory:
    """Sampled scope motion.

    ``times [N]`` s; ``T_world_cam [N, 4, 4]``; ``tips [N, 3]`` mm (= camera centres);
    ``params [N, 4]`` yaw, pitch, roll (rad) and depth (mm); ``clearance_mm [N]`` distance of the
    tip to tissue (implicit-surface estimate).
    """

    times: np.ndarray
    T_world_cam: np.ndarray
    params: np.ndarray
    clearance_mm: np.ndarray
    amplitude_scale: float
    attempt: int

    @property
    def tips(self) -> np.ndarray:
        return self.T_world_cam[:, :3, 3]


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis``: the first is ``VIEW_DOWN`` made perpendicular."""
    e1 = VIEW_DOWN - axis * (VIEW_DOWN @ axis)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def scope_poses(params: np.ndarray, view_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses of the scope for ``params [N, 4]`` (yaw, pitch, roll rad; depth mm).

    Returns ``T_world_cam [N, 4, 4]`` (OpenCV camera axes) and the unit shaft axes ``[N, 3]``.
    """
    nominal = NOMINAL_TARGET - PORTAL
    nominal /= np.linalg.norm(nominal)
    down, side = _basis(nominal)
    alpha = np.radians(view_angle_deg)
    poses = np.zeros((len(params), 4, 4))
    axes = np.zeros((len(params), 3))
    for i, (yaw, pitch, roll, depth) in enumerate(params):
        axis = nominal + np.tan(yaw) * side + np.tan(pitch) * down
        axis /= np.linalg.norm(axis)
        e1, e2 = _basis(axis)
        towards = np.cos(roll) * e1 + np.sin(roll) * e2
        z = np.cos(alpha) * axis + np.sin(alpha) * towards
        x = np.cross(towards, axis)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        poses[i] = make_pose(np.stack([x, y, z], axis=1), PORTAL + depth * axis)
        axes[i] = axis
    return poses, axes


def _smooth_signals(rng: np.random.Generator, times: np.ndarray, amplitudes: np.ndarray) -> np.ndarray:
    """``[N, len(amplitudes)]`` sums of three sinusoids, each signal peaking near its amplitude."""
    out = np.zeros((len(times), len(amplitudes)))
    for k, amplitude in enumerate(amplitudes):
        freqs = rng.uniform(0.06, 0.30, size=3)
        phases = rng.uniform(0.0, 2 * np.pi, size=3)
        weights = rng.uniform(0.5, 1.0, size=3)
        weights /= weights.sum()
        out[:, k] = amplitude * (
            weights[None, :] * np.sin(2 * np.pi * freqs[None, :] * times[:, None] + phases[None, :])
        ).sum(axis=1)
    return out


def _view_rays(fov_deg: float) -> np.ndarray:
    """13 camera-frame unit rays: the optical axis and rings at 45 % and 90 % of the half field."""
    half = np.radians(fov_deg) / 2.0
    rays = [np.array([0.0, 0.0, 1.0])]
    for fraction in (0.45, 0.9):
        for phi in np.arange(6) * np.pi / 3 + fraction:
            theta = fraction * half
            rays.append(np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)]))
    return np.array(rays)


def viewing_distances(
    T_world_cam: np.ndarray, rays_cam: np.ndarray, far_mm: float = 90.0, step_mm: float = 0.5
) -> np.ndarray:
    """Distance ``[N, R]`` (mm) along camera-frame ``rays_cam [R, 3]`` to the first tissue
    (marching the implicit surface; ``far_mm`` where none is met)."""
    steps = np.arange(step_mm, far_mm, step_mm)
    origins = T_world_cam[:, None, :3, 3]
    dirs = np.einsum("nij,rj->nri", T_world_cam[:, :3, :3], rays_cam)
    samples = origins[:, :, None, :] + steps[None, None, :, None] * dirs[:, :, None, :]
    inside = free_space_distance(samples.reshape(-1, 3)).reshape(dirs.shape[:2] + (len(steps),)) <= 0
    return np.where(inside.any(axis=2), steps[inside.argmax(axis=2)], far_mm)


def check_trajectory(
    T_world_cam: np.ndarray,
    shaft_axes: np.ndarray,
    depths: np.ndarray,
    margin_mm: float,
    fov_deg: float = 80.0,
    max_view_mm: float = 40.0,
) -> tuple[np.ndarray, str | None]:
    """Clearances ``[N]`` of the tips and the first violated rule (``None`` when all hold).

    Rules: tip ≥ ``margin_mm`` from tissue; shaft (from 3 mm inside the portal) ≥ 1 mm; the
    median viewing distance over the field of view 5–``max_view_mm`` mm at every frame.
    """
    tips = T_world_cam[:, :3, 3]
    clearance = free_space_distance(tips)
    if clearance.min() < margin_mm:
        return clearance, f"tip within {clearance.min():.2f} mm of tissue"
    fractions = np.linspace(0.0, 1.0, 12)
    shaft = (
        PORTAL[None, None, :]
        + (3.0 + fractions[None, :, None] * (depths[:, None, None] - 3.0)) * shaft_axes[:, None, :]
    )
    shaft_clearance = free_space_distance(shaft.reshape(-1, 3))
    if shaft_clearance.min() < 1.0:
        return clearance, f"shaft within {shaft_clearance.min():.2f} mm of tissue"
    typical = np.median(viewing_distances(T_world_cam, _view_rays(fov_deg)), axis=1)
    if typical.min() < 5.0 or typical.max() > max_view_mm:
        return clearance, f"median viewing distance {typical.min():.1f}–{typical.max():.1f} mm"
    return clearance, None


def plan_trajectory(
    motion: str,
    frames: int,
    fps: float,
    seed: int,
    *,
    view_angle_deg: float = 30.0,
    margin_mm: float = 3.0,
    fov_deg: float = 80.0,
    times: np.ndarray | None = None,
    max_attempts: int = 40,
) -> ScopeTrajectory:
    """Draw a safe, smooth scope motion of type ``motion`` for ``frames`` frames at ``fps``.

    ``times`` (s) overrides the sample times (motion blur samples the same draw inside each
    exposure via :func:`sample_params`). Raises ``ValueError`` for an unknown motion (a caller's
    mistake: ``PhantomConfig`` refuses one) and ``ArthrosplatError`` when no safe draw is found.
    """
    if motion not in AMPLITUDES:
        raise ValueError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}")
    if times is None:
        times = np.arange(frames) / fps
    for attempt in range(max_attempts):
        scale = 0.9**attempt
        params = sample_params(motion, seed, attempt, times, scale)
        poses, shaft_axes = scope_poses(params, view_angle_deg)
        clearance, problem = check_trajectory(
            poses, shaft_axes, params[:, 3], margin_mm, fov_deg, MAX_MEDIAN_VIEW_MM.get(motion, 40.0)
        )
        if problem is None:
            log.info("scope motion %s: draw %d accepted (amplitudes × %.2f)", motion, attempt, scale)
            return ScopeTrajectory(times, poses, params, clearance, scale, attempt)
        log.debug("scope motion %s draw %d rejected: %s", motion, attempt, problem)
    raise ArthrosplatError(f"no safe {motion} scope motion found for seed {seed}")


_AIM_ITERATIONS = 200  # the damped iteration takes 10-23 steps on the scripted motions


def _aim(target: np.ndarray, depth: float, spin: float, view_angle_deg: float) -> tuple[float, float, float]:
    """Yaw, pitch, roll (rad) that put ``target`` on the optical axis of a scope inserted ``depth`` mm.

    The shaft must lie ``view_angle_deg`` off the line of sight; of that cone of shafts the one
    above the line of sight (the oblique then looks down), turned by ``spin`` (rad) about the line
    of sight, is taken, so ``spin`` moves the tip around the target. "Above" is taken across the
    nominal side direction, which no line of sight into the notch comes near: a reference that
    depends on the sight's angle to the shaft's nominal direction turns over where the two align
    and made the view jump by up to 160° between frames. The tip moves with the shaft, so the
    shaft is a fixed point, found by damped iteration.
    """
    nominal = NOMINAL_TARGET - PORTAL
    nominal /= np.linalg.norm(nominal)
    down, side = _basis(nominal)
    alpha = np.radians(view_angle_deg)
    axis = nominal.copy()
    for _ in range(_AIM_ITERATIONS):
        sight = target - (PORTAL + depth * axis)
        sight /= np.linalg.norm(sight)
        above = np.cross(sight, side)
        above /= np.linalg.norm(above)
        towards_shaft = np.cos(spin) * above + np.sin(spin) * np.cross(sight, above)
        new_axis = np.cos(alpha) * sight + np.sin(alpha) * towards_shaft
        change = float(np.linalg.norm(new_axis - axis))
        axis = 0.5 * (axis + new_axis)
        axis /= np.linalg.norm(axis)
        if change < 1e-9:
            break
    else:
        raise ArthrosplatError(f"no scope pose aims at {np.round(target, 1).tolist()} from depth {depth:.1f} mm")
    yaw = np.arctan2(axis @ side, axis @ nominal)
    pitch = np.arctan2(axis @ down, axis @ nominal)
    axis_n = nominal + np.tan(yaw) * side + np.tan(pitch) * down
    axis_n /= np.linalg.norm(axis_n)
    e1, e2 = _basis(axis_n)
    sight = target - (PORTAL + depth * axis_n)
    roll = np.arctan2(sight @ e2, sight @ e1)
    return float(yaw), float(pitch), float(roll)


def _scripted_params(
    motion: str, rng: np.random.Generator, times: np.ndarray, scale: float, view_angle_deg: float = 30.0
) -> np.ndarray:
    """``approach``: the scope advances on the ACL (it grows from small to filling much of the view);
    ``orbit``: the tip swings around the line of sight to the ACL (seeing it from either side), and
    the oblique view is rolled away from the ACL at the start and again past halfway, then back:
    the view comes onto the ACL from elsewhere, leaves it and returns. One pass lasts ``SCRIPT_SECONDS``."""
    from arthrosplat.phantom.anatomy import ACL

    if motion == "far":
        return _far_params(rng, times, scale, view_angle_deg)
    spin_deg, away_deg, wobble_deg, travel_mm = np.array(AMPLITUDES[motion]) * scale
    s = np.clip(np.asarray(times, dtype=np.float64) / SCRIPT_SECONDS, 0.0, 1.0)
    centre = 0.5 * (ACL[0] + ACL[1])
    wobble = np.radians(_smooth_signals(rng, times, np.full(3, wobble_deg)))
    if motion == "approach":
        ease = s * s * (3 - 2 * s)
        depth = NOMINAL_DEPTH_MM - 5.0 + travel_mm * ease
        spin = np.zeros_like(s)
        look_away = np.zeros_like(s)
    else:
        spin = np.radians(spin_deg) * np.sin(2 * np.pi * s)
        depth = NOMINAL_DEPTH_MM + 2.0 + travel_mm * np.sin(4 * np.pi * s)
        # Rolling a 30° oblique scope turns its view over a 60° cone without moving the tip (the
        # surgeon's way of looking elsewhere): rolled away at the start, the first frame that shows
        # the ACL sees it small, at the edge of the view; past halfway it rolls away and back.
        look_away = np.radians(away_deg) * (np.exp(-((s / 0.12) ** 2)) + np.exp(-(((s - 0.55) / 0.1) ** 2)))
    params = np.empty((len(s), 4))
    for i in range(len(s)):
        params[i, :3] = _aim(centre, depth[i], spin[i], view_angle_deg)
    params[:, 2] += look_away
    params[:, :3] += wobble
    params[:, 3] = depth
    return params


def _far_params(rng: np.random.Generator, times: np.ndarray, scale: float, view_angle_deg: float) -> np.ndarray:
    """``far``: the scope starts on the ACL at the nominal insertion, withdraws to the portal over the
    first 15 % of the pass, sweeps its view over :data:`FAR_TARGETS` (tissue 40-60 mm away: the
    medial gutter and the posterior capsule across the notch) with a slow spin and a small in/out
    travel, and over the last 15 % advances on the ACL again. About 70 % of the pass is withdrawn;
    about half the frames have a median viewing distance ≥ 40 mm (51 % at 200 frames, seed 6)."""
    from arthrosplat.phantom.anatomy import ACL

    spin_deg, _, wobble_deg, travel_mm = np.array(AMPLITUDES["far"]) * scale
    s = np.clip(np.asarray(times, dtype=np.float64) / SCRIPT_SECONDS, 0.0, 1.0)
    near = 0.5 * (ACL[0] + ACL[1])
    # 0 → 1 over the withdrawal, 1 while far, 1 → 0 over the return (smoothstep both ways)
    out_ = np.clip(s / 0.15, 0.0, 1.0)
    back = np.clip((1.0 - s) / 0.15, 0.0, 1.0)
    far = np.minimum(out_ * out_ * (3 - 2 * out_), back * back * (3 - 2 * back))
    sweep = np.clip((s - 0.15) / 0.7, 0.0, 1.0) * (len(FAR_TARGETS) - 1)
    low = np.minimum(sweep.astype(int), len(FAR_TARGETS) - 2)
    t = sweep - low
    t = t * t * (3 - 2 * t)
    target_far = (1 - t)[:, None] * FAR_TARGETS[low] + t[:, None] * FAR_TARGETS[low + 1]
    targets = (1 - far)[:, None] * near[None, :] + far[:, None] * target_far
    depth = (1 - far) * NOMINAL_DEPTH_MM + far * (FAR_DEPTH_MM + travel_mm * (1 + np.sin(6 * np.pi * s)) / 2)
    spin = far * np.radians(spin_deg) * np.sin(2 * np.pi * s)
    wobble = np.radians(_smooth_signals(rng, times, np.full(3, wobble_deg)))
    params = np.empty((len(s), 4))
    for i in range(len(s)):
        params[i, :3] = _aim(targets[i], depth[i], spin[i], view_angle_deg)
    params[:, :3] += wobble
    params[:, 3] = depth
    return params


def sample_params(motion: str, seed: int, attempt: int, times: np.ndarray, scale: float) -> np.ndarray:
    """The motion parameters ``[N, 4]`` (yaw, pitch, roll rad; depth mm) of one draw at ``times``."""
    rng = np.random.default_rng([seed, attempt, MOTIONS.index(motion)])
    if motion in SCRIPTED:
        return _scripted_params(motion, rng, np.asarray(times, dtype=np.float64), scale)
    yaw_deg, pitch_deg, roll_deg, depth_mm = np.array(AMPLITUDES[motion]) * scale
    signals = _smooth_signals(
        rng, np.asarray(times, dtype=np.float64), np.array([yaw_deg, pitch_deg, roll_deg, depth_mm])
    )
    params = np.empty_like(signals)
    params[:, :3] = np.radians(signals[:, :3])
    params[:, 3] = NOMINAL_DEPTH_MM + signals[:, 3]
    return params
