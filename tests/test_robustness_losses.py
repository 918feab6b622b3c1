"""Robustness of the losses (issue 10): degenerate-geometry fuzz and mixed precision.

1. Fuzz: every loss and geometry function, and its gradient, on >= 10k random cases that mix
   the degenerate configurations (t = 0; R = I with F = 0; points behind the target or the
   source camera; flows far outside the image; depth 0, 1e-8, 1e6; extreme but NaN-free
   values) with ordinary ones, directly and through ``dcpi_objective``. Every value and every
   gradient must be finite; so must they in the exact degenerate configurations the fuzz only
   approaches.
2. AMP: the losses called directly under autocast (bf16 on the CPU) are float32 and match a float32
   run (the objective: ``tests/test_robustness_objective.py``; geometry:
   ``tests/test_robustness_geometry.py``; the module and the Trainer: ``tests/test_robustness_module.py``).
"""
from __future__ import annotations

import time

import torch

from dcpi import geometry as geo
from dcpi.losses import (
    LossConfig,
    bsca_loss,
    cgdc_loss,
    dcpi_objective,
    dpc_loss,
    edge_aware_smoothness,
    min_reprojection_loss,
    normal_loss,
    photometric_error,
)
from tests.conftest import bf16_autocast

# ----------------------------------------------------------------------------------------------
# degenerate geometry fuzz
# ----------------------------------------------------------------------------------------------

H, W = 8, 12
B = 128
ROUNDS = 80  # B * ROUNDS = 10240 cases
SCALES = (0, 1, 2)  # 8x12, 4x6, 2x3
CATEGORIES = (
    "ordinary",        # random plausible motion, flow = rigid flow + noise
    "t_zero",          # pure rotation, t = 0
    "R_I_F_0",         # R = I and F = 0 (random t)
    "static",          # R = I, t = 0, F = 0, constant depth / disparity (also exactly 0 or 1)
    "behind_target",   # depth <= 0 (negative, 0, -1e-8), also with t = 0 (points at the centre)
    "behind_source",   # small depth, t3 large and negative
    "source_plane",    # R = I and D = -t3 exactly at some pixels: z = 0 in the source camera
    "flow_outside",    # flows of +-1e4 px, or onto the derotation's line at infinity
    "extreme_depth",   # depth in {0, 1e-8, 1e6}, disparity in {0, 1, 1e-12}
    "extreme_all",     # rotations up to 10 rad, |t| up to 1e3, flows 1e4, depths 1e6 / 1e-8
    "t3_zero",         # lateral motion: t3 = 0 or |t3| < 1e-5 (focus of expansion at infinity)
)


def _pick(gen, shape, values):
    """Elementwise random choice among ``values``."""
    v = torch.tensor(values, dtype=torch.float32)
    return v[torch.randint(len(values), shape, generator=gen)]


def _rand(gen, *shape, lo=0.0, hi=1.0):
    return lo + (hi - lo) * torch.rand(*shape, generator=gen)


def _sign(gen, *shape):
    return torch.randint(0, 2, shape, generator=gen).float() * 2 - 1


def _disp_map(gen, cat, h, w):
    """A (1,h,w) sigmoid disparity for the objective (values in [0,1], exact 0/1 included)."""
    d = _rand(gen, 1, h, w, lo=0.01, hi=0.99)
    if cat in ("extreme_depth", "extreme_all", "behind_target"):
        special = _pick(gen, (1, h, w), [0.0, 1.0, 1e-12, 1 - 1e-7, 1e-30])
        d = torch.where(torch.rand(1, h, w, generator=gen) < 0.6, special, d)
    elif cat == "behind_source":
        d = _rand(gen, 1, h, w, lo=0.9, hi=1.0)  # depth ~ 0.1
    elif cat == "static":
        d = torch.full((1, h, w), float(_pick(gen, (1,), [0.0, 1.0, float(_rand(gen, 1))])))
    elif cat == "source_plane":
        d = torch.where(torch.rand(1, h, w, generator=gen) < 0.5, torch.full_like(d, 0.25), d)
    return d


def make_cases(seed: int, n: int | None = None):
    """One batch of ``n`` (default B) fuzz cases, one category per element (each ~n/11)."""
    from dcpi.geometry import disp_to_depth

    n = B if n is None else n
    gen = torch.Generator().manual_seed(seed)
    cats = [CATEGORIES[int(i) % len(CATEGORIES)] for i in torch.randperm(n, generator=gen)]
    K = torch.zeros(n, 3, 3)
    K[:, 0, 0] = _rand(gen, n, lo=4, hi=30)
    K[:, 1, 1] = _rand(gen, n, lo=4, hi=30)
    K[:, 0, 2] = _rand(gen, n, lo=0, hi=W - 1)
    K[:, 1, 2] = _rand(gen, n, lo=0, hi=H - 1)
    K[:, 2, 2] = 1
    rot = 0.05 * torch.randn(n, 3, generator=gen)
    t = 0.3 * torch.randn(n, 3, generator=gen)
    t[:, 2] = -_rand(gen, n, lo=0.05, hi=1.0)
    depth = _rand(gen, n, 1, H, W, lo=0.5, hi=80.0)  # raw depth for the direct calls
    rdisp = _rand(gen, n, 1, H, W, lo=0.0, hi=1.0)  # raw nonnegative disparity (smoothness)
    pseudo = _rand(gen, n, 1, H, W, lo=0.1, hi=10.0)
    pseudo = torch.where(torch.rand(n, 1, H, W, generator=gen) < 0.1, _pick(gen, (n, 1, H, W), [0.0, -1.0]), pseudo)
    frames = torch.rand(n, 3, 3, H, W, generator=gen)
    noise = torch.randn(n, 2, H, W, generator=gen)
    flow_kind = torch.zeros(n)  # 0: rigid flow of the objective's depth + noise, 1: as set, 2: horizon
    flow = torch.zeros(n, 2, H, W)
    disps = {s: torch.zeros(n, 1, H // 2**s, W // 2**s) for s in SCALES}
    for b, cat in enumerate(cats):
        for s in SCALES:
            disps[s][b] = _disp_map(gen, cat, H // 2**s, W // 2**s)
        if cat == "t_zero":
            t[b] = 0
        elif cat == "R_I_F_0":
            rot[b] = 0
            flow_kind[b] = 1  # F = 0
        elif cat == "static":
            rot[b] = 0
            t[b] = 0
            flow_kind[b] = 1
            depth[b] = float(_rand(gen, 1, lo=0.5, hi=50))
            rdisp[b] = float(_pick(gen, (1,), [0.0, 1.0, 1e-12]))
            frames[b, :] = frames[b, 0]
            if float(_rand(gen, 1)) < 0.5:
                frames[b] = 0.0  # constant (textureless) frames as well
        elif cat == "behind_target":
            depth[b] = torch.where(torch.rand(1, H, W, generator=gen) < 0.7,
                                   _pick(gen, (1, H, W), [0.0, -1e-8, -1e-3, -1.0, -50.0, 1e-8]), depth[b])
            rdisp[b] = _pick(gen, (1, H, W), [0.0, 1e-12, 1.0])
            u = float(_rand(gen, 1))
            if u < 0.25:
                t[b] = 0  # depth 0 and t = 0: points exactly at the camera centre (z = 0)
            elif u < 0.5:
                t[b, 2] = 0  # z = 0 exactly in the source camera as well
        elif cat == "behind_source":
            depth[b] = _rand(gen, 1, H, W, lo=1e-3, hi=1.0)
            t[b, 2] = -float(_rand(gen, 1, lo=10.0, hi=1e3))
        elif cat == "source_plane":
            rot[b] = 0
            t[b, 2] = -float(disp_to_depth(torch.tensor(0.25))[1])  # the objective's depth where disp = 0.25
            depth[b] = torch.where(torch.rand(1, H, W, generator=gen) < 0.5, -t[b, 2], depth[b])
        elif cat == "flow_outside":
            flow_kind[b] = 1
            flow[b] = torch.where(torch.rand(2, H, W, generator=gen) < 0.5, 1e4 * _sign(gen, 2, H, W),
                                  _rand(gen, 2, H, W, lo=-1e4, hi=1e4))
            if float(_rand(gen, 1)) < 0.5:  # flows onto the line at infinity of the derotation
                flow_kind[b] = 2
                rot[b] = _rand(gen, 3, lo=-2.0, hi=2.0)
        elif cat == "extreme_depth":
            depth[b] = _pick(gen, (1, H, W), [0.0, 1e-8, 1e6, 1.0, 10.0])
            rdisp[b] = _pick(gen, (1, H, W), [0.0, 1e-12, 1.0, 1e8])
            if float(_rand(gen, 1)) < 0.3:
                t[b] = 0
        elif cat == "extreme_all":
            rot[b] = _rand(gen, 3, lo=-10.0, hi=10.0)
            t[b] = _rand(gen, 3, lo=-1e3, hi=1e3)
            flow_kind[b] = 1
            flow[b] = _pick(gen, (2, H, W), [1e4, -1e4, 0.0, 1e-6, 3e3])
            depth[b] = _pick(gen, (1, H, W), [1e6, 1e-8, 0.0, 1e3, 5.0])
            K[b, 0, 0] = float(_pick(gen, (1,), [1e-2, 1e4]))
        elif cat == "t3_zero":
            t[b, 2] = float(_pick(gen, (1,), [0.0, 1e-7, -1e-7, -9e-6]))
    vec = torch.cat([rot, t], 1)
    with torch.no_grad():
        T = geo.pose_vec2mat(vec)
        # ordinary flows: the rigid flow of the objective's depth, plus noise (so that the CPG
        # losses have valid pixels)
        d0 = disp_to_depth(disps[0])[1]
        rflow, _ = geo.rigid_flow(d0, K, T)
        rflow = torch.nan_to_num(rflow, nan=0.0, posinf=1e4, neginf=-1e4).clamp(-1e4, 1e4)
        # horizon flows: p_s = p_t + F on the line h3 . p~_s = 0, h3 the last row of K R^T K^-1
        # (the derotated source point is at infinity)
        h3 = (K.double() @ T[:, :3, :3].double().transpose(1, 2) @ torch.linalg.inv(K.double()))[:, 2]
        pix = geo.pixel_grid(n, H, W, dtype=torch.float64)
        lin = h3[:, 0, None, None] * pix[:, 0] + h3[:, 1, None, None] * pix[:, 1] + h3[:, 2, None, None]
        nrm = (h3[:, :2] ** 2).sum(1).clamp_min(1e-12)[:, None, None]
        hflow = torch.stack([-lin * h3[:, 0, None, None] / nrm, -lin * h3[:, 1, None, None] / nrm], 1).float()
    scale = _pick(gen, (n, 1, 1, 1), [0.0, 0.1, 1.0, 5.0])
    kind = flow_kind.reshape(n, 1, 1, 1)
    flow = torch.where(kind == 0, rflow + scale * noise, torch.where(kind == 2, hflow, flow))
    return {"cats": cats, "K": K, "vec": vec, "depth": depth, "rdisp": rdisp, "pseudo": pseudo,
            "frames": frames, "flow": flow, "disps": disps}


def round_config(r: int) -> tuple[LossConfig, str]:
    """All switches on, the normal loss on; triangulation, derotation, out-of-bounds masking,
    outlier masks and gradient routing vary across rounds."""
    all_grad = ["depth", "pose", "flow"]
    kw = dict(
        triangulation=("lsq", "paper")[r % 2],
        derotation=("subtract", "homography")[(r // 2) % 2],
        mask_out_of_bounds=bool((r // 4) % 2),
        normal_weight=0.1,
    )
    if (r // 8) % 2:  # no outlier mask: every valid pixel enters the mean (harder)
        kw.update(cgdc_outlier=None, dpc_outlier=None, bsca_outlier=None)
    if (r // 16) % 2:  # every CPG loss may update depth, pose and flow
        kw.update(cgdc_grad=all_grad, dpc_grad=all_grad, bsca_grad=all_grad)
    return LossConfig(**kw), ",".join(f"{k}={v}" for k, v in kw.items())


class Failures:
    """Collects non-finite values / gradients: per (function, quantity), how many cases, which
    categories, and the first case (seed and batch element) to reproduce it."""

    def __init__(self) -> None:
        self.by_key: dict[str, dict] = {}
        self.count = 0

    def check(self, where: str, tensors: dict[str, torch.Tensor | None], cats: list[str], seed: int) -> None:
        for name, x in tensors.items():
            if x is None:
                continue
            if x.dim() == 0:
                if not torch.isfinite(x):
                    self._add(f"{where}: {name}", "(whole batch)", seed, -1)
                continue
            bad = ~torch.isfinite(x.reshape(x.shape[0], -1)).all(1)
            for b in bad.nonzero().flatten().tolist():
                self._add(f"{where}: {name}", cats[b], seed, b)

    def _add(self, key: str, cat: str, seed: int, b: int) -> None:
        self.count += 1
        e = self.by_key.setdefault(key, {"n": 0, "cats": {}, "first": (seed, b, cat)})
        e["n"] += 1
        e["cats"][cat] = e["cats"].get(cat, 0) + 1

    def report(self) -> str:
        return "\n".join(f"{k}: {e['n']} cases {e['cats']}; first: make_cases(seed={e['first'][0]}) element "
                         f"{e['first'][1]} ({e['first'][2]})" for k, e in self.by_key.items())


def _grads(out: torch.Tensor, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
    """Gradients of ``out`` (weighted by ones if it is not a scalar) w.r.t. every input."""
    if not out.requires_grad:
        return {}
    names = list(inputs)
    g = torch.autograd.grad(out, [inputs[n] for n in names], grad_outputs=torch.ones_like(out),
                            retain_graph=True, allow_unused=True)
    return {f"d/d{n}": gi for n, gi in zip(names, g, strict=True)}


def fuzz_objective(c: dict, cfg: LossConfig, seed: int, fails: Failures) -> dict[str, float]:
    disps = {s: d.clone().requires_grad_(True) for s, d in c["disps"].items()}
    vec = c["vec"].clone().requires_grad_(True)
    flow = c["flow"].clone().requires_grad_(True)
    T1 = geo.pose_vec2mat(vec)
    Tm = geo.pose_vec2mat(-vec)
    out = dcpi_objective(c["frames"], [0, -1, 1], disps, {-1: Tm, 1: T1}, c["K"], cfg, flow=flow,
                         cpg_on=True, dpc_on=True, pseudo_depth=c["pseudo"])
    inputs = {**{f"disp{s}": d for s, d in disps.items()}, "pose_vec": vec, "flow": flow}
    fails.check("objective", {"loss": out["loss"], **{f"term {k}": v for k, v in out["terms"].items()}},
                c["cats"], seed)
    fails.check("objective maps", dict(out["maps"]), c["cats"], seed)
    fails.check("objective d(loss)", _grads(out["loss"], inputs), c["cats"], seed)
    for k, v in out["terms"].items():
        fails.check(f"objective d(term {k})", _grads(v, inputs), c["cats"], seed)
    for k, m in out["masks"].items():
        assert m.dtype == torch.bool, k
    return {k: v.item() for k, v in out["terms"].items()}


def fuzz_direct(c: dict, cfg: LossConfig, seed: int, fails: Failures) -> None:
    """Each geometry function and each loss called directly, on raw (extreme) depths."""
    depth = c["depth"].clone().requires_grad_(True)
    rdisp = c["rdisp"].clone().requires_grad_(True)
    vec = c["vec"].clone().requires_grad_(True)
    flow = c["flow"].clone().requires_grad_(True)
    K = c["K"]
    frames = c["frames"]
    target, src = frames[:, 0], frames[:, 2]
    inputs = {"depth": depth, "rdisp": rdisp, "pose_vec": vec, "flow": flow}
    cats = c["cats"]

    T = geo.pose_vec2mat(vec)
    R, t = T[:, :3, :3], T[:, :3, 3]
    X = geo.backproject(depth, K)
    Xs = geo.transform_points(X, T)
    pix, pvalid = geo.project(Xs, K)
    rflow, rvalid = geo.rigid_flow(depth, K, T)
    frot, rot_valid = geo.rotational_flow(K, R, H, W)
    fhom, hom_valid = geo.derotate_flow(flow, K, R)
    warped, inb = geo.warp(src, flow)
    warped_r, inb_r = geo.warp(src, rflow)
    tri = {m: geo.triangulate_depth(flow, K, T, method=m, min_parallax=cfg.min_parallax) for m in ("lsq", "paper")}
    tri_max = geo.triangulate_depth(flow, K, T, max_depth=100.0)
    div = geo.flow_divergence(flow)
    grad_d = geo.depth_gradient(depth)
    cf_s, cd_s, dv_s = geo.dpc_terms(depth, flow - frot, K, t)
    t_h = (R.transpose(1, 2) @ t[:, :, None]).squeeze(-1)
    cf_h, cd_h, dv_h = geo.dpc_terms(depth, fhom, K, t_h)

    values = {
        "pose_vec2mat": T, "invert_pose": geo.invert_pose(T), "backproject": X, "transform_points": Xs,
        "project": pix, "rigid_flow": rflow, "rotational_flow": frot, "derotate_flow": fhom,
        "warp(flow)": warped, "warp(rigid_flow)": warped_r,
        "triangulate_depth(lsq)": tri["lsq"][0], "triangulate_depth(paper)": tri["paper"][0],
        "triangulate_depth(max_depth)": tri_max[0], "flow_divergence": div, "depth_gradient": grad_d,
        "dpc_terms(subtract) C_F": cf_s, "dpc_terms(subtract) C_D": cd_s,
        "dpc_terms(homography) C_F": cf_h, "dpc_terms(homography) C_D": cd_h,
    }
    for m in (pvalid, rvalid, rot_valid, hom_valid, inb, inb_r, tri["lsq"][1], tri["paper"][1], dv_s, dv_h):
        assert m.dtype == torch.bool and m.shape[1] == 1

    tri_depth, tri_valid = tri[cfg.triangulation]
    # photometric: the target against the warped source and (automask) the unwarped source
    e_flow = photometric_error(warped, target, cfg.ssim_alpha)
    e_rigid = photometric_error(warped_r, target, cfg.ssim_alpha)
    e_id = photometric_error(src, target, cfg.ssim_alpha)
    mr_loss, mr_min, _ = min_reprojection_loss([e_flow, e_rigid], [e_id, e_id])
    mr_loss_nomask, _, _ = min_reprojection_loss([e_rigid], None)
    n_loss, _ = normal_loss(depth, c["pseudo"], K)
    losses = {
        "cgdc_loss": cgdc_loss(tri_depth, depth, tri_valid, cfg.cgdc_outlier).loss,
        "cgdc_loss(no outlier mask)": cgdc_loss(tri_depth, depth, tri_valid, None).loss,
        "dpc_loss(subtract)": dpc_loss(cf_s, cd_s, dv_s & rot_valid, cfg.dpc_outlier).loss,
        "dpc_loss(homography)": dpc_loss(cf_h, cd_h, dv_h & hom_valid, cfg.dpc_outlier).loss,
        "dpc_loss(no outlier mask)": dpc_loss(cf_s, cd_s, dv_s & rot_valid, None).loss,
        "bsca_loss": bsca_loss(rflow, flow, rvalid, cfg.bsca_outlier).loss,
        "bsca_loss(no outlier mask)": bsca_loss(rflow, flow, rvalid, None).loss,
        "photometric_error(flow)": e_flow, "photometric_error(rigid)": e_rigid,
        "min_reprojection_loss": mr_loss, "min_reprojection_loss(min)": mr_min,
        "min_reprojection_loss(no automask)": mr_loss_nomask,
        "edge_aware_smoothness": edge_aware_smoothness(rdisp, target),
        "edge_aware_smoothness(1/depth)": edge_aware_smoothness(1.0 / depth.abs().clamp_min(1e-8), target),
        "normal_loss": n_loss,
    }
    for name, v in {**values, **losses}.items():
        fails.check(name, {"value": v, **_grads(v, inputs)}, cats, seed)


def run_fuzz(rounds: int = ROUNDS, seed0: int = 10_000):
    """Returns (number of cases, failures, cases per category, rounds in which each objective
    term was > 0)."""
    fails = Failures()
    n = 0
    per_cat = dict.fromkeys(CATEGORIES, 0)
    active: dict[str, int] = {}
    for r in range(rounds):
        seed = seed0 + r
        c = make_cases(seed)
        cfg, _ = round_config(r)
        terms = fuzz_objective(c, cfg, seed, fails)
        fuzz_direct(c, cfg, seed, fails)
        for k, v in terms.items():
            active[k] = active.get(k, 0) + int(v > 0)
        n += len(c["cats"])
        for cat in c["cats"]:
            per_cat[cat] += 1
    return n, fails, per_cat, active


def test_degenerate_geometry_fuzz_is_finite():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is several times faster on a shared CPU
    try:
        t0 = time.perf_counter()
        n, fails, per_cat, active = run_fuzz()
        dt = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    print(f"\nfuzz: {n} cases ({ROUNDS} rounds of {B}) in {dt:.1f} s; per category {per_cat}; "
          f"rounds with each term > 0: {active}")
    assert n >= 10_000
    assert min(per_cat.values()) >= 0.08 * n, per_cat  # every category has a meaningful share
    # the losses are not trivially masked out: every term is active in most rounds
    assert all(active[k] >= ROUNDS // 2 for k in ("photometric", "smoothness", "cgdc", "dpc", "bsca", "normal")), active
    assert fails.count == 0, f"{fails.count} non-finite values/gradients:\n" + fails.report()


def test_fuzz_covers_every_config_variant():
    """The fuzz's rounds exercise both triangulations, both derotations, with and without outlier
    masks, out-of-bounds masking and gradient routing, and the categories do what they say."""
    from dcpi.geometry import disp_to_depth

    seen = {round_config(r)[1] for r in range(ROUNDS)}
    assert len(seen) == 32
    c = make_cases(0)
    T = geo.pose_vec2mat(c["vec"])
    d0 = disp_to_depth(c["disps"][0])[1]
    z_obj = geo.transform_points(geo.backproject(d0, c["K"]), T)[:, 2]
    z_raw = geo.transform_points(geo.backproject(c["depth"], c["K"]), T)[:, 2]
    for b, cat in enumerate(c["cats"]):
        v, fl, d = c["vec"][b], c["flow"][b], c["depth"][b]
        if cat == "t_zero":
            assert (v[3:] == 0).all()
        if cat in ("R_I_F_0", "static"):
            assert (v[:3] == 0).all() and (fl == 0).all()
        if cat == "behind_target":
            assert (d <= 0).any()
        if cat == "behind_source":
            assert v[5] <= -10 and (z_raw[b] < 0).all()
        if cat == "source_plane":  # exactly on the source camera's plane, objective and direct
            assert (z_obj[b] == 0).any() and (z_raw[b] == 0).any()
        if cat == "extreme_depth":
            assert d.max() >= 1e6 and d.min() <= 1e-8
        if cat == "t3_zero":
            assert v[5].abs() < 1e-5
    cats = c["cats"]
    assert any(c["flow"][b].abs().max() == 1e4 for b, k in enumerate(cats) if k == "flow_outside")
    assert (c["disps"][0] == 0).any() and (c["disps"][0] == 1).any() and (c["disps"][0] == 1e-12).any()


def _exact_K(n=1):
    """Power-of-two focal length and integer principal point: K^-1 is exact, so the degenerate
    configurations below hit z = 0 exactly rather than within rounding."""
    K = torch.tensor([[4.0, 0.0, 5.0], [0.0, 4.0, 3.0], [0.0, 0.0, 1.0]])
    return K.expand(n, 3, 3).clone()


def _rot_y_90():
    """Exactly 90 degrees about y (X_s = R X_t): the ray through column u = cx ends up parallel to
    the image plane (z = 0 exactly)."""
    return torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def test_exact_degenerate_configurations_are_finite():
    """Configurations that the random fuzz only approaches: z = 0 exactly after a 90-degree
    rotation (rotational_flow / derotate_flow / rigid_flow / triangulation), D = -t3 exactly, and
    the objective on exactly these poses. Values and gradients finite, masks False there."""
    Hh, Ww = 8, 12
    K = _exact_K(2)
    T = torch.eye(4).repeat(2, 1, 1)
    T[0, :3, :3] = _rot_y_90()
    T[1, :3, 3] = torch.tensor([0.0, 0.0, -2.0])  # pure forward motion
    T.requires_grad_(True)
    depth = torch.full((2, 1, Hh, Ww), 2.0)
    depth[:, :, :, :3] = 0.0
    depth = depth.requires_grad_(True)  # element 1: D = -t3 = 2 exactly
    flow = torch.zeros(2, 2, Hh, Ww, requires_grad=True)
    R = T[:, :3, :3]
    frot, rv = geo.rotational_flow(K, R, Hh, Ww)
    fhom, hv = geo.derotate_flow(flow, K, R)
    rfl, rfv = geo.rigid_flow(depth, K, T)
    assert not rv[0, 0, :, 5].any() and not hv[0, 0, :, 5].any()  # u = cx = 5: z = 0 exactly
    assert not rfv[1].any()  # every point of element 1 on the source camera's plane, or at its centre
    tri = [geo.triangulate_depth(flow, K, T, method=m) for m in ("lsq", "paper")]
    cf, cd, dv = geo.dpc_terms(depth, flow - frot, K, T[:, :3, 3])
    assert not dv[1].any()  # D + t3 = 0
    outs = {"rotational_flow": frot, "derotate_flow": fhom, "rigid_flow": rfl, "tri_lsq": tri[0][0],
            "tri_paper": tri[1][0], "C_F": cf, "C_D": cd,
            "bsca": bsca_loss(rfl, flow + 1.0, rfv, None).loss, "dpc": dpc_loss(cf, cd, dv & rv, None).loss,
            "cgdc": cgdc_loss(tri[0][0], depth, tri[0][1], None).loss}
    for name, v in outs.items():
        assert torch.isfinite(v).all(), name
        for g in torch.autograd.grad(v, [depth, T, flow], torch.ones_like(v), retain_graph=True, allow_unused=True):
            assert g is None or torch.isfinite(g).all(), name
    # the objective on the same exact poses (disparity 0.25 -> depth -t3 for element 1)
    from dcpi.geometry import disp_to_depth

    disp = torch.full((2, 1, Hh, Ww), 0.25, requires_grad=True)
    T2 = T.detach().clone()
    T2[1, 2, 3] = -disp_to_depth(torch.tensor(0.25))[1]
    T2.requires_grad_(True)
    frames = torch.rand(2, 3, 3, Hh, Ww, generator=torch.Generator().manual_seed(0))
    for tri_m, der in (("lsq", "subtract"), ("paper", "homography")):
        cfg = LossConfig(triangulation=tri_m, derotation=der, normal_weight=0.1, cgdc_outlier=None,
                         dpc_outlier=None, bsca_outlier=None, cgdc_grad=["depth", "pose", "flow"],
                         dpc_grad=["depth", "pose", "flow"], mask_out_of_bounds=True)
        out = dcpi_objective(frames, [0, -1, 1], {0: disp}, {-1: T2, 1: T2}, K, cfg, flow=flow,
                             pseudo_depth=torch.rand(2, 1, Hh, Ww))
        assert torch.isfinite(out["loss"]), out["terms"]
        for g in torch.autograd.grad(out["loss"], [disp, T2, flow], allow_unused=True):
            assert g is None or torch.isfinite(g).all()


# ----------------------------------------------------------------------------------------------
# mixed precision (autocast)
# ----------------------------------------------------------------------------------------------


def test_losses_are_float32_under_autocast():
    """The losses called directly under autocast: float32 results equal to the float32 run."""
    gen = torch.Generator().manual_seed(3)
    x, y = torch.rand(2, 3, 16, 24, generator=gen), torch.rand(2, 3, 16, 24, generator=gen)
    d = 1 + 10 * torch.rand(2, 1, 16, 24, generator=gen)
    dg = d * (1 + 0.1 * torch.randn(2, 1, 16, 24, generator=gen))
    fl = torch.randn(2, 2, 16, 24, generator=gen)
    valid = torch.rand(2, 1, 16, 24, generator=gen) > 0.2
    K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]]).expand(2, 3, 3)

    def run():
        return {
            "photometric_error": photometric_error(x, y),
            "min_reprojection_loss": min_reprojection_loss([photometric_error(x, y)], [photometric_error(y, y)])[0],
            "edge_aware_smoothness": edge_aware_smoothness(1 / d, x),
            "normal_loss": normal_loss(d, dg, K)[0],
            "cgdc_loss": cgdc_loss(dg, d, valid, None).loss,
            "dpc_loss": dpc_loss(dg, d, valid, None).loss,
            "bsca_loss": bsca_loss(fl, fl + 0.1, valid, None).loss,
        }

    ref = run()
    with bf16_autocast():
        out = run()
    for k, v in out.items():
        assert v.dtype == torch.float32, (k, v.dtype)
        torch.testing.assert_close(v, ref[k], rtol=1e-5, atol=1e-7, msg=k)
