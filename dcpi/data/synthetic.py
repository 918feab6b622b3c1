"""Procedural synthetic driving sequences with exact ground truth (depth, flow, pose, masks).

Run ``python -m dcpi.data.synthetic --out DIR [--scenes N --val-scenes V --test-scenes T
--frames M --height H --width W --seed S --ext jpg|png --workers J]`` or call :func:`generate`.
:func:`ensure_generated` generates only when ``DIR/meta.json`` is missing or was written with
other parameters (``meta.json`` is written last, so its presence marks a complete set).

Scene model
-----------
World frame: ``x`` right, ``y`` down, ``z`` forward (the camera frame of a level camera), the
ground is the plane ``y = 0`` and the street runs along ``+z``.  Every scene (one
``numpy.random.Generator`` seeded by ``(seed, split, index)``) holds

* a road of 1 or 2 lanes per direction plus parking strips, lane markings (solid edge lines,
  dashed lane lines, centre line), kerbs (thin boxes), sidewalks and yards, and one cross
  street ahead of the end of the ego trajectory;
* building boxes on both sides at varying setbacks, with gaps, and a back row of taller blocks;
* poles and bollards (thin boxes), parked cars and vans (static boxes);
* moving vehicles (boxes translating with their own per-frame velocity): a *lead* vehicle in
  the ego lane (in about half of the scenes at nearly the ego speed, i.e. almost zero flow --
  the hard case of the paper -- otherwise pulling away), oncoming vehicles, vehicles
  overtaking in the second lane, and vehicles crossing along world ``x`` on the cross street;
  cars, vans and trucks (trucks have texture-less sides);
* sky beyond the scene: any ray that hits nothing closer than :data:`SKY_DEPTH` (150 m).

Rendering is exact, vectorised ray casting in float64 (ray/plane and ray/axis-aligned-box slab
tests, z-buffer = nearest positive hit).  Colours are pure albedo times a fixed per-face factor
(no view-dependent lighting), textured by the 3-D surface coordinates (object-local for moving
vehicles), so a static surface point has the same colour in every frame.  Textures mix rich
procedural patterns (sums of random sinusoids = band-limited noise, window grids, panels /
block grids, stripes, lane markings, paving) with deliberately texture-less surfaces of one
uniform colour (about a third of the facades, always the right-hand facades from 6 m to
45 m ahead of the start -- >= 10% of the image in the first frames of every scene -- and
truck sides).  The sky colour depends on the ray direction only (a sky at infinity), so sky
pixels do not obey brightness constancy under the 150 m GT depth: leave them out (``sky``).
Textures are antialiased analytically: the exact Jacobian of the surface coordinates w.r.t.
the pixel coordinates is computed per ray; every
sinusoid (and every periodic pattern) is faded out as its projected wavelength drops from
:data:`FADE_HI_PX` to :data:`FADE_LO_PX` pixels, and edges are box-filtered over
:data:`EDGE_FILTER_PX` pixels.  Geometric edges are antialiased by the pixel filter
(:data:`SAMPLING`): by default quincunx, i.e. 1/2 the pixel-centre ray + 1/8 each of the rays
through the four pixel corners (shared with the neighbours: 2 rays per pixel); ``"tent"`` is a
3x3 tent over half-pixel-spaced rays (4 rays per pixel, same warping error, 2.5x slower).
The GT (depth, flow, ids, masks) is that of the *pixel-centre* ray.  With these settings,
warping frame i+1 to frame i with the GT depth and pose reproduces frame i to ~1/255 (mean
absolute error over static, visible, non-sky pixels away from object outlines; ~2/255 after
JPEG at quality 95).

Ego motion: forward speed 0-1.5 m/frame (0-15 m/s at :data:`FPS` = 10 fps), a smooth random
profile, in about half of the scenes with a near stop; small smooth yaw (<= 1.4 deg), pitch and
roll (<= 0.7 deg) oscillations; camera height :data:`CAMERA_HEIGHT` (1.65 m) +- 2 cm.
Intrinsics are KITTI-like and vary per scene: ``fx = 0.58 W (1 +- 3%)``,
``fy = 1.92 H (1 +- 3%)``, principal point within 2% (x) / 3% (y) of the image centre.

Conventions (those of :mod:`dcpi.geometry`): pixel centres at integer coordinates, depth = z,
``T`` maps camera-``i`` coordinates to camera-``i+1`` coordinates, ``X_{i+1} = R X_i + t``,
flow ``i -> i+1`` with ``p_{i+1} = p_i + F(p_i)``, channel 0 = ``u`` (column).

Python API
----------
``generate(out, scenes=8, frames=40, height=96, width=320, seed=0, ext="jpg", test_scenes=2,
val_scenes=2, progress=True, workers=1) -> Path`` (defaults: the ``DEFAULT_*`` constants;
``scenes`` counts training scenes only), ``ensure_generated(out, **same)``,
``is_generated(out, **same)``, and for in-memory use ``make_scene(seed, split, index, frames)``,
``render_frame(scene, i, height, width)`` / ``render_scene(seed, split, index, frames, height,
width)`` (float images before quantisation plus the exact GT of each frame).

On-disk format (SC-Depth / official DCPI layout plus GT extras)
--------------------------------------------------------------
Scene folders are ``train_%03d`` / ``val_%03d``; the test scenes ``test_%03d`` only appear in
``testing/``, numbered consecutively (scene by scene, frame by frame; ``meta.json``'s
``test_frames`` lists the ``"<scene> <frame>"`` of each).
::

    DIR/meta.json                       generator, version, seed, sizes, scene lists, constants
    DIR/train.txt, DIR/val.txt          scene folder names under training/, one per line
    DIR/training/<scene>/%06d.jpg       frames (``--ext png``: lossless .png); JPEG quality 95
    DIR/training/<scene>/cam.txt        K (3x3, pixels, np.savetxt), constant within a scene
    DIR/training/<scene>/depth/%06d.npy float32 (H,W) z-depth; sky pixels hold 150
    DIR/training/<scene>/flow/%06d.npy  float32 (2,H,W) GT flow of frame i to i+1 (channel 0 = u);
                                        absent for the last frame
    DIR/training/<scene>/pose/%06d.txt  4x4 T mapping camera-i to camera-(i+1) coordinates;
                                        absent for the last frame
    DIR/training/<scene>/moving/%06d.png      uint8 0/255: pixel lies on a moving vehicle
    DIR/training/<scene>/dynamic/%06d.png     uint8 0/255: moving AND |F_gt - F_rigid| > 0.5 px
    DIR/training/<scene>/sky/%06d.png         uint8 0/255: sky (depth = 150 by convention)
    DIR/training/<scene>/textureless/%06d.png uint8 0/255: pixel lies on a uniform-colour surface
    DIR/training/<scene>/instance/%06d.png    uint16 object id: 0 sky, 1 ground, >= 2 boxes
    DIR/testing/color/%06d.jpg          every frame of the test scenes (never in train/val)
    DIR/testing/depth/%06d.npy          float32 (H,W), sky = 150 (leave it out: testing/sky)
    DIR/testing/mask/%06d.png           dynamic regions = moving-vehicle pixels (``moving``)
    DIR/testing/sky/%06d.png            sky mask
    DIR/testing/cam/%06d.txt            K of each test image

GT flow: the surface point seen at a pixel of frame ``i`` (fixed in its object's frame for a
moving vehicle) is moved to its position at time ``i+1`` and projected into camera ``i+1``.
On static pixels (and on the sky, treated as a static surface at 150 m) it therefore equals
``rigid_flow(depth, K, T)``.  ``dynamic`` is defined so that it covers *exactly* the pixels
where the GT flow and ``dcpi.geometry.rigid_flow`` of the saved float32 depth/K/T differ by
more than :data:`DYNAMIC_THRESHOLD_PX` (Euclidean norm): it is computed with that very function
from the saved values.  A vehicle moving at nearly the ego speed is in ``moving`` but may be
(partly) absent from ``dynamic``; the last frame's ``dynamic`` mask uses the (unsaved) motion to
one frame past the end.  The same seed gives byte-identical files.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import cv2
import numpy as np

__all__ = [
    "GENERATOR_VERSION",
    "DEFAULT_SCENES",
    "DEFAULT_VAL_SCENES",
    "DEFAULT_TEST_SCENES",
    "DEFAULT_FRAMES",
    "DEFAULT_HEIGHT",
    "DEFAULT_WIDTH",
    "DEFAULT_SEED",
    "DEFAULT_EXT",
    "JPEG_QUALITY",
    "SKY_DEPTH",
    "CAMERA_HEIGHT",
    "FPS",
    "DYNAMIC_THRESHOLD_PX",
    "Scene",
    "make_scene",
    "render_frame",
    "render_scene",
    "generate",
    "ensure_generated",
    "is_generated",
    "main",
]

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

_INCOMPLETE = ".synthetic_incomplete"
_NEAR = 0.05  # rays hitting closer than this are ignored (nothing is ever that close)
_SPLITS = {"train": 0, "val": 1, "test": 2}
PathLike = Union[str, os.PathLike]


# ----------------------------------------------------------------------------------------------
# Antialiased texture primitives.  A surface sample carries its 2-D surface coordinates (a, b)
# in metres and their derivatives w.r.t. the pixel coordinates, ja = (da/du, da/dv) and
# jb = (db/du, db/dv), in metres per pixel.
# ----------------------------------------------------------------------------------------------
def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


_LOG_LO, _LOG_HI = math.log(FADE_LO_PX), math.log(FADE_HI_PX)


def _fade(period_px: np.ndarray) -> np.ndarray:
    """Contrast weight of a feature whose projected period is ``period_px`` pixels."""
    return _smoothstep((np.log(np.maximum(period_px, 1e-12)) - _LOG_LO) / (_LOG_HI - _LOG_LO))


def _box(x: np.ndarray, x0: float, x1: float, f: np.ndarray) -> np.ndarray:
    """Indicator of [x0, x1] box-filtered with width f: |[x-f/2, x+f/2] & [x0, x1]| / f."""
    h = 0.5 * f
    return np.clip(np.minimum(x + h, x1) - np.maximum(x - h, x0), 0.0, None) / f


def _pbox(x: np.ndarray, period: float, x0: float, x1: float, f: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Periodic box (``[x0, x1]`` within each period, ``0 <= x0 < x1 <= period``), box-filtered
    with width ``f`` and faded to its duty cycle when the period shrinks below a few pixels
    (``fp`` = metres per pixel along x)."""
    m = np.mod(x, period)
    s = _box(m, x0, x1, f) + _box(m, x0 - period, x1 - period, f) + _box(m, x0 + period, x1 + period, f)
    duty = (x1 - x0) / period
    w = _fade(period / fp)
    return duty + w * (np.minimum(s, 1.0) - duty)


def _footprint(j: np.ndarray) -> np.ndarray:
    """Metres per pixel along one surface coordinate (norm of its image gradient)."""
    return np.maximum(np.sqrt(j[:, 0] ** 2 + j[:, 1] ** 2), 1e-9)


class Material:
    """Albedo as a function of surface coordinates; ``uniform`` materials are texture-less."""

    uniform = False

    def __call__(self, a, b, ja, jb) -> np.ndarray:  # (n,) (n,) (n,2) (n,2) -> (n,3)
        raise NotImplementedError


class Uniform(Material):
    uniform = True

    def __init__(self, rgb):
        self.rgb = np.asarray(rgb, dtype=np.float64)

    def __call__(self, a, b, ja, jb):
        return np.broadcast_to(self.rgb, (a.shape[0], 3)).copy()


class Noise(Material):
    """Base colour plus a sum of random sinusoids (band-limited value-noise look)."""

    def __init__(self, rng: np.random.Generator, base, amp: float, fmin: float, fmax: float,
                 n: int = 12, tint: float = 0.35, aniso: tuple = (1.0, 1.0)):
        self.base = np.asarray(base, dtype=np.float64)
        f = np.exp(rng.uniform(math.log(fmin), math.log(fmax), n))  # cycles per metre
        th = rng.uniform(0.0, math.pi, n)
        self.ka = f * np.cos(th) * aniso[0]
        self.kb = f * np.sin(th) * aniso[1]
        self.phase = rng.uniform(0.0, 2 * math.pi, n)
        w = (f / fmin) ** -0.5
        w = amp * w / np.sqrt((w ** 2).sum() / 2.0)  # total std ~ amp
        col = 1.0 + tint * rng.uniform(-1.0, 1.0, (n, 3))
        self.amps = w[:, None] * col

    def __call__(self, a, b, ja, jb):
        # float32 is plenty for a colour (phase error < 1e-3 rad at 300 m) and twice as fast
        f32 = np.float32
        a, b, ja, jb = a.astype(f32), b.astype(f32), ja.astype(f32), jb.astype(f32)
        ka, kb = self.ka.astype(f32), self.kb.astype(f32)
        ph = a[:, None] * ka + b[:, None] * kb
        fu = ja[:, 0:1] * ka + jb[:, 0:1] * kb
        fv = ja[:, 1:2] * ka + jb[:, 1:2] * kb
        # projected wavelength 1/|f| (pixels); log-wavelength = -log(|f|^2)/2
        t = (-0.5 * np.log(fu * fu + fv * fv + f32(1e-30)) - f32(_LOG_LO)) * f32(1.0 / (_LOG_HI - _LOG_LO))
        np.clip(t, 0, 1, out=t)
        w = t * t * (3 - 2 * t)
        w *= np.cos(f32(2 * math.pi) * ph + self.phase.astype(f32))
        return self.base + (w @ self.amps.astype(f32)).astype(np.float64)


@dataclass
class Rect:
    """A rectangle (optionally periodic) painted over a base material.

    Coordinates in metres; with ``pa``/``pb`` set, ``[a0, a1]`` / ``[b0, b1]`` are taken modulo
    the period, and ``ra`` / ``rb`` bound the region where the pattern exists.
    """

    rgb: tuple
    a0: float
    a1: float
    b0: float
    b1: float
    pa: Optional[float] = None
    pb: Optional[float] = None
    ra: Optional[tuple] = None
    rb: Optional[tuple] = None
    invert: bool = False  # paint outside the rectangle (e.g. mortar between blocks)

    def support(self, a, b, ja, jb) -> Optional[np.ndarray]:
        """Boolean preselection of the samples the rectangle can touch (None = all)."""
        if self.invert:
            return None
        sel = None
        for x, lo, hi, per, reg, j in ((a, self.a0, self.a1, self.pa, self.ra, ja),
                                       (b, self.b0, self.b1, self.pb, self.rb, jb)):
            bounds = []
            if not per and hi - lo < 1e8:
                bounds.append((lo, hi))
            if reg is not None:
                bounds.append(reg)
            for lo_, hi_ in bounds:
                pad = EDGE_FILTER_PX * (np.abs(j[:, 0]) + np.abs(j[:, 1]))
                m = (x > lo_ - pad) & (x < hi_ + pad)
                sel = m if sel is None else sel & m
        return sel

    def weight(self, a, b, ja, jb):
        fa, fb = _footprint(ja), _footprint(jb)
        wa, wb = EDGE_FILTER_PX * fa, EDGE_FILTER_PX * fb
        ma = _pbox(a, self.pa, self.a0, self.a1, wa, fa) if self.pa else _box(a, self.a0, self.a1, wa)
        mb = _pbox(b, self.pb, self.b0, self.b1, wb, fb) if self.pb else _box(b, self.b0, self.b1, wb)
        m = ma * mb
        if self.invert:
            m = 1.0 - m
        if self.ra is not None:
            m = m * _box(a, self.ra[0], self.ra[1], wa)
        if self.rb is not None:
            m = m * _box(b, self.rb[0], self.rb[1], wb)
        return m


class Painted(Material):
    """A base material with rectangles / periodic rectangles painted over it."""

    def __init__(self, base: Material, rects: Sequence[Rect]):
        self.base, self.rects = base, list(rects)

    def __call__(self, a, b, ja, jb):
        col = self.base(a, b, ja, jb)
        for r in self.rects:
            sel = r.support(a, b, ja, jb)
            if sel is None:
                m = r.weight(a, b, ja, jb)[:, None]
                col = col + m * (np.asarray(r.rgb) - col)
            elif sel.any():
                m = r.weight(a[sel], b[sel], ja[sel], jb[sel])[:, None]
                col[sel] = col[sel] + m * (np.asarray(r.rgb) - col[sel])
        return col


class Ground(Material):
    """Road (|x| < half width, or the cross street), sidewalks, yards; (a, b) = (x, z)."""

    def __init__(self, road: Material, walk: Material, yard: Material, road_half: float, walk_w: float,
                 z_cross: float, cross_half: float):
        self.road, self.walk, self.yard = road, walk, yard
        self.rh, self.ww, self.zc, self.ch = road_half, walk_w, z_cross, cross_half

    def __call__(self, a, b, ja, jb):
        fa, fb = _footprint(ja), _footprint(jb)
        wa, wb = EDGE_FILTER_PX * fa, EDGE_FILTER_PX * fb
        w_road = np.maximum(_box(a, -self.rh, self.rh, wa), _box(b, self.zc - self.ch, self.zc + self.ch, wb))
        w_walk_reg = np.maximum(_box(a, -self.rh - self.ww, self.rh + self.ww, wa),
                                _box(b, self.zc - self.ch - self.ww, self.zc + self.ch + self.ww, wb))
        w_walk = np.clip(w_walk_reg - w_road, 0.0, 1.0)
        w_yard = np.clip(1.0 - w_road - w_walk, 0.0, 1.0)
        col = np.zeros((a.shape[0], 3))
        for mat, w in ((self.road, w_road), (self.walk, w_walk), (self.yard, w_yard)):
            sel = w > 0
            if sel.any():
                col[sel] += w[sel, None] * mat(a[sel], b[sel], ja[sel], jb[sel])
        return col


def _sky_colour(d: np.ndarray, params: dict) -> np.ndarray:
    """Sky albedo as a function of the (world) ray direction only (the sky is at infinity)."""
    n = d / np.linalg.norm(d, axis=-1, keepdims=True)
    elev = np.arcsin(np.clip(-n[..., 1], -1.0, 1.0))
    azim = np.arctan2(n[..., 0], n[..., 2])
    t = _smoothstep(elev / 0.5)[..., None]
    col = params["horizon"] + t * (params["zenith"] - params["horizon"])
    cl = np.zeros(elev.shape)
    for ka, ke, ph in params["clouds"]:
        cl += np.cos(ka * azim + ke * elev + ph)
    cl = np.clip(cl / len(params["clouds"]) * 2.0, 0.0, 1.0) * params["cloud_amp"]
    return col + cl[..., None] * (1.0 - col)


# ----------------------------------------------------------------------------------------------
# Scene description
# ----------------------------------------------------------------------------------------------
@dataclass
class Box:
    """Axis-aligned box ``[lo, hi]`` in its own (object-local) coordinates.

    ``traj`` (frames+1, 3) holds the world offset of the local origin at each frame for moving
    boxes (None for static ones, whose local coordinates are world coordinates).
    ``mats[k]`` is the material of the faces normal to axis k.
    """

    lo: np.ndarray
    hi: np.ndarray
    mats: tuple
    kind: str
    traj: Optional[np.ndarray] = None
    origin: Optional[np.ndarray] = None  # static boxes: world position of the local origin

    @property
    def moving(self) -> bool:
        return self.traj is not None

    def offset(self, i: int) -> np.ndarray:
        """World position of the local origin at frame i."""
        if self.traj is not None:
            return self.traj[i]
        return self.origin if self.origin is not None else np.zeros(3)

    def bounds(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        o = self.offset(i)
        return self.lo + o, self.hi + o


@dataclass
class Scene:
    """A procedurally generated street and its camera trajectory (frames + 1 poses: the last
    one is only used for the last frame's ``dynamic`` mask)."""

    name: str
    frames: int
    K_norm: tuple  # (fx/W, fy/H, cx_n, cy_n) with cx = cx_n W - 0.5, cy = cy_n H - 0.5
    R: np.ndarray  # (frames+1, 3, 3) camera-to-world rotations
    c: np.ndarray  # (frames+1, 3) camera centres in the world
    boxes: list
    ground: Ground
    sky: dict
    info: dict = field(default_factory=dict)

    def K(self, height: int, width: int) -> np.ndarray:
        fxn, fyn, cxn, cyn = self.K_norm
        return np.array([[fxn * width, 0.0, cxn * width - 0.5],
                         [0.0, fyn * height, cyn * height - 0.5],
                         [0.0, 0.0, 1.0]])

    def box_offsets(self, i: int) -> np.ndarray:
        """(B,3) world position of every box's local origin at frame i."""
        if "_static_off" not in self.__dict__:
            self._lo = np.stack([b.lo for b in self.boxes])
            self._hi = np.stack([b.hi for b in self.boxes])
            self._static_off = np.stack([b.offset(0) if not b.moving else np.zeros(3) for b in self.boxes])
            self._movers = [k for k, b in enumerate(self.boxes) if b.moving]
        off = self._static_off.copy()
        for k in self._movers:
            off[k] = self.boxes[k].traj[i]
        return off

    def box_bounds(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(B,3) world lo / hi of every box at frame i."""
        off = self.box_offsets(i)
        return self._lo + off, self._hi + off

    def T(self, i: int) -> np.ndarray:
        """4x4 pose mapping camera-i coordinates to camera-(i+1) coordinates."""
        R0, R1 = self.R[i], self.R[i + 1]
        T = np.eye(4)
        T[:3, :3] = R1.T @ R0
        T[:3, 3] = R1.T @ (self.c[i] - self.c[i + 1])
        return T


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def _colour(rng, base, jitter=0.06):
    return tuple(np.clip(np.asarray(base) + rng.uniform(-jitter, jitter, 3), 0.02, 0.98))


_WALLS = [(0.78, 0.72, 0.62), (0.62, 0.62, 0.64), (0.64, 0.38, 0.30), (0.86, 0.85, 0.80),
          (0.48, 0.54, 0.62), (0.72, 0.64, 0.48), (0.40, 0.42, 0.40), (0.84, 0.76, 0.58)]
_CARS = [(0.75, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.15, 0.15, 0.17), (0.55, 0.57, 0.6),
         (0.2, 0.45, 0.25), (0.9, 0.75, 0.2), (0.45, 0.25, 0.15)]


def _facade(rng, uniform: bool) -> Material:
    wall = _colour(rng, _WALLS[rng.integers(len(_WALLS))])
    if uniform:
        return Uniform(wall)
    kind = rng.integers(4)
    base = Noise(rng, wall, amp=rng.uniform(0.03, 0.07), fmin=0.15, fmax=4.0, n=14)
    glass = _colour(rng, (0.18, 0.22, 0.28), 0.05)
    if kind == 0:  # window grid
        pa, pb = rng.uniform(2.2, 4.0), rng.uniform(2.8, 3.6)
        wa, wb = pa * rng.uniform(0.35, 0.6), pb * rng.uniform(0.35, 0.55)
        return Painted(base, [Rect(glass, 0.5 * (pa - wa), 0.5 * (pa + wa), 0.9, 0.9 + wb, pa, pb,
                                   rb=(pb * 0.7, 1e4))])
    if kind == 1:  # horizontal bands
        pb = rng.uniform(1.5, 3.5)
        band = _colour(rng, np.asarray(wall) * rng.uniform(0.55, 0.8), 0.03)
        return Painted(base, [Rect(band, -1e9, 1e9, 0.0, pb * rng.uniform(0.3, 0.5), None, pb)])
    if kind == 2:  # large blocks with mortar
        pa, pb = rng.uniform(0.8, 1.6), rng.uniform(0.4, 0.8)
        mortar = _colour(rng, (0.85, 0.85, 0.82), 0.05)
        g = min(pa, pb) * 0.12
        return Painted(base, [Rect(mortar, g, pa, g, pb, pa, pb, invert=True)])
    # vertical panels + windows
    pa = rng.uniform(1.5, 3.0)
    panel = _colour(rng, np.asarray(wall) * 0.75, 0.03)
    pb = rng.uniform(3.0, 4.0)
    return Painted(base, [Rect(panel, 0.0, pa * 0.3, -1e9, 1e9, pa),
                          Rect(glass, pa * 0.45, pa * 0.9, 1.0, 2.2, pa, pb, rb=(2.0, 1e4))])


def _car_mats(rng, length: float, width: float, height: float, along: int, truck: bool) -> tuple:
    """Materials (by face-normal axis) of a vehicle whose length runs along world axis ``along``
    (0 = x, 2 = z).  Local coordinates: box centred on x/z, ``y in [-height, 0]``."""
    body = _colour(rng, _CARS[rng.integers(len(_CARS))], 0.05)
    glass = _colour(rng, (0.12, 0.14, 0.18), 0.03)
    dark = (0.06, 0.06, 0.06)
    if truck:
        side = Uniform(body)
        cab = Painted(Noise(rng, body, 0.02, 0.5, 3.0, n=6),
                      [Rect(glass, -0.42 * width, 0.42 * width, height - 1.2, height - 0.4),
                       Rect((0.8, 0.1, 0.1), -0.48 * width, -0.33 * width, 0.4, 0.7),
                       Rect((0.8, 0.1, 0.1), 0.33 * width, 0.48 * width, 0.4, 0.7)])
        top = Uniform(body)
    else:
        h0 = height * rng.uniform(0.55, 0.62)
        h1 = height * 0.92
        side = Painted(Noise(rng, body, 0.015, 0.5, 3.0, n=6),
                       [Rect(glass, -0.3 * length, 0.32 * length, h0, h1),
                        Rect(dark, -0.38 * length, -0.2 * length, 0.0, 0.55),
                        Rect(dark, 0.2 * length, 0.38 * length, 0.0, 0.55)])
        cab = Painted(Noise(rng, body, 0.015, 0.5, 3.0, n=6),
                      [Rect(glass, -0.4 * width, 0.4 * width, h0, h1),
                       Rect((0.85, 0.12, 0.1), -0.47 * width, -0.3 * width, h0 - 0.3, h0 - 0.1),
                       Rect((0.85, 0.12, 0.1), 0.3 * width, 0.47 * width, h0 - 0.3, h0 - 0.1),
                       Rect((0.8, 0.8, 0.75), -0.2 * width, 0.2 * width, 0.25, 0.4)])
        top = Painted(Uniform(body), [Rect(glass, -0.35 * width, 0.35 * width, -0.2 * length, 0.15 * length)])
    # face normal x: (a, b) = (z, height); normal z: (a, b) = (x, height); normal y: (x, z)
    if along == 2:
        return (side, top, cab)
    # length along x: the top's (a, b) = (x, z) has length along a; swap for a consistent look
    top_x = top if truck else Painted(Uniform(body), [Rect(glass, -0.2 * length, 0.15 * length,
                                                           -0.35 * width, 0.35 * width)])
    return (cab, top_x, side)


def _vehicle_dims(rng, kind: str) -> tuple[float, float, float]:
    if kind == "truck":
        return rng.uniform(7.0, 10.0), rng.uniform(2.4, 2.55), rng.uniform(3.0, 3.6)
    if kind == "van":
        return rng.uniform(4.8, 5.5), rng.uniform(1.9, 2.05), rng.uniform(1.9, 2.3)
    return rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.35, 1.6)


def _make_vehicle(rng, kind: str, along: int, traj: Optional[np.ndarray]) -> Box:
    L, Wd, Hh = _vehicle_dims(rng, kind)
    if along == 2:
        lo, hi = np.array([-Wd / 2, -Hh, -L / 2]), np.array([Wd / 2, 0.0, L / 2])
    else:
        lo, hi = np.array([-L / 2, -Hh, -Wd / 2]), np.array([L / 2, 0.0, Wd / 2])
    return Box(lo, hi, _car_mats(rng, L, Wd, Hh, along, kind == "truck"),
               "vehicle" if traj is not None else "parked", traj)


def _overlap(a: Box, b: Box, frames: int, margin: float = 0.6) -> bool:
    for i in range(frames + 1):
        alo, ahi = a.bounds(i)
        blo, bhi = b.bounds(i)
        if np.all(alo[[0, 2]] - margin < bhi[[0, 2]]) and np.all(blo[[0, 2]] - margin < ahi[[0, 2]]):
            return True
    return False


def make_scene(seed: int, split: str = "train", index: int = 0, frames: int = DEFAULT_FRAMES) -> Scene:
    """Build the scene ``index`` of ``split`` for ``seed`` (independent of the image size)."""
    if frames < 2:
        raise ValueError(f"make_scene: need at least 2 frames, got {frames}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SPLITS[split], int(index)]))
    M = frames
    n = M + 1

    # --- intrinsics (normalised), road layout ---------------------------------------------
    K_norm = (0.58 * (1 + rng.uniform(-0.03, 0.03)), 1.92 * (1 + rng.uniform(-0.03, 0.03)),
              0.5 + rng.uniform(-0.02, 0.02), 0.5 + rng.uniform(-0.03, 0.03))
    lanes = int(rng.integers(1, 3))  # per direction
    lane_w = rng.uniform(3.1, 3.5)
    park = rng.uniform(2.1, 2.5)
    road_half = lanes * lane_w + park
    walk_w = rng.uniform(2.5, 4.0)
    ego_lane = int(rng.integers(lanes))  # 0 = inner lane
    x_lane = lambda k, side=1: side * (k + 0.5) * lane_w  # noqa: E731

    # --- ego trajectory ------------------------------------------------------------------
    nk = max(2, M // 8 + 2)
    tk = np.linspace(0, M, nk)
    vk = rng.uniform(0.2, 1.5, nk)
    stop = rng.random() < 0.5
    if stop:
        k0 = int(rng.integers(0, nk - 1))
        vk[k0:k0 + 2] = rng.uniform(0.0, 0.02, 2)
    speed = np.interp(np.arange(n), tk, vk)
    speed = np.convolve(np.pad(speed, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    ta = np.arange(n, dtype=np.float64)

    def osc(amp, pmin, pmax):
        return amp * np.sin(2 * math.pi * ta / rng.uniform(pmin, pmax) + rng.uniform(0, 2 * math.pi))

    yaw = osc(rng.uniform(0.0, 0.025), 20, 45)
    pitch = osc(rng.uniform(0.0, 0.008), 8, 20) + osc(0.003, 3, 6)
    roll = osc(rng.uniform(0.0, 0.008), 10, 25) + osc(0.002, 3, 6)
    height = CAMERA_HEIGHT + osc(0.015, 4, 10)
    c = np.zeros((n, 3))
    c[0] = [x_lane(ego_lane) + rng.uniform(-0.3, 0.3), -height[0], 0.0]
    for i in range(1, n):
        c[i, 0] = c[i - 1, 0] + speed[i - 1] * math.sin(yaw[i - 1])
        c[i, 2] = c[i - 1, 2] + speed[i - 1] * math.cos(yaw[i - 1])
    c[:, 1] = -height
    R = np.stack([_rot(yaw[i], pitch[i], roll[i]) for i in range(n)])
    z_end = c[-1, 2]

    # --- moving vehicles -----------------------------------------------------------------
    ego_box = Box(np.array([-0.95, -1.5, -3.5]), np.array([0.95, 0.0, 1.2]), (None, None, None), "ego",
                  c * np.array([1.0, 0.0, 1.0]))
    movers: list[Box] = []

    def try_add(make: Callable[[], Box], tries: int = 20) -> Optional[Box]:
        for _ in range(tries):
            box = make()
            if not any(_overlap(box, o, M) for o in movers + [ego_box]):
                movers.append(box)
                return box
        return None

    # lead vehicle in the ego lane
    near_speed = rng.random() < 0.5
    lead = _make_vehicle(rng, ["car", "car", "van"][rng.integers(3)], 2, None)
    gap0 = rng.uniform(9.0, 16.0) + lead.hi[2]
    if near_speed:
        rel = speed * rng.uniform(-0.01, 0.01)
    else:
        rel = np.full(n, rng.uniform(0.08, 0.4))
    gap = gap0 + np.concatenate([[0.0], np.cumsum(rel[:-1])])
    lead_traj = np.stack([np.full(n, x_lane(ego_lane) + rng.uniform(-0.2, 0.2)), np.zeros(n), c[:, 2] + gap], 1)
    lead.traj, lead.kind = lead_traj, "vehicle"
    movers.append(lead)
    z_far_lead = lead_traj[:, 2].max() + 6.0

    z_cross = max(z_end + rng.uniform(15.0, 35.0), z_far_lead + 8.0, 60.0)
    cross_half = rng.uniform(5.5, 7.0)

    def kind_of():
        return ["car", "car", "car", "van", "truck"][rng.integers(5)]

    for _ in range(int(rng.integers(1, 4))):  # oncoming
        def mk():
            lane = int(rng.integers(lanes))
            v = rng.uniform(0.6, 1.5)
            z0 = rng.uniform(15.0, 110.0)
            tr = np.stack([np.full(n, x_lane(lane, -1) + rng.uniform(-0.2, 0.2)), np.zeros(n), z0 - v * ta], 1)
            return _make_vehicle(rng, kind_of(), 2, tr)
        try_add(mk)
    if lanes == 2:  # overtaking in the other same-direction lane
        for _ in range(int(rng.integers(0, 3))):
            def mk():
                lane = 1 - ego_lane
                v = speed.mean() + rng.uniform(0.2, 0.6)
                z0 = rng.uniform(-15.0, 30.0)
                tr = np.stack([np.full(n, x_lane(lane) + rng.uniform(-0.2, 0.2)), np.zeros(n), z0 + v * ta], 1)
                return _make_vehicle(rng, kind_of(), 2, tr)
            try_add(mk)
    for _ in range(int(rng.integers(1, 3))):  # crossing along world x on the cross street
        def mk():
            d = 1 if rng.random() < 0.5 else -1
            v = rng.uniform(0.5, 1.2)
            x_mid = rng.uniform(-10.0, 10.0)  # where it is in the middle of the sequence
            z = z_cross + d * rng.uniform(1.4, 2.2)
            tr = np.stack([x_mid + d * v * (ta - M / 2), np.zeros(n), np.full(n, z)], 1)
            return _make_vehicle(rng, ["car", "car", "van", "truck"][rng.integers(4)], 0, tr)
        try_add(mk)

    # --- static objects -------------------------------------------------------------------
    z_min = -30.0
    z_max = z_end + SKY_DEPTH + 20.0
    def in_cross(z0, z1, pad=0.0):
        return (z1 > z_cross - cross_half - pad) and (z0 < z_cross + cross_half + pad)
    statics: list[Box] = []
    kerb = Uniform(_colour(rng, (0.7, 0.7, 0.68), 0.04))
    for side in (-1, 1):
        x0, x1 = sorted((side * road_half, side * (road_half + 0.2)))
        for za, zb in ((z_min, z_cross - cross_half), (z_cross + cross_half, z_max)):
            statics.append(Box(np.array([x0, -0.12, za]), np.array([x1, 0.0, zb]), (kerb, kerb, kerb), "kerb"))

    # buildings (front row); the right side (closer to the ego lane) gets texture-less facades
    # next to the start of the trajectory so that every scene has a large uniform surface.
    # the right side (closer to the ego lane) gets texture-less facades, close to the street and
    # without gaps, from 6 m to 45 m ahead of the start: every scene has a large uniform surface.
    forced_zone = (6.0, 45.0)
    for side in (-1, 1):
        z = z_min + rng.uniform(0.0, 8.0)
        while z < z_max:
            length = rng.uniform(6.0, 25.0)
            setback = 0.0 if rng.random() < 0.5 else rng.uniform(0.5, 3.5)
            depth = rng.uniform(8.0, 15.0)
            h = rng.uniform(5.0, 18.0)
            z0, z1 = z, z + length
            if in_cross(z0, z1, 2.0):
                z = z_cross + cross_half + 2.0 + rng.uniform(0.0, 3.0)
                continue
            forced = side == 1 and z1 > forced_zone[0] and z0 < forced_zone[1]
            if forced:
                setback, h = min(setback, 1.0), max(h, 8.0)
            face = side * (road_half + walk_w + setback)
            xa, xb = sorted((face, face + side * depth))
            fm = _facade(rng, forced or rng.random() < 0.3)
            sm = fm if forced or rng.random() < 0.5 else _facade(rng, rng.random() < 0.3)
            statics.append(Box(np.array([xa, -h, z0]), np.array([xb, 0.0, z1]), (fm, Uniform((0.3, 0.3, 0.3)), sm),
                               "building"))
            gap = rng.uniform(2.0, 9.0) if rng.random() < 0.35 else 0.0
            z = z1 + (0.0 if forced and z1 < forced_zone[1] else gap)
        # back row
        z = z_min
        while z < z_max:
            length = rng.uniform(25.0, 60.0)
            z0, z1 = z, z + length
            face = side * (road_half + walk_w + rng.uniform(22.0, 35.0))
            xa, xb = sorted((face, face + side * 15.0))
            h = rng.uniform(12.0, 30.0)
            if not in_cross(z0, z1, 2.0):
                fm = _facade(rng, rng.random() < 0.3)
                statics.append(Box(np.array([xa, -h, z0]), np.array([xb, 0.0, z1]), (fm, Uniform((0.3, 0.3, 0.3)), fm),
                                   "building"))
            z = z1 + rng.uniform(5.0, 20.0)

    # poles and bollards
    for side in (-1, 1):
        z = z_min + rng.uniform(0.0, 10.0)
        while z < z_max:
            s = rng.uniform(0.12, 0.2)
            h = rng.uniform(3.5, 7.0)
            xc = side * (road_half + 0.6)
            if not in_cross(z - 1, z + 1, 1.0):
                if rng.random() < 0.5:
                    m = Uniform(_colour(rng, (0.35, 0.37, 0.38), 0.08))
                else:
                    col = _colour(rng, (0.85, 0.2, 0.15), 0.08)
                    m = Painted(Uniform((0.9, 0.9, 0.9)), [Rect(col, -1e9, 1e9, 0.0, 0.5, None, 1.0)])
                statics.append(Box(np.array([xc - s / 2, -h, z - s / 2]), np.array([xc + s / 2, 0.0, z + s / 2]),
                                   (m, m, m), "pole"))
            z += rng.uniform(10.0, 25.0)
        z = z_min + rng.uniform(0.0, 10.0)
        while z < z_max:
            xc = side * (road_half + rng.uniform(0.5, walk_w - 0.3))
            if not in_cross(z - 1, z + 1, 1.0):
                m = Uniform(_colour(rng, (0.5, 0.45, 0.4), 0.1))
                statics.append(Box(np.array([xc - 0.08, -0.9, z - 0.08]), np.array([xc + 0.08, 0.0, z + 0.08]),
                                   (m, m, m), "pole"))
            z += rng.uniform(8.0, 40.0)

    # parked cars in the parking strips
    for side in (-1, 1):
        z = z_min + rng.uniform(0.0, 6.0)
        while z < z_max:
            kind = ["car", "car", "car", "van"][rng.integers(4)]
            v = _make_vehicle(rng, kind, 2, None)
            L = v.hi[2] - v.lo[2]
            zc = z + L / 2
            xc = side * (road_half - park / 2) + rng.uniform(-0.15, 0.15)
            if rng.random() < 0.6 and not in_cross(z, z + L, 1.5):
                v.origin = np.array([xc, 0.0, zc])
                statics.append(v)
            z += L + rng.uniform(0.8, 3.0)

    # --- ground and sky materials ---------------------------------------------------------
    asphalt = Noise(rng, _colour(rng, (0.34, 0.34, 0.35), 0.04), amp=rng.uniform(0.035, 0.06), fmin=0.3,
                    fmax=6.0, n=16, tint=0.15)
    white, yellow = (0.88, 0.88, 0.86), (0.85, 0.72, 0.2)
    dash = rng.uniform(2.5, 3.5), rng.uniform(5.5, 9.0)
    zr = (-1e4, z_cross - cross_half)
    zr2 = (z_cross + cross_half, 1e4)
    marks = []
    for zrange in (zr, zr2):
        for side in (-1, 1):
            xe = side * (road_half - park)
            marks.append(Rect(white, xe - 0.075, xe + 0.075, -1e9, 1e9, rb=zrange))
            if lanes == 2:
                xl = side * lane_w
                marks.append(Rect(white, xl - 0.07, xl + 0.07, 0.0, dash[0], pb=dash[0] + dash[1], rb=zrange))
        if rng.random() < 0.5:
            marks.append(Rect(yellow, -0.2, -0.08, -1e9, 1e9, rb=zrange))
            marks.append(Rect(yellow, 0.08, 0.2, -1e9, 1e9, rb=zrange))
        else:
            marks.append(Rect(white, -0.07, 0.07, 0.0, dash[0], pb=dash[0] + dash[1], rb=zrange))
    # a stop line before the cross street
    marks.append(Rect(white, 0.0, lanes * lane_w, z_cross - cross_half - 1.0, z_cross - cross_half - 0.5))
    road = Painted(asphalt, marks)
    tile = rng.uniform(0.5, 1.0)
    walk_base = Noise(rng, _colour(rng, (0.62, 0.6, 0.57), 0.05), amp=0.04, fmin=0.3, fmax=4.0, n=10)
    walk = Painted(walk_base, [Rect(_colour(rng, (0.45, 0.44, 0.42), 0.03), 0.04, tile, 0.04, tile, tile, tile,
                                    invert=True)])
    yard = Noise(rng, _colour(rng, [(0.3, 0.42, 0.22), (0.45, 0.4, 0.32)][rng.integers(2)], 0.04), amp=0.07,
                 fmin=0.2, fmax=4.0, n=14, tint=0.3)
    ground = Ground(road, walk, yard, road_half, walk_w, z_cross, cross_half)
    sky = {"horizon": np.array(_colour(rng, (0.78, 0.84, 0.9), 0.04)),
           "zenith": np.array(_colour(rng, (0.35, 0.55, 0.85), 0.05)),
           "clouds": [(rng.uniform(2, 8), rng.uniform(3, 12), rng.uniform(0, 2 * math.pi)) for _ in range(5)],
           "cloud_amp": rng.uniform(0.1, 0.5)}
    info = {"lanes": lanes, "stop": bool(stop), "lead_near_ego_speed": bool(near_speed),
            "moving_vehicles": len(movers), "z_cross": float(z_cross)}
    return Scene(f"{split}_{index:03d}", M, K_norm, R, c, movers + statics, ground, sky, info)


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------
_SHADE = {(0, 1): 0.82, (0, -1): 0.95, (1, -1): 1.0, (1, 1): 0.55, (2, -1): 0.9, (2, 1): 0.75}


_BITS = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=bool)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def _cast(scene: Scene, i: int, K: np.ndarray, us: np.ndarray, vs: np.ndarray):
    """Cast the rays through the pixel-coordinate grid ``us`` x ``vs`` of frame i.

    Returns (d (h,w,3) world ray directions with camera-z 1, depth (h,w) = ray parameter =
    camera z, oid (h,w) int32 (0 sky, 1 ground, 2 + box index), axis (h,w) int8 face-normal
    axis).  Each box is tested only over the bounding rectangle of its projection (of the part
    in front of the near plane).
    """
    R, c = scene.R[i], scene.c[i]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    h, w = vs.size, us.size
    dc = np.empty((h, w, 3))
    dc[..., 0] = ((us - cx) / fx)[None, :]
    dc[..., 1] = ((vs - cy) / fy)[:, None]
    dc[..., 2] = 1.0
    d = dc @ R.T
    inv = 1.0 / np.where(np.abs(d) < 1e-15, 1e-15, d)
    depth = np.full((h, w), np.inf)
    oid = np.zeros((h, w), np.int32)
    axis = np.full((h, w), -1, np.int8)
    # ground plane y = 0 (the camera is above it: c_y < 0)
    s = -c[1] * inv[..., 1]
    g = (d[..., 1] > 0) & (s > _NEAR)
    depth[g], oid[g], axis[g] = s[g], 1, 1
    # boxes: vectorised culling, then a slab test over each bounding rectangle
    lo_all, hi_all = scene.box_bounds(i)
    corners = np.where(_BITS[None], hi_all[:, None], lo_all[:, None])  # (B,8,3)
    Xc = (corners - c) @ R
    z = Xc[..., 2]
    keep = (z.max(1) > _NEAR) & (z.min(1) <= SKY_DEPTH)
    front = z > _NEAR
    zs = np.where(front, z, 1.0)
    pu = np.where(front, fx * Xc[..., 0] / zs + cx, np.nan)
    pv = np.where(front, fy * Xc[..., 1] / zs + cy, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        umin, umax = np.nanmin(np.where(keep[:, None], pu, 0.0), 1), np.nanmax(np.where(keep[:, None], pu, 0.0), 1)
        vmin, vmax = np.nanmin(np.where(keep[:, None], pv, 0.0), 1), np.nanmax(np.where(keep[:, None], pv, 0.0), 1)
    for bi in np.nonzero(keep & ~front.all(1))[0]:  # straddling the near plane: add edge crossings
        za, zb_ = z[bi, _EDGES[:, 0]], z[bi, _EDGES[:, 1]]
        cross = (za > _NEAR) != (zb_ > _NEAR)
        t = ((_NEAR - za) / (zb_ - za))[cross][:, None]
        P = Xc[bi, _EDGES[cross, 0]] + t * (Xc[bi, _EDGES[cross, 1]] - Xc[bi, _EDGES[cross, 0]])
        qu, qv = fx * P[:, 0] / P[:, 2] + cx, fy * P[:, 1] / P[:, 2] + cy
        umin[bi], umax[bi] = np.fmin(umin[bi], qu.min()), np.fmax(umax[bi], qu.max())
        vmin[bi], vmax[bi] = np.fmin(vmin[bi], qv.min()), np.fmax(vmax[bi], qv.max())
    c0 = np.clip(np.searchsorted(us, umin) - 1, 0, w)
    c1 = np.clip(np.searchsorted(us, umax) + 1, 0, w)
    r0 = np.clip(np.searchsorted(vs, vmin) - 1, 0, h)
    r1 = np.clip(np.searchsorted(vs, vmax) + 1, 0, h)
    ix, iy, iz = inv[..., 0].copy(), inv[..., 1].copy(), inv[..., 2].copy()
    for bi in np.nonzero(keep & (c1 > c0) & (r1 > r0))[0]:
        lo, hi = lo_all[bi] - c, hi_all[bi] - c
        sl = (slice(r0[bi], r1[bi]), slice(c0[bi], c1[bi]))
        ts = []
        for k, iv in enumerate((ix[sl], iy[sl], iz[sl])):
            t1, t2 = lo[k] * iv, hi[k] * iv
            ts.append((np.minimum(t1, t2), np.maximum(t1, t2)))
        (nx, fx_), (ny, fy_), (nz, fz_) = ts
        tn = np.maximum(np.maximum(nx, ny), nz)
        tf = np.minimum(np.minimum(fx_, fy_), fz_)
        zb = depth[sl]
        hit = (tn <= tf) & (tn > _NEAR) & (tn < zb)
        if hit.any():
            th = tn[hit]
            zb[hit] = th
            oid[sl][hit] = bi + 2
            axis[sl][hit] = np.where(th == nx[hit], 0, np.where(th == ny[hit], 1, 2))
    sky = depth > SKY_DEPTH
    oid[sky] = 0
    axis[sky] = -1
    depth[sky] = SKY_DEPTH
    return d, depth, oid, axis


_TA = np.array([2, 0, 0])  # face normal axis -> world axis of the surface coordinate a
_TB = np.array([1, 2, 1])  # ... and of b (y is flipped so that b = height above the ground)
_SHADE_T = np.array([[_SHADE[(k, -1)], _SHADE[(k, 1)]] for k in range(3)])  # [axis, normal > 0]


def _shade(scene: Scene, i: int, K: np.ndarray, R: np.ndarray, c: np.ndarray, d, depth, oid, axis):
    """Colours (n,3) and texture-less flags (n,) of (flattened) ray hits."""
    d = d.reshape(-1, 3)
    depth, oid, axis = depth.ravel(), oid.ravel(), axis.ravel()
    N = depth.size
    col = np.zeros((N, 3))
    flat = np.zeros(N, bool)
    sky = oid == 0
    if sky.any():
        col[sky] = _sky_colour(d[sky], scene.sky)
    hit = np.nonzero(~sky)[0]
    if hit.size == 0:
        return np.clip(col, 0.0, 1.0), flat
    o, ax = oid[hit].astype(np.int64), axis[hit].astype(np.int64)
    dd, s = d[hit], depth[hit]
    r = np.arange(hit.size)
    dax = dd[r, ax]
    # exact derivative of the hit point w.r.t. (u, v) on the plane X[ax] = const
    du = R[:, 0] / K[0, 0]
    dv = R[:, 1] / K[1, 1]
    dXu = s[:, None] * (du - dd * (du[ax] / dax)[:, None])
    dXv = s[:, None] * (dv - dd * (dv[ax] / dax)[:, None])
    offsets = np.concatenate([np.zeros((2, 3)), scene.box_offsets(i)])
    P = c + s[:, None] * dd - offsets[o]  # object-local coordinates
    ta, tb = _TA[ax], _TB[ax]
    sb = np.where(tb == 1, -1.0, 1.0)
    a_, b_ = P[r, ta], sb * P[r, tb]
    ja = np.stack([dXu[r, ta], dXv[r, ta]], 1)
    jb = sb[:, None] * np.stack([dXu[r, tb], dXv[r, tb]], 1)
    shade = np.where(o == 1, 1.0, _SHADE_T[ax, (dax < 0).astype(np.int64)])  # outward normal = -sign(d)
    key = o * 3 + ax
    order = np.argsort(key, kind="stable")  # group the samples by (object, face axis)
    key, a_, b_, ja, jb, shade = key[order], a_[order], b_[order], ja[order], jb[order], shade[order]
    ks, starts = np.unique(key, return_index=True)
    ends = np.append(starts[1:], hit.size)
    col_h = np.empty((hit.size, 3))
    flat_h = np.zeros(hit.size, bool)
    for k, s0, s1 in zip(ks, starts, ends):
        ob, axk = int(k // 3), int(k % 3)
        mat = scene.ground if ob == 1 else scene.boxes[ob - 2].mats[axk]
        col_h[s0:s1] = mat(a_[s0:s1], b_[s0:s1], ja[s0:s1], jb[s0:s1]) * shade[s0:s1, None]
        flat_h[s0:s1] = mat.uniform
    col[hit[order]] = col_h
    flat[hit[order]] = flat_h
    return np.clip(col, 0.0, 1.0), flat


def _tent(x: np.ndarray) -> np.ndarray:
    """(2H+1, 2W+1, ...) half-pixel samples -> (H, W, ...) with the 3x3 tent [1 2 1]^2 / 16."""
    r = 0.25 * x[0:-2:2] + 0.5 * x[1:-1:2] + 0.25 * x[2::2]
    return 0.25 * r[:, 0:-2:2] + 0.5 * r[:, 1:-1:2] + 0.25 * r[:, 2::2]


def _rigid_flow_torch(depth: np.ndarray, K32: np.ndarray, T32: np.ndarray) -> np.ndarray:
    import torch

    from dcpi.geometry import rigid_flow

    nt = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only cost (and the scenes run in parallel)
    try:
        with torch.no_grad():
            f, _ = rigid_flow(torch.from_numpy(depth)[None, None], torch.from_numpy(K32)[None],
                              torch.from_numpy(T32)[None])
    finally:
        torch.set_num_threads(nt)
    return f[0].numpy()


def render_frame(scene: Scene, i: int, height: int, width: int) -> dict:
    """Render frame ``i``; returns float64 image (H,W,3) in [0,1] (RGB) and the exact GT:
    depth (H,W) float32, flow (2,H,W) float32 to frame i+1, T (4,4) float64, K (3,3) float64,
    moving / dynamic / sky / textureless (H,W) bool, instance (H,W) uint16, and next_depth
    (H,W) float32, the depth in camera i+1 of each pixel's surface point after its motion (not
    written to disk; for occlusion tests on moving objects)."""
    K = scene.K(height, width)
    R, c = scene.R[i], scene.c[i]
    H, W = height, width
    if SAMPLING == "tent":  # 3x3 tent over the (2H+1)x(2W+1) half-pixel grid
        us, vs = np.arange(2 * W + 1) * 0.5 - 0.5, np.arange(2 * H + 1) * 0.5 - 0.5
        d, depth, oid, axis = _cast(scene, i, K, us, vs)
        col, flat = _shade(scene, i, K, R, c, d, depth, oid, axis)
        img = _tent(col.reshape(vs.size, us.size, 3))
        dC, zC, oC = d[1::2, 1::2], depth[1::2, 1::2], oid[1::2, 1::2]
        flatC = flat.reshape(vs.size, us.size)[1::2, 1::2]
    else:  # quincunx: pixel centre (1/2) + the four shared pixel corners (1/8 each)
        dC, zC, oC, aC = _cast(scene, i, K, np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        dK, zK, oK, aK = _cast(scene, i, K, np.arange(W + 1) - 0.5, np.arange(H + 1) - 0.5)
        col, flat = _shade(scene, i, K, R, c, np.concatenate([dC.reshape(-1, 3), dK.reshape(-1, 3)]),
                           np.concatenate([zC.ravel(), zK.ravel()]), np.concatenate([oC.ravel(), oK.ravel()]),
                           np.concatenate([aC.ravel(), aK.ravel()]))
        cC, cK = col[:H * W].reshape(H, W, 3), col[H * W:].reshape(H + 1, W + 1, 3)
        img = 0.5 * cC + 0.125 * (cK[:-1, :-1] + cK[1:, :-1] + cK[:-1, 1:] + cK[1:, 1:])
        flatC = flat[:H * W].reshape(H, W)
    X = c + zC[..., None] * dC
    moving_ids = np.array([bi + 2 for bi, b in enumerate(scene.boxes) if b.moving], np.int64)
    moving = np.isin(oC, moving_ids)
    disp = np.zeros_like(X)
    for bi, b in enumerate(scene.boxes):
        if b.moving:
            m = oC == bi + 2
            if m.any():
                disp[m] = b.traj[i + 1] - b.traj[i]
    Xn = (X + disp - scene.c[i + 1]) @ scene.R[i + 1]
    z1 = np.where(Xn[..., 2] > 1e-6, Xn[..., 2], 1e-6)
    u1 = K[0, 0] * Xn[..., 0] / z1 + K[0, 2]
    v1 = K[1, 1] * Xn[..., 1] / z1 + K[1, 2]
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    flow = np.stack([u1 - uu, v1 - vv]).astype(np.float32)
    depth32 = zC.astype(np.float32)
    T = scene.T(i)
    # dynamic = moving AND differs from dcpi.geometry.rigid_flow of the saved float32 values
    fr = _rigid_flow_torch(depth32, K.astype(np.float32), T.astype(np.float32))
    diff = np.sqrt(((flow - fr) ** 2).sum(0))
    dynamic = moving & (diff > DYNAMIC_THRESHOLD_PX)
    return {"image": img, "depth": depth32, "flow": flow, "T": T, "K": K, "moving": moving,
            "dynamic": dynamic, "sky": oC == 0, "textureless": flatC & (oC != 0),
            "instance": oC.astype(np.uint16), "next_depth": Xn[..., 2].astype(np.float32)}


def render_scene(seed: int = DEFAULT_SEED, split: str = "train", index: int = 0, frames: int = DEFAULT_FRAMES,
                 height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH):
    """Yield :func:`render_frame` dicts for every frame of one scene (float images, exact GT)."""
    scene = make_scene(seed, split, index, frames)
    for i in range(frames):
        yield render_frame(scene, i, height, width)


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------
def _imwrite(path: Path, img: np.ndarray, ext: str) -> None:
    if ext == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")


def _to_u8(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8), cv2.COLOR_RGB2BGR)


def _mask(m: np.ndarray) -> np.ndarray:
    return m.astype(np.uint8) * 255


def _savetxt(path: Path, a: np.ndarray) -> None:
    np.savetxt(path, a)


def _write_scene(job: tuple) -> list[dict]:
    """Render one scene and write it; returns per-frame summaries. Runs in worker processes."""
    out, seed, split, index, frames, height, width, ext, test_offset, queue = job
    out = Path(out)
    scene = make_scene(seed, split, index, frames)
    K = scene.K(height, width)
    summaries = []
    if split != "test":
        root = out / "training" / scene.name
        for sub in ("depth", "flow", "pose", "moving", "dynamic", "sky", "textureless", "instance"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        _savetxt(root / "cam.txt", K)
    for i in range(frames):
        fr = render_frame(scene, i, height, width)
        img = _to_u8(fr["image"])
        if split != "test":
            _imwrite(root / f"{i:06d}.{ext}", img, ext)
            np.save(root / "depth" / f"{i:06d}.npy", fr["depth"])
            if i < frames - 1:
                np.save(root / "flow" / f"{i:06d}.npy", fr["flow"])
                _savetxt(root / "pose" / f"{i:06d}.txt", fr["T"])
            for k in ("moving", "dynamic", "sky", "textureless"):
                _imwrite(root / k / f"{i:06d}.png", _mask(fr[k]), "png")
            _imwrite(root / "instance" / f"{i:06d}.png", fr["instance"], "png")
        else:
            j = test_offset + i
            t = out / "testing"
            _imwrite(t / "color" / f"{j:06d}.{ext}", img, ext)
            np.save(t / "depth" / f"{j:06d}.npy", fr["depth"])
            _imwrite(t / "mask" / f"{j:06d}.png", _mask(fr["moving"]), "png")
            _imwrite(t / "sky" / f"{j:06d}.png", _mask(fr["sky"]), "png")
            _savetxt(t / "cam" / f"{j:06d}.txt", K)
        summaries.append({"moving": float(fr["moving"].mean()), "dynamic": float(fr["dynamic"].mean()),
                          "textureless": float(fr["textureless"].mean()), "sky": float(fr["sky"].mean())})
        if queue is not None:
            queue.put(1)
    return summaries


def _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes) -> dict:
    return {"generator": "dcpi.data.synthetic", "version": GENERATOR_VERSION, "seed": int(seed),
            "scenes": int(scenes), "val_scenes": int(val_scenes), "test_scenes": int(test_scenes),
            "frames": int(frames), "height": int(height), "width": int(width), "ext": ext}


def is_generated(out: PathLike, scenes: int = DEFAULT_SCENES, frames: int = DEFAULT_FRAMES,
                 height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH, seed: int = DEFAULT_SEED,
                 ext: str = DEFAULT_EXT, test_scenes: int = DEFAULT_TEST_SCENES,
                 val_scenes: int = DEFAULT_VAL_SCENES) -> bool:
    """Whether ``out/meta.json`` records a complete set generated with these parameters."""
    try:
        meta = json.loads((Path(out) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    want = _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes)
    return all(meta.get(k) == v for k, v in want.items())


def generate(out: PathLike, scenes: int = DEFAULT_SCENES, frames: int = DEFAULT_FRAMES,
             height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH, seed: int = DEFAULT_SEED,
             ext: str = DEFAULT_EXT, test_scenes: int = DEFAULT_TEST_SCENES,
             val_scenes: int = DEFAULT_VAL_SCENES, progress: bool = True,
             workers: int = DEFAULT_WORKERS) -> Path:
    """Generate the dataset under ``out`` (see the module docstring for the format); returns
    ``Path(out)``.

    ``scenes`` is the number of *training* scenes; ``val_scenes`` more go to ``val.txt`` and
    ``test_scenes`` more to ``testing/``.  A previous output of this generator in ``out``
    (recognised by its ``meta.json``) is replaced; ``meta.json`` is written last.  ``workers``
    > 1 renders scenes in that many processes (the files are identical either way).
    """
    ext = ext.lower().lstrip(".")
    if ext not in ("jpg", "png"):
        raise ValueError(f"generate: ext must be 'jpg' or 'png', got {ext!r}")
    if frames < 2 or height < 8 or width < 8 or scenes < 0 or val_scenes < 0 or test_scenes < 0:
        raise ValueError(f"generate: bad sizes scenes={scenes} val={val_scenes} test={test_scenes} "
                         f"frames={frames} size={height}x{width} (need frames >= 2, sizes >= 8)")
    out = Path(out)
    meta_path, marker = out / "meta.json", out / _INCOMPLETE
    ours = marker.exists()
    if meta_path.exists():
        try:
            ours = ours or json.loads(meta_path.read_text()).get("generator") == "dcpi.data.synthetic"
        except (OSError, ValueError, AttributeError):
            pass
    if ours:  # a previous (possibly interrupted) output of this generator: replace it
        meta_path.unlink(missing_ok=True)
        for p in ("training", "testing"):
            shutil.rmtree(out / p, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("generation in progress or interrupted; meta.json is written last\n")
    if test_scenes:
        for sub in ("color", "depth", "mask", "sky", "cam"):
            (out / "testing" / sub).mkdir(parents=True, exist_ok=True)
    jobs = []
    for split, count in (("train", scenes), ("val", val_scenes), ("test", test_scenes)):
        for k in range(count):
            off = k * frames if split == "test" else 0
            jobs.append([str(out), int(seed), split, k, int(frames), int(height), int(width), ext, off, None])
    names = {s: [f"{s}_{k:03d}" for k in range(n)] for s, n in (("train", scenes), ("val", val_scenes),
                                                                ("test", test_scenes))}
    total = len(jobs) * frames
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="synthetic", unit="frame", leave=False)
    summaries: list = []
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        import queue as queue_mod

        ctx = mp.get_context("spawn")
        with ctx.Manager() as man:
            q = man.Queue()
            for j in jobs:
                j[-1] = q
            with ctx.Pool(min(workers, len(jobs))) as pool:
                res = pool.map_async(_write_scene, [tuple(j) for j in jobs], chunksize=1)
                while not res.ready():  # a failing worker ends the wait (res.get() re-raises)
                    try:
                        q.get(timeout=0.2)
                        if bar is not None:
                            bar.update(1)
                    except queue_mod.Empty:
                        pass
                summaries = res.get()
                if bar is not None:
                    bar.update(total - bar.n)
    else:
        for j in jobs:
            summaries.append(_write_scene(tuple(j[:-1]) + (None,)) if bar is None else _write_scene_bar(j, bar))
    if bar is not None:
        bar.close()
    (out / "train.txt").write_text("".join(n + "\n" for n in names["train"]))
    (out / "val.txt").write_text("".join(n + "\n" for n in names["val"]))
    meta = _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes)
    stats = {}
    for j, s in zip(jobs, summaries):
        name = f"{j[2]}_{j[3]:03d}"
        scene = make_scene(seed, j[2], j[3], frames)
        stats[name] = dict(scene.info, K=scene.K(height, width).round(6).tolist(),
                           moving_frames=sum(x["moving"] > 0 for x in s),
                           max_textureless=round(max(x["textureless"] for x in s), 4),
                           mean_dynamic=round(float(np.mean([x["dynamic"] for x in s])), 4))
    meta.update({
        "train": names["train"], "val": names["val"], "test": names["test"],
        "test_frames": [f"{n} {i}" for n in names["test"] for i in range(frames)],  # testing/ order
        "jpeg_quality": JPEG_QUALITY, "sky_depth": SKY_DEPTH, "camera_height": CAMERA_HEIGHT, "fps": FPS,
        "dynamic_threshold_px": DYNAMIC_THRESHOLD_PX,
        "flow": "float32 (2,H,W), frame i -> i+1, channel 0 = u (column), p_{i+1} = p_i + F",
        "pose": "4x4 T, X_{i+1} = R X_i + t (camera-i to camera-(i+1) coordinates)",
        "depth": "float32 (H,W) z-depth in metres; sky = sky_depth",
        "masks": {"moving": "on a moving vehicle", "dynamic": "moving and |F_gt - F_rigid| > 0.5 px",
                  "sky": "sky", "textureless": "on a uniform-colour surface",
                  "instance": "uint16 object id, 0 sky, 1 ground", "testing/mask": "moving"},
        "scene_stats": stats,
    })
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(tmp, meta_path)
    marker.unlink()
    return out


def _write_scene_bar(job: list, bar) -> list[dict]:
    class _Q:
        def put(self, _):
            bar.update(1)

    return _write_scene(tuple(job[:-1]) + (_Q(),))


def ensure_generated(out: PathLike, **kwargs) -> Path:
    """:func:`generate` unless ``out`` already holds a complete set with the same parameters."""
    keys = ("scenes", "frames", "height", "width", "seed", "ext", "test_scenes", "val_scenes")
    if is_generated(out, **{k: kwargs[k] for k in keys if k in kwargs}):
        return Path(out)
    return generate(out, **kwargs)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcpi.data.synthetic", description=__doc__.split("\n")[0])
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
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    out = generate(a.out, a.scenes, a.frames, a.height, a.width, a.seed, a.ext, a.test_scenes, a.val_scenes,
                   progress=not a.no_progress, workers=a.workers)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
