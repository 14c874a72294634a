"""Labels: 3D labels of the model's Gaussians, made from prompts, kept in ``RUN/ar/labels.json``, rendered as masks.

:class:`LabelTools` turns a prompt on a view (a mask, a box or points, clicks) into a view constraint
(a trimap, stored in ``RUN/ar/prompts/NAME/``), solves the label over all its prompts and hard seeds
with the 3D segmentation (``ar.segment3d``), stores it (``store.LabelRecord``), checks that a stored
label still names the model's Gaussians, and renders a label's masks in the registered frames (the
label's share of each pixel's weight, snapped to the frame's edges). Writing the masks of every frame
is ``ar.label_export``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from arthrosplat.ar.annotate import PALETTE, gaussians_under_mask, refine_edges
from arthrosplat.ar.context import RunContext
from arthrosplat.ar.model import render_coverage
from arthrosplat.ar.records import ar_lock
from arthrosplat.ar.store import LabelRecord, RecordStore, check_name
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import write_image
from arthrosplat.run import lineage_problem

EDIT_WEIGHT = 4.0
"""Weight of an edit's view constraint against the seed prompt's 1: the later word wins where they differ."""


class LabelTools:
    """The labels of the run of ``context``, kept in ``store``."""

    def __init__(self, context: RunContext, store: RecordStore) -> None:
        self.context = context
        self.store = store

    def labels(self) -> list[dict[str, Any]]:
        """The labels of ``labels.json``, after any interrupted commit was completed (``records.recover``)."""
        return self.store.read("labels")

    def label(self, name: str) -> dict[str, Any]:
        """The stored label ``name``, else an error naming ``labels.json``."""
        for record in self.labels():
            if record.get("name") == name:
                return record
        raise ArthrosplatError(f"no label {name!r} in {self.context.paths.ar_dir / 'labels.json'}")

    def working_mask(self, mask: np.ndarray) -> np.ndarray:
        """A user mask at the input's or the working resolution → working resolution ``[h, w]`` bool."""
        run = self.context
        mask = np.asarray(mask, dtype=bool)
        if mask.shape == (run.mapping.native.height, run.mapping.native.width):
            return run.mapping.mask_to_working(mask)
        if mask.shape == (run.camera.height, run.camera.width):
            return mask
        raise ArthrosplatError(
            f"mask is {mask.shape[1]}x{mask.shape[0]}; expected the input's size "
            f"{run.mapping.native.width}x{run.mapping.native.height} or the working size "
            f"{run.camera.width}x{run.camera.height}"
        )

    def gaussians_for_mask(self, frame: int, mask_working: np.ndarray) -> np.ndarray:
        """Ids ``[M]`` of the visible Gaussians under a working-resolution mask of input frame ``frame``
        (the seed view's own selection, without 3D propagation)."""
        run = self.context
        mask = self._prompt_mask(frame, mask_working)
        ids, _ = gaussians_under_mask(
            run.model, run.pose(frame), run.camera.K, run.camera.width, run.camera.height, mask
        )
        if len(ids) == 0:
            raise ArthrosplatError(f"no visible Gaussian lies under the mask on frame {frame}")
        return ids

    def _prompt_mask(self, frame: int, mask_working: np.ndarray) -> np.ndarray:
        mask = np.asarray(mask_working, dtype=bool) & self.context.fov_mask
        if not mask.any():
            raise ArthrosplatError(f"the annotation mask on frame {frame} is empty inside the field of view")
        return mask

    # --- 3D segmentation -------------------------------------------------------------------
    def view_constraint(
        self,
        frame: int,
        trimap: np.ndarray,
        kind: str,
        weight: float = 1.0,
        T_world_cam: np.ndarray | None = None,
        K: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """A prompt on one view: ``trimap [h, w]`` uint8 (255 the structure, 0 not it, 128 no word).

        The view is registered frame ``frame`` at working resolution, or any camera
        (``T_world_cam``, ``K`` of the trimap's size: the viewer's browser view).
        """
        T = self.context.pose(frame) if T_world_cam is None else np.asarray(T_world_cam, np.float64)
        K = self.context.camera.K if K is None else np.asarray(K, np.float64)
        return {
            "frame": int(frame),
            "kind": kind,
            "weight": float(weight),
            "T_world_cam": T,
            "K": K,
            "trimap": np.asarray(trimap, np.uint8),
        }

    def mask_trimap(self, mask_working: np.ndarray, frame: int) -> np.ndarray:
        """A whole-frame prompt: the mask is the structure, the rest of the field of view is not."""
        mask = self._prompt_mask(frame, mask_working)
        return np.where(mask, 255, np.where(self.context.fov_mask, 0, 128)).astype(np.uint8)

    def solve_label(
        self,
        views: Sequence[dict[str, Any]],
        hard_fg: np.ndarray | Sequence[int] = (),
        hard_bg: np.ndarray | Sequence[int] = (),
    ) -> np.ndarray:
        """The 3D label ``[N]`` bool from view constraints and hard seeds (Gaussian ids)."""
        from arthrosplat.ar.segment3d import Evidence, segment, view_evidence

        run = self.context
        evidence = Evidence.empty(len(run.model))
        for view in views:
            trimap = view["trimap"]
            h, w = trimap.shape
            fg, bg = view_evidence(
                run.model,
                view["T_world_cam"][None],
                view["K"],
                w,
                h,
                (trimap == 255)[None],
                (trimap == 0)[None],
                np.array([view["weight"]]),
            )
            evidence.fg += fg
            evidence.bg += bg
        evidence.hard_fg[np.asarray(hard_fg, dtype=np.int64)] = True
        evidence.hard_bg[np.asarray(hard_bg, dtype=np.int64)] = True
        evidence.hard_fg &= ~evidence.hard_bg  # the later word (a removal) wins
        return segment(
            run.model,
            evidence,
            run.gaussian_visibility[0],
            graph=run.gaussian_graph,
            settings=run.segment_settings,
        )

    def label_views(self, record: dict[str, Any]) -> list[dict[str, Any]]:
        """The stored view constraints of a label, trimaps loaded."""
        from arthrosplat.io import read_image

        views = []
        for view in record.get("views", []):
            trimap = read_image(self.context.paths.inside(view["trimap"]), grayscale=True)
            views.append(
                {
                    **view,
                    "T_world_cam": np.asarray(view["T_world_cam"], np.float64),
                    "K": np.asarray(view["K"], np.float64),
                    "trimap": trimap,
                }
            )
        return views

    def segment_label(
        self,
        name: str,
        frame: int,
        *,
        view: dict[str, Any] | None = None,
        add_ids: np.ndarray | Sequence[int] = (),
        remove_ids: np.ndarray | Sequence[int] = (),
        replace: bool = False,
        prompt: dict[str, Any] | None = None,
        mask_pixels: int | None = None,
        save: bool = True,
    ) -> dict[str, Any]:
        """Create or refine label ``name``: its stored prompts plus ``view`` (a :meth:`view_constraint`)
        and hard seeds ``add_ids`` / ``remove_ids``, segmented in 3D and saved in ``labels.json``.

        Trimaps go to ``RUN/ar/prompts/NAME/``, named by their content (a killed edit leaves the
        stored label's own trimaps untouched); the label keeps every prompt, so each edit re-solves
        the whole label (``replace`` starts afresh). ``save=False`` returns the record without
        writing ``labels.json``: ``LabelExport.export_label`` commits it together with its masks.
        """
        run = self.context
        check_name(name)
        existing = None if replace else next((r for r in self.labels() if r.get("name") == name), None)
        if existing is not None:
            self.label_ids(existing)
        views = self.label_views(existing) if existing is not None else []
        stored = list(existing.get("views", [])) if existing is not None else []
        hard_fg = set(existing.get("hard_fg", [])) if existing is not None else set()
        hard_bg = set(existing.get("hard_bg", [])) if existing is not None else set()
        hard_fg = (hard_fg - set(map(int, remove_ids))) | set(map(int, add_ids))
        hard_bg = (hard_bg - set(map(int, add_ids))) | set(map(int, remove_ids))
        if view is not None:
            folder = run.paths.ar_dir / "prompts" / name
            number = len(stored) if existing is not None else 0
            content = hashlib.blake2b(np.ascontiguousarray(view["trimap"]).tobytes(), digest_size=4).hexdigest()
            relative = (folder / f"{number:03d}_{view['kind']}_{int(view['frame']):06d}_{content}.png").relative_to(
                run.paths.root
            )
            with ar_lock(run.paths):
                write_image(run.paths.inside(relative), view["trimap"])
            views.append(view)
            stored.append({k: v for k, v in view.items() if k != "trimap"} | {"trimap": str(relative)})
        if not views and not hard_fg:
            raise ArthrosplatError(f"label {name!r} has no prompt yet: give --mask, --box or --points first")
        label = self.solve_label(views, np.array(sorted(hard_fg), np.int64), np.array(sorted(hard_bg), np.int64))
        ids = np.nonzero(label)[0]
        if len(ids) == 0:
            raise ArthrosplatError(f"label {name!r} came out empty: the prompts select nothing")
        edits = list(existing.get("edits", [])) if existing is not None else []
        if existing is not None and prompt:
            edits.append({"frame": int(frame), **prompt})
        record = self.add_label(
            name,
            existing["frame"] if existing is not None else frame,
            ids,
            prompt=existing["prompt"] if existing is not None else prompt,
            color=existing.get("color") if existing is not None else None,
            mask_pixels=existing.get("mask_pixels") if existing is not None else mask_pixels,
            views=stored,
            hard_fg=sorted(hard_fg),
            hard_bg=sorted(hard_bg),
            edits=edits,
            method="segment3d",
            save=save,
        )
        return record

    def click_edit(
        self, name: str, frame: int, uv_input: np.ndarray, *, add: bool, save: bool = True
    ) -> dict[str, Any]:
        """``--add`` / ``--remove`` clicks on ``frame``: the visible Gaussians under them become hard
        foreground / background seeds of label ``name``, which is re-solved with all its prompts (the
        cut carries the click over the part it lies on, up to the part's creases)."""
        run = self.context
        uv = run.mapping.to_working(np.asarray(uv_input, np.float64).reshape(-1, 2))
        prompt = {"add" if add else "remove": np.asarray(uv_input, float).reshape(-1, 2).tolist()}
        return self.click_edit_view(
            name,
            frame,
            run.pose(frame),
            run.camera.K,
            run.camera.width,
            run.camera.height,
            uv,
            add=add,
            prompt=prompt,
            save=save,
        )

    def click_edit_view(
        self,
        name: str,
        frame: int,
        T_world_cam: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        uv: np.ndarray,
        *,
        add: bool,
        prompt: dict[str, Any] | None = None,
        save: bool = True,
    ) -> dict[str, Any]:
        """:meth:`click_edit` on any view (the viewer's browser camera): clicks ``uv [P, 2]`` in its pixels."""
        from arthrosplat.ar.segment3d import click_gaussians

        self.label(name)
        ids = click_gaussians(self.context.model, T_world_cam, K, width, height, uv)
        prompt = prompt or {"add" if add else "remove": np.asarray(uv, float).reshape(-1, 2).tolist(), "view": "viewer"}
        return self.segment_label(
            name, frame, add_ids=ids if add else (), remove_ids=() if add else ids, prompt=prompt, save=save
        )

    def add_label(
        self,
        name: str,
        frame: int,
        ids: np.ndarray,
        *,
        prompt: dict[str, Any] | None = None,
        color: Sequence[int] | None = None,
        mask_pixels: int | None = None,
        save: bool = True,
        **extra: Any,
    ) -> dict[str, Any]:
        """Store (or replace) label ``name`` = Gaussians ``ids`` in ``labels.json`` (``extra``: the
        3D segmentation's stored prompts); ``save=False`` only makes the record (see ``LabelExport.export_label``).

        Each version of a label has a ``revision`` one above the one it replaces: the newer of the
        label in ``labels.json`` and the one committed with its masks wins (``records.recover``).
        """
        check_name(name)
        stamp = self.store.stamp("splat")
        gaussians = np.asarray(ids, dtype=np.int64).tolist()
        n_gaussians = len(self.context.model)

        def make(others: list[dict[str, Any]], before: dict[str, Any] | None) -> dict[str, Any]:
            chosen = color
            if chosen is None:
                used = {tuple(r.get("color", ())) for r in others}
                chosen = next((c for c in PALETTE if c not in used), PALETTE[len(others) % len(PALETTE)])
            record = LabelRecord(
                name=name,
                color=[int(c) for c in chosen],
                frame=int(frame),
                prompt=prompt or {},
                mask_pixels=mask_pixels,
                n_gaussians_model=n_gaussians,
                gaussians=gaussians,
                stamp=stamp,
                revision=int((before or {}).get("revision", 0)) + 1,
                solve=extra,
            )
            return record.to_json()

        return self.store.put("labels", name, make, save=save)

    def label_ids(self, record: dict[str, Any]) -> np.ndarray:
        """The Gaussian ids ``[M]`` of a label, refused when the model was retrained since it was made."""
        run = self.context
        ids = np.asarray(record.get("gaussians", []), dtype=np.int64)
        problem = lineage_problem(run.paths, record.get("lineage"), f"label {record.get('name')!r}")
        if problem is not None:
            raise ArthrosplatError(f"{problem}: its Gaussian ids do not name the same surface; annotate it again")
        if record.get("n_gaussians_model") not in (None, len(run.model)) or (len(ids) and ids.max() >= len(run.model)):
            raise ArthrosplatError(
                f"label {record.get('name')!r} was made on a model with {record.get('n_gaussians_model')} Gaussians; "
                f"splat.ply now has {len(run.model)}: annotate it again"
            )
        return ids

    def render_label(
        self, ids: np.ndarray, frames: np.ndarray | None = None, *, refine: bool | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Masks of a label (Gaussian ``ids``) in registered frames: ``(frames [F], masks [F, h, w] bool)``.

        A pixel is the label's where most of its rendered weight is (so a structure or instrument
        of the model in front hides it); ``refine`` (default ``self.context.refine_edges``) snaps each mask
        to its frame's edges (``annotate.refine_edges``).
        """
        indices, coverage = self.label_coverage(ids, frames)
        return indices, self.label_masks(indices, coverage, refine=refine)

    def label_coverage(self, ids: np.ndarray, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The label's share of each pixel's rendered weight: ``(frames [F], coverage [F, h, w] float 0..1)``
        in the registered frames ``frames`` (default all); where it is neither near 0 nor near 1 the
        model is unsure (``annotate.uncertain_band``)."""
        run = self.context
        indices, poses = run.trajectory
        if frames is not None:
            keep = np.isin(indices, np.asarray(frames, dtype=np.int64))
            indices, poses = indices[keep], poses[keep]
        member = np.zeros(len(run.model), dtype=np.float32)
        member[np.asarray(ids, dtype=np.int64)] = 1.0
        coverage = render_coverage(run.model, member, poses, run.camera.K, run.camera.width, run.camera.height)
        return indices, coverage

    def label_masks(self, indices: np.ndarray, coverage: np.ndarray, *, refine: bool | None = None) -> np.ndarray:
        """:meth:`render_label`'s masks ``[F, h, w]`` bool from :meth:`label_coverage`'s ``(indices, coverage)``."""
        run = self.context
        if run.refine_edges if refine is None else refine:
            masks = (
                np.stack(
                    [refine_edges(run.frame_image(int(i)), c, valid=run.fov_mask) for i, c in zip(indices, coverage)]
                )
                if len(indices)
                else coverage > 0.5
            )
        else:
            masks = coverage >= 0.5
        return masks & run.fov_mask[None]

    def annotate_mask(
        self, seed_frame: int, seed_mask: np.ndarray, clicks: Sequence[tuple[int, float, float, bool]] = ()
    ) -> dict[int, np.ndarray]:
        """``arthrosplat.evaluate``'s ``AnnotateFn`` (and, with ``clicks``, its ``CorrectFn``): seed
        mask (input resolution) → masks of every registered frame at the input resolution.

        ``clicks``: ``(frame, u, v, add)`` in input pixels, applied as ``--add`` / ``--remove``
        would be (hard seeds on the visible Gaussians under them). Nothing is saved.
        """
        from arthrosplat.ar.segment3d import click_gaussians

        run = self.context
        mask = self.working_mask(seed_mask)
        view = self.view_constraint(seed_frame, self.mask_trimap(mask, seed_frame), "seed")
        seeds: dict[bool, list[np.ndarray]] = {True: [np.zeros(0, np.int64)], False: [np.zeros(0, np.int64)]}
        for frame, u, v, add in clicks:
            uv = run.mapping.to_working(np.array([[u, v]], dtype=np.float64))
            seeds[bool(add)].append(
                click_gaussians(run.model, run.pose(frame), run.camera.K, run.camera.width, run.camera.height, uv)
            )
        ids = np.nonzero(self.solve_label([view], np.concatenate(seeds[True]), np.concatenate(seeds[False])))[0]
        indices, masks = self.render_label(ids)
        return {int(i): run.mapping.mask_to_input(m) for i, m in zip(indices, masks)}
