"""A tiny analytic scene for loss tests: a textured slanted plane seen from two cameras.

Independent of dcpi.geometry: images are rendered by ray-plane intersection, with a smooth
texture defined on the plane, so that warping with GT depth and pose must reproduce them.
"""
from __future__ import annotations

import math

import torch

from dcpi.geometry import pose_vec2mat


def _texture(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smooth 3-channel texture of plane coordinates (a, b) in metres; values in [0,1]."""
    c = []
    for k, (fa, fb, ph) in enumerate([(1.3, 0.7, 0.0), (0.9, 1.7, 1.0), (2.1, 1.1, 2.0)]):
        v = 0.5 + 0.25 * torch.sin(fa * a * 2 * math.pi / 2 + ph) * torch.cos(fb * b * 2 * math.pi / 2) \
            + 0.2 * torch.sin(0.37 * a * 2 * math.pi + 0.53 * b * 2 * math.pi + k)
        c.append(v)
    return torch.stack(c, 1).clamp(0, 1)


def render_plane(K: torch.Tensor, T: torch.Tensor, H: int, W: int, n=(0.15, -0.1, 1.0), d=8.0):
    """Render the plane ``n . X_t = d`` (target coordinates) from the camera with pose T
    (X_cam = R X_t + t). Returns (image (B,3,H,W), depth (B,1,H,W) in that camera)."""
    B = K.shape[0]
    dt = K.dtype
    n = torch.tensor(n, dtype=dt)
    n = n / n.norm()
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    ph = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
    rays = torch.linalg.inv(K) @ ph  # (B,3,N), z = 1
    R, t = T[:, :3, :3], T[:, :3, 3:]
    # X_t = R^T (lam r - t);  n . X_t = d
    nR = (R @ n.reshape(1, 3, 1)).transpose(1, 2)  # n^T R^T as row: (B,1,3)
    lam = (d + nR @ t) / (nR @ rays)  # (B,1,N)
    Xc = lam * rays
    Xt = R.transpose(1, 2) @ (Xc - t)
    # plane coordinates: two axes orthogonal to n
    e1 = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0], dtype=dt))
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(n, e1)
    a = (e1.reshape(1, 3, 1) * Xt).sum(1)
    b = (e2.reshape(1, 3, 1) * Xt).sum(1)
    img = _texture(a, b).reshape(B, 3, H, W)
    depth = Xc[:, 2].reshape(B, 1, H, W)
    return img, depth


def make_scene(B=2, H=64, W=96, dtype=torch.float32, seed=0, t=(0.05, 0.0, -0.4), rot=(0.0, 0.01, 0.0)):
    """Three frames [0, -1, +1] of the plane; camera moves forward (t3 < 0 towards +1)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0] = 0.58 * W * (1 + 0.05 * torch.rand(B, generator=g))
    K[:, 1, 1] = 1.92 * H * 0.5 * (1 + 0.05 * torch.rand(B, generator=g))
    K[:, 0, 2] = (W - 1) / 2 + torch.rand(B, generator=g)
    K[:, 1, 2] = (H - 1) / 2 - torch.rand(B, generator=g)
    K[:, 2, 2] = 1
    vec = torch.tensor([list(rot) + list(t)], dtype=dtype).expand(B, 6)
    T_next = pose_vec2mat(vec)
    T_prev = pose_vec2mat(-vec)  # a symmetric approximation is fine: each frame is rendered exactly
    eye = torch.eye(4, dtype=dtype).expand(B, 4, 4).clone()
    img0, depth0 = render_plane(K, eye, H, W)
    imgm, _ = render_plane(K, T_prev, H, W)
    imgp, _ = render_plane(K, T_next, H, W)
    frames = torch.stack([img0, imgm, imgp], 1)
    return {"frames": frames, "K": K, "depth": depth0, "poses": {-1: T_prev, 1: T_next}, "frame_ids": [0, -1, 1]}
