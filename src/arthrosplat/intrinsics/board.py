"""Calibration boards (ChArUco, chessboard): their geometry in millimetres and their detection in an image.

Board frame: origin at the board's top-left outer corner, x along the columns, y along the rows
(down the printed board), z into the board; millimetres. Detected corners are returned in OpenCV's
integer-centre pixel frame (``docs/conventions.md``), as ``cv2.calibrateCamera`` expects them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.options import ConfigError

BOARD_KINDS = ("charuco", "chessboard")
#: Fewest squares along a side: a 2-square side has one row of inner corners (a line, no plane).
MIN_SQUARES = 3
#: ``cv2.cornerSubPix`` half window (pixels) and stop criteria for the chessboard's corners.
_SUBPIX_HALF_WINDOW = 3
_SUBPIX_CRITERIA = (3, 50, 1e-4)  # cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT


def parse_squares(text: str) -> tuple[int, int]:
    """``"COLSxROWS"`` (squares across, squares down) → ``(cols, rows)``; an ``ArthrosplatError`` otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if match is None:
        raise ArthrosplatError(f"--squares {text!r} must be COLSxROWS, the board's squares across and down, e.g. 9x7")
    cols, rows = int(match.group(1)), int(match.group(2))
    if min(cols, rows) < MIN_SQUARES:
        raise ArthrosplatError(f"--squares {text}: a board needs at least {MIN_SQUARES} squares along each side")
    return cols, rows


@dataclass(frozen=True)
class Board:
    """A planar calibration board.

    ``cols`` × ``rows`` squares of ``square_mm``; a ChArUco board carries ArUco markers of
    ``marker_mm`` from ``dictionary`` (an OpenCV name such as ``DICT_4X4_50``) in its white squares.
    Checked on construction: :class:`~arthrosplat.options.ConfigError` names the flag to fix.
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise ConfigError(f"--board {self.kind!r}: use one of {', '.join(BOARD_KINDS)}")
        if not self.square_mm > 0:
            raise ConfigError(f"--square-mm {self.square_mm:g} must be the printed square's side in mm (> 0)")
        if self.kind == "chessboard" and self.marker_mm is not None:
            raise ConfigError("--marker-mm is for --board charuco only; a chessboard has no markers")
        if self.kind == "charuco":
            self._check_charuco()

    def _check_charuco(self) -> None:
        import cv2

        if self.marker_mm is None:
            raise ConfigError(
                "--board charuco needs --marker-mm, the printed side of one ArUco marker in mm "
                "(smaller than --square-mm; measure it on the print)"
            )
        if not 0 < self.marker_mm < self.square_mm:
            raise ConfigError(
                f"--marker-mm {self.marker_mm:g} must be positive and smaller than --square-mm {self.square_mm:g}"
            )
        if not re.fullmatch(r"DICT_\w+", self.dictionary) or not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(
                f"--dictionary {self.dictionary!r} is not an OpenCV ArUco dictionary; use e.g. DICT_4X4_50, "
                f"DICT_5X5_100 or DICT_6X6_250 (the one the board was generated with)"
            )
        size = int(self.dictionary.rsplit("_", 1)[1]) if self.dictionary.rsplit("_", 1)[1].isdigit() else None
        markers = (self.cols * self.rows) // 2
        if size is not None and markers > size:
            raise ConfigError(
                f"--squares {self.cols}x{self.rows} holds {markers} markers but {self.dictionary} has only {size}; "
                f"use the dictionary the board was generated with"
            )

    @cached_property
    def charuco(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` (ChArUco boards only)."""
        import cv2

        if self.marker_mm is None:
            raise ValueError("a chessboard has no ArUco markers")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, dictionary)

    @property
    def corner_count(self) -> int:
        """Number of inner corners, the calibration points: ``(cols - 1) * (rows - 1)``."""
        return (self.cols - 1) * (self.rows - 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.cols * self.square_mm, self.rows * self.square_mm

    def corner_points(self) -> np.ndarray:
        """Board-frame positions of the inner corners ``[corner_count, 3]`` float64, mm, z = 0.

        Row-major from the top-left inner corner (OpenCV's order for both kinds: a ChArUco corner id
        indexes this array).
        """
        i, j = np.meshgrid(np.arange(1, self.cols), np.arange(1, self.rows))
        points = np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)], axis=1)
        return points.astype(np.float64)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The board's corners in one image.

        Args:
            gray: ``[H, W]`` uint8.

        Returns:
            ``(ids [N] int64, pixels [N, 2] float64)``: corner ids (rows of :meth:`corner_points`) and
            their positions, OpenCV pixel centres at integers; ``None`` when the board is not found.
            A chessboard is found whole or not at all; a ChArUco board may be seen in part.
        """
        import cv2

        if self.kind == "charuco":
            detector = cv2.aruco.CharucoDetector(self.charuco)
            corners, ids, _, _ = detector.detectBoard(gray)
            if ids is None or len(ids) == 0:
                return None
            return ids.ravel().astype(np.int64), corners.reshape(-1, 2).astype(np.float64)
        pattern = (self.cols - 1, self.rows - 1)
        # The default search finds all 14 views of the tests' chessboard video; CALIB_CB_EXHAUSTIVE is ~7x
        # slower (0.8 s a 640x480 frame), paid on every frame of a video's stretches without the board.
        found, corners = cv2.findChessboardCornersSB(gray, pattern)
        if not found:
            return None
        window = (_SUBPIX_HALF_WINDOW, _SUBPIX_HALF_WINDOW)
        refined = cv2.cornerSubPix(gray, corners.astype(np.float32), window, (-1, -1), _SUBPIX_CRITERIA)
        return np.arange(self.corner_count, dtype=np.int64), refined.reshape(-1, 2).astype(np.float64)

    def texture(self, pixels_per_mm: float, margin_squares: float = 1.0) -> tuple[np.ndarray, float]:
        """The printed board as an image, with a white quiet zone of ``margin_squares`` squares.

        Returns:
            ``(image [H, W] uint8, margin_mm)``: texel ``(c, r)`` covers board-frame
            ``x = (c + 0.5) / pixels_per_mm - margin_mm`` (and likewise ``y``), mm.
        """
        import cv2

        margin_mm = margin_squares * self.square_mm
        width_mm, height_mm = self.size_mm
        size = (round(width_mm * pixels_per_mm), round(height_mm * pixels_per_mm))
        if self.kind == "charuco":
            board = self.charuco.generateImage(size, marginSize=0, borderBits=1)
        else:
            x = (np.arange(size[0]) + 0.5) / pixels_per_mm // self.square_mm
            y = (np.arange(size[1]) + 0.5) / pixels_per_mm // self.square_mm
            board = np.where((x[None, :] + y[:, None]) % 2 == 0, 0, 255).astype(np.uint8)
        pad = round(margin_mm * pixels_per_mm)
        image = cv2.copyMakeBorder(board, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
        return image, pad / pixels_per_mm
