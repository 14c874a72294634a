"""What the phantom renders: :class:`PhantomConfig` and the scope's :class:`Optics`.

Each option of ``arthrosplat phantom`` is declared once, as ``arthrosplat.options.flag`` metadata on
the field it sets (``phantom/cli.py`` adds them to the parser). Only the standard library is
imported, so the command's ``--help`` does not load the renderer. A configuration is checked when
it is built (``ConfigError`` naming the first unusable setting); :meth:`PhantomConfig.validate`
adds the check against this machine's memory.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from arthrosplat.options import ConfigError, flag

#: The scope motions (``phantom/motion.py`` draws them; the order seeds each motion's draw).
MOTIONS = ("common", "pivot", "inout", "roll", "approach", "orbit", "far")
#: Texture options of ``PhantomConfig.texture`` (``phantom/texture.py``).
TEXTURES = ("none", "fine")
#: Options of ``PhantomConfig.tissue_colours`` (``phantom/tissue_colours.py``).
TISSUE_COLOURS = ("distinct", "similar")
#: Largest image side the phantom renders, pixels.
MAX_SIDE = 16384
#: Memory per pixel while one frame renders (rays, hits, motion-blur samples: about 260 bytes measured
#: at 768x640) and per pixel and frame kept until the sequence is written (about 8 measured), bytes.
RENDER_BYTES_PER_PIXEL = 300
KEPT_BYTES_PER_PIXEL = 10


@dataclass(frozen=True)
class Optics:
    """The scope's field stop, light and sensor (all recorded in ``gt/exposure.json``).

    Vignetting multiplies the image by ``1 - vignetting_r2·ρ² - vignetting_r4·ρ⁴`` with ``ρ`` the
    distance from the image centre over the field-stop radius. The light sits ``light_offset_mm``
    below the lens (camera +y), emits ``∝ cos(angle to the optical axis) ** spot_exponent`` and
    falls off as 1/r². Noise is Poisson–Gaussian on the linear signal in [0, 1]:
    ``σ² = shot_noise · x + read_noise²``.
    """

    fov_deg: float = 80.0
    field_stop_fraction: float = 0.49  # radius / min(width, height)
    light_power: float = 120.0
    light_offset_mm: float = 0.8
    spot_exponent: float = 2.0
    ambient: float = 0.04
    vignetting_r2: float = 0.22
    vignetting_r4: float = 0.18
    exposure_target: float = 0.24  # mean linear brightness auto exposure steers towards
    exposure_rate: float = 0.25  # fraction of the log-gain error corrected per frame
    shot_noise: float = 4e-4
    read_noise: float = 2e-3
    gamma: float = 2.2


@dataclass(frozen=True)
class PhantomConfig:
    """What to render (validated on construction: :class:`~arthrosplat.options.ConfigError`).

    Attributes:
        frames: number of frames (≥ 2).
        width, height: image size in pixels (even, ≥ 32: H.264 needs even sizes).
        fps: frame rate; frame ``i`` is taken at ``i / fps`` seconds.
        motion: scope motion, ``common`` (clinical mix), ``pivot`` (about the portal), ``inout``
            (along the shaft) or ``roll`` (about the shaft; the 30° oblique sweeps the view).
        seed: seeds the motion draw and the sensor noise; the anatomy and its textures are the
            same for every seed (one physical knee).
        motion_blur: average ``generator.MOTION_BLUR_SAMPLES`` renders over the exposure (``shutter`` of
            the frame interval, centred on the frame time, which the GT pose describes).
        shutter: exposure time as a fraction of the frame interval (motion blur only).
        view_angle_deg: the arthroscope's oblique viewing angle.
        margin_mm: minimum distance from the scope tip to any tissue.
        voxel_mm: marching-cubes grid spacing of the knee mesh.
        distortion: OpenCV lens distortion ``k1 k2 p1 p2 [k3]`` of the rendered frames (empty:
            ideal pinhole, the default). With it, ``camera.json`` carries the coefficients and
            every ground-truth map is in the distorted frames' pixel grid.
        optics: field stop, light, vignetting, exposure and noise parameters.
        instruments: render a metal instrument entering and leaving the view in front of the
            tissue (``gt/instrument/``, ``gt/instrument.json``: its per-frame pose).
        speculars: a wetter film (``generator.SPECULAR_SCALE`` × every material's specular strength) and the
            ground-truth highlight masks ``gt/specular/``.
        debris: number of floating debris particles and bubbles (``gt/debris/``, ``gt/debris.json``).
        blurred_frames: fraction of frames blurred by camera shake (``gt/blurred_frames.json``).
        texture: ``none`` (the base textures) or ``fine``: high-contrast detail at 1–3 px
            (vessels, fibrillation, villi, fat lobules; ``texture.py``), the same for every seed.
        tissue_colours: ``distinct`` (the default albedos) or ``similar``: ligaments, synovium and
            fat pad share one texture and tone, a few ΔE apart (``tissue_colours.py``).
        See ``phantom/transient.py`` and ``phantom/texture.py``; all off by default.
    """

    frames: int = field(default=200, metadata=flag("--frames", "number of frames (default: %(default)s)"))
    width: int = field(
        default=384, metadata=flag("--width", "image width in pixels, even (default: %(default)s)", unit="px")
    )
    height: int = field(
        default=320, metadata=flag("--height", "image height in pixels, even (default: %(default)s)", unit="px")
    )
    fps: float = field(default=25.0, metadata=flag("--fps", "frame rate (default: %(default)s)", unit="1/s"))
    motion: str = field(
        default="common",
        metadata=flag(
            "--motion",
            "scope motion through the portal: common (clinical mix), pivot (about the "
            "portal), inout (along the shaft), roll (about the shaft); scripted at the ACL: approach "
            "(advancing on it), orbit (around it, looking away and back); far (withdrawn to the portal, "
            "looking across the joint at tissue 40-60 mm away for most of the pass) (default: %(default)s)",
            choices=MOTIONS,
        ),
    )
    seed: int = field(
        default=0, metadata=flag("--seed", "seed of the motion and the sensor noise (default: %(default)s)")
    )
    motion_blur: bool = field(
        default=False,
        metadata=flag("--motion-blur", "blur each frame over half a frame interval of scope motion (5x slower)"),
    )
    shutter: float = 0.5
    view_angle_deg: float = 30.0
    margin_mm: float = 3.0
    voxel_mm: float = 0.4
    distortion: tuple[float, ...] = ()  # ``--distortion K1,K2,P1,P2[,K3]``: parsed by ``phantom/cli.py``
    optics: Optics = field(default_factory=Optics)
    instruments: bool = field(
        default=False,
        metadata=flag(
            "--instruments",
            "a metal instrument enters and leaves the view in front of the tissue "
            "(gt/instrument/ masks, gt/instrument.json per-frame pose)",
        ),
    )
    speculars: bool = field(
        default=False,
        metadata=flag("--speculars", "a wetter film with stronger highlights, and their masks in gt/specular/"),
    )
    debris: int = field(
        default=0,
        metadata=flag(
            "--debris",
            "N floating debris particles and bubbles (gt/debris/ masks) (default: %(default)s)",
            metavar="N",
        ),
    )
    blurred_frames: float = field(
        default=0.0,
        metadata=flag(
            "--blurred-frames",
            "blur this fraction of the frames by camera shake (gt/blurred_frames.json) (default: %(default)s)",
            metavar="FRACTION",
            unit="share",
        ),
    )
    texture: str = field(
        default="none",
        metadata=flag(
            "--texture",
            "tissue detail: none (smooth base textures) or fine (high-contrast vessels, "
            "fibrillation, villi, fat lobules at 1-3 px) (default: %(default)s)",
            choices=TEXTURES,
        ),
    )
    tissue_colours: str = field(
        default="distinct",
        metadata=flag(
            "--tissue-colours",
            "distinct (each tissue its own colour) or similar: ligaments, synovium and fat pad share one "
            "texture and tone, a few CIE dE apart (a harder annotation test) (default: %(default)s)",
            choices=TISSUE_COLOURS,
        ),
    )

    def __post_init__(self) -> None:
        """Raise ``ConfigError`` naming the first unusable setting."""
        if self.motion not in MOTIONS:
            raise ConfigError(f"unknown motion {self.motion!r}; choose one of {', '.join(MOTIONS)}")
        if self.texture not in TEXTURES:
            raise ConfigError(f"unknown texture {self.texture!r}; choose one of {', '.join(TEXTURES)}")
        if self.tissue_colours not in TISSUE_COLOURS:
            raise ConfigError(
                f"unknown tissue colours {self.tissue_colours!r}; choose one of {', '.join(TISSUE_COLOURS)}"
            )
        if self.frames < 2:
            raise ConfigError(f"frames must be at least 2, got {self.frames}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if value < 32 or value > MAX_SIDE or value % 2:
                raise ConfigError(f"{name} must be an even number of pixels within 32..{MAX_SIDE}, got {value}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"fps must be positive, got {self.fps}")
        if not 0.0 < self.shutter <= 1.0:
            raise ConfigError(f"shutter must be in (0, 1], got {self.shutter}")
        if not 0.1 <= self.voxel_mm <= 2.0:
            raise ConfigError(f"voxel_mm must be within 0.1–2 mm, got {self.voxel_mm}")
        if len(self.distortion) not in (0, 4, 5):
            raise ConfigError(
                f"distortion takes 4 or 5 OpenCV coefficients (k1 k2 p1 p2 [k3]), got {len(self.distortion)}"
            )
        if not 0 <= self.debris <= 500:
            raise ConfigError(f"debris takes 0–500 particles, got {self.debris}")
        if not 0.0 <= self.blurred_frames <= 0.5:
            raise ConfigError(f"blurred_frames is a fraction of the frames within 0–0.5, got {self.blurred_frames}")
        if any(abs(c) > 1.0 for c in self.distortion):
            raise ConfigError(f"distortion coefficients beyond ±1 are not a mild lens: {self.distortion}")

    def validate(self) -> None:
        """Refuse a phantom this machine's memory cannot hold (``ArthrosplatError``); the settings
        themselves were checked when the configuration was built."""
        from arthrosplat.resources import check_memory

        pixels = self.width * self.height
        check_memory(
            pixels * (RENDER_BYTES_PER_PIXEL + self.frames * KEPT_BYTES_PER_PIXEL),
            f"a {self.frames}-frame phantom at {self.width}x{self.height}",
            "lower --width/--height or --frames",
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
