"""PCG stream losses (paper eq. 2, Monodepth2 style): SSIM + L1, min-reprojection, auto-mask,
edge-aware smoothness.

Hand-written rather than taken from kornia: eq. (2) needs Monodepth2's exact SSIM (3x3 mean
filter, reflection padding, C1 = 0.01^2, C2 = 0.03^2, output (1-SSIM)/2 clamped to [0,1]);
kornia's SSIM uses a Gaussian window and different padding.

Speed (issue 17; the values are unchanged bit for bit, ``tests/test_loss_equality.py`` pins
them): the 3x3 mean is a nine-term sum of shifted slices (``box3``, ``avg_pool2d``'s own sum
order, several times faster on the CPU), and the target's statistics (its padding, ``mu_y``,
``sigma_y``) do not depend on the prediction, so the objective computes them once per step
(:func:`target_stats`) and reuses them for every source frame and scale. The eager per-pair
kernel (:class:`_PhotometricError`) has a hand-written backward that performs autograd's own
floating-point operations in autograd's order, with fewer memory passes (same bits, tested).
On the CPU the per-pair kernel runs, by default, as one fused C++ loop of the same operations in
the same order (:mod:`dcpi.losses._fused_cpu`; same bits, tested), built on first use; the torch
formulation here stays the reference, the GPU path and the fallback.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from dcpi._kernels import CLAMP_GRAD_INCLUSIVE
from dcpi.losses import _fused_cpu as _fused
from dcpi.losses.common import masked_mean

C1 = 0.01**2
C2 = 0.03**2


def _sum9(src: Tensor, out: Tensor) -> Tensor:
    """``out`` (..., H, W) = the nine shifted (H, W) windows of ``src`` (..., H+2, W+2) summed in
    raster order, ``((s00 + s01) + s02) + s10 ...``: ``avg_pool2d``'s order (and, on a gradient
    padded by 2, ``avg_pool2d_backward``'s), written into ``out`` without a first copy."""
    H, W = out.shape[-2:]
    torch.add(src[..., :H, :W], src[..., :H, 1:W + 1], out=out)
    for i in range(3):
        for j in range(3):
            if 3 * i + j >= 2:
                out.add_(src[..., i:i + H, j:j + W])
    return out


def box3(xp: Tensor) -> Tensor:
    """3x3 mean of a padded (..., H+2, W+2) tensor -> (..., H, W): ``avg_pool2d(xp, 3, 1)``,
    bit for bit (the same nine-term sum in the same order, then / 9) and several times faster
    on the CPU, where ``avg_pool2d`` with few channels is slow."""
    return _sum9(xp, xp.new_empty((*xp.shape[:-2], xp.shape[-2] - 2, xp.shape[-1] - 2))).div_(9.0)


def _box3_adjoint(g: Tensor) -> Tensor:
    """Adjoint of :func:`box3`, (..., H, W) -> (..., H+2, W+2): ``avg_pool2d_backward``'s sum
    (each input pixel gathers ``g / 9`` of its nine outputs in raster order)."""
    return _sum9(_pad2_div9(g), g.new_empty((*g.shape[:-2], g.shape[-2] + 2, g.shape[-1] + 2)))


def _box3_traced(xp: Tensor) -> Tensor:
    """:func:`box3` as plain slices and adds, the form ``torch.compile`` traces (the compiled
    kernel of ``set_compiled``; its gradients were checked in this form, ``out=`` writes into
    slices are lowered differently by inductor)."""
    H, W = xp.shape[-2] - 2, xp.shape[-1] - 2
    out = xp[..., :H, :W].clone()
    for i in range(3):
        for j in range(3):
            if i or j:
                out.add_(xp[..., i:i + H, j:j + W])
    return out.div_(9.0)


def _box3_adjoint_traced(g: Tensor) -> Tensor:
    """:func:`_box3_adjoint` in the traced form (see :func:`_box3_traced`)."""
    gp = F.pad(g / 9.0, (2, 2, 2, 2))
    H, W = gp.shape[-2] - 2, gp.shape[-1] - 2
    out = gp[..., :H, :W].clone()  # = 0 + first term
    for i in range(3):
        for j in range(3):
            if i or j:
                out.add_(gp[..., i:i + H, j:j + W])
    return out


def _pad2_div9(g: Tensor, div: float = 9.0) -> Tensor:
    """``F.pad(g / div, (2, 2, 2, 2))`` with the quotient written into the zero frame directly."""
    H, W = g.shape[-2:]
    gp = g.new_empty((*g.shape[:-2], H + 4, W + 4))
    gp[..., :2, :].zero_()
    gp[..., H + 2:, :].zero_()
    gp[..., 2:H + 2, :2].zero_()
    gp[..., 2:H + 2, W + 2:].zero_()
    torch.div(g, div, out=gp[..., 2:H + 2, 2:W + 2])
    return gp


class _Box3(torch.autograd.Function):
    @staticmethod
    def forward(ctx, xp):
        return _box3_traced(xp)

    @staticmethod
    def backward(ctx, g):
        return _box3_adjoint_traced(g)


def mean3(xp: Tensor) -> Tensor:
    """Differentiable :func:`box3` (its backward is :func:`_box3_adjoint`), in the form that
    ``torch.compile`` traces (used by :func:`_ssim_l1` and :func:`ssim_dissimilarity`)."""
    return _Box3.apply(xp) if (xp.requires_grad and torch.is_grad_enabled()) else _box3_traced(xp)


def _pad(x: Tensor) -> Tensor:
    return F.pad(x, (1, 1, 1, 1), mode="reflect")


class TargetStats(NamedTuple):
    """The target image's SSIM statistics, shared by every prediction compared with it."""

    y: Tensor  # (B,C,H,W) the target
    yp: Tensor  # reflection-padded target (B,C,H+2,W+2)
    mu: Tensor  # its 3x3 mean
    mu2: Tensor  # mu ** 2
    sigma: Tensor  # its 3x3 variance


@torch.no_grad()
def target_stats(target: Tensor) -> TargetStats:
    """:class:`TargetStats` of ``target`` (no gradient: the target is data)."""
    y = target.detach().contiguous()  # a frame of (B,F,3,H,W) is a strided view
    yp = _pad(y)
    mu = box3(yp)
    mu2 = mu**2
    return TargetStats(y, yp, mu, mu2, box3(yp * yp) - mu2)


def _ssim_l1(x: Tensor, y: Tensor, yp: Tensor, mu: Tensor, mu2: Tensor, sigma: Tensor, alpha: float) -> Tensor:
    """The objective's per-pair kernel: eq. (2) of ``x`` against a target given by its
    statistics (the operations of ``photometric_error``, in its order)."""
    l1 = (x - y).abs().mean(1, keepdim=True)
    ssim = _ssim(x, TargetStats(y, yp, mu, mu2, sigma))
    return alpha * ssim.mean(1, keepdim=True) + (1 - alpha) * l1


def _photometric_forward(x: Tensor, y: Tensor, yp: Tensor, mu_y: Tensor, mu2: Tensor, sigma_y: Tensor,
                         alpha: float, keep: bool):
    """:func:`_ssim_l1`'s forward, value for value (same operations, same order, so the same
    bits), with fewer memory passes: ``mu_x ** 2`` once, ``2 mu_x mu_y`` from ``mu_x mu_y``
    (doubling is exact), in-place updates, no pad/clone copies in the 3x3 sums. Returns the
    (B,1,H,W) error and, with ``keep``, what :class:`_PhotometricError`'s backward needs."""
    t1 = x - y
    l1 = t1.abs().mean(1, keepdim=True)
    xp = _pad(x)
    mu_x = box3(xp)
    buf = xp * xp
    sigma_x = box3(buf)
    torch.mul(xp, yp, out=buf)
    sigma_xy = box3(buf)
    del buf
    p = mu_x * mu_x  # mu_x ** 2 (pow 2 is x * x, bit for bit)
    sigma_x.sub_(p)
    p2 = mu_x * mu_y
    sigma_xy.sub_(p2)
    A = p2.mul_(2).add_(C1)  # (2 mu_x) mu_y == 2 (mu_x mu_y): scaling by 2 is exact
    Bn = sigma_xy.mul_(2).add_(C2)
    n = A * Bn
    Cd = p.add_(mu2).add_(C1)
    Dd = sigma_x.add_(sigma_y).add_(C2)
    d = Cd * Dd
    qq = n.div_(d)
    s0 = torch.rsub(qq, 1).div_(2)
    mask = None
    if keep:  # where clamp's backward passes the gradient
        mask = ((s0 >= 0).logical_and_(s0 <= 1) if CLAMP_GRAD_INCLUSIVE else (s0 > 0).logical_and_(s0 < 1))
    out = s0.clamp_(0, 1).mean(1, keepdim=True).mul_(alpha).add_(l1.mul_(1 - alpha))
    return out, ((t1, xp, mu_x, A, Bn, Cd, Dd, d, qq, mask) if keep else None)


class _PhotometricError(torch.autograd.Function):
    """Eq. (2) of a prediction against a target given by its :class:`TargetStats`, with a
    hand-written backward.

    Hand-written because autograd's backward of :func:`_ssim_l1` makes some eighty memory passes
    (expanded channel means, the clamp's three-op mask, ``n / d`` recomputed, ``2 mu_x`` built
    twice by ``pow``'s backward, padded copies in every 3x3 adjoint); this one computes the same
    floating-point operations on every element, in autograd's order (including the order in which
    the four uses of ``mu_x`` and of the padded input add up), so the gradient is the same bit for
    bit (``tests/test_loss_equality.py``; ``tests/test_speed_opts.py`` compares it with autograd),
    with fewer passes: the scalar chain on the (B,1,H,W) gradient before it is broadcast, the
    clamp's mask saved by the forward, ``n / d`` reused, negations folded into subtractions,
    ``2 x`` scalings moved where they are exact."""

    @staticmethod
    def forward(ctx, x, y, yp, mu_y, mu2, sigma_y, alpha):
        out, saved = _photometric_forward(x, y, yp, mu_y, mu2, sigma_y, alpha, keep=True)
        ctx.save_for_backward(yp, mu_y, *saved)
        ctx.alpha = alpha
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        yp, mu_y, t1, xp, mu_x, A, Bn, Cd, Dd, d, qq, mask = ctx.saved_tensors
        alpha = ctx.alpha
        # out = alpha mean_c(clamp(s0)) + (1 - alpha) mean_c(|t1|), s0 = (1 - n/d) / 2:
        # autograd's g * alpha, expand / 3, where(mask), / 2, negation, in that order, on (B,1,H,W)
        g_r = torch.where(mask, (g * alpha).div_(3).div_(2), 0.0)  # = -dL/d(n/d)
        u = g_r / d  # = -dL/dn  (autograd: (-g_r) / d)
        g_d = torch.div(qq, d).mul_(g_r)  # dL/dd = -(-g_r) ((n/d)/d)
        a = u * A  # = -dL/dBn
        b = u.mul_(Bn)  # = -dL/dA
        g_Cd = g_d * Dd
        g_Dd = g_d.mul_(Cd)  # = dL/dsigma_x = dL/d(box3(xp xp))
        m2 = mu_x * 2  # pow's backward: g * (2 mu_x)
        two_mu_y = mu_y * 2
        # dL/dmu_x: the contributions of 2 mu_x mu_y (q1), mu_x ** 2 in d (p3), mu_x mu_y in
        # sigma_xy (p2) and mu_x ** 2 in sigma_x (p1), summed in autograd's order ((q1 + p3) + p2) + p1
        g_mu = g_Cd.mul_(m2)
        tmp = b.mul_(two_mu_y)
        g_mu.sub_(tmp)
        torch.mul(a, two_mu_y, out=tmp)
        g_mu.add_(tmp)
        torch.mul(g_Dd, m2, out=tmp)
        g_mu.sub_(tmp)
        del tmp, m2, two_mu_y
        # the three 3x3 adjoints share one zero-framed buffer (the interior is rewritten each time)
        gp = _pad2_div9(a, -4.5)  # dL/dbxy = -2a: -2a / 9 == a / -4.5
        gxp = _sum9(gp, xp.new_empty(xp.shape)).mul_(yp)
        torch.div(g_Dd, 9.0, out=gp[..., 2:-2, 2:-2])
        tmp = _sum9(gp, xp.new_empty(xp.shape)).mul_(xp)
        # dL/dxp: ((xp yp's + xp xp's first) + xp xp's second) + mu_x's, autograd's order
        gxp.add_(tmp).add_(tmp)
        torch.div(g_mu, 9.0, out=gp[..., 2:-2, 2:-2])
        gxp.add_(_sum9(gp, tmp))
        del gp, tmp
        gx = torch.ops.aten.reflection_pad2d_backward(gxp, t1, [1, 1, 1, 1])
        gx.add_(t1.sgn().mul_((g * (1 - alpha)).div_(3)))
        return gx, None, None, None, None, None, None


def _photometric_eager(x: Tensor, y: Tensor, yp: Tensor, mu: Tensor, mu2: Tensor, sigma: Tensor, alpha: float) -> Tensor:
    """:func:`_ssim_l1` without autograd's graph: the fused CPU kernel where it applies
    (:mod:`dcpi.losses._fused_cpu`, the same bits); else the hand-written Function when ``x``
    needs a gradient, the lean forward otherwise (the identity errors of the auto-mask)."""
    if _fused.applies(x):
        return _fused.photometric_error(x, y, yp, mu, mu2, sigma, alpha, C1, C2)
    if x.requires_grad and torch.is_grad_enabled():
        return _PhotometricError.apply(x, y, yp, mu, mu2, sigma, alpha)
    return _photometric_forward(x, y, yp, mu, mu2, sigma, alpha, keep=False)[0]


#: ``_ssim_l1`` compiled by ``set_compiled`` (None: eager)
_COMPILED = None
#: the compiled kernel of the last ``set_compiled(True, **kwargs)``, kept so that switching back
#: and forth (``benchmarks/speed.py`` interleaves eager and compiled steps) does not recompile
_COMPILED_CACHE: dict = {}


def set_compiled(enabled: bool = True, **compile_kwargs) -> None:
    """Opt-in: run the per-pair SSIM + L1 kernel through ``torch.compile`` (one fused loop
    instead of some thirty memory-bound passes; the first call compiles, tens of seconds on a
    CPU). Its forward values are the eager ones bit for bit (the same operations in the same
    order; ``tests/test_speed_opts.py``); gradients agree to float32 rounding."""
    global _COMPILED
    if not enabled:
        _COMPILED = None
        return
    kwargs = {"dynamic": False, **compile_kwargs}
    key = repr(sorted(kwargs.items()))
    if key not in _COMPILED_CACHE:
        _COMPILED_CACHE[key] = torch.compile(_ssim_l1, **kwargs)
    _COMPILED = _COMPILED_CACHE[key]


def _ssim(x: Tensor, st: TargetStats) -> Tensor:
    """Monodepth2's SSIM dissimilarity of ``x`` against a target given by its statistics (the
    same operations, in the same order, as :func:`ssim_dissimilarity`)."""
    xp = _pad(x)
    mu_x = mean3(xp)
    mu_y = st.mu
    sigma_x = mean3(xp * xp) - mu_x**2
    sigma_xy = mean3(xp * st.yp) - mu_x * mu_y
    n = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    d = (mu_x**2 + st.mu2 + C1) * (sigma_x + st.sigma + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM(x, y)) / 2 per pixel, averaged over channels' statistics: (B,C,H,W)."""
    x = _pad(x)
    y = _pad(y)
    mu_x = mean3(x)
    mu_y = mean3(y)
    sigma_x = mean3(x * x) - mu_x**2
    sigma_y = mean3(y * y) - mu_y**2
    sigma_xy = mean3(x * y) - mu_x * mu_y
    n = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    d = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85,
                      stats: TargetStats | None = None) -> Tensor:
    """Eq. (2) per pixel: ``alpha (1-SSIM)/2 + (1-alpha) |pred - target|_1`` -> (B,1,H,W).

    ``stats``: the target's :func:`target_stats`, when the caller compares several predictions
    with one target (the objective: every source frame and scale); computed here otherwise. A
    target that requires grad is not data: it takes the plain path."""
    if target.requires_grad:
        l1 = (pred - target).abs().mean(1, keepdim=True)
        return alpha * ssim_dissimilarity(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1
    st = target_stats(target) if stats is None else stats
    return (_COMPILED or _photometric_eager)(pred, *st, alpha)


def min_reprojection_loss(
    reprojection: list[Tensor],
    identity: list[Tensor] | None = None,
    identity_bias: float = 1e-5,
    mean_over: str = "all",
    min_identity: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Monodepth2's per-pixel minimum over source frames, with auto-masking.

    Args:
        reprojection: per-source-frame errors of the warped sources, each (B,1,H,W).
        identity: per-source-frame errors of the *unwarped* sources (auto-masking), or None.
        identity_bias: added to the identity errors so that exact ties go to the reprojection
            (Monodepth2 adds random noise of 1e-5 instead; a constant keeps the loss
            deterministic and flip-invariant).
        min_identity: ``min_identity_error(identity, identity_bias)`` precomputed (the objective
            shares it between scales); replaces ``identity``.

    Returns (loss, min_error (B,1,H,W), automask (B,1,H,W) bool). ``automask`` is True where a
    reprojection beats every identity error. ``mean_over="valid"``: the loss is the mean of
    ``min_error`` over those pixels (0 if there are none). ``mean_over="all"`` (the default,
    Monodepth2's): the mean over every pixel of the minimum over reprojection *and* identity errors,
    so an auto-masked pixel still counts, with its identity error (which has no gradient).
    """
    if mean_over not in ("valid", "all"):
        raise ValueError(f"mean_over must be 'valid' or 'all', got {mean_over!r}")
    min_rep = _min_of(reprojection)
    if min_identity is None and identity is not None:
        min_identity = min_identity_error(identity, identity_bias)
    if min_identity is None:
        mask = torch.ones_like(min_rep, dtype=torch.bool)
        return min_rep.mean(), min_rep, mask
    mask = min_rep < min_identity
    if mean_over == "all":
        return torch.minimum(min_rep, min_identity).mean(), min_rep, mask
    return masked_mean(min_rep, mask), min_rep, mask


def min_identity_error(identity: list[Tensor], identity_bias: float = 1e-5) -> Tensor:
    """The auto-mask's per-pixel minimum of the identity errors plus ``identity_bias``."""
    return _min_of([e + identity_bias for e in identity])


def _min_of(errors: list[Tensor]) -> Tensor:
    """Per-pixel minimum of (B,1,H,W) maps: ``cat(errors, 1).min(1)``'s values, as elementwise
    ``where`` (a reduction over the channel dimension is slow on the CPU); the gradient goes to
    the first minimum, and a NaN propagates, as with ``min``."""
    out = errors[0]
    for e in errors[1:]:
        out = torch.where((e < out) | torch.isnan(e), e, out)
    return out


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness on the mean-normalised disparity (Monodepth2):
    ``|d_x d*| exp(-|d_x I|) + |d_y d*| exp(-|d_y I|)`` with ``d* = d / mean(d)``."""
    norm = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    gdx = (norm[..., :, :-1] - norm[..., :, 1:]).abs()
    gdy = (norm[..., :-1, :] - norm[..., 1:, :]).abs()
    gix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    giy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()
