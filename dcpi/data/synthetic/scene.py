"""Scene sampling: streets, buildings, vehicles and the ego trajectory of one synthetic scene."""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .constants import CAMERA_HEIGHT, DEFAULT_FRAMES, SKY_DEPTH, SPLIT_INDEX
from .textures import Ground, Material, Noise, Painted, Rect, Uniform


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
    traj: np.ndarray | None = None
    origin: np.ndarray | None = None  # static boxes: world position of the local origin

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


def _make_vehicle(rng, kind: str, along: int, traj: np.ndarray | None) -> Box:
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


def scale_textures(scene: Scene, contrast: float) -> Scene:
    """Multiply the amplitude of every textured (:class:`Noise`) material of ``scene`` by
    ``contrast``, in place. Uniform-colour surfaces stay uniform, so the texture-less cases and
    their masks are unchanged; the random draws are the same, so geometry, motion and GT are too."""
    seen: set[int] = set()

    def walk(obj) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, Noise):
            obj.amps = obj.amps * float(contrast)
        elif isinstance(obj, (list, tuple)):
            for x in obj:
                walk(x)
        elif isinstance(obj, (Material, Box)):
            for x in vars(obj).values():
                walk(x)

    walk(scene.boxes)
    walk(scene.ground)
    return scene


def make_scene(seed: int, split: str = "train", index: int = 0, frames: int = DEFAULT_FRAMES,
               texture_contrast: float = 1.0) -> Scene:
    """Build the scene ``index`` of ``split`` for ``seed`` (independent of the image size)."""
    if frames < 2:
        raise ValueError(f"make_scene: need at least 2 frames, got {frames}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_INDEX[split], int(index)]))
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
    x_lane = lambda k, side=1: side * (k + 0.5) * lane_w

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

    def try_add(make: Callable[[], Box], tries: int = 20) -> Box | None:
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
    scene = Scene(f"{split}_{index:03d}", M, K_norm, R, c, movers + statics, ground, sky, info)
    return scale_textures(scene, texture_contrast) if texture_contrast != 1.0 else scene
