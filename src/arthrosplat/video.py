"""Video files through PyAV (FFmpeg): decode any container FFmpeg reads, encode H.264 MP4."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import atomic_path

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")


def probe_video(path: str | os.PathLike[str]) -> tuple[int, int, float, int]:
    """Return ``(width, height, fps, frame_count)`` of the first video stream.

    ``frame_count`` is the container's figure and may be 0 when the container does not store it.
    """
    import av

    path = Path(path)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ArthrosplatError(f"{path} has no video stream")
            stream = container.streams.video[0]
            fps = float(stream.average_rate or stream.guessed_rate or 0.0)
            return stream.codec_context.width, stream.codec_context.height, fps, int(stream.frames or 0)
    except (av.error.FFmpegError, OSError) as exc:
        raise ArthrosplatError(f"cannot read video {path}: {exc}") from None


def iter_video_frames(path: str | os.PathLike[str]) -> Iterator[np.ndarray]:
    """Decode every frame in presentation order as RGB uint8 ``[H, W, 3]``."""
    import av

    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"video not found: {path}")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ArthrosplatError(f"{path} has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield frame.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, OSError) as exc:
        raise ArthrosplatError(f"cannot decode video {path}: {exc}") from None


def write_video(path: str | os.PathLike[str], frames: Iterable[np.ndarray], fps: float, *, crf: int = 18) -> int:
    """Encode RGB uint8 frames ``[H, W, 3]`` (even sizes) as H.264 MP4, atomically; return the count.

    ``crf`` 18 is visually lossless; pass 0 for lossless ``yuv444p``-free tests at higher size.
    """
    from fractions import Fraction

    import av

    path = Path(path)
    count = 0
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(crf), "preset": "veryfast"}
            for image in frames:
                image = np.ascontiguousarray(image, dtype=np.uint8)
                if count == 0:
                    stream.height, stream.width = image.shape[:2]
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                for packet in stream.encode(frame):
                    container.mux(packet)
                count += 1
            for packet in stream.encode():
                container.mux(packet)
    return count
