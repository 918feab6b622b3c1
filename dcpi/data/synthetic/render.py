"""Ray casting and rendering: the image and the exact GT of one frame of a synthetic scene."""
from __future__ import annotations

import numpy as np

from .constants import (
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_SEED,
    DEFAULT_WIDTH,
    DYNAMIC_THRESHOLD_PX,
    MIN_HIT_DISTANCE,
    SAMPLING,
    SKY_DEPTH,
)
from .scene import Scene, make_scene
from .textures import sky_colour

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
    g = (d[..., 1] > 0) & (s > MIN_HIT_DISTANCE)
    depth[g], oid[g], axis[g] = s[g], 1, 1
    # boxes: vectorised culling, then a slab test over each bounding rectangle
    lo_all, hi_all = scene.box_bounds(i)
    corners = np.where(_BITS[None], hi_all[:, None], lo_all[:, None])  # (B,8,3)
    Xc = (corners - c) @ R
    z = Xc[..., 2]
    keep = (z.max(1) > MIN_HIT_DISTANCE) & (z.min(1) <= SKY_DEPTH)
    front = z > MIN_HIT_DISTANCE
    zs = np.where(front, z, 1.0)
    pu = np.where(front, fx * Xc[..., 0] / zs + cx, np.nan)
    pv = np.where(front, fy * Xc[..., 1] / zs + cy, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        umin, umax = np.nanmin(np.where(keep[:, None], pu, 0.0), 1), np.nanmax(np.where(keep[:, None], pu, 0.0), 1)
        vmin, vmax = np.nanmin(np.where(keep[:, None], pv, 0.0), 1), np.nanmax(np.where(keep[:, None], pv, 0.0), 1)
    for bi in np.nonzero(keep & ~front.all(1))[0]:  # straddling the near plane: add edge crossings
        za, zb_ = z[bi, _EDGES[:, 0]], z[bi, _EDGES[:, 1]]
        cross = (za > MIN_HIT_DISTANCE) != (zb_ > MIN_HIT_DISTANCE)
        t = ((MIN_HIT_DISTANCE - za) / (zb_ - za))[cross][:, None]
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
        hit = (tn <= tf) & (tn > MIN_HIT_DISTANCE) & (tn < zb)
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
        col[sky] = sky_colour(d[sky], scene.sky)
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
    for k, s0, s1 in zip(ks, starts, ends, strict=True):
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
