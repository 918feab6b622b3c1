"""The DCPI-Depth objective as one pure function of network outputs (no networks inside).

``dcpi_objective`` combines

* the PCG stream (eq. 2): per-scale min-reprojection photometric loss with auto-masking and
  edge-aware smoothness (Monodepth2), with disparities upsampled to full resolution;
* the CPG stream on the pair (t, t+1): CGDC (eq. 7) between D^C and D^G triangulated from the
  FlowNet's F^O and the pose (eqs. 3-6), and DPC (eq. 15) from F^Tra = F^O - F^Rot
  (eqs. 9-14);
* BSCA (eq. 16) between the rigid flow F^R (eq. 1) and F^O;
* the optional pseudo-depth normal loss (SC-DepthV3).

Total: ``L_pcg + lambda (L_c + w_d L_d + w_b L_b) + w_n L_n``.

Gradient routing (which of depth, pose, flow each CPG loss may update) is explicit in
``LossConfig``: each ``*_grad`` list names the inputs a loss may update. ``"pose"`` routes the
full 6-DoF ``T``; ``"pose_tz"`` only its forward translation ``t_z`` (the official release's L_c:
rotation and ``t_x, t_y`` get no gradient). The defaults, measured (``docs/fidelity.md``,
section 11): L_c and L_d reach the pose through ``t_z`` only and L_b trains only the FlowNet (the
release's routing); the FlowNet is updated only by L_b (F^O is detached in L_c and L_d, as the
paper says; the release does not detach it); F^Rot is detached in L_d. ``docs/fidelity.md``
records paper vs release vs ours for each.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from dcpi import geometry as geo
from dcpi._checks import NON_NEGATIVE, POSITIVE, UNIT, check_field_types, check_ranges
from dcpi.losses import _fused_cpu as _fused
from dcpi.losses.common import masked_mean, valid_fraction
from dcpi.losses.cpg import BscaError, bsca_loss, cgdc_loss, dpc_loss
from dcpi.losses.normal import NormalReduction, PseudoResize, normal_loss
from dcpi.losses.photometric import (
    edge_aware_smoothness,
    min_identity_error,
    min_reprojection_loss,
    photometric_error,
    target_stats,
)

GradTarget = Literal["depth", "pose", "pose_tz", "flow"]
_GRAD_TARGETS = ("depth", "pose", "pose_tz", "flow")


@dataclass
class LossConfig:
    """Hyper-parameters of the objective (``DCPIDepth(loss=...)``; YAML ``model.init_args.loss``).

    Defaults are the paper's or, where it states none, the official release's (docs/fidelity.md,
    section 5).

    Args:
        ssim_alpha: weight of SSIM against L1 in the photometric error, eq. (2) (0.85).
        automask: Monodepth2's auto-mask (pixels where the unwarped source fits better are left out).
        photometric_mean: ``"all"`` (default): Monodepth2's mean over every pixel of the per-pixel
            min(reprojection, identity) errors; ``"valid"``: the mean over the auto-mask's pixels
            only (our earlier default; ``all`` measured better, docs/fidelity.md, section 5).
        smoothness_weight: edge-aware disparity smoothness, divided by 2^scale (1e-3).
        mask_out_of_bounds: leave out pixels that reproject outside the source (Monodepth2 keeps
            them, border padding).
        min_depth, max_depth: the range of ``disp_to_depth`` (the release: 0.1 / 80).
        cgdc, dpc, bsca: switches of L_c (eq. 7), L_d (eq. 15) and L_b (eq. 16).
        cpg_weight: lambda in ``L_pcg + lambda (L_c + dpc_weight L_d + bsca_weight L_b)``; the
            release's 0.01 (the paper states none).
        dpc_weight, bsca_weight: the release's 0.2 each.
        cgdc_outlier, dpc_outlier, bsca_outlier: relative-error outlier thresholds of L_c, L_d,
            L_b (2, 0.2, 0.5); ``None`` disables that mask.
        triangulation: ``"lsq"`` (least squares over both image axes) or ``"paper"`` (eq. 6 as
            printed); see docs/fidelity.md, section 2.
        derotation: ``"homography"`` (exact) or ``"subtract"`` (eq. 9 as printed, first order in
            the rotation).
        min_parallax: pixels whose translational parallax per unit depth ratio is below this
            many pixels are left out of the triangulation mask (``geometry.triangulate_depth``).
        normal_weight: weight of the SC-DepthV3-style normal loss on a pseudo depth (0: off; the
            release's KITTI script: 0.01).
        cgdc_grad, dpc_grad, bsca_grad: what each loss may update, a subset of ``depth``,
            ``pose`` (the full T), ``pose_tz`` (its t_z only, the release's L_c) and ``flow``.
            Defaults: the release's ``[depth, pose_tz]``, ``[depth, pose_tz]``, ``[flow]``; the
            paper's reading (both streams updated by every loss) is ``[depth, pose]``,
            ``[depth, pose]``, ``[depth, pose, flow]``. ``flow`` in ``cgdc_grad`` / ``dpc_grad``
            lets L_c / L_d train the FlowNet (the release does; the paper: "updated solely by"
            eq. 16); the module then trains the FlowNet even with ``bsca`` off.
        normal_reduction: the normal loss over the 3 normal channels, ``"sum"`` (ours: the L1 norm)
            or ``"mean"`` (the release's and SC-DepthV3's ``(n - n^).abs().mean()``: a third).
        pseudo_depth_resize: how a pseudo depth of another size than the depth is resized before
            the normal loss: ``"nearest"`` (ours) or ``"bilinear"`` (the release's trainer).
        bsca_error: eq. (16)'s relative error, ``"per_pixel"`` (ours: ``||F^R - F^O||_1 /
            ||F^O||_1``) or ``"per_component"`` (the release: u and v each on its own, each masked
            by ``bsca_outlier`` on its own; :func:`dcpi.losses.bsca_loss`).
        bsca_scale: the scale whose (upsampled) depth makes L_b's rigid flow F^R (eq. 1): 0 (ours,
            the full-resolution depth) or e.g. 2 (the release: the last scale of its loop over
            [0, 1, 2]). The DepthNet must give that scale.
        release_flow_bias: add the release's pixel -> flow bias ``[u'/(W-1), v'/(H-1)]`` (up to
            1 px, a defect of the release: ``geometry.release_flow_bias``) to the flows it converts
            that way and we compute: L_b's rigid flow (eq. 1) and, with ``derotation: subtract``,
            F^Rot (eq. 10). Off by default; for reproducing the release only.

    The last five reproduce the release where it differs from us (issue 38); their defaults are
    ours, and none is measured yet (``docs/fidelity.md``, section 5).
    """

    ssim_alpha: float = 0.85
    automask: bool = True
    photometric_mean: Literal["valid", "all"] = "all"  # Monodepth2's; the measured winner (docs/fidelity.md)
    smoothness_weight: float = 1e-3  # divided by 2^scale
    mask_out_of_bounds: bool = False  # Monodepth2 keeps them (border padding)
    min_depth: float = 0.1
    max_depth: float = 100.0
    cgdc: bool = True
    dpc: bool = True
    bsca: bool = True
    cpg_weight: float = 0.01  # lambda: the release's `dcpi_weights` (the paper states none)
    dpc_weight: float = 0.2
    bsca_weight: float = 0.2
    cgdc_outlier: float | None = 2.0
    dpc_outlier: float | None = 0.2
    bsca_outlier: float | None = 0.5
    triangulation: Literal["lsq", "paper"] = "lsq"
    derotation: Literal["subtract", "homography"] = "homography"  # exact, or eq. (9) as printed
    min_parallax: float = 0.1
    normal_weight: float = 0.0
    # the release's routing (measured the better on the full image, docs/fidelity.md section 11)
    cgdc_grad: list[GradTarget] = field(default_factory=lambda: ["depth", "pose_tz"])
    dpc_grad: list[GradTarget] = field(default_factory=lambda: ["depth", "pose_tz"])
    bsca_grad: list[GradTarget] = field(default_factory=lambda: ["flow"])
    # the release's forms as options (issue 38; docs/fidelity.md, section 5); defaults are ours
    normal_reduction: NormalReduction = "sum"
    pseudo_depth_resize: PseudoResize = "nearest"
    bsca_error: BscaError = "per_pixel"
    bsca_scale: int = 0
    release_flow_bias: bool = False

    def __post_init__(self) -> None:
        check_field_types(self)
        # a negative weight would train *against* its loss without a word (issue 39)
        check_ranges(self, {
            "ssim_alpha": UNIT, "smoothness_weight": NON_NEGATIVE, "min_depth": POSITIVE, "max_depth": POSITIVE,
            "cpg_weight": NON_NEGATIVE, "dpc_weight": NON_NEGATIVE, "bsca_weight": NON_NEGATIVE,
            # 0 keeps no pixel (an empty mask; the losses stay finite), None switches the mask off
            "cgdc_outlier": NON_NEGATIVE, "dpc_outlier": NON_NEGATIVE, "bsca_outlier": NON_NEGATIVE,
            "min_parallax": NON_NEGATIVE, "normal_weight": NON_NEGATIVE, "bsca_scale": NON_NEGATIVE,
        })
        if self.max_depth <= self.min_depth:
            raise ValueError(f"LossConfig.max_depth ({self.max_depth}) must be larger than min_depth ({self.min_depth})")
        for name in ("cgdc_grad", "dpc_grad", "bsca_grad"):
            targets = set(getattr(self, name))
            bad = targets - set(_GRAD_TARGETS)
            if bad:
                raise ValueError(f"LossConfig.{name}: unknown gradient targets {sorted(bad)}; "
                                 f"expected a subset of {list(_GRAD_TARGETS)}")
            if {"pose", "pose_tz"} <= targets:
                raise ValueError(f"LossConfig.{name}: 'pose' (full T) and 'pose_tz' (t_z only) exclude "
                                 "each other; give one")

    def trains_flow_net(self) -> bool:
        """Whether a loss may update the FlowNet: L_b whenever it is on (whatever ``bsca_grad``, as
        before), L_c and L_d when they are on and their routing names ``flow``."""
        return self.bsca or (self.cgdc and "flow" in self.cgdc_grad) or (self.dpc and "flow" in self.dpc_grad)


def _route(x: Tensor, who: str, allowed: Sequence[str]) -> Tensor:
    return x if who in allowed else x.detach()


def _route_pose(T: Tensor, allowed: Sequence[str]) -> Tensor:
    """``T`` with the gradient path that ``allowed`` names: the full ``T`` (``"pose"``), its
    forward translation ``t_z = T[:, 2, 3]`` only (``"pose_tz"``, the release's L_c), or none.

    Same values in every case; only the autograd path differs."""
    if "pose" in allowed:
        return T
    if "pose_tz" not in allowed:
        return T.detach()
    onehot = torch.zeros_like(T)
    onehot[:, 2, 3] = 1.0
    return T.detach() + onehot * (T - T.detach())


def _zero(ref: Tensor) -> Tensor:
    return ref.new_zeros(())


def dcpi_objective(
    frames: Tensor,
    frame_ids: list[int],
    disps: dict[int, Tensor],
    poses: dict[int, Tensor],
    K: Tensor,
    cfg: LossConfig,
    flow: Tensor | None = None,
    cpg_on: bool = True,
    dpc_on: bool = True,
    pseudo_depth: Tensor | None = None,
    return_maps: bool = False,
) -> dict[str, Any]:
    """Compute every loss term.

    Args:
        frames: (B,F,3,H,W) un-augmented frames in [0,1], ordered as ``frame_ids``; the target
            is the frame whose id is 0.
        disps: {scale: (B,1,H/2^s,W/2^s)} sigmoid disparities of the DepthNet.
        poses: {frame_id: T_{t->s} (B,4,4)} for every non-zero frame id.
        K: (B,3,3) intrinsics at (H,W).
        flow: F^O_{t->t+1} (B,2,H,W) from the FlowNet (needed when a CPG loss is active).
        cpg_on / dpc_on: the schedule (:class:`dcpi.losses.schedule.CPGSchedule`); a loss is active only if its switch
            in ``cfg`` and the schedule both allow it.
        return_maps: also return the per-pixel maps of the losses (below), for diagnostics
            (:mod:`dcpi.vis`). The loss values are the same either way (the maps are references
            to what was computed, detached).

    Returns a dict with ``loss`` (total), ``terms`` {name: scalar}, ``masks`` {name: bool map},
    ``fractions`` {name: valid fraction} and ``maps`` (depth, depth_geo, flow_rigid, flow_opt)
    for logging. With ``return_maps`` ``maps`` also holds, at scale 0 and per source frame id,
    ``pcg_warped`` {fid: (B,3,H,W)} (the source warped into the target view),
    ``pcg_flow_rigid`` {fid: (B,2,H,W)} and ``pcg_error`` {fid: (B,1,H,W)} (eq. 2's error,
    before the out-of-bounds masking), and the per-pixel relative errors ``error_cgdc``,
    ``error_dpc``, ``error_bsca`` (B,1,H,W) of the active CPG losses (their masks are in
    ``masks``).
    """
    # Every loss runs in float32 even under autocast (the networks' outputs may be fp16/bf16).
    with torch.autocast(frames.device.type, enabled=False):
        return _dcpi_objective_f32(
            frames.float(), frame_ids, {s: d.float() for s, d in disps.items()},
            {k: T.float() for k, T in poses.items()}, K.float(), cfg,
            flow=None if flow is None else flow.float(), cpg_on=cpg_on, dpc_on=dpc_on,
            pseudo_depth=None if pseudo_depth is None else pseudo_depth.float(), return_maps=return_maps)


def _dcpi_objective_f32(frames: Tensor, frame_ids: list[int], disps: dict[int, Tensor], poses: dict[int, Tensor],
                        K: Tensor, cfg: LossConfig, flow: Tensor | None, cpg_on: bool, dpc_on: bool,
                        pseudo_depth: Tensor | None, return_maps: bool) -> dict[str, Any]:
    H, W = frames.shape[-2:]
    target = frames[:, frame_ids.index(0)]
    sources = {fid: frames[:, i] for i, fid in enumerate(frame_ids) if fid != 0}
    rays = geo.pixel_rays(K, H, W)  # K^{-1} p~, shared by every back-projection of this step
    terms, masks, maps, depths = _pcg_terms(target, sources, disps, poses, K, cfg, rays, return_maps)
    depth0 = maps["depth"]

    use_c = cfg.cgdc and cpg_on
    use_d = cfg.dpc and cpg_on and dpc_on
    use_b = cfg.bsca and cpg_on
    terms["cgdc"] = terms["dpc"] = terms["bsca"] = _zero(target)
    if use_c or use_d or use_b:
        if 1 not in poses:
            raise ValueError("the CPG stream needs frame id +1 in frame_ids (pair t, t+1)")
        if flow is None:
            raise ValueError("the CPG stream needs the FlowNet's flow F^O_{t->t+1}")
        if use_b and cfg.bsca_scale not in depths:
            raise ValueError(f"LossConfig.bsca_scale ({cfg.bsca_scale}): the DepthNet gave the scales {sorted(depths)}")
        _cpg_terms(depths, poses[1], flow, K, cfg, rays, use_c, use_d, use_b, terms, masks, maps, return_maps)

    terms["normal"] = _zero(target)
    if cfg.normal_weight > 0 and pseudo_depth is not None:
        terms["normal"], masks["normal"] = normal_loss(depth0, pseudo_depth, K, cfg.normal_reduction,
                                                       cfg.pseudo_depth_resize)

    total = (terms["photometric"] + terms["smoothness"]
             + cfg.cpg_weight * (terms["cgdc"] + cfg.dpc_weight * terms["dpc"] + cfg.bsca_weight * terms["bsca"])
             + cfg.normal_weight * terms["normal"])
    return {
        "loss": total,
        "terms": terms,
        "masks": masks,
        "fractions": {k: valid_fraction(v) for k, v in masks.items()},
        "maps": maps,
    }


def _pcg_terms(target: Tensor, sources: dict[int, Tensor], disps: dict[int, Tensor], poses: dict[int, Tensor],
               K: Tensor, cfg: LossConfig, rays: Tensor,
               return_maps: bool) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Any], dict[int, Tensor]]:
    """PCG stream, eq. (2) + smoothness: every scale's disparity upsampled to full resolution,
    min-reprojection over the source frames with auto-masking. Returns (terms, masks, maps,
    depths) with ``photometric``, ``smoothness``, the scale-0 ``automask`` and ``depth`` (scale 0),
    with ``return_maps`` the scale-0 ``pcg_warped``, ``pcg_flow_rigid``, ``pcg_error``, and
    ``depths`` {scale: its full-resolution depth} (L_b's ``bsca_scale``).

    Shared across scales and sources (same values, less work): the target's SSIM statistics,
    the identity errors' minimum (auto-mask) and the back-projection rays. The source frames
    of a scale go through eq. (1), the warp and eq. (2) as one batch of ``S*B`` (issue 17), in the
    order of ``frame_ids`` (rows ``i*B:(i+1)*B`` are the i-th source): every operation there is per
    sample, so each source's values are those of a call of its own, in half the calls for S = 2."""
    H, W = target.shape[-2:]
    B = target.shape[0]
    stacked = list(sources)
    S = len(stacked)
    stats = target_stats(target)
    min_idt = None
    if cfg.automask:
        min_idt = min_identity_error([photometric_error(src, target, cfg.ssim_alpha, stats) for src in sources.values()])
    # the sources stacked along the batch, with what each of their samples is compared with
    src_all = torch.cat([sources[f] for f in stacked])
    T_all = torch.cat([poses[f] for f in stacked])
    K_all, rays_all = K.repeat(S, 1, 1), rays.repeat(S, 1, 1)
    stats_all = type(stats)(*(t.repeat(S, 1, 1, 1) for t in stats))
    # the fused rigid warp gives only the warped sources: not where the out-of-view mask or the
    # maps need the flow and its masks
    fused_warp = (not cfg.mask_out_of_bounds and not return_maps
                  and _fused.rigid_grid_applies(rays_all, T_all, K_all))
    photo = _zero(target)
    smooth = _zero(target)
    masks: dict[str, Tensor] = {}
    maps: dict[str, Any] = {}
    if return_maps:
        maps.update(pcg_warped={}, pcg_flow_rigid={}, pcg_error={})
    depth0 = None
    depths: dict[int, Tensor] = {}
    for s in sorted(disps):
        disp = disps[s]
        full = disp.shape[-2:] == (H, W)
        disp_up = disp if full else F.interpolate(disp, (H, W), mode="bilinear", align_corners=False)
        _, depth = geo.disp_to_depth(disp_up, cfg.min_depth, cfg.max_depth)
        depths[s] = depth
        if s == 0:
            depth0 = depth
        depth_all = depth.repeat(S, 1, 1, 1)
        if fused_warp:  # eq. (1) and the warp's grid in one pass (the maths of the lines below)
            warped = geo.sample(src_all, _fused.rigid_grid(depth_all, rays_all, T_all, K_all))
        else:
            rflow, rvalid = geo.rigid_flow(depth_all, K_all, T_all, rays=rays_all)
            warped, inb = geo.warp(src_all, rflow, with_in_bounds=cfg.mask_out_of_bounds)
        err = photometric_error(warped, target, cfg.ssim_alpha, stats_all)
        if return_maps and s == 0:
            for name, t in (("pcg_warped", warped), ("pcg_flow_rigid", rflow), ("pcg_error", err)):
                maps[name].update(_rows(t.detach(), stacked, B))
        oob = None
        if cfg.mask_out_of_bounds:
            # out-of-view pixels cannot win the minimum
            assert inb is not None  # geo.warp gives it with with_in_bounds
            seen = inb & rvalid
            err = torch.where(seen, err, torch.full_like(err, 1e3))
            oob = seen.unflatten(0, (S, B)).any(0)
        errors = list(err.split(B))  # in the sources' order: the minimum's ties go to the first
        loss_s, min_rep, automask = min_reprojection_loss(errors, mean_over=cfg.photometric_mean, min_identity=min_idt)
        if oob is not None:
            automask = automask & oob
            loss_s = masked_mean(min_rep, automask)
        if s == 0:
            masks["automask"] = automask
        photo = photo + loss_s
        img_s = target if full else F.interpolate(target, disp.shape[-2:], mode="area")
        smooth = smooth + cfg.smoothness_weight / (2**s) * edge_aware_smoothness(disp, img_s)
    n = len(disps)
    return {"photometric": photo / n, "smoothness": smooth / n}, masks, {"depth": depth0, **maps}, depths


def _rows(t: Tensor, stacked: list[int], B: int) -> dict[int, Tensor]:
    """{frame id: its B rows} of a tensor whose batch holds the sources ``stacked``."""
    return dict(zip(stacked, t.split(B), strict=True))


def _cpg_terms(depths: dict[int, Tensor], T: Tensor, flow: Tensor, K: Tensor, cfg: LossConfig, rays: Tensor,
               use_c: bool, use_d: bool, use_b: bool, terms: dict[str, Tensor], masks: dict[str, Tensor],
               maps: dict[str, Any], return_maps: bool) -> None:
    """CPG stream + BSCA on the pair (t, t+1): CGDC (eq. 7) and DPC (eq. 15) on the scale-0 depth,
    BSCA (eq. 16) on the depth of ``cfg.bsca_scale``, each with the gradient routing of ``cfg``.
    Fills ``terms``, ``masks`` and ``maps`` in place (with ``return_maps`` also each active loss's
    ``error_<name>``)."""
    depth0 = depths[0]
    H, W = depth0.shape[-2:]
    if use_c:
        D = _route(depth0, "depth", cfg.cgdc_grad)
        Tc = _route_pose(T, cfg.cgdc_grad)
        Fo = _route(flow, "flow", cfg.cgdc_grad)
        depth_geo, tri_valid = geo.triangulate_depth(Fo, K, Tc, method=cfg.triangulation,
                                                     min_parallax=cfg.min_parallax, rays=rays)
        r = cgdc_loss(depth_geo, D, tri_valid, cfg.cgdc_outlier)
        terms["cgdc"] = r.loss
        masks["triangulation"] = tri_valid
        masks["cgdc"] = r.mask
        maps["depth_geo"] = depth_geo.detach()
        if return_maps:
            maps["error_cgdc"] = r.error.detach()
    if use_d:
        D = _route(depth0, "depth", cfg.dpc_grad)
        Td = _route_pose(T, cfg.dpc_grad)
        Fo = _route(flow, "flow", cfg.dpc_grad)
        # F^Rot (eq. 10) is detached: eq. (9) only removes the rotational part of the prior
        R = T[:, :3, :3].detach()
        if cfg.derotation == "subtract":
            frot, rot_valid = geo.rotational_flow(K, R, H, W)
            if cfg.release_flow_bias:
                frot = geo.release_flow_bias(frot)
            ftra, t_tra = Fo - frot, Td[:, :3, 3]
        else:
            ftra, rot_valid = geo.derotate_flow(Fo, K, R)
            t_tra = (R.transpose(1, 2) @ Td[:, :3, 3:]).squeeze(-1)
        c_f, c_d, dvalid = geo.dpc_terms(D, ftra, K, t_tra)
        r = dpc_loss(c_f, c_d, dvalid & rot_valid, cfg.dpc_outlier)
        terms["dpc"] = r.loss
        masks["dpc"] = r.mask
        if return_maps:
            maps["error_dpc"] = r.error.detach()
    if use_b:
        D = _route(depths[cfg.bsca_scale], "depth", cfg.bsca_grad)
        Tb = _route_pose(T, cfg.bsca_grad)
        Fo = _route(flow, "flow", cfg.bsca_grad)
        frig, rvalid = geo.rigid_flow(D, K, Tb, rays=rays)
        if cfg.release_flow_bias:
            frig = geo.release_flow_bias(frig)
        r = bsca_loss(frig, Fo, rvalid, cfg.bsca_outlier, cfg.bsca_error)
        terms["bsca"] = r.loss
        masks["bsca"] = r.mask
        maps["flow_rigid"] = frig.detach()
        if return_maps:
            maps["error_bsca"] = r.error.detach()
    maps["flow_opt"] = flow.detach()
