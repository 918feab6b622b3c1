"""The objective's loss values and gradients against stored golden values.

Every loss term, mask size and map of ``dcpi_objective``, and the gradient with respect to each of
its inputs (disparities at 4 scales, poses, flow), on fixed seeded batches (``make_inputs``), must
match ``tests/data/loss_golden.json`` within the tolerances below. A golden case holds only outputs:
each term, mask sizes, the maps' absolute sums, and per gradient its norm, sum, max |g| and 256
entries at fixed random positions; a checksum of the inputs guards against a change of the
generator itself. A last case runs the networks of the synthetic config (ResNet18, PoseNet, DIS +
refiner) and compares the gradient norm of every parameter tensor; it is skipped (not failed) when
the networks' outputs themselves differ (not the loss code's doing).

How the golden file was made: ``python tests/test_loss_equality.py --write --store`` at commit
4b5b455 (the code before issue 37 item 6, which kept the values of c93a79c bit for bit: the
hand-written photometric backward, the sources stacked in reverse, the fused C++ kernel on), on an
AMD EPYC (AVX2), torch 2.14.1, 2 threads; the file's ``made`` field records this. Its cases equal,
entry for entry, the c93a79c reference that 4b5b455 stored for this CPU (``tests/data/loss_reference.json``).

Tolerances (not bits): float32 rounding differs between CPUs (an AVX2 EPYC and the earlier
machine differed by ~4e-6 relative on the loss), between the fused kernel and the torch reference
of eq. (2) (``DCPI_PHOTOMETRIC_KERNEL=torch``), and with the order in which a gradient's
contributions are summed (issue 37 stacks the sources in their natural order). Values: ``RTOL``
relative. Gradient norms and max |g|: ``RTOL`` relative; a gradient's sum and sampled entries:
``GRAD_TOL`` of the tensor's max |g| (one entry is a long float32 sum; its own relative error is
not meaningful). Measured on the golden CPU after issue 37 item 6: values equal; gradient entries
within 1e-7 of max |g| with the fused kernel, 3.5e-6 with the torch reference.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

GOLDEN = Path(__file__).resolve().parent / "data" / "loss_golden.json"
RTOL = 1e-5
GRAD_TOL = 3e-5
B, H, W = 2, 96, 320
N_SAMPLES = 256

# cfg overrides per case (dcpi.losses.LossConfig fields) and objective keyword arguments
#: c93a79c's defaults, pinned: the paper's gradient routing and the photometric mean over valid
#: pixels. Today's defaults are the release's routing and Monodepth2's mean over all pixels (issue
#: #14), which the "full_variants" case covers
PAPER_ROUTING = dict(cgdc_grad=["depth", "pose"], dpc_grad=["depth", "pose"], bsca_grad=["depth", "pose", "flow"],
                     photometric_mean="valid")
CASES = {
    "pcg": dict(cfg=dict(photometric_mean="valid"), kw=dict(cpg_on=False, dpc_on=False)),
    "full": dict(cfg=dict(PAPER_ROUTING), kw=dict(cpg_on=True, dpc_on=True)),
    "full_variants": dict(
        cfg=dict(photometric_mean="all", mask_out_of_bounds=True, derotation="subtract", triangulation="paper",
                 normal_weight=0.1, cgdc_grad=["depth", "pose_tz"], dpc_grad=["depth", "pose", "flow"],
                 bsca_grad=["flow"]),
        kw=dict(cpg_on=True, dpc_on=True), pseudo_depth=True),
    "no_automask_cgdc_only": dict(cfg=dict(automask=False, dpc=False, bsca=False, **PAPER_ROUTING),
                                  kw=dict(cpg_on=True, dpc_on=False)),
}


def _smooth_noise(g: torch.Generator, shape, k: int) -> torch.Tensor:
    x = torch.rand(*shape, generator=g, dtype=torch.float64)
    return F.avg_pool2d(x, k, 1, k // 2, count_include_pad=False)


def make_inputs(seed: int = 17) -> dict:
    """A seeded batch: textured frames [0, -1, +1] with a moving camera, sigmoid disparities at
    4 scales near the scene's, poses T_{t->s} and a noisy flow F^O_{t->t+1}. Built in float64,
    returned as float32 leaves (those that the losses differentiate require grad)."""
    from dcpi import geometry as geo

    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = 0.58 * W * (1 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 1, 1] = 1.92 * H * (1 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 0, 2] = (W - 1) / 2 + torch.rand(B, generator=g, dtype=torch.float64)
    K[:, 1, 2] = (H - 1) / 2 - torch.rand(B, generator=g, dtype=torch.float64)
    K[:, 2, 2] = 1
    rows = torch.linspace(0, 1, H, dtype=torch.float64).reshape(1, 1, H, 1)
    depth = 4.0 + 40.0 * (1 - rows) ** 2 + 3.0 * _smooth_noise(g, (B, 1, H, W), 9) * 2
    texture = 0.25 * _smooth_noise(g, (B, 3, H, W), 3) + 0.75 * _smooth_noise(g, (B, 3, H, W), 7)
    texture = (texture - texture.amin((2, 3), keepdim=True)) / (texture.amax((2, 3), keepdim=True)
                                                               - texture.amin((2, 3), keepdim=True))
    vec = {-1: torch.tensor([0.002, -0.01, 0.001, -0.03, 0.01, -0.35], dtype=torch.float64),
           1: torch.tensor([-0.003, 0.012, -0.001, 0.02, -0.01, 0.4], dtype=torch.float64)}
    poses = {}
    frames = [texture]
    for fid in (-1, 1):
        v = vec[fid].expand(B, 6) * (1 + 0.1 * torch.rand(B, 1, generator=g, dtype=torch.float64))
        T = geo.pose_vec2mat(v.float()).double()
        poses[fid] = T
        flow, _ = geo.rigid_flow(depth.float(), K.float(), T.float())
        # approximate the source image: the texture moved by minus the flow, plus a brightness change
        src, _ = geo.warp(texture.float(), -flow)
        frames.append((src.double() * (0.97 + 0.06 * torch.rand(B, 1, 1, 1, generator=g, dtype=torch.float64))
                       + 0.02 * _smooth_noise(g, (B, 3, H, W), 3)).clamp(0, 1))
    frames = torch.stack(frames, 1).float()
    gt_flow, _ = geo.rigid_flow(depth.float(), K.float(), poses[1].float())
    flow = gt_flow.double() + 1.5 * (_smooth_noise(g, (B, 2, H, W), 5) - 0.5) + 0.3 * (
        torch.rand(B, 2, H, W, generator=g, dtype=torch.float64) - 0.5)
    disp_gt = ((1 / depth) - 0.01) / (10 - 0.01)
    logit = torch.log(disp_gt / (1 - disp_gt))
    disps = {}
    for s in range(4):
        lg = F.avg_pool2d(logit, 2**s) if s else logit
        lg = lg + 0.3 * (torch.rand(lg.shape, generator=g, dtype=torch.float64) - 0.5)
        disps[s] = torch.sigmoid(lg).float().requires_grad_(True)
    pseudo = (depth * 1.7).float()
    pseudo[:, :, :8] = 0  # no pseudo depth in the top rows
    return {"frames": frames, "frame_ids": [0, -1, 1], "disps": disps,
            "poses": {k: T.float().requires_grad_(True) for k, T in poses.items()}, "K": K.float(),
            "flow": flow.float().requires_grad_(True), "pseudo_depth": pseudo}


def _checksum(inp: dict) -> list[float]:
    parts = [inp["frames"], inp["K"], inp["flow"], inp["pseudo_depth"], *inp["disps"].values(), *inp["poses"].values()]
    return [float(p.detach().double().sum()) for p in parts] + [float(p.detach().double().abs().sum()) for p in parts]


def _grad_summary(g: torch.Tensor, n: int = N_SAMPLES) -> dict:
    g = g.detach().double().flatten()
    idx = torch.randperm(g.numel(), generator=torch.Generator().manual_seed(g.numel()))[:n]
    return {"norm": float(g.norm()), "sum": float(g.sum()), "absmax": float(g.abs().max()),
            "nonzero": int((g != 0).sum()), "samples": g[idx].tolist()}


def run_case(name: str) -> dict:
    from dcpi.losses import LossConfig, dcpi_objective

    case = CASES[name]
    inp = make_inputs()
    cfg = LossConfig(**case["cfg"])
    out = dcpi_objective(inp["frames"], inp["frame_ids"], inp["disps"], inp["poses"], inp["K"], cfg, flow=inp["flow"],
                         pseudo_depth=inp["pseudo_depth"] if case.get("pseudo_depth") else None, **case["kw"])
    out["loss"].backward()
    res = {"checksum": _checksum(inp), "loss": float(out["loss"].detach()),
           "terms": {k: float(v.detach()) for k, v in out["terms"].items()},
           "masks": {k: int(v.sum()) for k, v in out["masks"].items()},
           "maps": {k: float(v.detach().double().abs().sum()) for k, v in out["maps"].items()},
           "grads": {}}
    for s, d in inp["disps"].items():
        res["grads"][f"disp{s}"] = _grad_summary(d.grad)
    for fid, T in inp["poses"].items():
        res["grads"][f"pose{fid}"] = _grad_summary(T.grad)
    if inp["flow"].grad is not None:
        res["grads"]["flow"] = _grad_summary(inp["flow"].grad)
    return res


def run_networks() -> dict:
    """One full DCPI objective on the synthetic config's networks (ResNet18, PoseNet, DIS +
    refiner), from seeded initial weights; gradient norms of every parameter tensor."""
    from dcpi.losses import LossConfig, dcpi_objective
    from dcpi.models import PoseNet, create_depth_net, create_flow_net

    torch.manual_seed(0)
    nets = {"depth": create_depth_net("resnet18"), "pose": PoseNet(), "flow": create_flow_net("opencv_dis", refine=True)}
    for n in nets.values():
        n.train()
    inp = make_inputs()
    frames = inp["frames"]
    disps = nets["depth"](frames[:, 0])
    poses = {fid: nets["pose"].pose(frames[:, 0], frames[:, i], fid) for i, fid in ((1, -1), (2, 1))}
    flow = nets["flow"](frames[:, 0], frames[:, 2])
    net_sum = [float(d.detach().double().sum()) for d in disps.values()] + \
        [float(T.detach().double().sum()) for T in poses.values()] + [float(flow.detach().double().abs().sum())]
    out = dcpi_objective(frames, inp["frame_ids"], disps, poses, inp["K"], LossConfig(**PAPER_ROUTING), flow=flow, cpg_on=True,
                         dpc_on=True)
    out["loss"].backward()
    grads = {f"{k}.{p}": float(t.grad.double().norm()) for k, n in nets.items()
             for p, t in n.named_parameters() if t.grad is not None}
    return {"checksum": _checksum(inp), "net_outputs": net_sum, "loss": float(out["loss"].detach()),
            "terms": {k: float(v.detach()) for k, v in out["terms"].items()}, "param_grad_norms": grads}



# --------------------------------------------------------------------------- comparison
def _close(a: float, b: float, rtol: float = RTOL, scale: float | None = None) -> bool:
    ref = abs(b) if scale is None else scale
    return abs(a - b) <= rtol * ref + 1e-30


def _check_scalars(got: dict, ref: dict, where: str) -> list[str]:
    return [f"{where}.{k}: {got[k]!r} vs golden {v!r} (rel {abs(got[k] - v) / max(abs(v), 1e-30):.2e})"
            for k, v in ref.items() if not _close(got[k], v)]


def compare_case(got: dict, ref: dict) -> list[str]:
    """The differences of a :func:`run_case` result from its golden case beyond the tolerances."""
    if not all(_close(a, b) for a, b in zip(got["checksum"], ref["checksum"], strict=True)):
        return ["inputs differ from the golden case's (make_inputs or dcpi.geometry's pose/warp changed)"]
    errs = _check_scalars({"loss": got["loss"]}, {"loss": ref["loss"]}, "")
    errs += _check_scalars(got["terms"], ref["terms"], "terms")
    errs += _check_scalars(got["maps"], ref["maps"], "maps")
    if got["masks"] != ref["masks"]:
        errs.append(f"mask sizes {got['masks']} vs golden {ref['masks']}")
    if set(got["grads"]) != set(ref["grads"]):
        errs.append(f"gradients of {sorted(got['grads'])} vs golden {sorted(ref['grads'])}")
    for k, r in ref["grads"].items():
        if k not in got["grads"]:
            continue
        g = got["grads"][k]
        for q in ("norm", "absmax"):
            if not _close(g[q], r[q]):
                errs.append(f"grad {k} {q}: {g[q]!r} vs golden {r[q]!r}")
        if not _close(g["sum"], r["sum"], GRAD_TOL, scale=r["absmax"] * math.sqrt(len(r["samples"]))):
            errs.append(f"grad {k} sum: {g['sum']!r} vs golden {r['sum']!r}")
        bad = [i for i, (a, b) in enumerate(zip(g["samples"], r["samples"], strict=True))
               if not _close(a, b, GRAD_TOL, scale=r["absmax"])]
        if bad:
            i = bad[0]
            errs.append(f"grad {k}: {len(bad)} of {len(r['samples'])} sampled entries differ, e.g. "
                        f"{g['samples'][i]!r} vs {r['samples'][i]!r} (absmax {r['absmax']!r})")
    return errs


def compare_networks(got: dict, ref: dict) -> list[str] | None:
    """Differences of the networks case; None when the networks' outputs themselves differ."""
    if not all(_close(a, b) for a, b in zip(got["net_outputs"], ref["net_outputs"], strict=True)):
        return None
    errs = _check_scalars({"loss": got["loss"]}, {"loss": ref["loss"]}, "")
    errs += _check_scalars(got["terms"], ref["terms"], "terms")
    if set(got["param_grad_norms"]) != set(ref["param_grad_norms"]):
        return errs + ["the networks' parameter names differ"]
    # a parameter's gradient is a long float32 sum through the networks' backward: compared at RTOL of its
    # own norm or GRAD_TOL of the largest gradient norm of its network
    for k, v in ref["param_grad_norms"].items():
        net = k.split(".")[0]
        scale = max(x for kk, x in ref["param_grad_norms"].items() if kk.startswith(net + "."))
        if not (_close(got["param_grad_norms"][k], v) or _close(got["param_grad_norms"][k], v, GRAD_TOL, scale=scale)):
            errs.append(f"grad norm {k}: {got['param_grad_norms'][k]!r} vs golden {v!r}")
    return errs


def golden() -> dict:
    return json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("name", list(CASES))
def test_losses_and_gradients_match_the_golden_values(name):
    errs = compare_case(run_case(name), golden()["cases"][name])
    assert not errs, "\n".join(errs)


def test_networks_gradients_match_the_golden_values():
    got = run_networks()
    errs = compare_networks(got, golden()["networks"])
    if errs is None:
        pytest.skip("the networks' outputs differ from the golden run's (not the loss code's doing)")
    assert not errs, "\n".join(errs)


def test_the_comparison_can_fail():
    """A change of a loss term by 3 RTOL, or of one gradient entry by 3 GRAD_TOL of its max, is
    caught; half of each is not; so is a change of the networks' loss."""
    data = golden()
    ref = data["cases"]["full"]

    def changed(term: float, entry: float) -> list[str]:
        got = json.loads(json.dumps(ref))
        got["terms"]["dpc"] *= 1 + term
        got["grads"]["flow"]["samples"][3] += entry * ref["grads"]["flow"]["absmax"]
        return compare_case(got, ref)

    errs = changed(3 * RTOL, 3 * GRAD_TOL)
    assert any("terms.dpc" in e for e in errs) and any("grad flow: 1 of" in e for e in errs)
    assert not changed(RTOL / 2, GRAD_TOL / 2)
    net = json.loads(json.dumps(data["networks"]))
    net["loss"] *= 1 + 3 * RTOL
    assert compare_networks(net, data["networks"])
    assert not compare_networks(data["networks"], data["networks"])


def made() -> dict:
    """How a golden file is made: the commit, the CPU, torch, threads and the photometric kernel."""
    import platform
    import subprocess

    from dcpi import settings
    from dcpi.losses import _fused_cpu

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    cpu = platform.processor()
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    kernel = "cpp" if _fused_cpu.applies(torch.zeros(1, 3, 2, 2)) else "torch"
    return {"command": "python tests/test_loss_equality.py --write --store", "commit": commit, "cpu": cpu,
            "capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "kernel": kernel, "setting": settings.get().photometric_kernel}


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_loss_equality.py --write [--store]  (prints, or stores in tests/data)")
    torch.set_num_threads(2)
    data = {"made": made(), "cases": {name: run_case(name) for name in CASES}, "networks": run_networks()}
    text = json.dumps(data, separators=(",", ":")) + "\n"
    if "--store" in sys.argv:
        GOLDEN.write_text(text)
        print(f"wrote {GOLDEN} ({len(text) / 1024:.0f} KiB): {data['made']}")
    else:
        print(text)
