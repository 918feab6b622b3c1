"""Camera geometry of DCPI-Depth: pure, batched, differentiable functions.

Convention (used everywhere in dcpi, stated once here)
------------------------------------------------------
* ``T`` (B,4,4) maps *target*-camera coordinates to *source*-camera coordinates,
  ``X_s = R @ X_t + t``, exactly as in the paper's eq. (1).
* Flow ``F_{t->s}`` (B,2,H,W) is in pixels: ``p_s = p_t + F(p_t)``; channel 0 is the
  horizontal (``u``, column) component, channel 1 the vertical (``v``, row) one.
* ``K`` (B,3,3) is in pixels of the tensor's own resolution, one matrix per sample.
* Pixel centres sit at integer coordinates: pixel ``(v, u)`` of an image is at ``u`` in
  ``[0, W-1]``, ``v`` in ``[0, H-1]``.  Hence ``grid_sample`` is always called with
  ``align_corners=True`` (normalised -1/+1 are the centres of the first/last pixel), a
  horizontal flip maps ``u -> W-1-u`` (``cx -> W-1-cx``), and resizing by a factor ``s``
  maps ``u -> (u+0.5)*s - 0.5`` (the half-pixel convention of antialiased resizing).
* Depth is the z-coordinate in the camera frame (not the ray length).
* Nothing assumes a fixed batch size; every function broadcasts over ``B``.

Functions return their validity masks explicitly (bool tensors); callers average over valid
pixels only.  Where a quantity is undefined the value is replaced by a finite placeholder and
the mask is False, so that both the value and its gradient stay finite.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Literal, ParamSpec, TypeVar

import kornia.geometry.conversions as KC
import torch
import torch.nn.functional as F
from torch import Tensor

# the hand-written autograd kernels (bit-identical to autograd; see each one's docstring)
from dcpi._kernels import _Project, _project_ops, _sample_grid, _SampleGrid

__all__ = [
    "pixel_grid",
    "pixel_rays",
    "pose_vec2mat",
    "invert_pose",
    "scale_intrinsics",
    "flip_intrinsics",
    "backproject",
    "project",
    "transform_points",
    "rigid_flow",
    "rotational_flow",
    "derotate_flow",
    "release_flow_bias",
    "warp",
    "sample",
    "triangulate_depth",
    "flow_divergence",
    "depth_gradient",
    "dpc_terms",
]

_EPS = 1e-6
P = ParamSpec("P")
R = TypeVar("R")


def _no_autocast(fn: Callable[P, R]) -> Callable[P, R]:
    """Run ``fn`` with autocast disabled on the device of its first tensor argument: autocast
    would otherwise run every ``@`` (matmul) in fp16/bf16 even on float32 inputs."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        dev = next((a.device.type for a in (*args, *kwargs.values()) if isinstance(a, Tensor)), "cpu")
        with torch.autocast(dev, enabled=False):
            return fn(*args, **kwargs)

    return wrapper


def _f32(x: Tensor) -> Tensor:
    """Geometry runs in float32 even under autocast (fp16 loses sub-pixel precision)."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def pixel_grid(batch: int, height: int, width: int, *, device: torch.device | str | None = None,
               dtype: torch.dtype = torch.float32) -> Tensor:
    """Pixel-centre coordinates (B,2,H,W): channel 0 = u (column), channel 1 = v (row)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v], 0).unsqueeze(0).expand(batch, 2, height, width)


@functools.lru_cache(maxsize=64)
def _cached_grid(height: int, width: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(grid (1,2,H,W), homogeneous (1,3,H*W)) for one (shape, device, dtype), built once.

    Internal and read-only (callers only read them; ``pixel_grid`` stays a fresh tensor for
    outside use). Built outside inference mode so that autograd may save them."""
    with torch.inference_mode(False), torch.no_grad():
        grid = pixel_grid(1, height, width, device=device, dtype=dtype).contiguous()
        ph = torch.cat([grid, torch.ones_like(grid[:, :1])], 1).reshape(1, 3, -1)
    return grid, ph


def _grid(batch: int, height: int, width: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    return _cached_grid(height, width, torch.device(device), dtype)[0].expand(batch, 2, height, width)


def _homogeneous(batch: int, height: int, width: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    return _cached_grid(height, width, torch.device(device), dtype)[1].expand(batch, 3, height * width)


@_no_autocast
def pixel_rays(K: Tensor, height: int, width: int) -> Tensor:
    """``K^{-1} p~`` for every pixel, (B,3,H*W): the rays that ``backproject`` scales by depth.
    Callers that back-project several depths with one ``K`` compute them once and pass them."""
    K = _f32(K)
    return torch.linalg.inv(K) @ _homogeneous(K.shape[0], height, width, K.device, K.dtype)


def disp_to_depth(disp: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> tuple[Tensor, Tensor]:
    """Sigmoid disparity -> ``(scaled_disp, depth)`` with depth in [min_depth, max_depth]
    (Monodepth2's mapping: the disparity is affine in [1/max_depth, 1/min_depth])."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


@_no_autocast
def pose_vec2mat(vec: Tensor) -> Tensor:
    """(B,6) ``[axis-angle (3), translation (3)]`` -> T (B,4,4) with ``X_s = R X_t + t``.

    The rotation is ``exp([w]_x)`` (Rodrigues, through kornia), applied before the translation.
    """
    vec = _f32(vec)
    R = KC.axis_angle_to_rotation_matrix(vec[:, :3])
    T = torch.zeros(vec.shape[0], 4, 4, device=vec.device, dtype=vec.dtype)
    T[:, :3, :3] = R
    T[:, :3, 3] = vec[:, 3:]
    T[:, 3, 3] = 1.0
    return T


@_no_autocast
def invert_pose(T: Tensor) -> Tensor:
    """Inverse of a rigid transform (B,4,4): ``[R^T, -R^T t]`` (exact, no general inverse)."""
    T = _f32(T)
    R = T[:, :3, :3]
    t = T[:, :3, 3:]
    Rt = R.transpose(1, 2)
    out = torch.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3:] = -Rt @ t
    out[:, 3, 3] = 1.0
    return out


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """K (...,3,3) of an image resized by factors (sx, sy), pixel-centre convention.

    ``u' = (u + 0.5) sx - 0.5`` gives ``fx' = sx fx`` and ``cx' = sx (cx + 0.5) - 0.5``.
    """
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * sx
    K[..., 0, 1] = K[..., 0, 1] * sx
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 1] = K[..., 1, 1] * sy
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def flip_intrinsics(K: Tensor, width: int) -> Tensor:
    """K (...,3,3) after a horizontal flip ``u -> W-1-u``: ``cx -> W-1-cx`` (fx stays positive:
    the flipped image is a valid image of a mirrored world, not a camera with negative fx)."""
    K = K.clone()
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


@_no_autocast
def backproject(depth: Tensor, K: Tensor, rays: Tensor | None = None) -> Tensor:
    """Depth (B,1,H,W) -> camera points (B,3,H,W): ``X = D K^{-1} p~``.

    ``rays``: ``pixel_rays(K, H, W)`` when the caller already has them."""
    depth, K = _f32(depth), _f32(K)
    B, _, H, W = depth.shape
    if rays is None:
        rays = pixel_rays(K, H, W)
    return (rays * depth.reshape(B, 1, -1)).reshape(B, 3, H, W)


@_no_autocast
def transform_points(points: Tensor, T: Tensor) -> Tensor:
    """Apply T (B,4,4) to points (B,3,H,W): ``R X + t``."""
    points, T = _f32(points), _f32(T)
    B, _, H, W = points.shape
    X = T[:, :3, :3] @ points.reshape(B, 3, -1) + T[:, :3, 3:]
    return X.reshape(B, 3, H, W)


@_no_autocast
def project(points: Tensor, K: Tensor, min_depth: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Camera points (B,3,H,W) -> (pixels (B,2,H,W), valid (B,1,H,W)).

    ``valid`` is ``z > min_depth``; for invalid points z is clamped before the division so the
    result and its gradient stay finite (their value is meaningless and masked).
    """
    points, K = _f32(points), _f32(K)
    if K.requires_grad and torch.is_grad_enabled():
        return _project_ops(points, K, min_depth)[:2]
    if points.requires_grad and torch.is_grad_enabled():
        return _Project.apply(points, K, min_depth)
    with torch.no_grad():
        return _project_ops(points, K, min_depth)[:2]


@_no_autocast
def rigid_flow(depth: Tensor, K: Tensor, T: Tensor, min_depth: float = 1e-3,
               rays: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Rigid flow F^R_{t->s} of eq. (1): ``p~_t + [F;0] ~ K [R|t] [D K^{-1} p~_t; 1]``.

    Returns (flow (B,2,H,W), valid (B,1,H,W)) where ``valid`` marks points in front of the
    source camera. ``rays``: ``pixel_rays(K, H, W)``, if the caller has them.
    """
    pts = transform_points(backproject(depth, K, rays), T)
    pix, valid = project(pts, K, min_depth)
    B, _, H, W = depth.shape
    return pix - _grid(B, H, W, depth.device, pix.dtype), valid


@_no_autocast
def rotational_flow(K: Tensor, R: Tensor, height: int, width: int, min_depth: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Rotational flow F^Rot_{t->s} of eq. (10), used by eq. (9) ``F^Tra = F^O - F^Rot``.

    With ``t = 0`` the depth cancels in eq. (10), leaving the homography ``K R K^{-1}``; the
    result equals ``rigid_flow(D, K, [R|0])`` for any D.  Returns (flow, valid) where valid marks
    rays that stay in front of the rotated camera.
    """
    K, R = _f32(K), _f32(R)
    B = K.shape[0]
    Hm = K @ R @ torch.linalg.inv(K)
    pix = _grid(B, height, width, K.device, K.dtype)
    ph = _homogeneous(B, height, width, K.device, K.dtype)
    x = (Hm @ ph).reshape(B, 3, height, width)
    z = x[:, 2:3]
    valid = z > min_depth
    z_safe = torch.where(valid, z, torch.full_like(z, min_depth))
    return x[:, :2] / z_safe - pix, valid


def release_flow_bias(flow: Tensor) -> Tensor:
    """The official release's pixel -> flow conversion, a release defect reproduced on request only.

    Its Project3D normalises the projected pixel ``p' = p + F`` (eq. 1 or eq. 10) to [-1, 1] by
    ``W-1`` and ``H-1`` and its flow multiplies back by ``W/2`` and ``H/2``, so its flow is
    ``F + [u'/(W-1), v'/(H-1)]``: up to 1 px too large. Returns that biased flow (B,2,H,W)."""
    H, W = flow.shape[-2:]
    if H < 2 or W < 2:
        raise ValueError(f"release_flow_bias needs H, W >= 2, got {H}x{W}")
    proj = flow + _grid(flow.shape[0], H, W, flow.device, flow.dtype)
    return flow + proj / flow.new_tensor([W - 1.0, H - 1.0]).view(1, 2, 1, 1)


@_no_autocast
def derotate_flow(flow: Tensor, K: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Exact translational flow: map each source pixel through the inverse rotation homography.

    From ``X_s = R X_t + t`` follows ``R^T X_s = X_t + R^T t``: the source camera rotated back
    by ``R^T`` sees a pure translation ``t' = R^T t``. Its pixels are ``K R^T K^{-1} p~_s``, so
    this returns ``(F^Tra, valid)`` with ``F^Tra = pi(K R^T K^{-1} (p~_t + [F;0])) - p_t``, to be
    used with ``t' = R^T t`` in ``dpc_terms``. Eq. (9)'s ``F^O - F^Rot`` equals it only to first
    order in the rotation angle.
    """
    flow, K, R = _f32(flow), _f32(K), _f32(R)
    B, _, H, W = flow.shape
    Hinv = K @ R.transpose(1, 2) @ torch.linalg.inv(K)
    pix = _grid(B, H, W, flow.device, flow.dtype)
    ps = torch.cat([pix + flow, torch.ones_like(pix[:, :1])], 1).reshape(B, 3, -1)
    x = (Hinv @ ps).reshape(B, 3, H, W)
    z = x[:, 2:3]
    valid = z > 1e-6
    z_safe = torch.where(valid, z, torch.full_like(z, 1e-6))
    return x[:, :2] / z_safe - pix, valid


@_no_autocast
def warp(image: Tensor, flow: Tensor, with_in_bounds: bool = True) -> tuple[Tensor, Tensor | None]:
    """Sample ``image`` (B,C,H,W) at ``p + flow(p)``: returns (warped, in_bounds (B,1,H,W)).

    Bilinear ``grid_sample`` with ``align_corners=True`` (pixel-centre convention, see module
    docstring) and ``padding_mode="border"``; ``in_bounds`` marks pixels whose sample point lies
    inside the source image (``0 <= u <= W-1``, ``0 <= v <= H-1``).  The image and flow may
    have different spatial sizes only if flow is given at the image resolution (it is not
    rescaled here). ``with_in_bounds=False``: ``in_bounds`` is not computed and is None (a caller
    that keeps out-of-view pixels saves its seven passes).
    """
    flow = _f32(flow)
    B, _, H, W = flow.shape
    p = _grid(B, H, W, flow.device, flow.dtype) + flow
    u, v = p[:, 0], p[:, 1]
    # Keep the sampling coordinates finite and bounded for grid_sample; out-of-range pixels are
    # flagged by in_bounds anyway.
    if p.requires_grad and torch.is_grad_enabled():
        grid = _SampleGrid.apply(p)
    else:
        grid = _sample_grid(p)[0]
    out = sample(image, grid)
    if not with_in_bounds:
        return out, None
    inb = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return out, inb.unsqueeze(1)


def sample(image: Tensor, grid: Tensor) -> Tensor:
    """``image`` (B,C,H,W) sampled at ``grid`` (B,H,W,2) of normalised coordinates, as :func:`warp`
    samples (bilinear, border padding, ``align_corners=True``)."""
    return F.grid_sample(_f32(image), grid, mode="bilinear", padding_mode="border", align_corners=True)


@_no_autocast
def triangulate_depth(
    flow: Tensor,
    K: Tensor,
    T: Tensor,
    method: Literal["lsq", "paper"] = "lsq",
    min_parallax: float = 0.1,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    rays: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Geometric depth D^G_t from dense correspondences and ego-motion, eqs. (3)-(6).

    With normalised coordinates ``p^_t = K^{-1} p~_t`` and ``p^_s = K^{-1}(p~_t + [F;0])`` (eq. 3),
    eq. (5) gives, for i in {1,2}, the linear equation ``a_i D = b_i`` with
    ``a_i = p^_{s,i} r_3^T p^_t - r_i^T p^_t`` and ``b_i = t_i - p^_{s,i} t_3``.

    * ``method="paper"``: eq. (6) as printed, ``D = (b_1 + b_2) / (a_1 + a_2)``.
    * ``method="lsq"`` (default): the per-pixel least-squares solution of the two equations,
      each weighted by its focal length so that residuals are in pixels:
      ``D = sum_i f_i^2 a_i b_i / sum_i f_i^2 a_i^2``.  Unlike eq. (6) it does not break down
      when ``a_1 = -a_2`` (parallax along the image diagonal).

    ``f_i a_i`` is the rotation-compensated translational parallax in pixels per unit depth
    ratio; the relative depth error caused by a flow error ``e`` (pixels) is about
    ``e / |f a|``.  Pixels are invalid when the parallax (``||f a||`` for lsq,
    ``|mean(f) (a_1 + a_2)|`` for paper) is below ``min_parallax`` pixels, when the depth is
    non-finite, ``<= min_depth`` (behind the target camera) or above ``max_depth``, or when the
    point lies behind the source camera (``D r_3^T p^_t + t_3 <= min_depth``).

    Returns (depth (B,1,H,W), valid (B,1,H,W)); invalid depth is set to ``min_depth`` (finite,
    gradient-safe). ``rays``: ``pixel_rays(K, H, W)`` (the normalised ``p^_t``), if the caller
    has them.
    """
    flow, K, T = _f32(flow), _f32(K), _f32(T)
    B, _, H, W = flow.shape
    Kinv = torch.linalg.inv(K)
    pix = _grid(B, H, W, flow.device, flow.dtype)
    ones = torch.ones_like(pix[:, :1])
    pt = (Kinv @ _homogeneous(B, H, W, flow.device, flow.dtype)) if rays is None else rays  # (B,3,N)
    ps = (Kinv @ torch.cat([pix + flow, ones], 1).reshape(B, 3, -1))
    R, t = T[:, :3, :3], T[:, :3, 3]
    rp = R @ pt  # rows r_i^T p^_t, (B,3,N)
    a = ps[:, :2] * rp[:, 2:3] - rp[:, :2]  # (B,2,N)
    b = t[:, :2, None] - ps[:, :2] * t[:, 2:3, None]
    f = torch.stack([K[:, 0, 0], K[:, 1, 1]], 1)[:, :, None]  # (B,2,1)
    if method == "lsq":
        fa, fb = f * a, f * b
        den = (fa * fa).sum(1)
        num = (fa * fb).sum(1)
        parallax = den.clamp_min(0).sqrt()
    elif method == "paper":
        den = a.sum(1)
        num = b.sum(1)
        parallax = den.abs() * f.mean(1)
    else:
        raise ValueError(f"triangulate_depth: unknown method {method!r}; expected 'lsq' or 'paper'")
    ok = parallax >= min_parallax
    den_safe = torch.where(ok, den, torch.ones_like(den))
    depth = num / den_safe
    z_src = depth * rp[:, 2] + t[:, 2:3]
    valid = ok & torch.isfinite(depth) & (depth > min_depth) & (z_src > min_depth)
    if max_depth is not None:
        valid = valid & (depth <= max_depth)
    depth = torch.where(valid, depth, torch.full_like(depth, min_depth))
    return depth.reshape(B, 1, H, W), valid.reshape(B, 1, H, W)


def _central_diff(x: Tensor) -> tuple[Tensor, Tensor]:
    """Unnormalised central differences of eq. (8): d/du ~ x(u+1)-x(u-1), d/dv ~ x(v+1)-x(v-1).

    The one-pixel border (where eq. (8)'s four-neighbour stencil is undefined) is 0 in both
    outputs; callers mask it with ``interior_mask``.
    """
    du = torch.zeros_like(x)
    dv = torch.zeros_like(x)
    du[..., 1:-1, 1:-1] = x[..., 1:-1, 2:] - x[..., 1:-1, :-2]
    dv[..., 1:-1, 1:-1] = x[..., 2:, 1:-1] - x[..., :-2, 1:-1]
    return du, dv


def interior_mask(batch: int, height: int, width: int, device: torch.device | str | None = None) -> Tensor:
    """(B,1,H,W) bool: pixels that have all four neighbours (eq. 8's stencil is defined)."""
    m = torch.zeros(batch, 1, height, width, dtype=torch.bool, device=device)
    m[..., 1:-1, 1:-1] = True
    return m


@_no_autocast
def flow_divergence(flow: Tensor) -> Tensor:
    """div F of eq. (8), as printed: ``F_u(u+1,v) - F_u(u-1,v) + F_v(u,v+1) - F_v(u,v-1)``.

    Unnormalised central differences (twice the derivative). (B,2,H,W) -> (B,1,H,W); the
    one-pixel border is 0 (see ``interior_mask``).
    """
    flow = _f32(flow)
    du, _ = _central_diff(flow[:, 0:1])
    _, dv = _central_diff(flow[:, 1:2])
    return du + dv


@_no_autocast
def depth_gradient(depth: Tensor) -> Tensor:
    """Depth gradient with eq. (8)'s stencil: (B,1,H,W) -> (B,2,H,W) ``[dD/du, dD/dv]`` (x2).

    Using the same unnormalised stencil as ``flow_divergence`` keeps C^F and C^D of eq. (14)
    on the same scale (both are twice the continuous quantity).
    """
    du, dv = _central_diff(_f32(depth))
    return torch.cat([du, dv], 1)


@_no_autocast
def dpc_terms(
    depth: Tensor,
    flow_tra: Tensor,
    K: Tensor,
    t: Tensor,
    min_t3: float = 1e-5,
    min_depth: float = 1e-3,
) -> tuple[Tensor, Tensor, Tensor]:
    """Differential properties C^F and C^D of eq. (14), for *our* T convention.

    The paper derives eqs. (11)-(14) with ``D_s = D_t - t_3`` (eq. 11). With ``X_s = X_t + t``
    (R = I after removing F^Rot, eq. 9) we have ``D_s = D_t + t_3``, and the translational flow
    is ``F^Tra = -t_3 q_t / (D_t + t_3)`` with ``q_t = p_t - p_o - [fx t_1/t_3, fy t_2/t_3]``
    (eq. 13; p_o = principal point from K).  Taking the divergence (eq. 12) and rearranging:

    ``C^F = -(D_t + t_3)/t_3 * div F^Tra - div p``,  ``C^D = -q_t . grad D_t / (D_t + t_3)``,

    i.e. the paper's formulas with t replaced by -t (derivation in docs/fidelity.md).  ``div``
    and ``grad`` use eq. (8)'s unnormalised stencil, under which ``div p = 4``.

    Args: depth (B,1,H,W); flow_tra (B,2,H,W) = F^O - F^Rot; K (B,3,3); t (B,3).
    Returns (C_F, C_D, valid), each (B,1,H,W).  ``valid`` is False on the border, where
    ``|t_3| < min_t3`` (no forward motion: eq. 13 undefined), where ``D_t + t_3 <= min_depth``
    (behind the source camera), and where anything is non-finite.
    """
    depth, flow_tra, K, t = _f32(depth), _f32(flow_tra), _f32(K), _f32(t)
    B, _, H, W = depth.shape
    t3 = t[:, 2].reshape(B, 1, 1, 1)
    t_ok = t3.abs() >= min_t3
    t3_safe = torch.where(t_ok, t3, torch.full_like(t3, min_t3))
    fx = K[:, 0, 0].reshape(B, 1, 1)
    fy = K[:, 1, 1].reshape(B, 1, 1)
    cx = K[:, 0, 2].reshape(B, 1, 1)
    cy = K[:, 1, 2].reshape(B, 1, 1)
    pix = _grid(B, H, W, depth.device, depth.dtype)
    t1 = t[:, 0].reshape(B, 1, 1)
    t2 = t[:, 1].reshape(B, 1, 1)
    t3s = t3_safe.reshape(B, 1, 1)
    q = torch.stack([pix[:, 0] - cx - fx * t1 / t3s, pix[:, 1] - cy - fy * t2 / t3s], 1)
    ds = depth + t3_safe
    ds_ok = ds > min_depth
    ds_safe = torch.where(ds_ok, ds, torch.full_like(ds, 1.0))
    div_p = 4.0  # eq. (8) stencil applied to p = (u, v): (u+1)-(u-1) + (v+1)-(v-1)
    c_f = -(ds_safe / t3_safe) * flow_divergence(flow_tra) - div_p
    c_d = -(q * depth_gradient(depth)).sum(1, keepdim=True) / ds_safe
    valid = interior_mask(B, H, W, device=depth.device) & t_ok & ds_ok
    valid = valid & torch.isfinite(c_f) & torch.isfinite(c_d)
    zero = torch.zeros_like(c_f)
    return torch.where(valid, c_f, zero), torch.where(valid, c_d, zero), valid
