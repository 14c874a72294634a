"""The real regression set: public endoscopy sequences converted into arthrosplat's input layout.

    .venv/bin/python benchmarks/real_data.py NAME SOURCE OUT
    .venv/bin/python benchmarks/real_data.py --list

``SOURCE`` is a local copy of the sequence's files as they are in the public repository (the path
and commit are listed by ``--list`` and in ``docs/real.md``); ``OUT`` receives:

- ``frames/%06d.png`` — RGB frames at native resolution, in time order;
- ``camera.json`` — the intrinsics (``docs/formats.md``; pixel centres at +0.5), when known;
- ``reference_mask.png`` — the hand-made field-of-view mask (255 inside), native resolution:
  a shape chosen by eye on enlarged, gamma-brightened frames (``HAND_MASKS``), rasterised at
  pixel centres;
- C3VD only: ``native_frames/`` and ``reference_mask_native.png``, the fisheye frames and their
  mask before undistortion (undistorted at the same K, the picture fills the whole frame);
- ``reference.tum`` — reference poses camera→world (TUM, mm), when the sequence has any;
  timestamps are frame position / ``fps``;
- ``sequence.json`` — origin (repository, commit, path), licence, fps, units and notes.

Sequences whose licence allows it are committed under ``benchmarks/data/real/NAME/`` (their
``SOURCE`` is that folder); the others are only ever converted from a local copy. C3VD's
fisheye frames (and the hand mask with them) are undistorted here to a pinhole with the same K,
because the camera file of this project takes OpenCV's radial-tangential model.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("real_data")

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "benchmarks" / "data" / "real"


# --------------------------------------------------------------------------- hand-made masks

def convex_polygon_mask(width: int, height: int, vertices: list[tuple[float, float]]) -> np.ndarray:
    """``[H, W]`` bool: pixel centres inside the convex polygon (continuous coordinates, any orientation)."""
    u = np.arange(width)[None, :] + 0.5
    v = np.arange(height)[:, None] + 0.5
    points = np.asarray(vertices, dtype=np.float64)
    x, y = points[:, 0], points[:, 1]
    sign = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    inside = np.ones((height, width), dtype=bool)
    for (x0, y0), (x1, y1) in zip(points, np.roll(points, -1, axis=0)):
        inside &= sign * ((x1 - x0) * (v - y0) - (y1 - y0) * (u - x0)) >= 0
    return inside


def ellipse_mask(width: int, height: int, cx: float, cy: float, a: float, b: float) -> np.ndarray:
    """``[H, W]`` bool: pixel centres inside the axis-aligned ellipse (semi-axes ``a`` along x, ``b`` along y)."""
    u = np.arange(width)[None, :] + 0.5
    v = np.arange(height)[:, None] + 0.5
    return ((u - cx) / a) ** 2 + ((v - cy) / b) ** 2 < 1.0


def _endonerf_mask() -> np.ndarray:
    """The whole 640x512 frame but the da Vinci console's two burned-in boxes at the bottom
    (x < 161 below y 505.5; 164 < x < 336 below y 501), read off 4x enlargements."""
    u = np.arange(640)[None, :] + 0.5
    v = np.arange(512)[:, None] + 0.5
    boxes = ((u < 161) & (v > 505.5)) | ((u > 164) & (u < 336) & (v > 501))
    return ~boxes


# Read by eye on 4-6x enlargements (gamma 0.5) with a pixel grid drawn over them; the polygons'
# vertices lie where the edges meet the image border, the ellipse was adjusted until it followed
# the visible rim all round (its axis ratio, 0.93, is PAL's pixel aspect: fy / fx = 1.067).
HAND_MASKS: dict[str, Callable[[], np.ndarray]] = {
    "c3vd-cecum-t1a": lambda: convex_polygon_mask(1350, 1080, [
        (201, 0), (1147.5, 0), (1350, 251), (1350, 828.5), (1147.5, 1080), (202.5, 1080), (0, 829), (0, 251)]),
    # The same scope's octagon (checked on 6x enlargements of its four corners), less the grey codec line that
    # the preview's last row becomes (native rows from 1077.6 on).
    "c3vd-preview": lambda: HAND_MASKS["c3vd-cecum-t1a"]() & (np.arange(1080)[:, None] + 0.5 < 447 / (448 / 1080)),
    # Not drawn: the per-pixel 90th percentile over the 600 frames, its rim's half-level crossings fitted with a
    # circle (residual 0.5 px mean), then checked on 8x enlargements of the four arcs, which it follows within a px.
    "kalia-colonoscopy": lambda: ellipse_mask(192, 192, 95.25, 96.0, 110.6, 110.6),
    "endovis17-short": lambda: convex_polygon_mask(1920, 1080, [(327.5, 36), (1592, 36), (1592, 1047), (327.5, 1047)]),
    "open-cas-liver": lambda: ellipse_mask(720, 576, 364.0, 300.0, 269.0, 290.0),
    "surgt-left": lambda: np.ones((1024, 1280), dtype=bool),  # no field stop: the whole frame is picture
    "endonerf-cutting": _endonerf_mask,
    "endonerf-pulling": _endonerf_mask,
}


# --------------------------------------------------------------------------- sequences

@dataclass(frozen=True)
class Sequence:
    name: str
    repository: str
    commit: str
    path: str
    licence: str
    committed: bool
    fps: float
    what: str
    convert: Callable[[Path, Path], dict] = field(repr=False)


def _numeric_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _write_frames(out: Path, frames: list[np.ndarray], folder: str = "frames") -> None:
    from arthrosplat.io import write_image

    (out / folder).mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        write_image(out / folder / f"{i:06d}.png", frame)


def _decode(video: Path) -> list[np.ndarray]:
    import av

    with av.open(str(video)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


C3VD_SIZE = (1350, 1080)


def _write_c3vd(out: Path, native: list[np.ndarray], mask_name: str) -> None:
    """Write C3VD's native fisheye frames (``[1080, 1350, 3]`` uint8) beside their undistortion to a pinhole with
    the same K, the hand mask (native and undistorted) and ``camera.json``, with the public fisheye calibration."""
    import cv2

    from arthrosplat.camera import Camera
    from arthrosplat.io import write_image

    K = np.array([[767.386, 0.0, 679.054], [0.0, 767.506, 543.647], [0.0, 0.0, 1.0]])  # OpenCV: centres at 0
    D = np.array([-0.18867, -0.003927, 0.030525, -0.012757])
    width, height = C3VD_SIZE
    # Undistort to a pinhole with the same K (frames and mask alike); rays outside the native image are no picture.
    map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, (width, height), cv2.CV_32FC1)
    # Undistorted at the same K the picture fills the frame: the field stop is measured on the native frames.
    _write_frames(out, native, "native_frames")
    _write_frames(out, [cv2.remap(f, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) for f in native])
    native_mask = HAND_MASKS[mask_name]().astype(np.float32)
    warped = cv2.remap(
        native_mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    write_image(out / "reference_mask.png", ((warped > 0.5) * 255).astype(np.uint8))
    write_image(out / "reference_mask_native.png", (native_mask > 0.5).astype(np.uint8) * 255)
    camera = Camera(width=width, height=height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5)
    camera.save(out / "camera.json")


def _convert_c3vd(source: Path, out: Path) -> dict:
    """C3VD cecum_t1_a: every 30th frame (``N_color.png``), ``pose.txt`` (column-major 4x4 camera→world, mm,
    one line per original frame), the public fisheye calibration."""
    from arthrosplat.geometry import write_tum
    from arthrosplat.io import read_image

    files = sorted(source.glob("*_color.png"), key=_numeric_key)
    if not files:
        raise SystemExit(f"{source}: no *_color.png (expected the C3VD cecum_t1_a folder)")
    numbers = [int(f.name.split("_")[0]) for f in files]
    lines = [line for line in (source / "pose.txt").read_text().splitlines() if line.strip()]
    T_world_cam = np.stack([np.array([float(v) for v in lines[n].split(",")]).reshape(4, 4).T for n in numbers])
    _write_c3vd(out, [read_image(f) for f in files], "c3vd-cecum-t1a")
    write_tum(out / "reference.tum", np.arange(len(files)) / 1.0, T_world_cam)
    return {"frames": len(files), "original_frame_numbers": numbers,
            "undistorted": "fisheye (k1-k4) -> pinhole, same K", "reference_poses": "pose.txt, camera->world, mm"}


# C3VDv3's project-page preview: six panels side by side (colour, depth, normals, flow, occlusion, ...), each a
# whole 1350x1080 frame squeezed to 2678/6 x 448 px; its top and bottom rim rows sit where the cecum octagon's
# do with this vertical scale (448 / 1080), not with 446 / 1080 (the last row is a grey codec line).
C3VD_PREVIEW_SCALE = (2678 / 6 / 1350, 448 / 1080)
# The 60 fps video repeats each frame 3-5 times: a frame is new when its mean absolute difference from the last
# kept one exceeds this (repeats differ by < 0.2 grey levels, new frames by > 0.7).
C3VD_PREVIEW_NEW_FRAME = 0.5


def _convert_c3vd_preview(source: Path, out: Path) -> dict:
    """C3VDv3 ``assets/aligned_prev_final.mp4``: the colour panel, repeats dropped, brought back to 1350x1080."""
    import cv2

    video = source / "aligned_prev_final.mp4" if source.is_dir() else source
    if not video.is_file():
        raise SystemExit(f"{video} not found: SOURCE must hold aligned_prev_final.mp4 (DurrLab/C3VDv3, assets/)")
    frames = _decode(video)
    if frames[0].shape[:2] != (448, 2678):
        got = f"{frames[0].shape[1]}x{frames[0].shape[0]}"
        raise SystemExit(f"{video}: expected the 2678x448 six-panel preview, got {got}")
    panel = int(np.ceil(C3VD_PREVIEW_SCALE[0] * C3VD_SIZE[0]))
    kept, last = [], None
    for i, frame in enumerate(frames):
        colour = frame[:, :panel].astype(np.int16)
        if last is None or np.abs(colour - last).mean() > C3VD_PREVIEW_NEW_FRAME:
            kept.append(i)
            last = colour
    sx, sy = C3VD_PREVIEW_SCALE
    # Native pixel centre u + 0.5 sits at panel coordinate (u + 0.5) * s: the inverse map of the resampling.
    to_panel = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])
    native = [cv2.warpAffine(np.ascontiguousarray(frames[i][:, :panel]), to_panel, C3VD_SIZE,
                             flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
              for i in kept]
    _write_c3vd(out, native, "c3vd-preview")
    return {"frames": len(kept), "original_frame_numbers": kept, "video_frames": len(frames),
            "resampled": f"colour panel ({panel}x448 of 2678x448) -> 1350x1080, cubic",
            "undistorted": "fisheye (k1-k4) -> pinhole, same K", "reference_poses": None}


def _llff_intrinsics(poses_bounds: Path) -> tuple[int, int, float]:
    """``(H, W, f)`` from an LLFF ``poses_bounds.npy`` (``[N, 17]``: 3x5 [R | t | (H, W, f)] + near/far)."""
    data = np.load(poses_bounds, allow_pickle=False)
    hwf = data[0, :15].reshape(3, 5)[:, 4]
    return int(round(hwf[0])), int(round(hwf[1])), float(hwf[2])


def _convert_endonerf(scene: str) -> Callable[[Path, Path], dict]:
    def convert(source: Path, out: Path) -> dict:
        from arthrosplat.camera import Camera
        from arthrosplat.io import write_image

        video = source / f"{scene}_gt.mp4"
        bounds = source / f"{scene}_poses_bounds.npy"
        for needed in (video, bounds):
            if not needed.is_file():
                raise SystemExit(f"{needed} not found: SOURCE must hold {scene}_gt.mp4 (EndoGaussian, branch page) "
                                 f"and {scene}_poses_bounds.npy (SurgicalGaussian's data/endonerf/*/poses_bounds.npy)")
        frames = _decode(video)
        height, width, f = _llff_intrinsics(bounds)
        if (height, width) != frames[0].shape[:2]:
            raise SystemExit(f"{bounds} is for {width}x{height}, {video} is {frames[0].shape[1]}x{frames[0].shape[0]}")
        _write_frames(out, frames)
        # LLFF places the principal point at the image centre.
        Camera(width=width, height=height, fx=f, fy=f, cx=width / 2, cy=height / 2).save(out / "camera.json")
        write_image(out / "reference_mask.png", HAND_MASKS[f"endonerf-{scene}"]().astype(np.uint8) * 255)
        return {"frames": len(frames), "reference_poses": None, "note": "static camera (EndoNeRF poses are identity)"}
    return convert


def _convert_endovis(source: Path, out: Path) -> dict:
    from arthrosplat.io import write_image

    video = source / "short_source.mp4" if source.is_dir() else source
    frames = _decode(video)
    _write_frames(out, frames)
    write_image(out / "reference_mask.png", HAND_MASKS["endovis17-short"]().astype(np.uint8) * 255)
    return {"frames": len(frames), "reference_poses": None,
            "note": "no intrinsics published with the clip; frames are not in time order (field stop only)"}


def _convert_kalia(source: Path, out: Path) -> dict:
    """meghakalia/unsupervised_pose_estimation ``assets/colonoscopy.mp4``: input | predicted depth, 192 px each."""
    from arthrosplat.io import write_image

    video = source / "colonoscopy.mp4" if source.is_dir() else source
    frames = _decode(video)
    if frames[0].shape[:2] != (192, 384):
        got = f"{frames[0].shape[1]}x{frames[0].shape[0]}"
        raise SystemExit(f"{video}: expected 384x192 (colour | depth), got {got}")
    _write_frames(out, [np.ascontiguousarray(f[:, :192]) for f in frames])
    write_image(out / "reference_mask.png", HAND_MASKS["kalia-colonoscopy"]().astype(np.uint8) * 255)
    return {"frames": len(frames), "reference_poses": None,
            "note": "no intrinsics; 6 fps with cuts between shots (field stop only)"}


def _opencv_yaml_matrix(fs, key: str) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise SystemExit(f"calibration: no {key}")
    return node.mat()


def _convert_surgt(source: Path, out: Path) -> dict:
    """SurgT: side-by-side stereo video (left | right, 2 x 1280 wide); the left view and its calibration."""
    import cv2

    from arthrosplat.camera import Camera
    from arthrosplat.io import write_image

    frames = _decode(source / "video.mp4")
    width = frames[0].shape[1] // 2
    _write_frames(out, [np.ascontiguousarray(f[:, :width]) for f in frames])
    fs = cv2.FileStorage(str(source / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    K, D = _opencv_yaml_matrix(fs, "M1"), _opencv_yaml_matrix(fs, "D1").ravel()
    fs.release()
    height = frames[0].shape[0]
    Camera(width=width, height=height, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]) + 0.5,
           cy=float(K[1, 2]) + 0.5, distortion=tuple(float(d) for d in D)).save(out / "camera.json")
    write_image(out / "reference_mask.png", HAND_MASKS["surgt-left"]().astype(np.uint8) * 255)
    return {"frames": len(frames), "reference_poses": None, "view": "left half of the side-by-side stereo video"}


def _convert_open_cas(source: Path, out: Path) -> dict:
    """Open-CAS (Maier-Hein et al. 2014) ex-vivo porcine liver, stereo pair 22: the left image only."""
    from arthrosplat.camera import Camera
    from arthrosplat.io import read_image, write_image

    images = sorted(source.glob("*IMG_left.*"))
    if not images:
        raise SystemExit(f"{source}: no *IMG_left image")
    _write_frames(out, [read_image(images[0])])
    K = np.loadtxt(source / "calib.left.intrinsics.txt")
    D = np.loadtxt(source / "calib.left.distortion.txt").ravel()
    Camera(width=720, height=576, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]) + 0.5,
           cy=float(K[1, 2]) + 0.5, distortion=tuple(float(d) for d in D)).save(out / "camera.json")
    write_image(out / "reference_mask.png", HAND_MASKS["open-cas-liver"]().astype(np.uint8) * 255)
    return {"frames": 1, "reference_poses": None, "note": "a single frame (left of a stereo pair): field stop only"}


SEQUENCES: dict[str, Sequence] = {s.name: s for s in [
    Sequence("c3vd-cecum-t1a", "hduthie/thesis-colonoscopy-eval", "7157f9a", "data/C3VD/cecum_t1_a/",
             "C3VD: CC BY-NC-SA 4.0 (non-commercial): not committed", False, 1.0,
             "real Olympus colonoscope in a silicone colon phantom, 1350x1080, every 30th frame (10, ~1 s apart), "
             "octagonal field of view, reference poses in mm", _convert_c3vd),
    Sequence("c3vd-preview", "DurrLab/C3VDv3", "ad9391d", "assets/aligned_prev_final.mp4",
             "C3VD: CC BY-NC-SA 4.0 (non-commercial): not committed", False, 15.0,
             "real Olympus colonoscope in a silicone colon phantom, the project page's 289-frame 60 fps preview: "
             "75 distinct consecutive frames (~15 fps) of forward motion, colour panel squeezed to 446x448 and "
             "resampled to 1350x1080, octagonal field of view; no poses", _convert_c3vd_preview),
    Sequence("endonerf-cutting", "CUHK-AIM-Group/EndoGaussian (branch page) + xwx0924/SurgicalGaussian",
             "9331cf7 / 309dbde", "cutting_gt.mp4 + data/endonerf/cutting_tissues_twice/poses_bounds.npy",
             "Inria Gaussian-splatting licence (video): not committed", False, 30.0,
             "da Vinci stereo-left video, 640x512, 156 frames, tissue cut by instruments, static camera",
             _convert_endonerf("cutting")),
    Sequence("endonerf-pulling", "CUHK-AIM-Group/EndoGaussian (branch page) + xwx0924/SurgicalGaussian",
             "9331cf7 / 309dbde", "pulling_gt.mp4 + data/endonerf/pulling_soft_tissues/poses_bounds.npy",
             "Inria Gaussian-splatting licence (video): not committed", False, 30.0,
             "da Vinci stereo-left video, 640x512, 63 frames, tissue pulled by instruments, static camera",
             _convert_endonerf("pulling")),
    Sequence("endovis17-short", "jlee17/iot-devcloud", "7c87548",
             "python/developer_samples/surgery-segmentation-python/data/short_source.mp4",
             "no licence stated: not committed", False, 10.0,
             "EndoVis 2017 robotic instruments, 1920x1080 with a rectangular picture in black bars, 20 frames "
             "not in time order", _convert_endovis),
    Sequence("kalia-colonoscopy", "meghakalia/unsupervised_pose_estimation", "75da29a", "assets/colonoscopy.mp4",
             "monodepth2's Niantic licence (non-commercial, all rights reserved); frames' origin not stated: "
             "not committed", False, 6.0,
             "colonoscopy (in-vivo or ex-vivo, not stated) beside its predicted depth: 600 frames, 192x192 colour, "
             "a round field stop clipped by all four image edges; no intrinsics", _convert_kalia),
    Sequence("surgt-left", "Cartucho/SurgT_labelling", "abf95a3", "data/video.mp4, data/calibration.yaml",
             "Apache-2.0: committed in benchmarks/data/real/surgt-left/", True, 25.0,
             "stereo endoscopy clip, 10 frames, left view 1280x1024, full-frame picture (no field stop)",
             _convert_surgt),
    Sequence("open-cas-liver", "UCL/scikit-surgerysurfacematch", "240b1fa",
             "tests/data/open_cas_tmi/Stereo_SD_d_complete_22/",
             "BSD-3-Clause (cite Maier-Hein et al. 2014): committed in benchmarks/data/real/open-cas-liver/",
             True, 25.0,
             "ex-vivo porcine liver, one 720x576 PAL frame: round field stop seen as an ellipse, soft rim, "
             "dark-grey surround, black bars", _convert_open_cas),
]}


def convert(name: str, source: Path, out: Path) -> dict:
    """Convert ``name`` from ``source`` into ``out``; returns the ``sequence.json`` written there."""
    from arthrosplat.io import write_json

    sequence = SEQUENCES[name]
    out.mkdir(parents=True, exist_ok=True)
    details = sequence.convert(source, out)
    record = {"name": name, "repository": sequence.repository, "commit": sequence.commit, "path": sequence.path,
              "licence": sequence.licence, "what": sequence.what, "fps": sequence.fps, "source": str(source.resolve()),
              "units": {"reference.tum": "mm, camera->world, timestamps = frame position / fps",
                        "camera.json": "pixels, centres at +0.5"}, **details}
    write_json(out / "sequence.json", record)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", nargs="?", choices=sorted(SEQUENCES))
    parser.add_argument("source", nargs="?", type=Path, help="local copy of the sequence's files")
    parser.add_argument("out", nargs="?", type=Path, help="folder to write")
    parser.add_argument("--list", action="store_true", help="list the sequences, their origin and licence")
    args = parser.parse_args(argv)
    if args.list or args.name is None:
        for s in SEQUENCES.values():
            print(f"{s.name}: {s.repository} @ {s.commit}: {s.path}\n    {s.licence}\n    {s.what}")
        return 0
    if args.source is None or args.out is None:
        parser.error("NAME SOURCE OUT")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    record = convert(args.name, args.source, args.out)
    print(json.dumps({k: record[k] for k in ("name", "frames", "licence")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
