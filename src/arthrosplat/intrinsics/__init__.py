"""Camera intrinsics from a board video (``arthrosplat calibrate-camera``): boards, calibration, synthetic views."""
