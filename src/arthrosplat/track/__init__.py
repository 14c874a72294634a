"""``arthrosplat track``: carry a finished run's labels, landmarks and measurements onto a new
recording of the same anatomy (a video, an image folder or a live capture device), frame by frame.

- :mod:`.model`: what the tracker needs from RUN, loaded and verified once (``TrackModel``).
- :mod:`.source`: frames from a file, a folder or ``device:N``; real-time pacing that drops frames.
- :mod:`.localise`: per-frame localisation in RUN's world (KLT of map points + PnP with a motion
  prior, keyframe re-acquisition, descriptor relocalisation when lost).
- :mod:`.render`: the low-resolution render: label coverage, depth (occlusion), its warp to a
  frame's pose and the render-and-compare pose refinement.
- :mod:`.worker`: that render in a child process, always on the newest pose.
- :mod:`.outputs`: the output folder (``trajectory.tum``, ``annotations/``, ``landmarks.json``,
  ``overlay.mp4``, ``track.json``).
- :mod:`.command`: the loop behind the command and the viewer's live mode.
"""
