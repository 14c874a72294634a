"""The label render of ``arthrosplat track`` in a process of its own (``RenderWorker``).

The CPU rasterizer's numba kernels hold the interpreter lock while they run, so a render thread
would stop the tracking loop for the whole of each render (measured on the phantom benchmark: the
loop ran at 18 fps with a render thread, 37 fps without one). The render therefore runs in a
child process (``python -m arthrosplat.track.worker``, so nothing of the parent's main module is
imported again): it loads ``RUN/splat.ply`` itself, takes the labels' indicator channels from
shared memory, and renders the pose it is sent (16 float64, raw bytes on its stdin) into a shared
output buffer, answering one byte on its stdout. A thread of the tracker's process drives it,
always with the newest pose asked for (older requests are superseded), so the loop never waits
for the rasterizer: each frame takes the newest finished render and warps it to its own pose
(``render.LowResRenderer.warp``). Nothing is pickled: the pipes carry bytes, the arrays live in
shared memory.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.track.render import LowResRenderer, Render

log = logging.getLogger(__name__)

_READY = b"r"
_DONE = b"d"
_POSE_BYTES = 16 * 8


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach to the parent's block without handing it to this process's resource tracker (which
    would unlink it when the child exits)."""
    from multiprocessing import resource_tracker

    block = shared_memory.SharedMemory(name=name)
    try:
        resource_tracker.unregister(block._name, "shared_memory")  # type: ignore[attr-defined]
    except (AttributeError, KeyError, ValueError):  # pragma: no cover - private API moved
        pass
    return block


def _read_exactly(stream: Any, count: int) -> bytes:
    data = b""
    while len(data) < count:
        chunk = stream.read(count - len(data))
        if not chunk:
            return b""
        data += chunk
    return data


def serve(ply: str, members: str, shape: tuple[int, int, int, int], K: np.ndarray, out: str) -> None:
    """The child: render each pose read from stdin into the shared buffer ``out``.

    ``shape``: ``(n_labels, n_gaussians, height, width)``; ``K``: the render's ``[3, 3]`` intrinsics.
    """
    import sys

    import numba
    import torch

    from arthrosplat.ar.model import GaussianModel, render

    numba.set_num_threads(1)
    torch.set_num_threads(1)
    n_labels, n, height, width = shape
    model = GaussianModel.from_ply(ply)
    if len(model) != n:
        raise SystemExit(f"track render process: {ply} holds {len(model)} Gaussians, expected {n}")
    member_block, out_block = _attach(members), _attach(out)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    member = np.ndarray((n_labels, n), dtype=np.float32, buffer=member_block.buf)
    result = np.ndarray((height, width, 3 + n_labels + 2), dtype=np.float32, buffer=out_block.buf)
    try:
        rgb = torch.as_tensor(model.rgb(), dtype=torch.float32)
        features = torch.cat([rgb, torch.as_tensor(member.T.copy())], dim=1).contiguous()
        stdout.write(_READY)
        stdout.flush()
        while message := _read_exactly(stdin, _POSE_BYTES):
            T = np.frombuffer(message, dtype=np.float64).reshape(4, 4)
            with torch.no_grad():
                colour, alpha = render(model, T, K, width, height, mode="RGB+ED", features=features)
            result[..., : 3 + n_labels + 1] = colour[0].numpy()
            result[..., -1] = alpha[0].numpy()
            stdout.write(_DONE)
            stdout.flush()
    finally:
        del member, result  # the views must go before their blocks close
        member_block.close()
        out_block.close()


class RenderWorker:
    """Renders ``renderer``'s views of ``RUN/splat.ply`` (``ply``) in a child process."""

    def __init__(self, renderer: LowResRenderer, ply: str) -> None:
        self.renderer = renderer
        labels = renderer.model.labels
        n = len(renderer.model.gaussians)
        L = len(labels)
        self.channels = 3 + L + 2
        self.members = shared_memory.SharedMemory(create=True, size=max(L * n * 4, 4))
        member = np.ndarray((L, n), dtype=np.float32, buffer=self.members.buf)
        for j, label in enumerate(labels):
            member[j] = label.member
        size = renderer.height * renderer.width * self.channels * 4
        self.out = shared_memory.SharedMemory(create=True, size=size)
        self.result = np.ndarray(
            (renderer.height, renderer.width, self.channels), dtype=np.float32, buffer=self.out.buf
        )
        import arthrosplat

        K = ",".join(repr(float(v)) for v in np.asarray(renderer.K, dtype=np.float64).ravel())
        shape = f"{L},{n},{renderer.height},{renderer.width}"
        env = dict(os.environ)
        package_root = str(Path(arthrosplat.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([package_root, *filter(None, [env.get("PYTHONPATH")])])
        self.process = subprocess.Popen(
            [sys.executable, "-m", "arthrosplat.track.worker", ply, self.members.name, shape, K, self.out.name],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        self.cond = threading.Condition()
        self.pending: np.ndarray | None = None
        self.latest: tuple[np.ndarray, Render] | None = None
        self.error: BaseException | None = None
        self.stopped = False
        self.renders = 0
        self.cpu_s = 0.0
        if self._answer() != _READY:
            self._release()
            raise RuntimeError("the render process did not start (see its message above)")
        self.thread = threading.Thread(target=self._drive, name="track-render", daemon=True)
        self.thread.start()

    def _drive(self) -> None:
        while True:
            with self.cond:
                while self.pending is None and not self.stopped:
                    self.cond.wait()
                if self.stopped or self.pending is None:
                    return
                T: np.ndarray = self.pending
                self.pending = None
            try:
                assert self.process.stdin is not None
                self.process.stdin.write(np.ascontiguousarray(T, dtype=np.float64).tobytes())
                self.process.stdin.flush()
                if self._answer() != _DONE:
                    raise RuntimeError("the render process stopped (see its message above)")
                data = self.result.copy()
                rendered = self.renderer.finish(data[..., : self.channels - 1], data[..., -1])
            except (OSError, RuntimeError) as exc:
                with self.cond:
                    self.error = exc
                    self.cond.notify_all()
                return
            with self.cond:
                self.latest = (T, rendered)
                self.renders += 1
                self.cond.notify_all()

    def request(self, T_world_cam: np.ndarray) -> None:
        """Render ``T_world_cam`` next (replacing a request not started yet)."""
        with self.cond:
            self.pending = np.array(T_world_cam, dtype=np.float64)
            self.cond.notify_all()

    def newest(self) -> tuple[np.ndarray, Render] | None:
        """``(T_render, render)`` of the newest finished render, or ``None``."""
        with self.cond:
            if self.error is not None:
                raise self.error
            return self.latest

    def render_now(self, T_world_cam: np.ndarray, timeout: float = 60.0) -> tuple[np.ndarray, Render]:
        """Ask for ``T_world_cam`` and wait for its render (the first frame, or after a jump)."""
        T = np.array(T_world_cam, dtype=np.float64)
        self.request(T)
        with self.cond:
            self.cond.wait_for(
                lambda: (
                    self.error is not None
                    or self.stopped
                    or (self.latest is not None and np.array_equal(self.latest[0], T))
                ),
                timeout,
            )
        got = self.newest()
        if got is None or not np.array_equal(got[0], T):
            raise RuntimeError("the render process did not answer")
        return got

    def close(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify_all()
        if hasattr(self, "thread"):
            self.thread.join(timeout=30.0)
        self._release()

    def _answer(self) -> bytes:
        """One byte from the child (``b""`` when it exited)."""
        assert self.process.stdout is not None
        return self.process.stdout.read(1)

    def _release(self) -> None:
        import resource

        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        try:
            if self.process.stdin is not None:
                self.process.stdin.close()  # end of input: the child returns
        except OSError:
            pass
        try:
            self.process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.process.terminate()
            self.process.wait(timeout=5.0)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        #: The child's CPU time (s), known once it has been waited for (no other child ends meanwhile).
        self.cpu_s = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        if self.process.stdout is not None:
            self.process.stdout.close()
        for block in (self.members, self.out):
            block.close()
            block.unlink()


def main(argv: list[str]) -> None:
    """``python -m arthrosplat.track.worker PLY MEMBERS L,N,H,W K9 OUT`` (started by ``RenderWorker``)."""
    ply, members, shape, K, out = argv
    L, n, h, w = (int(v) for v in shape.split(","))
    serve(ply, members, (L, n, h, w), np.array([float(v) for v in K.split(",")]).reshape(3, 3), out)


if __name__ == "__main__":
    main(sys.argv[1:])
