"""The ground truth of an evaluation: what a GT folder holds, and the checks that it is the run's.

:func:`load_ground_truth` reads a GT folder as the phantom writes it (``docs/formats.md``) into a
:class:`GroundTruth`; :func:`check_ground_truth` refuses one that describes another sequence than
the run's input (image size, frame times, frame count, the pictures themselves).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_image
from arthrosplat.run import RunPaths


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
