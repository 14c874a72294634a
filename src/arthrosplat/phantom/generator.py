"""``generate``: render a phantom sequence with its full ground truth into a folder.

Layout of ``OUT`` (see ``docs/formats.md``, section "Phantom output"): ``video.mp4``,
``frames/%06d.png``, ``camera.json``, ``phantom.json`` and ``gt/`` with ``mesh.ply``,
``labels.json``, ``trajectory.tum``, ``depth/``, ``normals/``, ``labels/``, ``fov_mask.png``,
``exposure.json`` and ``landmarks.json``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.phantom.config import PhantomConfig

if TYPE_CHECKING:
    from arthrosplat.camera import Camera
    from arthrosplat.phantom.anatomy import KneeMesh
    from arthrosplat.phantom.motion import ScopeTrajectory
    from arthrosplat.phantom.render import Hits, Renderer
    from arthrosplat.phantom.transient import Debris, InstrumentPath

log = logging.getLogger(__name__)

MOTION_BLUR_SAMPLES = 5
#: Specular strength multiplier of ``PhantomConfig.speculars``.
SPECULAR_SCALE = 2.5
#: A ground-truth highlight is a pixel whose specular term alone reaches this linear level after
#: vignetting and gain (half of full scale, 186 of 255 grey levels after gamma, before the diffuse part).
SPECULAR_GT_LEVEL = 0.5


def _prepare_out(out: Path) -> None:
    """Create ``out``; clear a previous phantom there, refuse to mix into a foreign folder."""
    if out.exists() and not out.is_dir():
        raise ArthrosplatError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "phantom.json").is_file():
            raise ArthrosplatError(f"output folder {out} is not empty and holds no phantom; choose another")
        for name in ("frames", "gt"):
            shutil.rmtree(out / name, ignore_errors=True)
        for name in ("video.mp4", "camera.json", "phantom.json"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def generate(out: str | Path, conf: PhantomConfig) -> dict[str, Any]:
    """Render the phantom sequence ``conf`` into ``out`` with its ground truth.

    Returns a summary (also written to ``out/phantom.json``): the configuration, the written
    paths, camera, motion statistics (path length in mm, rotation in degrees, clearance) and
    timing. Same ``conf`` → byte-identical frames, PNGs and ``.npy`` files.
    """
    from arthrosplat.io import write_image, write_json
    from arthrosplat.phantom import transient
    from arthrosplat.phantom.anatomy import build_knee_mesh
    from arthrosplat.phantom.motion import plan_trajectory
    from arthrosplat.phantom.render import Renderer, scope_camera
    from arthrosplat.progress import progress_bar
    from arthrosplat.video import write_video

    conf.validate()
    started = time.time()
    out = Path(out)
    _prepare_out(out)
    gt = out / "gt"
    knee = build_knee_mesh(conf.voxel_mm)
    camera = scope_camera(conf.width, conf.height, conf.optics, conf.distortion)
    from arthrosplat.kernels import announce_compilation
    from arthrosplat.phantom import noise, render, shading

    announce_compilation("the phantom's rendering kernels", (noise, render, shading), seconds=35)
    renderer = Renderer(
        knee,
        camera,
        conf.optics,
        SPECULAR_SCALE if conf.speculars else 1.0,
        texture=conf.texture,
        tissue_colours=conf.tissue_colours,
    )
    trajectory = plan_trajectory(
        conf.motion, conf.frames, conf.fps, conf.seed, view_angle_deg=conf.view_angle_deg, margin_mm=conf.margin_mm
    )
    poses = trajectory.T_world_cam
    fov_deg = conf.optics.fov_deg
    instrument = transient.instrument_path(poses, trajectory.times, conf.seed, fov_deg) if conf.instruments else None
    debris = transient.debris_field(conf.debris, poses, trajectory.times, conf.seed, fov_deg) if conf.debris else None
    blur_kernels = transient.blurred_frame_kernels(conf.frames, conf.blurred_frames, conf.width, conf.seed)
    instrument_rows: list[dict[str, Any]] = []

    camera.save(out / "camera.json")
    _write_scene_gt(gt, knee, renderer, trajectory)

    exposure_rows: list[dict[str, float]] = []
    depth_stats: list[float] = []

    sequence = _Sequence(conf, renderer, trajectory, instrument, debris, blur_kernels)

    def frames() -> Iterator[np.ndarray]:
        gain = None
        for index in progress_bar(range(conf.frames), desc=f"phantom {conf.motion}", unit="frame"):
            T = poses[index]
            hits, radiance, kind = sequence.radiance(index)
            brightness = renderer.brightness(radiance)
            wanted = conf.optics.exposure_target / max(brightness, 1e-9)
            if gain is None:
                gain = wanted
            else:
                gain = math.exp(math.log(gain) + conf.optics.exposure_rate * (math.log(wanted) - math.log(gain)))
            rng = np.random.default_rng([conf.seed, index, 7])
            image = renderer.expose(radiance, gain, rng)
            exposure_rows.append({"index": index, "gain": gain, "brightness": brightness})

            name = f"{index:06d}"
            write_image(out / "frames" / f"{name}.png", image)
            _write_frame_gt(gt, name, renderer, hits, T, kind, gain, conf)
            depth_stats.append(float(np.median(hits.depth[hits.depth > 0])))
            if instrument is not None:
                instrument_rows.append(
                    {
                        "index": index,
                        "tip": instrument.tips[index].tolist(),
                        "base": instrument.bases[index].tolist(),
                        "visible_px": int((kind == 1).sum()),
                    }
                )
            yield image

    count = write_video(out / "video.mp4", frames(), conf.fps)
    _write_exposure_gt(gt, conf, camera, exposure_rows)
    files = _write_transient_gt(gt, conf, instrument, instrument_rows, debris, blur_kernels)
    summary: dict[str, Any] = {
        "out": str(out),
        "config": conf.to_dict(),
        "frames": count,
        "camera": camera.to_dict(),
        "fov_deg": conf.optics.fov_deg,
        "mesh": {"vertices": len(knee.vertices), "faces": len(knee.faces), "unit": "mm"},
        "motion": _motion_summary(trajectory, depth_stats),
        "files": {
            "video": "video.mp4",
            "frames": "frames/%06d.png",
            "camera": "camera.json",
            "mesh": "gt/mesh.ply",
            "labels_json": "gt/labels.json",
            "trajectory": "gt/trajectory.tum",
            "depth": "gt/depth/%06d.npy",
            "normals": "gt/normals/%06d.npy",
            "labels": "gt/labels/%06d.png",
            "fov_mask": "gt/fov_mask.png",
            "exposure": "gt/exposure.json",
            "landmarks": "gt/landmarks.json",
            **files,
        },
        "seconds": round(time.time() - started, 2),
    }
    write_json(out / "phantom.json", summary)
    return summary


@dataclass
class _Sequence:
    """What every frame of one phantom sequence is rendered from: the scope's path, the renderer
    and the transient content (instrument, debris, shaken frames)."""

    conf: PhantomConfig
    renderer: Renderer
    trajectory: ScopeTrajectory
    instrument: InstrumentPath | None
    debris: Debris | None
    blur_kernels: dict[int, np.ndarray]  # frame -> camera-shake kernel

    def radiance(self, index: int) -> tuple[Hits, np.ndarray, np.ndarray]:
        """Frame ``index``: the tissue hits at its pose, linear radiance ``[H, W, 3]`` (motion blur,
        transients and camera shake included) and per field-stop pixel object kind ``[N]``."""
        from arthrosplat.phantom import transient

        T = self.trajectory.T_world_cam[index]
        hits = self.renderer.trace(T)
        if self.conf.motion_blur:
            sub_poses = self.sub_exposure_poses(index)
            radiance = np.sum(
                [
                    self.with_transients(self.renderer.radiance(sub_hits, sub), sub_hits, sub, index)[0]
                    for sub in sub_poses
                    for sub_hits in [self.renderer.trace(sub)]
                ],
                axis=0,
            ) / len(sub_poses)
            kind = self.with_transients(np.zeros_like(radiance), hits, T, index)[1]
        else:
            radiance, kind = self.with_transients(self.renderer.radiance(hits, T), hits, T, index)
        if index in self.blur_kernels:
            radiance = transient.blur_inside(radiance, self.renderer.mask, self.blur_kernels[index])
        return hits, radiance, kind

    def sub_exposure_poses(self, index: int) -> np.ndarray:
        """Camera→world poses ``[S, 4, 4]`` spread over frame ``index``'s exposure (motion blur)."""
        from arthrosplat.phantom.motion import sample_params, scope_poses

        conf, trajectory = self.conf, self.trajectory
        offsets = (np.arange(MOTION_BLUR_SAMPLES) / (MOTION_BLUR_SAMPLES - 1) - 0.5) * conf.shutter / conf.fps
        params = sample_params(
            conf.motion, conf.seed, trajectory.attempt, trajectory.times[index] + offsets, trajectory.amplitude_scale
        )
        return scope_poses(params, conf.view_angle_deg)[0]

    def with_transients(
        self, radiance: np.ndarray, hits: Hits, T: np.ndarray, index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Composite the instrument and the debris over the tissue by depth; per field-stop pixel
        object kind ``[N]`` (0 tissue, 1 instrument, 2 debris)."""
        from arthrosplat.phantom import transient

        renderer, instrument, debris = self.renderer, self.instrument, self.debris
        if instrument is None and debris is None:
            return radiance, np.zeros(len(renderer.pixel_index), dtype=np.int64)
        o = self.conf.optics
        tool = None if instrument is None else (instrument.tips[index], instrument.bases[index], instrument.radius_mm)
        overlay = transient.render_overlay(
            renderer.rays_cam,
            T,
            o.light_offset_mm,
            o.light_power,
            o.spot_exponent,
            o.ambient,
            tool,
            debris,
            float(self.trajectory.times[index]),
        )
        tissue_depth = np.where(hits.depth > 0, hits.depth, np.inf)
        front = overlay.depth < tissue_depth
        flat = radiance.reshape(-1, 3)
        rows = renderer.pixel_index[front]
        flat[rows] = overlay.radiance[front]
        return radiance, np.where(front, overlay.kind, 0)


def _write_scene_gt(gt: Path, knee: KneeMesh, renderer: Renderer, trajectory: ScopeTrajectory) -> None:
    """The static ground truth under ``gt``: field-stop mask, part names, mesh (mm), trajectory, landmarks."""
    from arthrosplat.geometry import write_tum
    from arthrosplat.io import write_image, write_json
    from arthrosplat.phantom.anatomy import PART_NAMES
    from arthrosplat.phantom.landmarks import knee_landmarks

    write_image(gt / "fov_mask.png", renderer.mask.astype(np.uint8) * 255)
    write_json(gt / "labels.json", {"0": "none", **{str(k): v for k, v in PART_NAMES.items()}})
    write_mesh_ply(gt / "mesh.ply", knee.vertices, knee.faces, knee.face_labels, knee.vertex_normals)
    write_tum(gt / "trajectory.tum", trajectory.times, trajectory.T_world_cam)
    write_json(gt / "landmarks.json", knee_landmarks(knee, renderer.intersector))


def _write_frame_gt(
    gt: Path,
    name: str,
    renderer: Renderer,
    hits: Hits,
    T: np.ndarray,
    kind: np.ndarray,
    gain: float,
    conf: PhantomConfig,
) -> None:
    """One frame's ground-truth maps under ``gt``: z-depth (mm), camera-frame normals, part labels,
    and the masks of the transients the sequence has (``kind [N]`` per field-stop pixel)."""
    from arthrosplat.io import save_npy, write_image

    depth = renderer.to_image_plane(hits.depth.astype(np.float32))
    normals_cam = (hits.normals @ T[:3, :3]).astype(np.float32)  # R^T n
    save_npy(gt / "depth" / f"{name}.npy", depth)
    save_npy(gt / "normals" / f"{name}.npy", renderer.to_image_plane(normals_cam))
    write_image(gt / "labels" / f"{name}.png", renderer.to_image_plane(hits.parts.astype(np.uint8)))
    if conf.instruments:
        write_image(gt / "instrument" / f"{name}.png", renderer.to_image_plane(((kind == 1) * 255).astype(np.uint8)))
    if conf.debris:
        write_image(gt / "debris" / f"{name}.png", renderer.to_image_plane(((kind == 2) * 255).astype(np.uint8)))
    if conf.speculars:
        highlight = (renderer.specular(hits, T) * gain * renderer.vignette() >= SPECULAR_GT_LEVEL) & (kind == 0)
        write_image(gt / "specular" / f"{name}.png", renderer.to_image_plane((highlight * 255).astype(np.uint8)))


def _write_exposure_gt(gt: Path, conf: PhantomConfig, camera: Camera, exposure_rows: list[dict[str, float]]) -> None:
    """``gt/exposure.json``: the optics, the field stop and each frame's gain and metered brightness."""
    from arthrosplat.io import write_json

    write_json(
        gt / "exposure.json",
        {
            "description": "per-frame auto-exposure gain g and metered brightness b; pixel = "
            "255 * clip(g * vignetting * radiance + noise) ** (1 / gamma)",
            "optics": dataclasses.asdict(conf.optics),
            "field_stop": {
                "cx": camera.cx,
                "cy": camera.cy,
                "radius": conf.optics.field_stop_fraction * min(conf.width, conf.height),
            },
            "frames": exposure_rows,
        },
    )


def _write_transient_gt(
    gt: Path,
    conf: PhantomConfig,
    instrument: InstrumentPath | None,
    instrument_rows: list[dict[str, Any]],
    debris: Debris | None,
    blur_kernels: dict[int, np.ndarray],
) -> dict[str, str]:
    """The JSON ground truth of the optional transients; returns their entries of the summary's ``files``."""
    from arthrosplat.io import write_json

    files: dict[str, str] = {}
    if instrument is not None:
        write_json(
            gt / "instrument.json",
            {
                "description": "per frame the instrument's capsule in the world frame: axis from tip to base "
                "(mm) and radius; the union over frames is its swept volume",
                "unit": "mm",
                "radius_mm": instrument.radius_mm,
                "frames": instrument_rows,
            },
        )
        files.update(instrument="gt/instrument/%06d.png", instrument_json="gt/instrument.json")
    if debris is not None:
        write_json(
            gt / "debris.json",
            {
                "description": "floating spheres: centre at time t = centre + velocity * t (world mm, s); "
                "kind 0 bubble, 1 tissue fragment",
                "unit": "mm",
                "particles": [
                    {"centre": c.tolist(), "velocity": v.tolist(), "radius": float(r), "kind": int(k)}
                    for c, v, r, k in zip(debris.centres, debris.velocities, debris.radii, debris.kinds)
                ],
            },
        )
        files.update(debris="gt/debris/%06d.png", debris_json="gt/debris.json")
    if conf.speculars:
        files.update(specular="gt/specular/%06d.png")
    if conf.blurred_frames:
        write_json(
            gt / "blurred_frames.json",
            {
                "description": "frames blurred by camera shake during the exposure (linear kernel, px)",
                "frames": sorted(blur_kernels),
                "kernel_length_px": {str(k): float(v.shape[0]) for k, v in sorted(blur_kernels.items())},
            },
        )
        files.update(blurred_frames="gt/blurred_frames.json")
    return files


def _motion_summary(trajectory: ScopeTrajectory, depth_stats: list[float]) -> dict[str, Any]:
    """Path length and extent of the scope tip (mm), total view rotation (degrees), clearance and
    the median of the frames' median depths (mm), and which draw of the motion was accepted."""
    tips = trajectory.tips
    axes = trajectory.T_world_cam[:, :3, 2]
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axes[1:], axes[:-1]), -1.0, 1.0)))
    return {
        "path_length_mm": float(np.linalg.norm(np.diff(tips, axis=0), axis=1).sum()),
        "extent_mm": float(np.linalg.norm(tips.max(axis=0) - tips.min(axis=0))),
        "view_rotation_deg": float(turn.sum()),
        "min_clearance_mm": float(trajectory.clearance_mm.min()),
        "median_depth_mm": float(np.median(depth_stats)),
        "draw": trajectory.attempt,
        "amplitude_scale": trajectory.amplitude_scale,
    }


_PLY_VERTEX = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")])
_PLY_FACE = np.dtype([("count", "u1"), ("vertex_indices", "<i4", (3,)), ("label", "u1")])


def _ply_header(vertex_count: int, face_count: int) -> bytes:
    return (
        "ply\nformat binary_little_endian 1.0\n"
        "comment arthrosplat phantom knee cavity, world frame, millimetres\n"
        "comment face label = part id, names in labels.json; normals point into the cavity\n"
        f"element vertex {vertex_count}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {face_count}\n"
        "property list uchar int vertex_indices\nproperty uchar label\nend_header\n"
    ).encode("ascii")


def write_mesh_ply(
    path: Path, vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray, vertex_normals: np.ndarray
) -> None:
    """Binary little-endian PLY, atomically: vertices ``x y z`` (float64, mm) with ``nx ny nz``
    (float32, into the cavity); faces ``vertex_indices`` (uchar count, int32) and ``label``
    (uchar part id). Written with numpy (plyfile encodes list properties row by row: 6 s here)."""
    from arthrosplat.io import write_bytes_atomic

    vertex = np.empty(len(vertices), dtype=_PLY_VERTEX)
    vertex["x"], vertex["y"], vertex["z"] = np.asarray(vertices, dtype=np.float64).T
    vertex["nx"], vertex["ny"], vertex["nz"] = np.asarray(vertex_normals, dtype=np.float32).T
    face = np.empty(len(faces), dtype=_PLY_FACE)
    face["count"] = 3
    face["vertex_indices"] = faces
    face["label"] = face_labels
    write_bytes_atomic(path, _ply_header(len(vertex), len(face)) + vertex.tobytes() + face.tobytes())


def _read_mesh_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(vertices [V, 3], faces [F, 3], labels [F])`` of a PLY with a per-face ``label``.

    Our own layout is read straight into numpy; any other PLY (re-saved by another tool) goes
    through plyfile.
    """
    from plyfile import PlyData

    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if end > 0:
        header = data[: end + len(b"end_header\n")]
        counts = [
            int(line.split()[2])
            for line in header.decode("ascii", "replace").splitlines()
            if line.startswith("element ")
        ]
        if len(counts) == 2 and header == _ply_header(*counts):
            body = memoryview(data)[len(header) :]
            vertex = np.frombuffer(body, dtype=_PLY_VERTEX, count=counts[0])
            face = np.frombuffer(body[vertex.nbytes :], dtype=_PLY_FACE, count=counts[1])
            vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
            return vertices, face["vertex_indices"].astype(np.int64), face["label"].astype(np.int64)
    ply = PlyData.read(str(path))
    vertex = ply["vertex"]
    face = ply["face"]
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    return vertices, np.stack(face["vertex_indices"]).astype(np.int64), np.asarray(face["label"], dtype=np.int64)


def generate_or_reuse(out: str | Path, conf: PhantomConfig) -> tuple[dict[str, Any], bool]:
    """``generate`` unless ``out`` already holds the phantom of exactly ``conf``.

    ``phantom.json`` is written last, so its presence with an equal configuration means the
    phantom is complete. Returns ``(summary, reused)``.
    """
    import json

    from arthrosplat.io import read_json

    record = Path(out) / "phantom.json"
    if record.is_file():
        try:
            summary = read_json(record, "phantom summary")
        except ArthrosplatError:
            summary = None
        if isinstance(summary, dict) and summary.get("config") == json.loads(json.dumps(conf.to_dict())):
            return summary, True
    return generate(out, conf), False


def load_gt_mesh(gt_dir: str | Path):
    """Read a phantom's ``gt/mesh.ply`` and ``gt/labels.json``.

    Returns ``(mesh, face_labels, names)``: a ``trimesh.Trimesh`` in world millimetres (faces
    wound with normals into the cavity), ``face_labels [F]`` int64 part ids and ``names`` part id →
    name (0 = "none").
    """
    import trimesh

    from arthrosplat.io import read_json

    gt_dir = Path(gt_dir)
    path = gt_dir / "mesh.ply"
    if not path.is_file():
        raise ArthrosplatError(f"ground-truth mesh not found: {path}")
    try:
        vertices, faces, labels = _read_mesh_ply(path)
    except (KeyError, ValueError, OSError, IndexError) as exc:
        raise ArthrosplatError(f"ground-truth mesh {path} is unreadable: {exc}") from None
    names = {int(k): str(v) for k, v in read_json(gt_dir / "labels.json", "phantom labels").items()}
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return mesh, labels, names
