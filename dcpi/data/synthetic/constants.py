"""Constants of the synthetic set generator (sizes, file format, scene and antialiasing settings)."""
from __future__ import annotations

import os

GENERATOR_VERSION = "1.0.0"
#: Default sizes (what ``configs/synthetic.yaml`` uses): 8 train + 2 val + 2 test scenes of
#: 40 frames at 96x320 -- a few minutes of CPU training.
DEFAULT_SCENES = 8
DEFAULT_VAL_SCENES = 2
DEFAULT_TEST_SCENES = 2
DEFAULT_FRAMES = 40
DEFAULT_HEIGHT = 96
DEFAULT_WIDTH = 320
DEFAULT_SEED = 0
DEFAULT_EXT = "jpg"
DEFAULT_WORKERS = 1
JPEG_QUALITY = 95
PNG_COMPRESSION = 3
#: Depth of the sky (and of anything farther than it), in metres.
SKY_DEPTH = 150.0
CAMERA_HEIGHT = 1.65
FPS = 10.0
#: ``dynamic`` = moving AND ||F_gt - F_rigid|| > this many pixels.
DYNAMIC_THRESHOLD_PX = 0.5
#: Texture antialiasing: a sinusoid / periodic pattern has full contrast when its projected
#: wavelength is >= FADE_HI_PX pixels and is gone at <= FADE_LO_PX (smoothstep in log scale).
FADE_LO_PX = 3.0
FADE_HI_PX = 10.0
#: Width (pixels) of the box filter applied to texture edges (lane markings, windows, ...).
EDGE_FILTER_PX = 2.0
#: Pixel filter: "quincunx" (centre + 4 shared corners, 2 rays per pixel) or "tent" (3x3 tent
#: over half-pixel-spaced rays, 4 rays per pixel).
SAMPLING = "quincunx"

INCOMPLETE_MARKER = ".synthetic_incomplete"
MIN_HIT_DISTANCE = 0.05  # rays hitting closer than this are ignored (nothing is ever that close)
#: the split's index in the per-scene seed (train / val / test scenes of one seed differ)
SPLIT_INDEX = {"train": 0, "val": 1, "test": 2}
PathLike = str | os.PathLike
