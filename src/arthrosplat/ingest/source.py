"""The user's input sequence: a video file or a folder of images, and the selection of its frames.

Frames are identified by their **input frame index**: the decode order of the video, or the
position of the image in the folder sorted by name (numbers inside names compared as numbers,
so ``f2.png`` comes before ``f10.png``; zero-padded names sort the same either way).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.video import VIDEO_SUFFIXES

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FOLDER_FPS = 25.0

_RANGE_PATTERN = re.compile(r"^\s*(-?\d+)?\s*:\s*(-?\d+)?\s*(?::\s*(-?\d+)?\s*)?$")


@dataclass(frozen=True)
class FrameRange:
    """A ``START:STOP[:STEP]`` selection with Python slice semantics (STOP exclusive).

    ``None`` ends mean "from the first" / "to the last"; negative values count from the end.
    Unlike a Python slice, an explicit end beyond the sequence is an error, not silently clipped.
    """

    start: int | None = None
    stop: int | None = None
    step: int | None = None
    text: str = ":"

    @classmethod
    def parse(cls, text: str | None) -> FrameRange:
        """Parse ``"100:300"``, ``"::2"``, ``"50:"``…; ``None`` or ``""`` selects every frame."""
        if text is None or not text.strip():
            return cls()
        match = _RANGE_PATTERN.match(text)
        if match is None:
            raise ArthrosplatError(
                f"frame range {text!r} is malformed; expected START:STOP[:STEP] with integers, "
                f"e.g. 100:300 or 0:200:2 (either end may be empty)"
            )
        start, stop, step = (None if g is None else int(g) for g in match.groups())
        if step is not None and step <= 0:
            raise ArthrosplatError(f"frame range {text!r}: STEP must be a positive integer, got {step}")
        return cls(start, stop, step, text.strip())

    def resolve(self, count: int) -> np.ndarray:
        """Selected input indices ``[N]`` int64 for a sequence of ``count`` frames.

        Raises ``ArthrosplatError`` when an explicit end lies outside ``[-count, count]``
        (STOP may equal ``count``) or the selection is empty.
        """
        for name, value in (("START", self.start), ("STOP", self.stop)):
            if value is None:
                continue
            limit_ok = -count <= value < count if name == "START" else -count <= value <= count
            if not limit_ok:
                raise ArthrosplatError(
                    f"frame range {self.text!r} is out of bounds: {name}={value} but the input has "
                    f"{count} frame(s) (valid indices 0..{count - 1})"
                )
        indices = np.arange(count, dtype=np.int64)[slice(self.start, self.stop, self.step)]
        if indices.size == 0:
            raise ArthrosplatError(f"frame range {self.text!r} selects no frames of the {count} in the input")
        return indices


@dataclass
class FrameSource:
    """An opened input sequence (nothing decoded yet).

    ``width``/``height`` are the native frame size in pixels; ``count`` the number of frames
    (for a video, the container's figure, or counted from its packets when it stores none).
    """

    path: Path
    kind: str  # "video" or "images"
    width: int
    height: int
    count: int
    fps: float | None
    files: list[Path] = field(default_factory=list)

    def describe(self) -> dict:
        """JSON description for ``frames.json`` (absolute path, kind, native size, count)."""
        return {
            "kind": self.kind,
            "path": str(self.path.resolve()),
            "width": self.width,
            "height": self.height,
            "frame_count": self.count,
            **({"fps": self.fps} if self.fps else {}),
        }

    def read(self, indices: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(input index, RGB uint8 [H, W, 3])`` for the sorted ``indices``, in order.

        A video is decoded from its start and decoding stops after the last selected frame;
        only selected frames are converted to RGB.
        """
        if self.kind == "video":
            yield from self._read_video(indices)
        else:
            yield from self._read_images(indices)

    def _read_video(self, indices: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        import av

        wanted = set(int(i) for i in indices)
        last = int(indices[-1])
        delivered = 0
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for index, frame in enumerate(container.decode(stream)):
                    if index in wanted:
                        # The frame's own range: full-range (JPEG) recordings would lose contrast
                        # if converted as the limited range swscale assumes otherwise.
                        image = frame.to_ndarray(format="rgb24", src_color_range=frame.color_range)
                        self._check_size(image, f"frame {index} of {self.path}")
                        delivered += 1
                        yield index, image
                    if index >= last:
                        break
        except av.error.FFmpegError as exc:
            if delivered == 0:
                raise ArthrosplatError(f"no frames could be decoded from video {self.path} ({exc})") from None
            raise ArthrosplatError(
                f"cannot decode video {self.path} after {delivered} of the {len(wanted)} selected frames: {exc}"
            ) from None
        if delivered == 0:
            raise ArthrosplatError(f"no frames could be decoded from video {self.path}")
        if delivered < len(wanted):
            raise ArthrosplatError(
                f"video {self.path} ended after {delivered} of the {len(wanted)} selected frames "
                f"(its container claims {self.count} frames); choose a range that ends earlier with --frames"
            )

    def _read_images(self, indices: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        from arthrosplat.io import read_image

        for index in indices:
            path = self.files[int(index)]
            image = read_image(path)
            self._check_size(image, f"image {path}")
            yield int(index), image

    def _check_size(self, image: np.ndarray, what: str) -> None:
        height, width = image.shape[:2]
        if (width, height) != (self.width, self.height):
            differing = "images of differing sizes: " if self.kind == "images" else ""
            raise ArthrosplatError(
                f"{differing}{what} is {width}x{height} but the sequence starts at {self.width}x{self.height}"
            )


def check_fps(value: float | str, what: str = "--fps") -> float:
    """A frame rate in Hz: finite and positive (timestamps are ``index / fps``; JSON has no ``Infinity``).

    Raises:
        ArthrosplatError: naming ``what`` and the fix.
    """
    try:
        fps = float(value)
    except (TypeError, ValueError):
        raise ArthrosplatError(f"{what} {value!r} is not a number; give the frame rate in Hz, e.g. 25") from None
    if not (math.isfinite(fps) and fps > 0):
        raise ArthrosplatError(f"{what} {value!r} must be a finite, positive frame rate in Hz, e.g. 25 or 29.97")
    return fps


def natural_key(name: str) -> list:
    """Sort key comparing digit runs as numbers (``f2`` < ``f10``), the rest case-insensitively."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def open_source(path: str | Path) -> FrameSource:
    """Open a video file or an image folder, reading only what gives its size and length.

    Raises ``ArthrosplatError`` for a missing path, an unsupported file, an unreadable video,
    a folder without png/jpg images, or a video with no frames.
    """
    path = Path(path)
    if path.is_dir():
        return _open_folder(path)
    if not path.exists():
        raise ArthrosplatError(f"input not found: {path} (give a video file or a folder of images)")
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ArthrosplatError(f"input {path} is neither a folder nor a video ({', '.join(VIDEO_SUFFIXES)})")
    return _open_video(path)


def _open_folder(path: Path) -> FrameSource:
    from arthrosplat.io import read_image

    files = sorted(
        (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: natural_key(p.name),
    )
    if not files:
        raise ArthrosplatError(f"image folder {path} contains no images ({', '.join(IMAGE_SUFFIXES)})")
    first = read_image(files[0])
    height, width = first.shape[:2]
    return FrameSource(path, "images", width, height, len(files), None, files)


def _open_video(path: Path) -> FrameSource:
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ArthrosplatError(f"video {path} has no video stream")
            stream = container.streams.video[0]
            width, height = stream.codec_context.width, stream.codec_context.height
            rate = stream.average_rate or stream.guessed_rate
            fps = float(rate) if rate else None
            if fps is not None and not (math.isfinite(fps) and fps > 0):
                log.warning("%s claims %s fps: ignored (give --fps)", path, fps)
                fps = None
            count = int(stream.frames or 0)
            if count <= 0:
                # Some containers (MKV, raw AVI) store no frame count: count packets, no decoding.
                count = sum(1 for packet in container.demux(stream) if packet.size > 0)
                log.info("%s stores no frame count: %d frames counted from its packets", path, count)
    except av.error.FFmpegError as exc:
        raise ArthrosplatError(f"cannot read video {path}: {exc}") from None
    if count <= 0 or width <= 0 or height <= 0:
        raise ArthrosplatError(f"video {path} contains no frames")
    return FrameSource(path, "video", width, height, count, fps)
