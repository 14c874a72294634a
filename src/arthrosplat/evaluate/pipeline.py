"""The evaluation stage: gather a run's artefacts and the ground truth, run every metric, write ``RUN/eval/``.

``main(conf, paths)`` is what ``arthrosplat evaluate`` calls. Each part reads only what it needs
and is skipped with a note when that is missing, so a partial run (no splat yet, no GT labels)
still gets the parts it can. Our side of measurement and annotation goes through
``arthrosplat.ar.session.ArRun`` (``measure_points``, ``annotate_mask``); other tools can be
evaluated by calling :func:`evaluate_measurement` / :func:`evaluate_annotation` with their own
callables.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.align import Similarity
from arthrosplat.evaluate.annotation import AnnotateFn, CorrectFn
from arthrosplat.evaluate.measurement import MeasureFn
from arthrosplat.evaluate.parts import PARTS
from arthrosplat.io import read_image, read_json, write_json
from arthrosplat.run import RunPaths, finished_lineage, run_lock, write_stage_record

log = logging.getLogger(__name__)

STAGE = "evaluate"


@dataclass(frozen=True)
class EvaluateConfig:
    """What to evaluate and how.

    Attributes:
        gt_dir: the ground-truth folder (``OUT/gt`` of the phantom).
        pairs: random pixel pairs of the measurement protocol.
        structure: structure name (``labels.json``) for the annotation protocol.
        seed: seeds surface sampling, pixel pairs and subsampling.
        skip: parts not to compute (``geometry``, ``images``, ``trajectory``, ``measurement``,
            ``annotation``, ``baseline``).
        icp: refine the alignment by ICP (else the trajectory Sim(3) alone).
        icp_scale: let ICP change the trajectory's scale too (symmetric, needs GT depth).
        anchor_weight: weight of the camera-centre pairs in the ICP relative to the cloud's pairs.
        trim_fraction: share of closest pairs ICP keeps each iteration.
        gt_samples: points sampled on the GT mesh for ICP.
        icp_points: reconstructed points used by ICP (subsampled).
        max_points: reconstructed points whose surface distance is computed (subsampled).
        seen_samples: GT-surface samples in view (from GT depth) for completeness / symmetric Hausdorff.
        completeness_mm: distance under which a seen GT sample counts as reconstructed.
        min_structure_pixels: a frame shows the structure when its GT mask has this many pixels.
        seed_pixels: the annotation's seed frame is the first registered one where the structure
            covers this many pixels (``None``: ``min_structure_pixels``).
        flow: optical flow of the annotation baseline (``dis`` or ``farneback``).
        side_by_side: how many held-out frames get a GT | render | error image.
        accept_flagged_alignment: let ``measure`` take its mm from an alignment that the checks
            flagged (recorded in ``alignment.json``; without it such an alignment gives no scale).
    """

    gt_dir: str
    pairs: int = 500
    structure: str = "acl"
    seed: int = 0
    skip: tuple[str, ...] = ()
    icp: bool = True
    icp_scale: bool = False
    accept_flagged_alignment: bool = False
    anchor_weight: float = 1.0
    trim_fraction: float = 0.9
    gt_samples: int = 300_000
    icp_points: int = 20_000
    max_points: int = 200_000
    seen_samples: int = 100_000
    completeness_mm: float = 2.0
    min_structure_pixels: int = 50
    seed_pixels: int | None = None
    flow: str = "dis"
    side_by_side: int = 4

    def validate(self) -> None:
        unknown = [part for part in self.skip if part not in PARTS]
        if unknown:
            raise ArthrosplatError(f"unknown part(s) to skip: {', '.join(unknown)}; parts are {', '.join(PARTS)}")
        if self.pairs < 1:
            raise ArthrosplatError(f"--pairs must be at least 1, got {self.pairs}")
        if not 0.1 <= self.trim_fraction <= 1.0:
            raise ArthrosplatError(f"--trim must be within 0.1..1, got {self.trim_fraction}")
        if self.flow not in ("dis", "farneback"):
            raise ArthrosplatError(f"unknown optical flow {self.flow!r}; use dis or farneback")
        if self.seed_pixels is not None and self.seed_pixels < 1:
            raise ArthrosplatError(f"--seed-pixels must be at least 1, got {self.seed_pixels}")


# --- the ground truth ----------------------------------------------------------------------------


@dataclass
class GroundTruth:
    """What a GT folder offers; ``None`` for what it lacks. Poses and depth in mm, GT world frame."""

    root: Path
    mesh: Any
    names: dict[int, str]
    camera: Camera | None
    poses: dict[int, np.ndarray]
    fov_mask: np.ndarray | None
    frames_dir: Path | None
    camera_path: Path | None = None
    stamps: np.ndarray | None = None

    def depth(self, frame: int) -> np.ndarray | None:
        path = self.root / "depth" / f"{frame:06d}.npy"
        if not path.is_file():
            return None
        from arthrosplat.io import load_npy

        return load_npy(path, "GT depth")

    def labels(self, frame: int) -> np.ndarray | None:
        path = self.root / "labels" / f"{frame:06d}.png"
        return read_image(path, unchanged=True) if path.is_file() else None


def load_ground_truth(gt_dir: str | Path, fps: float) -> GroundTruth:
    """Read ``gt_dir`` (mesh required); GT trajectory frame indices are ``round(timestamp · fps)``."""
    import trimesh

    from arthrosplat.geometry import read_tum

    root = Path(gt_dir)
    mesh_path = root / "mesh.ply"
    if not mesh_path.is_file():
        raise ArthrosplatError(f"ground-truth mesh not found: {mesh_path} (pass the phantom's OUT/gt as --gt)")
    try:
        if (root / "labels.json").is_file():
            from arthrosplat.phantom import load_gt_mesh

            mesh, _, names = load_gt_mesh(root)
        else:
            mesh = trimesh.load(mesh_path, force="mesh", process=False)
            names = {}
    except ArthrosplatError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure on a user's file is a bad input
        raise ArthrosplatError(
            f"ground-truth mesh {mesh_path} is unreadable ({type(exc).__name__}: {exc}); "
            f"give a triangle mesh PLY (docs/formats.md)"
        ) from None
    faces = getattr(mesh, "faces", None)
    if faces is None or len(faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise ArthrosplatError(
            f"ground-truth mesh {mesh_path} has no triangles or non-finite vertices; "
            f"give a triangle mesh PLY (docs/formats.md)"
        )
    camera, camera_path = None, None
    for candidate in (root / "camera.json", root.parent / "camera.json"):
        if candidate.is_file():
            camera, camera_path = Camera.load(candidate), candidate
            break
    poses: dict[int, np.ndarray] = {}
    stamps = None
    if (root / "trajectory.tum").is_file():
        stamps, T = read_tum(root / "trajectory.tum")
        poses = {int(i): pose for i, pose in zip(np.rint(stamps * fps).astype(np.int64), T)}
    fov = read_image(root / "fov_mask.png", grayscale=True) > 127 if (root / "fov_mask.png").is_file() else None
    frames_dir = root.parent / "frames" if (root.parent / "frames").is_dir() else None
    return GroundTruth(root, mesh, names, camera, poses, fov, frames_dir, camera_path, stamps)


#: Lowest PSNR (dB, inside the run's mask) between a run's ingested frame and the GT sequence's
#: frame of the same index, brought to the working camera like ingest does. Measured on 192x160
#: phantoms ingested from their (lossy) video at 128 px: the right sequence 37-41 dB (with and
#: without lens distortion); the same anatomy on another seed or motion 12-16 dB
#: (docs/evaluation.md, "Is it the run's ground truth?").
SAME_SEQUENCE_MIN_PSNR_DB = 25.0
#: Frames compared by the photometric identity check (spread over the ingested frames).
IDENTITY_FRAMES = 3
#: Largest distance of ``timestamp · fps`` from an integer for a GT pose to sit on a frame time.
FRAME_TIME_TOLERANCE = 0.01


def check_ground_truth(gt: GroundTruth, index: dict[str, Any], paths: RunPaths) -> list[str]:
    """Refuse a GT that does not describe the run's input sequence; return notes on what was not checkable.

    Checked: the image size (GT ``camera.json``, ``fov_mask.png``, depth and label maps against the
    run's native camera), the GT timestamps (each on a frame time ``index / fps`` of the run), the
    frame count (the GT's frames and a gap-free GT trajectory must have one entry per input frame;
    no GT index beyond the input) and, with the phantom's ``frames/`` beside the GT, the pictures
    themselves: a few ingested frames against the GT frames of the same index, rectified like ingest.

    Raises:
        ArthrosplatError: naming the GT file, what differs, and what to pass instead.
    """
    fix = "pass the ground truth of the sequence this run was made from"
    if "native_camera" not in index or "frame_count" not in index.get("source", {}):
        raise ArthrosplatError(
            f"{paths.frames_index} lacks native_camera or source.frame_count, which the ground-truth "
            f"check needs; rerun `arthrosplat ingest --force`"
        )
    native = Camera.from_dict(index["native_camera"], source=f"{paths.frames_index} (native_camera)")
    count = int(index["source"]["frame_count"])
    fps = float(index["fps"])
    notes: list[str] = []

    def same_size(what: Path, width: int, height: int) -> None:
        if (width, height) != (native.width, native.height):
            raise ArthrosplatError(
                f"{what} is for {width}x{height} images but the run's input is {native.width}x{native.height}; {fix}"
            )

    if gt.camera is not None:
        assert gt.camera_path is not None, "load_ground_truth sets the camera and its path together"
        same_size(gt.camera_path, gt.camera.width, gt.camera.height)
    if gt.fov_mask is not None:
        same_size(gt.root / "fov_mask.png", gt.fov_mask.shape[1], gt.fov_mask.shape[0])
    for folder, pattern in (("depth", "*.npy"), ("labels", "*.png")):
        first = next(iter(sorted(p for p in (gt.root / folder).glob(pattern) if p.stem.isdigit())), None)
        if first is not None:
            image = gt.depth(int(first.stem)) if folder == "depth" else gt.labels(int(first.stem))
            assert image is not None, "first is a file listed just above"
            same_size(first, image.shape[1], image.shape[0])

    tum = gt.root / "trajectory.tum"
    if gt.stamps is not None:
        ticks = gt.stamps * fps
        off = np.abs(ticks - np.rint(ticks))
        if off.max() > FRAME_TIME_TOLERANCE:
            worst = int(np.argmax(off))
            raise ArthrosplatError(
                f"{tum}: timestamp {gt.stamps[worst]:.6g} s is not a frame time of the run (index / {fps:g} fps "
                f"gives {ticks[worst]:.3f}); the GT is another sequence or another frame rate: {fix}, or ingest "
                f"with the GT's --fps"
            )
        frames = np.rint(ticks).astype(np.int64)
        if len(np.unique(frames)) != len(frames):
            raise ArthrosplatError(f"{tum}: several poses fall on one frame at {fps:g} fps; {fix}")
        if frames.min() < 0 or frames.max() >= count:
            raise ArthrosplatError(
                f"{tum} has poses for frames {frames.min()}..{frames.max()} but the run's input "
                f"has {count} frames (0..{count - 1}); {fix}"
            )
        gap_free = frames.max() - frames.min() + 1 == len(frames)
        if gap_free and len(frames) != count:
            raise ArthrosplatError(
                f"{tum} has one pose per frame for {len(frames)} frames but the run's input has {count}; {fix}"
            )
    if gt.frames_dir is None:
        notes.append("ground truth: no frames/ beside it, so the pictures were not compared with the run's")
        return notes
    from arthrosplat.ingest.source import IMAGE_SUFFIXES

    gt_frames = [p for p in gt.frames_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    if not gt_frames:
        notes.append(f"ground truth: {gt.frames_dir} holds no images, so the pictures were not compared")
        return notes
    if len(gt_frames) != count:
        raise ArthrosplatError(f"{gt.frames_dir} has {len(gt_frames)} frames but the run's input has {count}; {fix}")
    notes.extend(_check_same_pictures(gt, index, native, paths, fix))
    return notes


def _check_same_pictures(
    gt: GroundTruth, index: dict[str, Any], native: Camera, paths: RunPaths, fix: str
) -> list[str]:
    """PSNR of a few ingested frames against the GT sequence's frames of the same index (see above)."""
    from arthrosplat.evaluate.images import masked_psnr
    from arthrosplat.ingest.rectify import Rectifier

    assert gt.frames_dir is not None, "the caller checks that the GT has frames/"
    working = index["working"]
    size = (int(working["width"]), int(working["height"]))
    long_side = 0 if size == (native.width, native.height) else max(size)
    rectifier = Rectifier.build(native, long_side, bool(working["undistorted"]))
    mask = read_image(paths.mask, grayscale=True) > 127 if paths.mask.is_file() else np.ones(size[::-1], bool)
    ingested = [int(i) for i in index["indices"]]
    picks = sorted(
        {
            ingested[p]
            for p in np.linspace(0, len(ingested) - 1, min(IDENTITY_FRAMES, len(ingested))).round().astype(int)
        }
    )
    scores = []
    for frame in picks:
        gt_path = gt.frames_dir / f"{frame:06d}.png"
        if not gt_path.is_file() or not paths.frame_png(frame).is_file():
            continue
        expected = rectifier.apply(read_image(gt_path))
        scores.append(masked_psnr(read_image(paths.frame_png(frame)), expected, mask))
        if scores[-1] < SAME_SEQUENCE_MIN_PSNR_DB:
            raise ArthrosplatError(
                f"{gt_path} does not show the run's frame {frame} (PSNR {scores[-1]:.1f} dB inside the mask, the same "
                f"sequence gives > {SAME_SEQUENCE_MIN_PSNR_DB:g}): the ground truth is another sequence's; {fix}"
            )
    if not scores:
        return ["ground truth: no GT frame with the index of an ingested frame, so the pictures were not compared"]
    frames = ", ".join(map(str, picks))
    return [f"ground truth: frames {frames} match the GT's pictures (PSNR ≥ {min(scores):.1f} dB)"]


# --- the parts -----------------------------------------------------------------------------------


def reconstruction_cloud(paths: RunPaths) -> np.ndarray | None:
    """The run's dense cloud ``[N, 3]`` (run units): ``points.ply``, else the opaque Gaussians of ``splat.ply``."""
    from plyfile import PlyData

    if paths.points_ply.is_file():
        vertex = PlyData.read(str(paths.points_ply))["vertex"].data
        return np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    if paths.splat_ply.is_file():
        from arthrosplat.splat.ply import dense_points, read_gaussian_ply

        return dense_points(read_gaussian_ply(paths.splat_ply))[0].astype(np.float64)
    return None


def seen_gt_samples(gt: GroundTruth, frames: list[int], conf: EvaluateConfig) -> np.ndarray | None:
    """``[S, 3]`` samples of the GT surface in view of ``frames`` (GT depth + GT poses), or ``None``."""
    from arthrosplat.evaluate.geometry import seen_surface_samples

    if gt.camera is None or not frames:
        return None
    usable = [(f, d) for f in frames if (d := gt.depth(f)) is not None]
    if not usable:
        return None
    return seen_surface_samples(
        [d for _, d in usable], gt.camera.K, np.stack([gt.poses[f] for f, _ in usable]), conf.seen_samples, conf.seed
    )


def align_run(
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    conf: EvaluateConfig,
    rng: np.random.Generator,
    seen: np.ndarray | None = None,
) -> tuple[Similarity, dict[str, Any]]:
    """The Sim(3) run → GT.

    With a trajectory pair: the trajectories' similarity, then a rigid ICP of the cloud onto the GT
    surface at the trajectory's scale — the camera motion fixes the scale independently of the
    surface noise, which biases any ICP scale low (see ``icp_with_scale``); with ``conf.icp_scale``
    the ICP also estimates it, with the reverse pairs from the ``seen`` GT samples. The camera
    centres of both trajectories stay in the ICP as anchor pairs (weight ``conf.anchor_weight``).
    ``icp_camera_shift_mm`` says how far the ICP moved the cameras from the trajectory alignment.
    Without a trajectory: the global search, then ICP with scale.
    """
    from scipy.spatial import cKDTree

    from arthrosplat.evaluate.align import global_initialisation, icp_with_scale, sim3_from_trajectories
    from arthrosplat.evaluate.geometry import sample_surface_with_normals

    info: dict[str, Any] = {}
    init = None
    if run_traj is not None and gt.poses:
        gt_idx = np.array(sorted(gt.poses))
        try:
            init, matched = sim3_from_trajectories(
                run_traj[0], run_traj[1], gt_idx, np.stack([gt.poses[i] for i in gt_idx])
            )
        except ArthrosplatError as exc:
            if cloud is None or not conf.icp:
                raise
            info["trajectory_alignment_failed"] = str(exc)
        else:
            info.update(
                initialisation="trajectory",
                alignment_frames=matched,
                scale_trajectory=init.scale,
                trajectory_sim3=init.to_dict(),
            )
    if cloud is None or len(cloud) < 3 or not conf.icp:
        if init is None:
            raise ArthrosplatError(
                "cannot align: the run has no point cloud (points.ply / splat.ply) and there is "
                "no trajectory pair (RUN/trajectory.tum and GT_DIR/trajectory.tum)"
            )
        info["method"] = "trajectory"
        return init, info
    samples, normals = sample_surface_with_normals(gt.mesh, conf.gt_samples, seed=conf.seed)
    tree = cKDTree(samples)
    source = cloud[rng.choice(len(cloud), min(conf.icp_points, len(cloud)), replace=False)]
    icp = partial(icp_with_scale, target_normals=normals, trim_fraction=conf.trim_fraction, max_iterations=100)
    if init is None:
        init, starts = global_initialisation(source, samples, target_normals=normals, seed=conf.seed)
        result = icp(source, tree, init)
        info.update(initialisation="global-pca-search", global_starts=len(starts), method="global-search+icp-sim3")
    else:
        assert run_traj is not None, "an initialisation without the global search comes from the trajectory pair"
        common_idx, run_rows, _ = np.intersect1d(run_traj[0], gt_idx, return_indices=True)
        anchors = (run_traj[1][run_rows, :3, 3], np.stack([gt.poses[int(i)] for i in common_idx])[:, :3, 3])
        if conf.icp_scale and seen is not None:
            result = icp(source, tree, init, seen=seen, anchors=anchors, anchor_weight=conf.anchor_weight)
            info["method"] = "trajectory-sim3+icp-sim3-symmetric+camera-anchors"
        else:
            if conf.icp_scale:
                info["icp_scale_unavailable"] = "no GT depth of the registered frames: ICP kept the trajectory's scale"
            result = icp(source, tree, init, estimate_scale=False, anchors=anchors, anchor_weight=conf.anchor_weight)
            info["method"] = "trajectory-sim3+icp-rigid+camera-anchors"
        shift = np.linalg.norm(result.transform.apply(anchors[0]) - init.apply(anchors[0]), axis=1)
        info["icp_camera_shift_mm"] = float(np.sqrt(np.mean(shift**2)))
    info.update(
        icp_iterations=result.iterations,
        icp_converged=result.converged,
        icp_inlier_rmse_mm=result.inlier_rmse,
        icp_trim_fraction=conf.trim_fraction,
        icp_points=len(source),
    )
    return result.transform, info


def check_alignment(
    alignment: Similarity,
    info: dict[str, Any],
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    frames: list[int],
    paths: RunPaths,
    seed: int,
    max_frames: int = 10,
    max_points: int = 20_000,
) -> dict[str, Any]:
    """Figures that say whether the alignment can be believed, and its flags (``align.alignment_flags``).

    ``scale_expected_depth``: the scale the viewing depths imply (GT depth of up to ``max_frames``
    registered frames against the run's cloud seen from its poses); ``alignment_camera_residual_mm``:
    RMS distance of the aligned run cameras to the GT cameras; ``gt_median_depth_mm``: the yardstick.
    """
    from arthrosplat.evaluate.align import alignment_flags, depth_implied_scale

    out: dict[str, Any] = {}
    pose_of = {int(i): T for i, T in zip(*run_traj)} if run_traj is not None else {}
    frames = [f for f in frames if f in pose_of]
    if frames:
        run_centres = np.stack([pose_of[f][:3, 3] for f in frames])
        gt_centres = np.stack([gt.poses[f][:3, 3] for f in frames])
        out["alignment_camera_residual_mm"] = float(
            np.sqrt(np.mean(np.sum((alignment.apply(run_centres) - gt_centres) ** 2, axis=1)))
        )
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)]
    medians = {}
    for frame in picks:
        depth = gt.depth(frame)
        if depth is not None and np.any(depth > 0):
            medians[frame] = float(np.median(depth[depth > 0]))
    if medians:
        out["gt_median_depth_mm"] = float(np.median(list(medians.values())))
        if cloud is not None and len(cloud) and paths.camera.is_file():
            camera = Camera.load(paths.camera)
            rng = np.random.default_rng(seed)
            subset = cloud[rng.choice(len(cloud), min(max_points, len(cloud)), replace=False)]
            expected = depth_implied_scale(
                subset,
                np.stack([pose_of[f] for f in medians]),
                camera.K,
                (camera.width, camera.height),
                np.array(list(medians.values())),
            )
            if expected is not None:
                out["scale_expected_depth"] = expected
    out["flags"] = alignment_flags(
        alignment.scale,
        expected_scale=out.get("scale_expected_depth"),
        scale_trajectory=info.get("scale_trajectory"),
        camera_residual_mm=out.get("alignment_camera_residual_mm"),
        icp_rmse_mm=info.get("icp_inlier_rmse_mm"),
        gt_median_depth_mm=out.get("gt_median_depth_mm"),
    )
    return out


def evaluate_geometry(
    cloud_gt: np.ndarray,
    gt: GroundTruth,
    seen: np.ndarray | None,
    conf: EvaluateConfig,
    eval_dir: Path,
    notes: list[str],
) -> dict[str, float]:
    """Surface distances of the aligned cloud ``[N, 3]`` (mm); error PLY and histogram into ``eval_dir``."""
    from arthrosplat.evaluate.geometry import plot_error_histogram, surface_errors, write_error_ply

    if seen is None:
        notes.append("geometry: no GT depth of the registered frames, so no completeness / symmetric Hausdorff")
    errors = surface_errors(cloud_gt, gt.mesh, seen)
    stats = errors.summary(conf.completeness_mm)
    saturate = max(float(np.percentile(errors.to_gt, 95)), 1e-6)
    write_error_ply(eval_dir / "error_cloud.ply", cloud_gt, errors.to_gt, saturate)
    plot_error_histogram(eval_dir / "error_histogram.png", errors.to_gt)
    return stats


def evaluate_cloud(
    cloud: np.ndarray,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    conf: EvaluateConfig,
    eval_dir: Path,
) -> tuple[Similarity, dict[str, Any], list[str]]:
    """Alignment and geometry of any reconstruction: a cloud ``[N, 3]`` and its camera path (run units).

    For baselines (COLMAP's sparse points and its registered images' poses) evaluated exactly like
    our model. Returns the similarity, the flat metrics and the notes.
    """
    notes: list[str] = []
    rng = np.random.default_rng(conf.seed)
    eval_dir.mkdir(parents=True, exist_ok=True)
    frames = [int(f) for f in run_traj[0] if int(f) in gt.poses] if run_traj is not None else []
    seen = seen_gt_samples(gt, frames, conf)
    alignment, info = align_run(cloud, run_traj, gt, conf, rng, seen)
    write_json(eval_dir / "alignment.json", {**alignment.to_dict(), **info})
    subset = cloud[rng.choice(len(cloud), min(conf.max_points, len(cloud)), replace=False)]
    metrics = {"scale": alignment.scale, **evaluate_geometry(alignment.apply(subset), gt, seen, conf, eval_dir, notes)}
    return alignment, metrics, notes


def training_split(paths: RunPaths) -> tuple[list[int], list[int]] | None:
    """``(train frames, held-out frames)`` from ``RUN/splat/train.json``, or ``None`` without it."""
    path = paths.splat_dir / "train.json"
    if not path.is_file():
        return None
    metrics = read_json(path, "training summary").get("metrics", {})
    train = [int(f["frame"]) for f in metrics.get("train", {}).get("frames", [])]
    test = [
        int(f["frame"])
        for key in ("heldout_keyframes", "heldout_frames")
        for f in metrics.get(key, {}).get("frames", [])
    ]
    return train, test


def evaluate_images(
    ar_run: Any, split: tuple[list[int], list[int]], conf: EvaluateConfig, eval_dir: Path
) -> dict[str, float]:
    """Masked PSNR / SSIM of renders at the run's poses against the ingested frames, also with the
    frames' specular highlights left out (``psnr_test_no_specular``, …; ``evaluate.images.fov_scores``);
    side-by-side PNGs."""
    from arthrosplat.evaluate.images import fov_scores, write_side_by_side

    mask = ar_run.fov_mask
    out: dict[str, float] = {}
    for name, frames in (("train", split[0]), ("test", split[1])):
        scores = []
        for number, frame in enumerate(frames):
            # A model trained with the scope's light holds albedo: compare what the scope would have seen.
            pred = ar_run.render_frame(frame, "as seen by the scope")
            image = ar_run.frame_image(frame)
            scores.append(fov_scores(pred, image, mask))
            if name == "test" and number < conf.side_by_side:
                write_side_by_side(eval_dir / "renders" / f"{frame:06d}.png", image, pred, mask)
        if frames:
            keys = {
                "psnr": f"psnr_{name}",
                "ssim": f"ssim_{name}",
                "psnr_no_specular": f"psnr_{name}_no_specular",
                "ssim_no_specular": f"ssim_{name}_no_specular",
                "specular_share": f"specular_share_{name}",
            }
            for key, flat in keys.items():
                out[flat] = float(np.nanmean([s[key] for s in scores]))
            out[f"frames_{name}"] = len(frames)
    return out


def evaluate_measurement(
    measure: MeasureFn, gt: GroundTruth, frames: np.ndarray, alignment: Similarity, conf: EvaluateConfig, eval_dir: Path
) -> dict[str, float]:
    """The pixel-pair protocol with ``measure`` as our side (pixels in GT resolution = input resolution)."""
    from arthrosplat.evaluate.measurement import (
        compare_pairs,
        gt_pair_points,
        measured_pair_points,
        pair_far_depth,
        plot_measurements,
        sample_pixel_pairs,
    )

    if gt.camera is None:
        raise ArthrosplatError(f"{gt.root}: no camera.json beside the GT; the pixel pairs cannot be ray cast")
    fov = gt.fov_mask if gt.fov_mask is not None else np.ones((gt.camera.height, gt.camera.width), bool)
    pairs = sample_pixel_pairs(frames, fov, conf.pairs, seed=conf.seed)
    g1, g2 = gt_pair_points(gt.mesh, gt.camera.K, gt.poses, pairs)
    p1, p2 = measured_pair_points(measure, pairs)
    result = compare_pairs(g1, g2, p1, p2, alignment, pair_far_depth(gt.poses, pairs, g1, g2))
    plot_measurements(eval_dir / "measurement.png", {"ours": result})

    def finite_or_none(values: np.ndarray) -> list[float | None]:
        return [float(v) if np.isfinite(v) else None for v in values]

    write_json(
        eval_dir / "measurement_pairs.json",
        {
            "unit": "mm",
            "frame": pairs.frame,
            "uv1": pairs.uv1,
            "uv2": pairs.uv2,
            "gt_mm": finite_or_none(np.linalg.norm(g1 - g2, axis=1)),
            "measured_mm": finite_or_none(alignment.scale * np.linalg.norm(p1 - p2, axis=1)),
        },
    )
    return result.summary()


def gt_structure_masks(gt: GroundTruth, frames: list[int], label: int) -> dict[int, np.ndarray]:
    """GT masks ``[H, W]`` bool of part ``label`` for those ``frames`` that have a GT label image."""
    masks = {}
    for frame in frames:
        labels = gt.labels(frame)
        if labels is not None:
            masks[frame] = labels == label
    return masks


def evaluate_annotation(
    annotate: AnnotateFn | None,
    gt: GroundTruth,
    registered: list[int],
    ingested: list[int],
    conf: EvaluateConfig,
    eval_dir: Path,
    notes: list[str],
    run_images: Callable[[int], np.ndarray] | None = None,
    correct: CorrectFn | None = None,
) -> dict[str, float]:
    """mIoU and boundary F (2 px) of ``annotate`` (ours) and of the flow baseline on the registered frames
    showing the structure.

    Both are seeded with the GT mask of the first registered frame where the structure covers
    ``seed_pixels`` (default: where it is visible);
    that seed frame itself is not scored. The baseline runs over every ingested frame in order
    (the video it would see), on the phantom's frames when they are beside ``gt_dir`` (input
    resolution), else on ``run_images(frame)``. With ``correct``, one correction click
    (:func:`~arthrosplat.evaluate.annotation.correction_click`) on the worst frame of ours is
    given to the tool and the whole sequence scored again (``annotation_click_*``).
    """
    from arthrosplat.evaluate.annotation import (
        CLICK_MIN_DEPTH_PX,
        WRONG_BELOW,
        boundary_f,
        evaluate_masks,
        first_visible,
        pixel_scores,
        plot_iou_histogram,
        propagate_by_flow,
        structure_label,
        summarise,
        worst_frame_click,
    )

    label = structure_label(gt.names, conf.structure)
    gt_masks = gt_structure_masks(gt, registered, label)
    seed_pixels = conf.min_structure_pixels if conf.seed_pixels is None else conf.seed_pixels
    seed = first_visible(gt_masks, seed_pixels)
    if seed is None:
        notes.append(f"annotation: {conf.structure} covers ≥ {seed_pixels} px in no registered frame")
        return {}
    scored = {f: m for f, m in gt_masks.items() if f != seed}
    out: dict[str, float] = {"annotation_seed_frame": int(seed)}
    scores: dict[str, dict[int, float]] = {}

    def score(key: str, prefix: str, predicted: dict[int, np.ndarray]) -> None:
        scores[key] = evaluate_masks(predicted, scored, conf.min_structure_pixels)
        boundary = evaluate_masks(predicted, scored, conf.min_structure_pixels, boundary_f)
        out.update(summarise(scores[key], prefix, boundary))
        out.update(pixel_scores(predicted, scored, prefix, gt.fov_mask))  # precision, recall, out of view

    if annotate is not None:
        predicted = annotate(seed, gt_masks[seed])
        score("ours", "annotation", predicted)
        if correct is not None:
            click = worst_frame_click(predicted, gt_masks, scores["ours"])
            if click is None:
                notes.append(
                    f"annotation: no frame of ours is wrong (IoU < {WRONG_BELOW}) by an error "
                    f"{CLICK_MIN_DEPTH_PX:g} px thick; no correction click"
                )
            else:
                score("ours_click", "annotation_click", correct(seed, gt_masks[seed], [click]))
                out["annotation_click_frame"] = int(click[0])
                out["annotation_click_add"] = int(click[3])  # 1: an add click, 0: a remove click
    if "baseline" not in conf.skip:
        order = sorted(ingested)
        images = []
        for frame in order:
            if gt.frames_dir is not None and (gt.frames_dir / f"{frame:06d}.png").is_file():
                images.append(read_image(gt.frames_dir / f"{frame:06d}.png"))
            elif run_images is not None:
                images.append(run_images(frame))
            else:
                notes.append("baseline: no frames to propagate through")
                images = []
                break
        if images and seed in order:
            shape = gt_masks[seed].shape
            images = [im if im.shape[:2] == shape else _resize_image(im, shape) for im in images]
            fov = gt.fov_mask if gt.fov_mask is not None and gt.fov_mask.shape == shape else None
            masks = propagate_by_flow(images, order.index(seed), gt_masks[seed], fov, method=conf.flow)
            score("baseline", "baseline", {f: m for f, m in zip(order, masks)})
        elif images:
            notes.append(f"baseline: the seed frame {seed} was not ingested")
    if scores:
        plot_iou_histogram(
            eval_dir / "annotation_iou.png",
            {
                {"ours": "ours", "ours_click": "ours + 1 click"}.get(k, f"optical flow ({conf.flow})"): v.values()
                for k, v in scores.items()
            },
        )
        write_json(eval_dir / "annotation_iou.json", {k: {str(f): s for f, s in v.items()} for k, v in scores.items()})
    return out


def _resize_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


# --- the stage -----------------------------------------------------------------------------------


def main(conf: EvaluateConfig, paths: RunPaths) -> dict[str, Any]:
    """Evaluate ``paths`` against ``conf.gt_dir``; writes ``RUN/eval/`` and returns the flat metrics.

    Holds the run folder's lock; ``eval/alignment.json`` and ``eval/evaluation.json`` record the
    lineage (stage digests) of what was evaluated, so a scale from a rerun SLAM is not trusted.
    """
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder not found: {paths.root}")
    with run_lock(paths):
        return _evaluate(conf, paths)


def _trajectory_metrics(paths: RunPaths, gt: GroundTruth) -> dict[str, Any]:
    """ATE and RPE of the run's trajectory against the GT's (mm, degrees; evo after Sim(3))."""
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files

    result = evaluate_trajectory_files(paths.trajectory, gt.root / "trajectory.tum")
    return {
        "ate_mm": result["ate_rmse"],
        "rpe_mm": result["rpe_trans_rmse"],
        "rpe_deg": result["rpe_rot_rmse_deg"],
        "trajectory_frames": result["frames_matched"],
    }


def _annotation_metrics(
    conf: EvaluateConfig,
    paths: RunPaths,
    gt: GroundTruth,
    ar_run: Any,
    ar_why: str | None,
    registered: list[int],
    ingested: list[int],
    notes: list[str],
) -> dict[str, Any]:
    """The annotation part: the run's own labels (unless skipped, or without an AR session) beside
    the optical-flow baseline, against the GT label masks."""
    annotate = None
    if "annotation" in conf.skip:
        notes.append("annotation: skipped (--skip-annotation)")
    elif ar_run is None:
        notes.append(f"annotation: skipped, {ar_why}")
    else:
        annotate = ar_run.annotate_mask
    return evaluate_annotation(
        annotate,
        gt,
        registered,
        ingested,
        conf,
        paths.eval_dir,
        notes,
        run_images=lambda f: read_image(paths.frame_png(f)),
        correct=None if annotate is None else ar_run.annotate_mask,
    )


def _evaluate(conf: EvaluateConfig, paths: RunPaths) -> dict[str, Any]:
    from arthrosplat.evaluate.report import write_metrics
    from arthrosplat.ingest import read_frames_index

    conf.validate()
    started = time.time()
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder not found: {paths.root}")
    index = read_frames_index(paths)
    fps = float(index["fps"])
    ingested = [int(i) for i in index["indices"]]
    gt = load_ground_truth(conf.gt_dir, fps)
    gt_notes = check_ground_truth(gt, index, paths)
    wants_annotation = "annotation" not in conf.skip or "baseline" not in conf.skip
    if wants_annotation and gt.names:
        from arthrosplat.evaluate.annotation import structure_label

        structure_label(gt.names, conf.structure)  # an unknown name fails now, not after the other parts
    eval_dir = paths.eval_dir
    eval_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(conf.seed)
    notes: list[str] = list(gt_notes)
    metrics: dict[str, Any] = {}
    timings: dict[str, float] = {}

    run_traj = None
    if paths.trajectory.is_file():
        from arthrosplat.slam import load_trajectory

        run_traj = load_trajectory(paths)
    else:
        notes.append("the run has no trajectory.tum: no trajectory, measurement or annotation parts")
    registered = [int(i) for i in run_traj[0]] if run_traj is not None else []
    gt_frames = [f for f in registered if f in gt.poses]

    t0 = time.time()
    cloud = reconstruction_cloud(paths)
    seen = seen_gt_samples(gt, gt_frames, conf)
    alignment, align_info, made_from = _align(conf, paths, gt, cloud, run_traj, gt_frames, seen, rng, metrics, notes)
    timings["alignment"] = time.time() - t0

    def part(name: str, ready: bool, why: str) -> bool:
        if name in conf.skip:
            notes.append(f"{name}: skipped (--skip-{name})")
            return False
        if not ready:
            notes.append(f"{name}: skipped, {why}")
        return ready

    if part("geometry", cloud is not None, "the run has no points.ply or splat.ply"):
        assert cloud is not None, "part() is ready only with a cloud"
        t0 = time.time()
        subset = cloud[rng.choice(len(cloud), min(conf.max_points, len(cloud)), replace=False)]
        metrics.update(evaluate_geometry(alignment.apply(subset), gt, seen, conf, eval_dir, notes))
        timings["geometry"] = time.time() - t0

    ar_run, ar_why = _ar_session(paths)
    split = training_split(paths)
    if part(
        "images",
        ar_run is not None and split is not None and run_traj is not None,
        ar_why or "the run has no splat/train.json (train / held-out split)",
    ):
        assert split is not None, "part() is ready only with a split"
        t0 = time.time()
        metrics.update(evaluate_images(ar_run, split, conf, eval_dir))
        timings["images"] = time.time() - t0

    if part("trajectory", run_traj is not None and gt.poses != {}, "no trajectory pair (run and GT)"):
        metrics.update(_trajectory_metrics(paths, gt))

    if part(
        "measurement",
        ar_run is not None and gt.camera is not None and bool(gt_frames),
        ar_why or "no GT camera.json or no registered frame with a GT pose",
    ):
        t0 = time.time()
        metrics.update(evaluate_measurement(ar_run.measure_points, gt, np.array(gt_frames), alignment, conf, eval_dir))
        timings["measurement"] = time.time() - t0

    if wants_annotation and gt.names and bool(registered) and (gt.root / "labels").is_dir():
        t0 = time.time()
        metrics.update(_annotation_metrics(conf, paths, gt, ar_run, ar_why, registered, ingested, notes))
        timings["annotation"] = time.time() - t0
    elif wants_annotation:
        notes.append("annotation: skipped, no GT labels/ + labels.json or no registered frame")

    metrics.update({f"seconds_{k}": round(v, 3) for k, v in timings.items()})
    write_metrics(eval_dir / "metrics.json", metrics)
    _write_report(eval_dir, metrics, notes, f"Evaluation of {paths.root.name} against {gt.root}")
    write_json(
        eval_dir / "evaluation.json",
        {"config": asdict(conf), "notes": notes, "alignment": align_info, "lineage": made_from},
    )
    write_stage_record(paths, STAGE, asdict(conf), started, notes=notes)
    for note in notes:
        if not note.startswith("WARNING"):  # the warnings were logged as such when they arose
            log.info("evaluate: %s", note)
    return metrics


def _align(
    conf: EvaluateConfig,
    paths: RunPaths,
    gt: GroundTruth,
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt_frames: list[int],
    seen: np.ndarray | None,
    rng: np.random.Generator,
    metrics: dict[str, Any],
    notes: list[str],
) -> tuple[Similarity, dict[str, Any], dict[str, str]]:
    """Align the run to the GT (:func:`align_run`), check it and write ``eval/alignment.json``.

    Adds the alignment's figures to ``metrics`` and its warnings to ``notes``; returns the Sim(3)
    run → GT, its description and the lineage (stage digests) it was made from.
    """
    alignment, align_info = align_run(cloud, run_traj, gt, conf, rng, seen)
    checks = check_alignment(alignment, align_info, cloud, run_traj, gt, gt_frames, paths, conf.seed)
    made_from = finished_lineage(paths)
    write_json(
        paths.eval_dir / "alignment.json",
        {
            **alignment.to_dict(),
            **align_info,
            "checks": checks,
            "maps": "run world frame -> GT world frame (mm)",
            "lineage": made_from,
            "accepted_flagged": bool(checks["flags"]) and conf.accept_flagged_alignment,
        },
    )
    metrics["scale"] = alignment.scale
    metrics.update(
        {
            k: align_info[k]
            for k in (
                "scale_trajectory",
                "icp_iterations",
                "icp_inlier_rmse_mm",
                "icp_camera_shift_mm",
                "alignment_frames",
            )
            if k in align_info
        }
    )
    metrics.update({k: checks[k] for k in ("scale_expected_depth", "alignment_camera_residual_mm") if k in checks})
    metrics["alignment_flags"] = len(checks["flags"])
    for flag in checks["flags"]:
        log.warning("evaluate: %s", flag)
        notes.append(f"WARNING alignment: {flag}")
    return alignment, align_info, made_from


def _write_report(eval_dir: Path, metrics: dict[str, Any], notes: list[str], title: str) -> None:
    """``eval/report.md`` and ``eval/report.html`` with the figures the parts wrote into ``eval_dir``."""
    from arthrosplat.evaluate.report import write_reports

    images = [
        (caption, name)
        for caption, name in (
            ("distance to the GT surface", "error_histogram.png"),
            ("measurement: distributions, violin and box plot of errors", "measurement.png"),
            ("annotation IoU per frame", "annotation_iou.png"),
        )
        if (eval_dir / name).is_file()
    ]
    images += [
        (f"held-out frame {p.stem}: GT | render | error ×4", f"renders/{p.name}")
        for p in sorted((eval_dir / "renders").glob("*.png"))
    ]
    write_reports(eval_dir, metrics, notes, images, title)


def _ar_session(paths: RunPaths) -> tuple[Any, str]:
    """An ``ArRun`` on the run when the AR tools and a trained model are there, else ``(None, why)``."""
    if not paths.splat_ply.is_file():
        return None, "the run has no splat.ply"
    try:
        from arthrosplat.ar.session import ArRun
    except ImportError as exc:
        return None, f"the AR tools are not available ({exc})"
    return ArRun(paths), ""
