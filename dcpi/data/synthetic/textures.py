"""Antialiased procedural textures (materials) and the sky colour of the synthetic scenes."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .constants import EDGE_FILTER_PX, FADE_HI_PX, FADE_LO_PX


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
    pa: float | None = None
    pb: float | None = None
    ra: tuple | None = None
    rb: tuple | None = None
    invert: bool = False  # paint outside the rectangle (e.g. mortar between blocks)

    def support(self, a, b, ja, jb) -> np.ndarray | None:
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


def sky_colour(d: np.ndarray, params: dict) -> np.ndarray:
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
