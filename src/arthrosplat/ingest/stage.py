"""The ingest stage: ``main(conf, paths)`` and the readers later stages use.

``main`` decodes the selected frames once, streaming: each is resized and undistorted to the
working camera and written as ``RUN/frames/%06d.png`` (named by input frame index) while a sample
of native frames is kept for the field-stop detection. The frame folder is built beside the run
and swapped in whole, so a rerun never leaves frames of an older selection behind.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.camera import AUTO_CAMERA, Camera
from arthrosplat.checksums import input_identity
from arthrosplat.errors import ArthrosplatError
from arthrosplat.ingest.config import IngestConfig
from arthrosplat.io import atomic_dir, read_image, read_json, remove_written, write_image, write_json
from arthrosplat.run import RunPaths, prepare_out, run_stage

if TYPE_CHECKING:
    from arthrosplat.ingest.rectify import Rectifier
    from arthrosplat.ingest.source import FrameSource

log = logging.getLogger(__name__)

STAGE = "ingest"
# Native frames kept for the field-stop detection, spread evenly over the selection.
MASK_SAMPLE_FRAMES = 48
# Bytes per working pixel of one frame that the later stages hold at once for every frame: slam
# and splat load all frames as uint8 RGB (3), training also keeps them as float32 RGB (12).
PIPELINE_BYTES_PER_PIXEL = 15
# Bytes per working pixel while one frame is rectified: two float32 maps, the RGB result and its PNG.
RECTIFY_BYTES_PER_PIXEL = 14


def main(conf: IngestConfig, paths: RunPaths, *, force: bool = False, force_out: bool = False) -> dict[str, Any]:
    """Run ingest into the run folder ``paths``; return a summary (also stored in the stage record).

    Writes ``frames/%06d.png`` (RGB uint8, working resolution, undistorted), ``frames.json``,
    ``camera.json`` (working-resolution camera), ``mask.png`` (255 inside the field of view) and
    the stage record. Skips all work when a finished ingest with the same configuration (and the
    same input files) exists, unless ``force``. ``force_out`` lets ``paths`` be a non-empty folder
    that is not a run folder, or one holding the input (see :func:`arthrosplat.run.prepare_out`).

    Raises:
        ArthrosplatError: missing/unreadable input or camera file, camera size not matching the
            input, a malformed, empty or out-of-bounds frame range, images of differing sizes,
            an override mask of the wrong size, zero decodable frames, an unsafe ``--out``.
    """
    from arthrosplat.ingest.rectify import Rectifier
    from arthrosplat.ingest.source import FrameRange, open_source

    conf.validate()
    selection = FrameRange.parse(conf.frames)
    source = open_source(conf.input)
    native = _native_camera(conf, source)
    if (native.width, native.height) != (source.width, source.height):
        raise ArthrosplatError(
            f"camera file {conf.camera} is for {native.width}x{native.height} but the input {conf.input} is "
            f"{source.width}x{source.height}; camera.json must describe the input's native resolution"
        )
    indices = selection.resolve(source.count)
    _check_working_memory(native, conf.long_side, len(indices))
    override = _load_override_mask(conf.mask, native) if conf.mask else None
    if conf.masks:
        from arthrosplat.ingest.user_masks import match_user_masks

        match_user_masks(conf.masks, source, indices)  # every input is checked before a record is removed
    rectifier = Rectifier.build(native, conf.long_side, conf.undistort)
    record_config = _record_config(conf, native, source)
    prepare_out(paths, [*conf.input_paths(), *source.files], force_out=force_out)
    return run_stage(
        STAGE,
        conf,
        paths,
        force=force,
        record_config=record_config,
        execute=lambda _: _ingest(conf, paths, source, indices, native, rectifier, override),
    )


def _ingest(
    conf: IngestConfig,
    paths: RunPaths,
    source: FrameSource,
    indices: np.ndarray,
    native: Camera,
    rectifier: Rectifier,
    override: np.ndarray | None,
) -> tuple[dict[str, Any], list[Path]]:
    """Write the ingest artefacts; returns the summary and the paths written."""
    from arthrosplat.ingest.source import DEFAULT_FOLDER_FPS

    if not conf.undistort and native.has_distortion:
        log.warning("--no-undistort: %s keeps its distortion coefficients; later stages assume a pinhole", paths.camera)
    log.info(
        "ingest: %d of %d input frames, %dx%d -> %dx%d%s",
        len(indices),
        source.count,
        native.width,
        native.height,
        rectifier.working.width,
        rectifier.working.height,
        ", undistorted" if rectifier.map_x is not None else "",
    )
    written, samples = _write_frames(source, indices, rectifier, paths, keep_samples=override is None)
    mask_info: dict[str, Any]
    if override is not None:
        native_mask, mask_info = override, {"source": "override", "path": str(Path(conf.mask or "").resolve())}
    else:
        native_mask, mask_info = _detect_native_mask(samples, native)
    working_mask = rectifier.apply_mask(native_mask)
    mask_info["fraction_inside"] = round(float(working_mask.mean()), 6)
    robust = _robust_entries(conf, source, written, rectifier, paths, working_mask)
    auto = conf.camera == AUTO_CAMERA and conf.camera_estimate is None  # the estimate is a given camera here
    if auto:  # the provisional camera's principal point and focal come from the field stop just found
        native = provisional_camera(native.width, native.height, _field_stop_circle(native_mask, mask_info))
    working_camera = native.resized(rectifier.working.width, rectifier.working.height) if auto else rectifier.working

    estimated = conf.camera_estimate is not None
    fps = conf.fps or source.fps or DEFAULT_FOLDER_FPS
    source_doc = source.describe()
    if source.kind == "images":
        source_doc["files"] = [source.files[i].name for i in written]  # the image behind each index
    write_json(
        paths.frames_index,
        {
            "indices": written.tolist(),
            "timestamps": (written / fps).tolist(),
            "fps": fps,
            "count": int(len(written)),
            "selection": conf.frames or ":",
            "source": source_doc,
            "native_camera": native.to_dict(),
            "working": {
                "width": rectifier.working.width,
                "height": rectifier.working.height,
                "scale_x": rectifier.working.width / native.width,
                "scale_y": rectifier.working.height / native.height,
                "undistorted": rectifier.map_x is not None,
            },
            "mask": mask_info,
            **({"intrinsics": {"source": AUTO_CAMERA, "provisional": working_camera.to_dict()}} if auto else {}),
            **(
                {"intrinsics": {"source": AUTO_CAMERA, "estimate": dict(conf.camera_estimate or {})}}
                if estimated
                else {}
            ),
            **robust,
            "units": {
                "timestamps": "seconds, input frame index / fps",
                "intrinsics": "pixels, pixel centres at +0.5",
                "indices": "input frame index (decode order of the video, or position in the name-sorted folder)",
            },
        },
    )
    if auto:
        remove_written(paths.camera)  # the slam stage writes the self-calibrated one
    else:
        rectifier.working.save(paths.camera)
    write_image(paths.mask, working_mask.astype(np.uint8) * 255)

    summary = {
        "frames": int(len(written)),
        "first": int(written[0]),
        "last": int(written[-1]),
        "width": rectifier.working.width,
        "height": rectifier.working.height,
        "fps": fps,
        "undistorted": rectifier.map_x is not None,
        "camera": AUTO_CAMERA if auto else ("estimated" if estimated else "given"),
        "mask": mask_info["source"],
        "mask_fraction": mask_info["fraction_inside"],
        "run": str(paths.root),
    }
    outputs = [paths.frames_dir, paths.frames_index, *([] if auto else [paths.camera]), paths.mask]
    if conf.masks:
        from arthrosplat.ingest.user_masks import masks_dir

        outputs.append(masks_dir(paths))
    return summary, outputs


def _robust_entries(
    conf: IngestConfig,
    source: FrameSource,
    written: np.ndarray,
    rectifier: Rectifier,
    paths: RunPaths,
    working_mask: np.ndarray,
) -> dict[str, Any]:
    """``frames.json`` entries for the robust stages: per-frame quality and bad frames
    (``ingest/quality.py``), and the user's masks stored in ``RUN/masks/`` (``ingest/user_masks.py``)."""
    from arthrosplat.ingest.quality import assess_frames
    from arthrosplat.ingest.user_masks import ingest_user_masks, masks_dir

    entries = assess_frames(paths.frames_dir, written, working_mask)
    if entries["bad_frames"]:
        log.info(
            "ingest: %d blurred or turbulent frame(s), never keyframes: %s",
            len(entries["bad_frames"]),
            entries["bad_frames"][:10],
        )
    remove_written(masks_dir(paths))
    if conf.masks:
        entries["user_masks"] = ingest_user_masks(conf.masks, source, written, rectifier, paths)
    return entries


def _write_frames(
    source: FrameSource,
    indices: np.ndarray,
    rectifier: Rectifier,
    paths: RunPaths,
    keep_samples: bool,
) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """Decode, rectify and write the selected frames; the frame folder is swapped in whole.

    Returns the written input indices ``[N]`` int64 and, when ``keep_samples``, ``(input index,
    brightness)`` (``[H, W]`` uint8, native) of up to ``MASK_SAMPLE_FRAMES`` frames spread over the selection.
    """
    from arthrosplat.ingest.mask import channel_max
    from arthrosplat.progress import progress_bar

    spread = np.linspace(0, len(indices) - 1, min(MASK_SAMPLE_FRAMES, len(indices))).round().astype(int)
    sample_indices = {int(indices[p]) for p in spread} if keep_samples else set()
    samples: list[tuple[int, np.ndarray]] = []
    written: list[int] = []
    with atomic_dir(paths.frames_dir) as frames_tmp:
        for index, image in progress_bar(source.read(indices), total=len(indices), desc="ingest", unit="frame"):
            if index in sample_indices:
                samples.append((index, channel_max(image)))  # all the detector needs, a third of the memory
            write_image(frames_tmp / f"{index:06d}.png", rectifier.apply(image))
            written.append(index)
    return np.asarray(written, dtype=np.int64), samples


def _detect_native_mask(samples: list[tuple[int, np.ndarray]], native: Camera) -> tuple[np.ndarray, dict[str, Any]]:
    """Field-of-view mask ``[H, W]`` bool at native resolution from ``(input index, brightness)``
    samples in time order, and its description (with the per-stretch check of ``field_of_view_changes``)."""
    from arthrosplat.ingest.mask import detect_field_of_view, field_of_view_changes

    indices = np.array([index for index, _ in samples], dtype=np.int64)
    brightness = np.stack([image for _, image in samples])
    fov = detect_field_of_view(brightness)
    info: dict[str, Any] = {
        "source": "detected" if fov.kind != "none" else "none",
        **fov.to_dict(),
        "frames_used": len(samples),
    }
    if fov.kind == "none":
        log.warning("no field stop found: the mask covers the whole image (give --mask to override)")
    segments = field_of_view_changes(brightness, indices, fov)
    moved = [segment for segment in segments if segment["moved"]]
    info["segments"] = segments
    info["moved"] = bool(moved)
    if moved:
        log.warning(
            "the field of view differs in frames %s from the whole sequence's (scope turned or zoomed?); "
            "the mask fits the whole sequence: check it or give --mask",
            ", ".join(f"{m['first']}-{m['last']} (IoU {m['iou']:.3f})" for m in moved),
        )
    return fov.mask(), info


def read_frames_index(paths: RunPaths) -> dict[str, Any]:
    """``RUN/frames.json`` as a dict (keys ``indices``, ``timestamps``, ``fps``, ``native_camera``…)."""
    if not paths.frames_index.is_file():
        raise ArthrosplatError(f"{paths.root} has no frames.json; run `arthrosplat ingest` first")
    return read_json(paths.frames_index, "frames index")


def load_frames(paths: RunPaths, indices: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Load the ingested frames.

    Args:
        paths: the run folder.
        indices: input frame indices to load (each must have been ingested); ``None`` loads all.

    Returns:
        ``indices [N]`` int64 (input frame indices: ascending for all, else in the order asked) and
        ``images [N, H, W, 3]`` uint8 RGB at the working resolution, undistorted.
    """
    available = np.asarray(read_frames_index(paths)["indices"], dtype=np.int64)
    if indices is None:
        wanted = available
    else:
        wanted = np.asarray(indices, dtype=np.int64).reshape(-1)
        missing = np.setdiff1d(wanted, available)
        if missing.size:
            raise ArthrosplatError(f"frame(s) {missing[:5].tolist()} were not ingested into {paths.root}")
    if wanted.size == 0:
        return wanted, np.zeros((0, 0, 0, 3), dtype=np.uint8)
    first = read_image(paths.frame_png(int(wanted[0])))
    images = np.empty((len(wanted), *first.shape), dtype=np.uint8)
    images[0] = first
    for row, index in enumerate(wanted[1:], start=1):
        image = read_image(paths.frame_png(int(index)))
        if image.shape != first.shape:
            raise ArthrosplatError(f"{paths.frame_png(int(index))} differs in size; rerun ingest with --force")
        images[row] = image
    return wanted, images


def load_mask(paths: RunPaths) -> np.ndarray:
    """The field-of-view mask at working resolution: ``[H, W]`` bool, True inside the field stop."""
    if not paths.mask.is_file():
        raise ArthrosplatError(f"{paths.root} has no mask.png; run `arthrosplat ingest` first")
    return read_image(paths.mask, grayscale=True) > 127


def _check_working_memory(native: Camera, long_side: int, frames: int) -> None:
    """Refuse a working size whose frames cannot fit in memory, before the rectifier allocates."""
    from arthrosplat.ingest.rectify import working_size
    from arthrosplat.resources import check_memory

    width, height = working_size(native.width, native.height, long_side)
    what = f"{frames} frames at {width}x{height} (--long-side {long_side} on a {native.width}x{native.height} input)"
    fix = "lower --long-side or select fewer --frames"
    check_memory(width * height * RECTIFY_BYTES_PER_PIXEL, f"rectifying one frame at {width}x{height}", fix)
    check_memory(frames * width * height * PIPELINE_BYTES_PER_PIXEL, what, fix)


def _load_override_mask(path: str, native: Camera) -> np.ndarray:
    mask = read_image(Path(path), grayscale=True)
    if mask.shape != (native.height, native.width):
        raise ArthrosplatError(
            f"mask {path} is {mask.shape[1]}x{mask.shape[0]} but the input is {native.width}x{native.height}; "
            f"an override mask must have the input's native size"
        )
    inside = mask > 127
    if not inside.any():
        raise ArthrosplatError(f"mask {path} is black everywhere (255 marks the field of view)")
    return inside


# Field of view of the provisional camera of ``--camera auto`` across the field stop's diameter:
# the middle of the 50–150° that the slam stage's focal sweep spans (slam/autocalib.py).
PROVISIONAL_FOV_DEG = 90.0


def provisional_camera(width: int, height: int, field_stop: tuple[float, float, float] | None = None) -> Camera:
    """The pinhole camera ``--camera auto`` ingests with, at ``width × height`` (px).

    ``field_stop``: ``(cx, cy, radius)`` in pixels (centres at +0.5); the principal point is its
    centre and the focal length gives it ``PROVISIONAL_FOV_DEG`` across its diameter. ``None``
    (not known yet, or no field stop): the image centre and its inscribed circle.
    """
    cx, cy, radius = field_stop if field_stop is not None else (width / 2, height / 2, min(width, height) / 2)
    focal = radius / np.tan(np.radians(PROVISIONAL_FOV_DEG) / 2)
    return Camera(int(width), int(height), float(focal), float(focal), float(cx), float(cy))


def _native_camera(conf: IngestConfig, source: FrameSource) -> Camera:
    """The input's camera at its native size: the provisional pinhole of ``--camera auto``, the
    carried estimate of ``--auto-k1``'s second pass, or the calibration file."""
    if conf.camera != AUTO_CAMERA:
        return Camera.load(conf.camera)
    if conf.camera_estimate is None:
        return provisional_camera(source.width, source.height)
    return Camera.from_dict(conf.camera_estimate.get("native_camera"), source="the self-calibration's native_camera")


def _field_stop_circle(native_mask: np.ndarray, mask_info: dict[str, Any]) -> tuple[float, float, float] | None:
    """``(cx, cy, radius)`` (native px) of the field stop: the detected circle, else the centroid
    and equal-area radius of the mask (an ellipse, a polygon, an override); ``None`` without one."""
    circle = mask_info.get("circle_native_px")
    if circle is not None:
        return float(circle["cx"]), float(circle["cy"]), float(circle["radius"])
    if native_mask.all():
        return None
    rows, cols = np.nonzero(native_mask)
    return float(cols.mean() + 0.5), float(rows.mean() + 0.5), float(np.sqrt(len(rows) / np.pi))


def _record_config(conf: IngestConfig, native: Camera, source: FrameSource) -> dict[str, Any]:
    """The configuration a finished ingest is recognised by: options, camera, and input identity."""
    config = asdict(conf)
    if conf.camera_estimate is None:  # only --auto-k1's second pass has one: older records stay valid
        del config["camera_estimate"]
    config["input"] = str(Path(conf.input).resolve())
    config["input_identity"] = {**input_identity(source.files or [source.path]), "frames": source.count}
    if conf.camera != AUTO_CAMERA:
        config["camera"] = str(Path(conf.camera).resolve())
        config["native_camera"] = native.to_dict()
        config["camera_identity"] = input_identity([Camera.calibration_file(conf.camera)])
    if conf.masks:
        config["masks"] = str(Path(conf.masks).resolve())
        config["masks_identity"] = input_identity(sorted(Path(conf.masks).glob("*.png")))
    if conf.mask:
        config["mask"] = str(Path(conf.mask).resolve())
        config["mask_identity"] = input_identity([Path(conf.mask)])
    return config


def would_keep(conf: IngestConfig, paths: RunPaths) -> bool:
    """Whether :func:`main` with ``conf`` would keep the finished ingest in ``paths`` (same options,
    camera and input files, record intact) instead of redoing it; opens the input's header only."""
    from arthrosplat.ingest.source import open_source
    from arthrosplat.run import stage_problem

    conf.validate()
    source = open_source(conf.input)
    return stage_problem(paths, STAGE, _record_config(conf, _native_camera(conf, source), source)) is None
