"""The synthetic knee phantom: a labelled knee-cavity mesh in millimetres, rendered as an
arthroscope sees it, with full ground truth (poses, depth, normals, labels, exposure).

Writes ``OUT/video.mp4``, ``OUT/frames/``, ``OUT/camera.json`` and ``OUT/gt/``. See
``docs/formats.md``.

Public API (imported lazily, so ``arthrosplat --help`` stays instant):

- :class:`PhantomConfig` — what to render (frames, size, fps, motion, seed, motion blur, optics);
- :func:`generate` ``(out, conf) -> dict`` — render a sequence and its ground truth into ``out``;
- :func:`load_gt_mesh` ``(gt_dir) -> (trimesh.Trimesh, face_labels [F], names)``.

Modules: ``config`` (``PhantomConfig``, ``Optics``: what to render, each flag on its field),
``anatomy`` (implicit knee, marching cubes, part labels), ``noise`` (seeded gradient noise),
``shading`` (procedural tissue textures, scope light), ``motion`` (portal-constrained scope
trajectories), ``render`` (embree ray casting, image formation), ``landmarks`` (named surface points
for measurement ground truth), ``transient`` (instrument, debris, shaken frames), ``generator``
(files).
Design and measured figures: ``docs/phantom.md``.
"""

from __future__ import annotations

from arthrosplat._lazy import lazy_exports

_EXPORTS = {
    "PhantomConfig": "config",
    "generate": "generator",
    "generate_or_reuse": "generator",
    "load_gt_mesh": "generator",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
