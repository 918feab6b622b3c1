"""The command line: ``python -m dcpi.data.synthetic --out DIR [...]`` (see the package docstring)."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .constants import (
    DEFAULT_EXT,
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_SCENES,
    DEFAULT_SEED,
    DEFAULT_TEST_SCENES,
    DEFAULT_VAL_SCENES,
    DEFAULT_WIDTH,
    DEFAULT_WORKERS,
)
from .write import generate


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcpi.data.synthetic",
                                description=sys.modules[__package__].__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scenes", type=int, default=DEFAULT_SCENES, help="training scenes")
    p.add_argument("--val-scenes", type=int, default=DEFAULT_VAL_SCENES)
    p.add_argument("--test-scenes", type=int, default=DEFAULT_TEST_SCENES)
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per scene")
    p.add_argument("--height", type=int, default=DEFAULT_HEIGHT)
    p.add_argument("--width", type=int, default=DEFAULT_WIDTH)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--ext", choices=("jpg", "png"), default=DEFAULT_EXT)
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS, help="processes (one scene each)")
    p.add_argument("--texture-contrast", type=float, default=1.0,
                   help="multiply the amplitude of every textured surface (uniform ones stay uniform)")
    p.add_argument("--purpose", choices=("depth", "flow"), default="depth",
                   help="what the set is for, recorded in meta.json (flow: supervised flow pretraining, dcpi.flow)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    out = generate(a.out, a.scenes, a.frames, a.height, a.width, a.seed, a.ext, a.test_scenes, a.val_scenes,
                   progress=not a.no_progress, workers=a.workers,
                   texture_contrast=a.texture_contrast, purpose=a.purpose)
    print(out)
    return 0
