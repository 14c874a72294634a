"""Per-frame masks from the user (``--masks DIR``): pixels that no stage may learn from.

An instrument, a burned-in overlay or anything else the user marks: PNGs named like the frames
(the input image's name for an image folder, else ``%06d.png`` by input frame index), grey ≤ 127 =
ignore, brighter = use, at the input's native resolution. Ingest warps each exactly as it warps the
frames and stores it as ``RUN/masks/%06d.png`` (255 use, 0 ignore); frames without a mask file
are used whole. Tracking, depth and training read them with :func:`load_ignore_masks`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.errors import ArthrosplatError

if TYPE_CHECKING:
    from arthrosplat.ingest.rectify import Rectifier
    from arthrosplat.ingest.source import FrameSource
    from arthrosplat.run import RunPaths

MASKS_DIR = "masks"


def masks_dir(paths: RunPaths) -> Path:
    """``RUN/masks``: the stored per-frame masks."""
    return paths.root / MASKS_DIR


def _candidates(source: FrameSource, index: int) -> list[str]:
    names = [f"{index:06d}.png"]
    if source.kind == "images":
        names.insert(0, Path(source.files[index].name).with_suffix(".png").name)
    return names


def match_user_masks(folder: str, source: FrameSource, indices: np.ndarray) -> list[tuple[int, Path]]:
    """The user's mask file of each input frame in ``indices [N]`` that has one: ``(index, path)``.

    Ingest calls it before anything in the run folder changes, so a wrong ``--masks`` removes nothing.

    Raises:
        ArthrosplatError: ``folder`` is not a folder or holds no mask for any selected frame.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ArthrosplatError(f"--masks {folder} is not a folder (PNGs named like the frames, 0 = ignore)")
    found = []
    for index in indices:
        path = next((root / n for n in _candidates(source, int(index)) if (root / n).is_file()), None)
        if path is not None:
            found.append((int(index), path))
    if not found:
        raise ArthrosplatError(
            f"--masks {folder} holds no PNG named like any selected frame "
            f"(e.g. {_candidates(source, int(indices[0]))[0]})"
        )
    return found


def ingest_user_masks(
    folder: str, source: FrameSource, indices: np.ndarray, rectifier: Rectifier, paths: RunPaths
) -> dict[str, Any]:
    """Warp the user's masks in ``folder`` for the written input frames ``indices [N]`` into
    ``RUN/masks/`` (swapped in whole); returns the ``frames.json`` entry ``{"source", "frames"}``.

    Raises:
        ArthrosplatError: as :func:`match_user_masks`, or a mask has another size than the input.
    """
    from arthrosplat.io import atomic_dir, read_image, write_image

    matched = match_user_masks(folder, source, indices)
    with atomic_dir(masks_dir(paths)) as tmp:
        for index, path in matched:
            mask = read_image(path, grayscale=True)
            if mask.shape != (source.height, source.width):
                raise ArthrosplatError(
                    f"mask {path} is {mask.shape[1]}x{mask.shape[0]} but the input is "
                    f"{source.width}x{source.height}; masks must have the input's native size"
                )
            use = rectifier.apply_mask(mask > 127)
            write_image(tmp / f"{index:06d}.png", use.astype(np.uint8) * 255)
    return {"source": str(Path(folder).resolve()), "frames": [index for index, _ in matched]}


def load_ignore_masks(paths: RunPaths, indices: np.ndarray) -> np.ndarray | None:
    """The user's ignore masks for ``indices [N]``: ``[N, H, W]`` bool, True = ignore; None when
    the run has none (frames without a mask file are all False)."""
    # The run's files are read directly: ``ingest.stage`` imports this module.
    from arthrosplat.io import read_image, read_json

    entry = read_json(paths.frames_index, "frame index").get("user_masks")
    if not entry:
        return None
    have = set(entry["frames"])
    shape = read_image(paths.mask, grayscale=True).shape
    out = np.zeros((len(indices), *shape), dtype=bool)
    for row, index in enumerate(indices):
        if int(index) in have:
            out[row] = read_image(masks_dir(paths) / f"{int(index):06d}.png", grayscale=True) <= 127
    return out
