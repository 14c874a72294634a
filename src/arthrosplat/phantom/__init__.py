"""The synthetic knee phantom: a labelled knee-cavity mesh in millimetres, rendered as an
arthroscope sees it, with full ground truth (poses, depth, normals, labels, exposure).

Writes ``OUT/video.mp4``, ``OUT/frames/``, ``OUT/camera.json`` and ``OUT/gt/``. See
``docs/formats.md``.
"""
