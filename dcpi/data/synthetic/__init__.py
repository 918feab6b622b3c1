"""Procedural synthetic driving sequences with exact ground truth (depth, flow, pose, masks).

Run ``python -m dcpi.data.synthetic --out DIR [--scenes N --val-scenes V --test-scenes T
--frames M --height H --width W --seed S --ext jpg|png --workers J]`` or call :func:`generate`.
:func:`ensure_generated` generates only when ``DIR/meta.json`` is missing or was written with
other parameters (``meta.json`` is written last, so its presence marks a complete set).

Modules, by job: :mod:`~dcpi.data.synthetic.textures` (antialiased materials, sky colour),
:mod:`~dcpi.data.synthetic.scene` (scene sampling), :mod:`~dcpi.data.synthetic.render` (ray
casting, exact GT), :mod:`~dcpi.data.synthetic.write` (the files, :func:`generate`),
:mod:`~dcpi.data.synthetic.cli` (the command line) and :mod:`~dcpi.data.synthetic.constants`;
every name listed below is importable from this package.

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
val_scenes=2, progress=True, workers=1, texture_contrast=1.0, purpose="depth") -> Path`` (defaults:
the ``DEFAULT_*`` constants; ``scenes`` counts training scenes only; ``purpose="flow"`` marks a set
for supervised flow pretraining in its ``meta.json``, see :mod:`dcpi.flow`), ``ensure_generated(out, **same)``,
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

from .cli import main
from .constants import (
    CAMERA_HEIGHT,
    DEFAULT_EXT,
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_SCENES,
    DEFAULT_SEED,
    DEFAULT_TEST_SCENES,
    DEFAULT_VAL_SCENES,
    DEFAULT_WIDTH,
    DEFAULT_WORKERS,
    DYNAMIC_THRESHOLD_PX,
    EDGE_FILTER_PX,
    FADE_HI_PX,
    FADE_LO_PX,
    FPS,
    GENERATOR_VERSION,
    INCOMPLETE_MARKER,
    JPEG_QUALITY,
    PNG_COMPRESSION,
    SAMPLING,
    SKY_DEPTH,
    PathLike,
)
from .render import render_frame, render_scene
from .scene import Box, Scene, make_scene
from .textures import Ground, Material, Noise, Painted, Rect, Uniform
from .write import ensure_generated, generate, is_generated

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
    "INCOMPLETE_MARKER",
    "Scene",
    "make_scene",
    "render_frame",
    "render_scene",
    "generate",
    "ensure_generated",
    "is_generated",
    "main",
]
