"""The ingest stage's settings, each with the command-line flag that sets it (torch- and NumPy-free).

:class:`IngestConfig` validates itself when it is built (:class:`~arthrosplat.options.ConfigError`);
``ingest/cli.py`` adds its flags to every command that starts from a video (``ingest``, ``slam``,
``reconstruct``, ``batch``) with :func:`~arthrosplat.options.add_config_arguments`.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arthrosplat.options import ConfigError, flag

# OpenCV's remap takes maps of at most SHRT_MAX pixels a side; no scope comes near half of it.
MAX_LONG_SIDE = 16384


def _fps(text: str) -> float:
    """``--fps``: finite and positive, or a one-line usage error."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.source import check_fps

    try:
        return check_fps(text, what="value")
    except ArthrosplatError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass(frozen=True)
class IngestConfig:
    """What ``arthrosplat ingest`` does. Construction validates (:meth:`validate`).

    Attributes:
        input: video file (mp4/mov/avi/mkv…) or folder of png/jpg images sorted by name.
        camera: ``camera.json`` with the intrinsics at the input's native resolution, or ``"auto"``:
            the slam stage self-calibrates the focal length (``slam/autocalib.py``); ingest then
            writes no ``camera.json``, only the provisional camera in ``frames.json``'s
            ``intrinsics`` (principal point at the field-stop centre,
            :func:`arthrosplat.ingest.stage.provisional_camera`).
        frames: ``"START:STOP[:STEP]"`` over input frame indices, Python slice semantics
            (STOP exclusive, either end may be empty, negative counts from the end); ``None``: all.
        long_side: working resolution's long side in pixels (0 keeps the native size).
        undistort: remove the lens distortion of ``camera.json`` (same K, no distortion).
        mask: override field-of-view mask, a PNG at the native resolution (grey > 127 = inside);
            ``None`` detects the field stop.
        fps: frame rate for timestamps; ``None`` takes the video's, or 25 for an image folder.
        masks: folder of per-frame masks (PNGs named like the frames, 0 = ignore), see
            ``ingest/user_masks.py``; ``None``: none.
        camera_estimate: with ``camera`` ``"auto"``, the slam stage's self-calibration (its
            ``intrinsics`` record, ``native_camera`` included: the input's camera, ``k1`` as its
            distortion) to ingest with: the second pass of ``--auto-k1`` (``slam/autok1.py``).
            The frames are undistorted with it, ``camera.json`` is written and ``frames.json``'s
            ``intrinsics`` carries it as ``estimate``. Data, not a path: the estimate lives in the
            run folder, which an input may not (``run.prepare_out``).

    ``IngestConfig(input="", camera="")`` is a valid configuration: the defaults of the rest.
    """

    input: str = field(
        metadata=flag(
            "input",
            "video file (mp4, mov, avi, mkv) or folder of png/jpg images sorted by name",
            metavar="INPUT",
        )
    )
    camera: str = field(
        metadata=flag(
            "--camera",
            "the intrinsics at the input's native resolution: camera.json, an OpenCV calibration "
            "(.yaml/.yml/.xml: camera_matrix, distortion_coefficients, image_width, image_height) or COLMAP "
            "cameras.txt/cameras.bin (docs/formats.md); default: camera.json beside the video, or inside or "
            "beside the image folder; `auto`: no calibration, the slam stage estimates the focal length from the "
            "video (principal point at the field-stop centre; refused when the motion cannot determine it, "
            "docs/slam.md)",
            metavar="CAMERA_FILE",
        )
    )
    frames: str | None = field(
        default=None,
        metadata=flag(
            "--frames",
            "input frames to use, Python slice semantics over input frame indices, STOP exclusive, "
            "either end may be empty, negatives count from the end (e.g. 100:300, 0:400:2, 50:, "
            "--frames=-100:); default: all",
            metavar="START:STOP[:STEP]",
        ),
    )
    long_side: int = field(
        default=384,
        metadata=flag(
            "--long-side",
            "long side of the working resolution in pixels, intrinsics scaled to match; 0 keeps the "
            "native size (default: %(default)s)",
            metavar="PX",
            unit="px",
        ),
    )
    undistort: bool = field(
        default=True,
        metadata=flag(
            "--no-undistort",
            "keep the lens distortion of the camera file instead of removing it (for frames that are "
            "already undistorted)",
            dest="undistort",
        ),
    )
    mask: str | None = field(
        default=None,
        metadata=flag(
            "--mask",
            "field-of-view mask at the native resolution (white = inside) instead of detecting the "
            "arthroscope's field stop",
            metavar="PNG",
        ),
    )
    fps: float | None = field(
        default=None,
        metadata=flag(
            "--fps",
            "frame rate for timestamps (index / fps); default: the video's own, 25 for an image folder",
            metavar="HZ",
            type=_fps,
            unit="Hz",
        ),
    )
    masks: str | None = field(
        default=None,
        metadata=flag(
            "--masks",
            "per-frame masks of what no stage may learn from (instruments, overlays): PNGs at the native "
            "resolution named like the frames (%%06d.png by input index, or the image's name), black = ignore",
            metavar="DIR",
        ),
    )
    camera_estimate: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        self._check()

    def validate(self) -> None:
        """Raise :class:`~arthrosplat.options.ConfigError` for options that cannot work (the files are
        checked on opening); construction already did."""
        self._check()

    def _check(self) -> None:
        from arthrosplat.camera import AUTO_CAMERA
        from arthrosplat.errors import ArthrosplatError

        if self.fps is not None:
            from arthrosplat.ingest.source import check_fps

            try:
                check_fps(self.fps)
            except ArthrosplatError as exc:  # naming --fps and the fix
                raise ConfigError(str(exc)) from None
        if self.camera_estimate is not None and self.camera != AUTO_CAMERA:
            raise ConfigError("ingest: a camera estimate is only taken with camera auto")
        if not isinstance(self.long_side, int) or not 0 <= self.long_side <= MAX_LONG_SIDE:
            raise ConfigError(
                f"--long-side must be positive (or 0 for the native size) and at most {MAX_LONG_SIDE} pixels, "
                f"got {self.long_side}"
            )

    def input_paths(self) -> list[Path]:
        """The input, camera file and override mask this ingest reads (``camera`` ``auto`` names none):
        what a run folder's ``--out`` must neither hold nor lie inside (``run.prepare_out``)."""
        from arthrosplat.camera import AUTO_CAMERA

        named = (self.input, None if self.camera == AUTO_CAMERA else self.camera, self.mask)
        return [Path(item) for item in named if item]
