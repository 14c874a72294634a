"""What every part of the viewer reads and writes: the run, the AR session, the panel's controls.

:class:`ViewerState` declares the state :class:`arthrosplat.viewer.app.ViewerApp` sets up (in
its ``__init__`` and ``_add_gui``) and the three things every layer above it uses: the status
line (:meth:`ViewerState.say`), the scale it shows, and the guard that turns a refused action
(``ArthrosplatError``) into that line instead of an exception in viser's callback thread.

The viewer is built in layers, each using only those below it: this state, the free 3D view's
scene (``viewer.scene``), the scope's view and playback (``viewer.scope``), the record list and
its exports (``viewer.records``), the tools (``viewer.tools``) and the app with its panel
(``viewer.app``).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.ar.edits import RecordEditor
from arthrosplat.ar.session import ArRun
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths
from arthrosplat.viewer.access import AccessGuard
from arthrosplat.viewer.overlay import Letterbox

if TYPE_CHECKING:
    import viser


class ViewerState:
    """The state of one viewer (set by ``ViewerApp``), with the status line every tool writes to."""

    paths: RunPaths
    session: ArRun
    editor: RecordEditor
    lock: threading.RLock
    pending: list[np.ndarray]
    """The first pick of a measurement in the free 3D view (``[x, y, z, σ, dx, dy, dz]``)."""
    pending_pixels: list[np.ndarray]
    """The first point of a measurement on the frame (working pixels)."""
    last_measurement: dict[str, Any] | None
    indices: np.ndarray
    poses: np.ndarray
    fps: float
    listed: list[tuple[str, dict[str, Any]]]
    player: threading.Thread | None
    playing: threading.Event
    letterboxes: dict[int, Letterbox]
    """What each browser's canvas shows: the letterbox of the frame on it (scope view)."""
    current_frame: int
    current_image: np.ndarray
    display_scale: int
    access: AccessGuard
    server: viser.ViserServer
    # The panel's controls (``ViewerApp._add_gui``).
    free_view: viser.GuiCheckboxHandle
    frame_slider: viser.GuiSliderHandle[int]
    play_button: viser.GuiButtonHandle
    frame_text: viser.GuiMarkdownHandle
    display: viser.GuiDropdownHandle[Any]
    blend: viser.GuiSliderHandle[float]
    lighting: viser.GuiDropdownHandle[Any]
    tool: viser.GuiDropdownHandle[Any]
    hint: viser.GuiMarkdownHandle
    name_input: viser.GuiTextHandle
    length_input: viser.GuiNumberHandle[float]
    status: viser.GuiMarkdownHandle
    record_list: viser.GuiMarkdownHandle
    record_choice: viser.GuiDropdownHandle[Any]
    rename_input: viser.GuiTextHandle

    def _guard(self, action) -> None:
        try:
            with self.lock:
                action()
        except ArthrosplatError as exc:
            self.say(f"**error:** {exc}")

    def say(self, text: str) -> None:
        self.status.content = f"{text}\n\n{self._scale_text()}"

    def _scale_text(self) -> str:
        scale = self.session.scale
        if scale.mm_per_unit is None:
            return "scale: none (arbitrary units) — measure a known length and press *set scale*"
        return f"scale: {scale.mm_per_unit:.4g} mm per unit (from {scale.source})"
