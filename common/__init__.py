"""Shared by every process: wire protocol, key expressions, Zenoh setup, configs, policy nets, the fake robot."""

import os

# OpenCV reads its decoder pixel limit once, when cv2 loads; every entry point imports this package before
# any part, so the limit holds for the whole process (common/images.py says why and how much).
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(1 << 24))
