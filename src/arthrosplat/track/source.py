"""Frames for ``arthrosplat track``: a video file, an image folder or a capture device ``device:N``.

A file read without ``--realtime`` delivers every frame, as fast as the tracker takes them. A
capture device, or a file with ``--realtime``, is read by a thread at the source's own rate into a
one-frame slot: the tracker always takes the newest frame and the ones it had no time for are
dropped (counted), so it never falls behind the scope. Devices are opened through OpenCV
(:func:`open_capture`, which tests replace with a fake).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError

log = logging.getLogger(__name__)

DEVICE_PREFIX = "device:"


def open_capture(index: int) -> Any:
    """An OpenCV capture of device ``index`` (``cv2.VideoCapture``: ``read() -> (ok, BGR)``,
    ``get(cv2.CAP_PROP_FPS)``, ``release()``)."""
    import cv2

    return cv2.VideoCapture(index)


def device_index(spec: str) -> int | None:
    """``N`` of ``device:N``; ``None`` for a path; an error for a malformed device."""
    if not spec.startswith(DEVICE_PREFIX):
        return None
    text = spec[len(DEVICE_PREFIX) :]
    if not text.isdigit():
        raise ArthrosplatError(f"VIDEO {spec!r}: a capture device is device:N with N a number, e.g. device:0")
    return int(text)


@dataclass
class Frame:
    """One delivered frame: its input ``index`` (position in the source), RGB ``image [H, W, 3]`` uint8."""

    index: int
    image: np.ndarray


@dataclass
class FrameFeed:
    """An opened source. ``fps``: its rate (Hz); ``live``: frames are paced and may be dropped;
    ``dropped``: frames the tracker had no time for (live only)."""

    name: str
    width: int
    height: int
    fps: float
    live: bool
    frames: Iterator[Frame]
    dropped: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def __iter__(self) -> Iterator[Frame]:
        return self.frames

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class _LatestSlot:
    """The newest frame a reader thread produced, and how many were overwritten unread."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.frame: Frame | None = None
        self.done = False
        self.overwritten = 0
        self.error: BaseException | None = None

    def put(self, frame: Frame) -> None:
        with self.cond:
            if self.frame is not None:
                self.overwritten += 1
            self.frame = frame
            self.cond.notify_all()

    def finish(self, error: BaseException | None = None) -> None:
        with self.cond:
            self.done = True
            self.error = error
            self.cond.notify_all()

    def take(self) -> Frame | None:
        """The newest unread frame (waits for one); ``None`` once the source ended and all is read."""
        with self.cond:
            while self.frame is None and not self.done:
                self.cond.wait(timeout=0.5)
            frame, self.frame = self.frame, None
            if frame is None and self.error is not None:
                raise self.error
            return frame


def _live_feed(name: str, width: int, height: int, fps: float, produce) -> FrameFeed:
    """A feed whose frames a thread running ``produce(slot, stop)`` puts into a one-frame slot."""
    slot = _LatestSlot()
    feed: FrameFeed

    def worker() -> None:
        try:
            produce(slot, feed._stop)
            slot.finish()
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            slot.finish(exc)

    def frames() -> Iterator[Frame]:
        while True:
            frame = slot.take()
            feed.dropped = slot.overwritten
            if frame is None:
                return
            yield frame

    feed = FrameFeed(name, width, height, fps, True, frames())
    feed._thread = threading.Thread(target=worker, name="track-source", daemon=True)
    feed._thread.start()
    return feed


def _open_device(index: int, spec: str) -> FrameFeed:
    import cv2

    capture = open_capture(index)
    if capture is None or not capture.isOpened():
        raise ArthrosplatError(f"VIDEO {spec}: cannot open capture device {index}")
    ok, first = capture.read()
    if not ok or first is None:
        capture.release()
        raise ArthrosplatError(f"VIDEO {spec}: capture device {index} delivers no frames")
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
    fps = fps if np.isfinite(fps) and fps > 0 else 30.0
    height, width = first.shape[:2]

    def produce(slot: _LatestSlot, stop: threading.Event) -> None:
        count = 0
        image = first
        try:
            while not stop.is_set():
                slot.put(Frame(count, cv2.cvtColor(image, cv2.COLOR_BGR2RGB)))
                count += 1
                ok, image = capture.read()
                if not ok or image is None:
                    return
        finally:
            capture.release()

    return _live_feed(spec, width, height, fps, produce)


def _prefetched(spec: str, source: Any, indices: np.ndarray, fps: float, depth: int = 4) -> FrameFeed:
    """Every frame of a file, in order, decoded a few frames ahead by a thread (decoding overlaps
    the tracking; nothing is dropped)."""
    import queue

    ahead: queue.Queue[Frame | BaseException | None] = queue.Queue(maxsize=depth)
    feed: FrameFeed

    def put(item: Frame | BaseException | None) -> bool:
        while not feed._stop.is_set():
            try:
                ahead.put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    def worker() -> None:
        try:
            for i, image in source.read(indices):
                if not put(Frame(int(i), image)):
                    return
            put(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            put(exc)

    def frames() -> Iterator[Frame]:
        while (item := ahead.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item

    feed = FrameFeed(spec, source.width, source.height, fps, False, frames())
    feed._thread = threading.Thread(target=worker, name="track-decode", daemon=True)
    feed._thread.start()
    return feed


def open_feed(spec: str, *, realtime: bool, default_fps: float = 25.0) -> FrameFeed:
    """Open ``VIDEO`` (a video file, an image folder or ``device:N``) for the tracker.

    ``realtime``: pace a file at its own rate and drop frames the tracker has no time for (a device
    always is). ``default_fps``: the rate of an image folder (RUN's).
    """
    from arthrosplat.ingest.source import open_source

    index = device_index(spec)
    if index is not None:
        return _open_device(index, spec)
    source = open_source(Path(spec))
    fps = float(source.fps or default_fps)
    indices = np.arange(source.count)
    if not realtime:
        return _prefetched(spec, source, indices, fps)

    def produce(slot: _LatestSlot, stop: threading.Event) -> None:
        start = time.perf_counter()
        for i, image in source.read(indices):
            if stop.is_set():
                return
            delay = start + i / fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            slot.put(Frame(int(i), image))

    return _live_feed(spec, source.width, source.height, fps, produce)
