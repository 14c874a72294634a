"""Camera intrinsics (pinhole, OpenCV or OpenCV-fisheye distortion) and the calibration files users have.

:meth:`Camera.load` is the one entry point: our ``camera.json`` (distortion as a list or as named
coefficients, ``distortion_model`` honoured), OpenCV ``cv::FileStorage`` calibrations (YAML / XML
with ``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``) and COLMAP
``cameras.txt`` / ``cameras.bin`` (or a model folder holding one). Every reader ends in the same
strict validation (:meth:`Camera.from_dict`), whose refusals name the file, the key and the fix.
Formats: ``docs/formats.md``.

Conventions (see ``docs/conventions.md``): OpenCV axes (x right, y down, z forward); a pixel
with column ``c`` and row ``r`` covers ``[c, c+1) × [r, r+1)`` and its centre is at
``(c + 0.5, r + 0.5)``. ``cx, cy`` are given in that continuous frame, so resizing an image
by a factor ``s`` scales ``fx, fy, cx, cy`` by ``s`` exactly. OpenCV functions that address
pixels by integer index (remap, undistort maps, optical flow) put pixel centres at integers:
hand them :meth:`Camera.K_opencv` and add 0.5 to the pixel positions they return.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_json, write_json

log = logging.getLogger(__name__)

#: ``--camera auto`` (and a manifest's camera ``auto``): no calibration file; the slam stage
#: self-calibrates the focal length (docs/slam.md, "--camera auto").
AUTO_CAMERA = "auto"

_REQUIRED_KEYS = ("width", "height", "fx", "fy", "cx", "cy")

#: The lens models: none, OpenCV's (Brown–Conrady: k1 k2 p1 p2 [k3 [k4 k5 k6]]) and OpenCV's
#: fisheye (equidistant, k1..k4 on the angle: ``cv2.fisheye``).
DISTORTION_MODELS = ("pinhole", "opencv", "fisheye")
#: Names other tools give the same models (ROS ``camera_info``, Kalibr).
_MODEL_ALIASES = {
    "plumb_bob": "opencv",
    "radtan": "opencv",
    "rational_polynomial": "opencv",
    "none": "pinhole",
    "equidistant": "fisheye",
    "opencv_fisheye": "fisheye",
    "kannala_brandt": "fisheye",
}
#: Coefficient names in OpenCV's order, per model; a named-coefficient dict may leave trailing ones out (0).
_COEFFICIENTS = {"opencv": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "fisheye": ("k1", "k2", "k3", "k4")}
_LENGTHS = {"opencv": (4, 5, 8), "fisheye": (4,)}
#: How far the principal point may sit outside the image, as a share of its size (cropped sensors
#: put it off-centre, never this far).
_PRINCIPAL_POINT_MARGIN = 0.25
# The widest field of view a focal length may imply across the image, degrees: a pinhole (rectilinear)
# lens cannot reach 180°, and the widest fisheye scopes stay well under 300° (angle = radius / f).
_MAX_PINHOLE_FOV_DEG = 170.0
_MAX_FISHEYE_FOV_DEG = 300.0
#: Least share of the undistorted field of view whose rays land inside the input: below it the
#: coefficients map the picture to (almost) nothing.
_MIN_COVERED_FRACTION = 0.25

#: COLMAP camera models that map onto ours: name → (our model, parameter layout).
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("pinhole", ("f", "cx", "cy")),
    "PINHOLE": ("pinhole", ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": ("opencv", ("f", "cx", "cy", "k1")),
    "RADIAL": ("opencv", ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": ("opencv", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "FULL_OPENCV": ("opencv", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "OPENCV_FISHEYE": ("fisheye", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
}
_OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera at one resolution, with an optional lens model.

    ``distortion``: the coefficients of ``distortion_model`` in OpenCV's order — ``"opencv"``:
    ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``, empty for an ideal pinhole; ``"fisheye"``:
    ``(k1, k2, k3, k4)`` of ``cv2.fisheye``, the equidistant projection
    ``θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` (not a pinhole even with zeros).
    Coefficients act on normalised image coordinates, so they hold at every resolution.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=())
    distortion_model: str = "opencv"

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]`` float64, pixel centres at +0.5."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_opencv(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]`` for OpenCV's integer pixel centres (``cx - 0.5, cy - 0.5``)."""
        K = self.K
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K

    @property
    def has_distortion(self) -> bool:
        """Whether the lens differs from an ideal pinhole (a fisheye does even with zero coefficients)."""
        return self.is_fisheye or any(abs(c) > 0.0 for c in self.distortion)

    @property
    def is_fisheye(self) -> bool:
        return self.distortion_model == "fisheye"

    def resized(self, width: int, height: int) -> Camera:
        """The same camera seen at another resolution (intrinsics scaled per axis)."""
        sx = width / self.width
        sy = height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self.cx * sx,
            cy=self.cy * sy,
        )

    def without_distortion(self) -> Camera:
        return replace(self, distortion=(), distortion_model="opencv")

    def fov_degrees(self) -> tuple[float, float]:
        """Horizontal and vertical field of view of the full image, in degrees."""
        return (
            math.degrees(2 * math.atan(self.width / (2 * self.fx))),
            math.degrees(2 * math.atan(self.height / (2 * self.fy))),
        )

    def pixel_rays(self) -> np.ndarray:
        """Camera-frame ray directions through every pixel centre, ``[H, W, 3]`` float64, z = 1."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1)

    def project_rays(self, rays: np.ndarray) -> np.ndarray:
        """Camera-frame rays ``[N, 3]`` (z > 0) → pixel positions ``[N, 2]`` float64 through the lens model.

        Pixel centres at +0.5 (``docs/conventions.md``); ``cv2.projectPoints`` or
        ``cv2.fisheye.projectPoints`` do the distortion.
        """
        import cv2

        rays = np.ascontiguousarray(np.asarray(rays, dtype=np.float64).reshape(-1, 1, 3))
        if len(rays) == 0:
            return np.zeros((0, 2))
        zero = np.zeros(3)
        if self.is_fisheye:
            projected, _ = cv2.fisheye.projectPoints(rays, zero, zero, self.K, np.asarray(self.distortion))
        else:
            projected, _ = cv2.projectPoints(rays, zero, zero, self.K, np.asarray(self.distortion, dtype=np.float64))
        return projected.reshape(-1, 2).astype(np.float64)

    def undistort_pixels(self, uv: np.ndarray, new_K: np.ndarray) -> np.ndarray:
        """Pixel positions ``[N, 2]`` of this (distorted) camera → positions ``[N, 2]`` in the pinhole ``new_K``.

        The inverse of :meth:`project_rays`, iterated to 1e-12 (OpenCV's default 5 iterations leave
        ~0.01 px near the corners of a strong lens). Pixel centres at +0.5 on both sides.
        """
        import cv2

        uv = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2))
        if len(uv) == 0:
            return np.zeros((0, 2))
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        coefficients = np.asarray(self.distortion, dtype=np.float64)
        if self.is_fisheye:
            out = cv2.fisheye.undistortPoints(
                uv, self.K, coefficients, R=np.eye(3), P=np.asarray(new_K, np.float64), criteria=criteria
            )
        else:
            # positional: (src, K, D, dst, R, P, criteria)
            out = cv2.undistortPoints(uv, self.K, coefficients, None, None, np.asarray(new_K, np.float64), criteria)
        return out.reshape(-1, 2).astype(np.float64)

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
        if self.distortion:
            data["distortion"] = list(self.distortion)
            if self.distortion_model != "opencv":
                data["distortion_model"] = self.distortion_model
        return data

    @classmethod
    def from_dict(cls, data: Any, source: str = "camera.json", keys: dict[str, str] | None = None) -> Camera:
        """Validate and build; every problem is an ``ArthrosplatError`` naming ``source``, the key and the fix.

        ``data``: ``width``, ``height`` (whole pixels), ``fx``, ``fy``, ``cx``, ``cy`` (pixels, centres
        at +0.5); optional ``distortion`` (a list in OpenCV's order or a dict of named coefficients)
        and ``distortion_model`` (``pinhole``, ``opencv`` — the default —, ``fisheye``). Numbers may
        be JSON numbers or numeric strings, never booleans. Refused besides: a principal point far
        outside the image, distortion that maps the image to (almost) nothing or folds it.
        ``keys`` renames keys in the messages to the names of the file they came from.
        """
        keys = keys or {}

        def name(key: str) -> str:
            return keys.get(key, key)

        if not isinstance(data, dict):
            raise ArthrosplatError(
                f"{source}: expected a JSON object with keys {', '.join(_REQUIRED_KEYS)} (docs/formats.md)"
            )
        missing = [name(key) for key in _REQUIRED_KEYS if key not in data]
        if missing:
            raise ArthrosplatError(f"{source}: missing key(s) {', '.join(missing)} (docs/formats.md)")
        width, height = (_whole_number(data[k], f"{source}: key {name(k)}") for k in ("width", "height"))
        fx, fy, cx, cy = (_number(data[k], f"{source}: key {name(k)}") for k in ("fx", "fy", "cx", "cy"))
        for key, value in (("fx", fx), ("fy", fy)):
            if not value > 0:
                raise ArthrosplatError(
                    f"{source}: key {name(key)} = {value:g} must be a positive focal length in "
                    f"pixels (about width / (2 tan(fov / 2)))"
                )
        for key, value, size in (("cx", cx, width), ("cy", cy, height)):
            low, high = -_PRINCIPAL_POINT_MARGIN * size, (1 + _PRINCIPAL_POINT_MARGIN) * size
            if not low <= value <= high:
                raise ArthrosplatError(
                    f"{source}: key {name(key)} = {value:g} puts the principal point far outside the "
                    f"{width}x{height} image (allowed {low:g}..{high:g}); it is in pixels from the image's "
                    f"{'left' if key == 'cx' else 'top'} edge, near {size / 2:g} for most scopes"
                )
        model, distortion = _distortion(data, source, name)
        for key, focal, size in (("fx", fx, width), ("fy", fy, height)):
            fisheye = model == "fisheye"
            half = (size / 2) / focal if fisheye else math.atan((size / 2) / focal)
            limit = _MAX_FISHEYE_FOV_DEG if fisheye else _MAX_PINHOLE_FOV_DEG
            if 2 * math.degrees(half) > limit:
                raise ArthrosplatError(
                    f"{source}: key {name(key)} = {focal:g} gives a field of view of over {limit:g}° across the "
                    f"{size}-pixel image ({model} model); a focal length is in pixels, about size / (2 tan(fov / 2))"
                )
        camera = cls(width, height, fx, fy, cx, cy, distortion, model)
        if camera.has_distortion:
            camera._check_lens(f"{source}: key {name('distortion')} {list(distortion)} ({model} model)")
        return camera

    def _check_lens(self, what: str) -> None:
        """Refuse coefficients that fold the image or send (almost) all of it outside the input.

        Both are judged inside the disc of diameter ``min(width, height)`` about the principal point
        (where a scope's field stop lies): calibrated polynomials are often meaningless, even
        folding, in the corners, which a scope image never uses.
        """
        radius = 0.5 * min(self.width, self.height)
        for angle in np.linspace(0.0, 2 * np.pi, 16, endpoint=False):
            direction = np.array([math.cos(angle), math.sin(angle)])
            steps = np.linspace(0.0, radius, 129)[:, None] * direction  # undistorted pixel offsets
            rays = np.concatenate([steps / [self.fx, self.fy], np.ones((len(steps), 1))], axis=1)
            along = (self.project_rays(rays) - [self.cx, self.cy]) @ direction
            if not np.all(np.isfinite(along)) or np.any(np.diff(along) <= 0):
                raise ArthrosplatError(
                    f"{what} folds the image (the distorted radius stops growing inside the field of view): "
                    f"check the coefficients' order and sign (OpenCV: k1 k2 p1 p2 k3; fisheye: k1 k2 k3 k4) and "
                    f"that they are for normalised coordinates, not pixels"
                )
        rays = self.without_distortion().pixel_rays()[:: max(1, self.height // 48), :: max(1, self.width // 48)]
        rays = rays.reshape(-1, 3)
        in_disc = np.hypot(rays[:, 0] * self.fx, rays[:, 1] * self.fy) <= radius
        uv = self.project_rays(rays[in_disc])
        inside = (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= self.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= self.height)
        )
        if inside.mean() < _MIN_COVERED_FRACTION:
            raise ArthrosplatError(
                f"{what} maps the image to nothing: only {100 * inside.mean():.0f}% of the undistorted field of "
                f"view sees the input (undistortion would black out the rest); check the coefficients (OpenCV "
                f"order k1 k2 p1 p2 k3, for normalised coordinates), or pass --no-undistort for frames that are "
                f"already undistorted"
            )

    @staticmethod
    def calibration_file(path: str | Path) -> Path:
        """The file :meth:`load` reads for ``path``: ``path`` itself, or a COLMAP model folder's
        ``cameras.bin`` (else ``cameras.txt``). What a run records as its camera input."""
        path = Path(path)
        if not path.is_dir():
            return path
        found = [path / name for name in ("cameras.bin", "cameras.txt") if (path / name).is_file()]
        if not found:
            raise ArthrosplatError(
                f"camera folder {path} holds no COLMAP cameras.bin or cameras.txt; "
                f"pass the calibration file itself (docs/formats.md)"
            )
        return found[0]

    @classmethod
    def load(cls, path: str | Path) -> Camera:
        """Read any supported calibration file (see the module docstring; ``docs/formats.md``).

        ``.json``: our ``camera.json``; ``.yaml`` / ``.yml`` / ``.xml``: OpenCV ``FileStorage``;
        ``cameras.txt`` / ``cameras.bin`` (or a COLMAP model folder holding one): COLMAP.
        """
        path = cls.calibration_file(path)
        if not path.is_file():
            raise ArthrosplatError(
                f"camera file not found: {path} (pass --camera with camera.json, an OpenCV "
                f"calibration .yaml/.xml or COLMAP cameras.txt/.bin)"
            )
        suffix = path.suffix.lower()
        if suffix == ".json":
            return cls.from_dict(read_json(path, "camera file"), source=str(path))
        if suffix in _OPENCV_SUFFIXES:
            return _read_opencv_storage(path)
        if suffix == ".txt":
            return _read_colmap_text(path)
        if suffix == ".bin":
            return _read_colmap_binary(path)
        raise ArthrosplatError(
            f"camera file {path}: unknown format {suffix or '(no suffix)'}; use camera.json, an "
            f"OpenCV calibration (.yaml, .yml, .xml) or COLMAP cameras.txt / cameras.bin"
        )

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())


def load_camera(path: str | Path) -> Camera:
    """:meth:`Camera.load`: any supported calibration file → :class:`Camera` (native resolution)."""
    return Camera.load(path)


# --- validation helpers ---------------------------------------------------------------------------


def _number(value: Any, what: str) -> float:
    """A finite float from a JSON number or numeric string; booleans are refused (``True`` is not 1.0)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
        shown = json.dumps(value) if isinstance(value, (bool, list, dict, type(None))) else repr(value)
        raise ArthrosplatError(f"{what} = {shown} is not a number; write a plain number, e.g. 512.0")
    try:
        number = float(value)
    except ValueError:
        raise ArthrosplatError(f"{what} = {value!r} is not a number; write a plain number, e.g. 512.0") from None
    if not math.isfinite(number):
        raise ArthrosplatError(f"{what} = {value!r} is not finite; write a plain number, e.g. 512.0")
    return number


def _whole_number(value: Any, what: str) -> int:
    number = _number(value, what)
    if not number.is_integer() or number <= 0:
        raise ArthrosplatError(
            f"{what} = {value!r} must be a whole, positive number of pixels (the input's frame size, e.g. 1920)"
        )
    return int(number)


def _distortion(data: dict[str, Any], source: str, name) -> tuple[str, tuple[float, ...]]:
    """``(model, coefficients)`` from ``distortion`` and ``distortion_model``."""
    raw_model = data.get("distortion_model", None)
    if raw_model is None:
        model = "opencv"
    elif not isinstance(raw_model, str):
        raise ArthrosplatError(
            f"{source}: key {name('distortion_model')} must be one of {', '.join(DISTORTION_MODELS)}, got {raw_model!r}"
        )
    else:
        model = _MODEL_ALIASES.get(raw_model.strip().lower(), raw_model.strip().lower())
        if model not in DISTORTION_MODELS:
            raise ArthrosplatError(
                f"{source}: key {name('distortion_model')} = {raw_model!r} is not a lens model "
                f"arthrosplat knows; use one of {', '.join(DISTORTION_MODELS)}"
            )
    raw = data.get("distortion")
    key = name("distortion")
    if raw is None or (isinstance(raw, (list, tuple, dict)) and len(raw) == 0):
        # A fisheye lens without coefficients is still the equidistant projection, not a pinhole;
        # a pinhole is held as the OpenCV model without coefficients (one way to say "no lens").
        return ("fisheye", (0.0,) * 4) if model == "fisheye" else ("opencv", ())
    if model == "pinhole":
        values = raw.values() if isinstance(raw, dict) else raw
        if any(_number(v, f"{source}: key {key}") != 0.0 for v in values):
            raise ArthrosplatError(
                f"{source}: key {name('distortion_model')} is pinhole but {key} has non-zero "
                f"coefficients; drop one of them, or set the model to opencv or fisheye"
            )
        return "opencv", ()
    names = _COEFFICIENTS[model]
    if isinstance(raw, dict):
        unknown = [k for k in raw if k not in names]
        if unknown:
            raise ArthrosplatError(
                f"{source}: key {key} has unknown coefficient(s) {', '.join(map(str, unknown))} "
                f"for the {model} model; use {', '.join(names)}"
            )
        last = max(names.index(k) for k in raw)
        length = min(n for n in _LENGTHS[model] if n > last)
        coefficients = tuple(_number(raw.get(k, 0.0), f"{source}: key {key}.{k}") for k in names[:length])
    elif isinstance(raw, (list, tuple)):
        coefficients = tuple(_number(v, f"{source}: key {key}[{i}]") for i, v in enumerate(raw))
        if len(coefficients) not in _LENGTHS[model]:
            expected = " or ".join(map(str, _LENGTHS[model]))
            raise ArthrosplatError(
                f"{source}: key {key} must have {expected} coefficients for the {model} model "
                f"({', '.join(names)}), got {len(coefficients)}"
            )
    else:
        raise ArthrosplatError(
            f"{source}: key {key} must be a list of coefficients or an object of named ones "
            f"({', '.join(names)}), got {json.dumps(raw)}"
        )
    return model, coefficients


# --- other tools' calibration files ---------------------------------------------------------------


def _read_opencv_storage(path: Path) -> Camera:
    """An OpenCV ``FileStorage`` calibration (what ``cv2.calibrateCamera`` users save) → :class:`Camera`.

    ``camera_matrix`` (3x3), ``distortion_coefficients`` (optional), ``image_width``,
    ``image_height``; the model from ``distortion_model`` (a string) or the OpenCV sample's
    ``fisheye_model`` (non-zero: fisheye). OpenCV puts pixel centres at integers: ``cx, cy`` get +0.5.
    """
    import cv2

    try:
        data, (matrix, distortion) = _opencv_storage_fields(path)
    except (cv2.error, SystemError) as exc:  # the parser's cv2.error arrives wrapped in a SystemError
        cause = exc.__cause__ or exc.__context__ or exc
        reason = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise ArthrosplatError(
            f"camera file {path} is not a readable OpenCV FileStorage YAML/XML ({reason}); "
            f"write it with cv2.FileStorage (YAML files start with %YAML:1.0)"
        ) from None
    keys = {
        "width": "image_width",
        "height": "image_height",
        "fx": f"{matrix}[0][0]",
        "fy": f"{matrix}[1][1]",
        "cx": f"{matrix}[0][2]",
        "cy": f"{matrix}[1][2]",
        "distortion": distortion,
    }
    return Camera.from_dict(data, source=str(path), keys=keys)


#: An OpenCV stereo calibration's left camera (``cv2.stereoCalibrate`` users' ``M1``, ``D1``; the right
#: one is ``M2``, ``D2``): what a monocular run of the left view needs.
_STEREO_LEFT = ("M1", "D1")


def _stereo_left_camera(storage: Any, path: Path) -> tuple[str, str]:
    """The keys of a stereo calibration's left camera; refused without the image size (one view's,
    which the file cannot imply: side-by-side videos are twice as wide)."""
    if storage.getNode("image_width").empty() or storage.getNode("image_height").empty():
        raise ArthrosplatError(
            f"{path} is an OpenCV stereo calibration (left camera {_STEREO_LEFT[0]}, {_STEREO_LEFT[1]}; right M2, "
            f"D2) without the image size; add image_width and image_height of one view (e.g. 1280 and 1024 for "
            f"the left half of a 2560x1024 side-by-side video) and give the left view's frames, or convert a "
            f"shipped sample with benchmarks/real_data.py (docs/real.md)"
        )
    log.warning("camera file %s: a stereo calibration; using its left camera (%s, %s)", path, *_STEREO_LEFT)
    return _STEREO_LEFT


def _opencv_storage_fields(path: Path) -> tuple[dict[str, Any], tuple[str, str]]:
    """The calibration's values under our ``camera.json`` keys (cx, cy already +0.5), and the file's
    names of the camera matrix and the distortion (``camera_matrix``, or a stereo file's ``M1``)."""
    import cv2

    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not storage.isOpened():
            raise ArthrosplatError(f"camera file {path} cannot be opened as an OpenCV FileStorage YAML/XML")
        matrix_key, distortion_key = "camera_matrix", "distortion_coefficients"
        if storage.getNode(matrix_key).empty() and not storage.getNode(_STEREO_LEFT[0]).empty():
            matrix_key, distortion_key = _stereo_left_camera(storage, path)
        node = storage.getNode(matrix_key)
        K = node.mat() if node.isMap() or node.isSeq() else None
        if K is None or K.shape != (3, 3):
            raise ArthrosplatError(
                f"{path}: key {matrix_key} is missing or not a 3x3 matrix "
                f"(an OpenCV calibration: camera_matrix, distortion_coefficients, "
                f"image_width, image_height)"
            )
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
            raise ArthrosplatError(
                f"{path}: key {matrix_key} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}"
            )
        data: dict[str, Any] = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5}
        for key, ours in (("image_width", "width"), ("image_height", "height")):
            size = storage.getNode(key)
            if not size.empty():
                data[ours] = size.real() if size.isReal() or size.isInt() else size.string()
        node = storage.getNode(distortion_key)
        if not node.empty():
            coefficients = node.mat()
            data["distortion"] = [] if coefficients is None else coefficients.ravel().tolist()
        model = storage.getNode("distortion_model")
        if not model.empty():
            data["distortion_model"] = model.string()
        elif not storage.getNode("fisheye_model").empty() and storage.getNode("fisheye_model").real() != 0:
            data["distortion_model"] = "fisheye"
        return data, (matrix_key, distortion_key)
    finally:
        storage.release()


def _colmap_camera(path: Path, where: str, model_name: str, width: Any, height: Any, params: list[float]) -> Camera:
    """One COLMAP camera → :class:`Camera`. COLMAP's pixel centres are at +0.5 like ours: no shift."""
    if model_name not in _COLMAP_MODELS:
        raise ArthrosplatError(
            f"{path}: {where} uses the COLMAP model {model_name}, which arthrosplat does not "
            f"read; calibrate with one of {', '.join(_COLMAP_MODELS)}"
        )
    model, layout = _COLMAP_MODELS[model_name]
    if len(params) != len(layout):
        raise ArthrosplatError(
            f"{path}: {where}: {model_name} has {len(layout)} parameters ({' '.join(layout)}), got {len(params)}"
        )
    values = dict(zip(layout, params))
    focal_x, focal_y = (values["f"], values["f"]) if "f" in values else (values["fx"], values["fy"])
    coefficients = [values.get(k, 0.0) for k in _COEFFICIENTS.get(model, ())]
    if model == "opencv":
        coefficients = coefficients[: 8 if "k4" in values else (5 if "k3" in values else 4)]
    data = {
        "width": width,
        "height": height,
        "fx": focal_x,
        "fy": focal_y,
        "cx": values["cx"],
        "cy": values["cy"],
        "distortion_model": model,
        "distortion": coefficients,
    }
    keys = {k: f"{where} {k}" for k in ("width", "height", "fx", "fy", "cx", "cy")}
    keys["distortion"] = f"{where} distortion parameters"
    return Camera.from_dict(data, source=str(path), keys=keys)


def _only_camera(path: Path, cameras: list[Camera]) -> Camera:
    if not cameras:
        raise ArthrosplatError(
            f"{path} holds no camera; export the model with COLMAP (one camera: CAMERA_ID MODEL "
            f"WIDTH HEIGHT PARAMS...) or pass another calibration file"
        )
    if len(cameras) > 1 and any(c != cameras[0] for c in cameras[1:]):
        raise ArthrosplatError(
            f"{path} holds {len(cameras)} different cameras; keep only the one that took this "
            f"input (one line in cameras.txt)"
        )
    return cameras[0]


def _read_colmap_text(path: Path) -> Camera:
    """COLMAP ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line, ``#`` comments."""
    cameras = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise ArthrosplatError(f"camera file {path} is not a COLMAP cameras.txt (not text)") from None
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 4:
            raise ArthrosplatError(f"{path}:{number}: a COLMAP camera line is CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        where = f"line {number}"
        params = [_number(v, f"{path}: {where} parameter {i + 1}") for i, v in enumerate(fields[4:])]
        cameras.append(_colmap_camera(path, where, fields[1].upper(), fields[2], fields[3], params))
    return _only_camera(path, cameras)


def _read_colmap_binary(path: Path) -> Camera:
    """COLMAP ``cameras.bin``: uint64 count, then per camera int32 id, int32 model, uint64 width, height,
    float64 params (as many as the model has; pycolmap's model table says how many)."""
    import pycolmap

    data = path.read_bytes()
    cameras, offset = [], 8
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        for number in range(count):
            camera_id, model_id, width, height = struct.unpack_from("<iiQQ", data, offset)
            offset += 24
            # pycolmap's enum accepts any integer (as ``CameraModelId.???``), so the id is checked by value.
            known = {int(m.value): m for m in pycolmap.CameraModelId.__members__.values() if m.name != "INVALID"}
            if model_id not in known:
                raise ArthrosplatError(
                    f"{path}: camera {number + 1} has an unknown COLMAP model id {model_id}; is it a cameras.bin?"
                )
            model = known[model_id]
            size = len(pycolmap.Camera.create_from_model_id(camera_id, model, 1.0, 1, 1).params)
            params = list(struct.unpack_from(f"<{size}d", data, offset))
            offset += 8 * size
            cameras.append(_colmap_camera(path, f"camera {camera_id}", model.name, width, height, params))
    except struct.error:
        raise ArthrosplatError(f"camera file {path} is truncated or not a COLMAP cameras.bin") from None
    if offset != len(data):
        raise ArthrosplatError(
            f"camera file {path} has {len(data) - offset} bytes after its cameras; is it a COLMAP cameras.bin?"
        )
    return _only_camera(path, cameras)
